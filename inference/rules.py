"""Multiple Object Support Inference: the thesis' Procedure 2 (3.1.2), step by step, on the features of 2.5."""

from __future__ import annotations

import inspect

import numpy as np

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference import features as F
from supportmap.inference.hierarchical import floor_region
from supportmap.inference.regions import FRINGE_TOP, Region

# ---------------------------------------------------------------- Procedure 2's thresholds, by name
# (the keyword defaults of rules_support; config section inference.rules gives them by the lower-case names)
OVERLAP_MIN = 0.1  # horzSupport: share of the supported footprint over the supporter
GAP_TOL = 0.03  # horzSupport: 3 cm vertical slack for resting contact (Kinect noise plus the hidden contact strip)
PROX_MAX = 1.5  # findClosestSupport: f_p < 1 means close (2.5.1), 1.5 leaves room for large supporters' radii
# findBestSupport: supporters below are kept if their f_br is at least this share of the best f_br
# (several supporters are allowed: support by multiple objects)
BR_KEEP = 0.35
# findContainment: f_cnt above which support is containment (a quarter: one view sees mostly the part of a
# contained object that sticks out of its container)
CNT_MIN = 0.25
DEPTH_MIN = 0.5  # findRegionsInContact: f_depth above which two regions are in contact
# findContainment: a region whose footprint lies within a prop's (SINK_OVERLAP) and whose visible bottom is
# 1 cm (SINK_MIN, about the rim noise) below that prop's rim comes out of it, so it is contained even when
# only its top shows above the rim (f_cnt small)
SINK_MIN = 0.01
SINK_OVERLAP = 0.8
# support from the side by leaning: a flat slab (planarity >= LEAN_PLANARITY) whose face is tilted from
# vertical (|n_z| of its face normal within LEAN_TILT, about 9-37 degrees) and whose top lies at least
# LEAN_MIN (1.5 cm) further toward a touching region than its bottom leans on it, even where the stability
# test of eq. 2.5 passes (its foot is seen in front of its centroid; measured on the leaning books of 20
# generated scenes)
LEAN_PLANARITY = 0.9
LEAN_TILT = (0.15, 0.6)
LEAN_MIN = 0.015


def rules_support(regions: dict[int, Region], classes: dict[int, StructureClass], *,
                  overlap_min: float = OVERLAP_MIN, gap_tol: float = GAP_TOL, prox_max: float = PROX_MAX,
                  br_keep: float = BR_KEEP, cnt_min: float = CNT_MIN, depth_min: float = DEPTH_MIN,
                  sink_min: float = SINK_MIN, sink_overlap: float = SINK_OVERLAP,
                  beta1: float | None = None, beta2: float | None = None,
                  lean_planarity: float = LEAN_PLANARITY, lean_tilt: tuple[float, float] = LEAN_TILT,
                  lean_min: float = LEAN_MIN) -> list[SupportRelation]:
    """Support relations of every region by Procedure 2 (3.1.2; local ids; supporter 0 = the unseen floor).

    The thresholds are the module's constants of the same names in capitals (where each comes from);
    beta1, beta2: f_depth's logistic (eq. 2.2); None = features.DEPTH_BETA1 and DEPTH_BETA2 (the thesis'
    values; ``infer_support`` passes the support model's learned ones).
    """
    beta1 = F.DEPTH_BETA1 if beta1 is None else beta1
    beta2 = F.DEPTH_BETA2 if beta2 is None else beta2
    floor = floor_region(classes, regions)  # CanSeeFloor / findFloorRegion
    rels: list[SupportRelation] = []
    below_of: dict[int, list[int]] = {}
    for i in sorted(regions):
        m = classes.get(i, StructureClass.PROP)
        if m == StructureClass.FLOOR:
            continue
        if m in (StructureClass.STRUCTURE, StructureClass.FURNITURE):
            rels.append(SupportRelation(i, floor, SupportType.BELOW))
            continue
        below_of[i] = _support_from_below(regions, classes, i, floor, overlap_min, gap_tol, prox_max,
                                          br_keep, cnt_min)
    for i, below in below_of.items():
        for j in below:
            contained = j != F.FLOOR and (F.containment(regions[i], regions[j]) >= cnt_min or (
                classes.get(j) == StructureClass.PROP and _sunk(regions[i], regions[j], sink_min, sink_overlap)))
            t = SupportType.CONTAINMENT if contained else SupportType.BELOW  # findContainment
            rels.append(SupportRelation(i, j, t))
        lean = (lean_planarity, lean_tilt, lean_min)
        for j in _support_from_side(regions, classes, i, below, below_of, depth_min, beta1, beta2, lean):
            rels.append(SupportRelation(i, j, SupportType.SIDE))
    return rels


def _support_from_below(regions: dict[int, Region], classes: dict[int, StructureClass], i: int, floor: int,
                        overlap_min: float, gap_tol: float, prox_max: float, br_keep: float,
                        cnt_min: float) -> list[int]:
    """findSupportFromBelow over horzSupport, then findClosestSupport (f_p), then findBestSupport (f_br)."""
    a = regions[i]
    cands = []
    for j, b in regions.items():
        if j == i or classes.get(j) == StructureClass.STRUCTURE:
            continue
        if F.proximity(a, b) > F.FAR and j != floor:
            continue
        if _resting(a, b, overlap_min, gap_tol) or (
                F.containment_bound(a, b) >= cnt_min and F.containment(a, b) >= cnt_min):
            cands.append(j)
    if not cands:
        # nothing visible below: the floor if i is at floor height, else the closest lower region
        if floor == F.FLOOR and a.z_min - a.ground_z <= gap_tol:
            return [F.FLOOR]
        lower = [j for j, b in regions.items() if j != i and classes.get(j) != StructureClass.STRUCTURE
                 and F.vertical_gap(a, b) >= -gap_tol and F.horizontal_overlap(a, b) > 0]
        if not lower:
            return [floor]
        return [min(lower, key=lambda j: F.vertical_gap(a, regions[j]))]
    close = [j for j in cands if F.proximity(a, regions[j]) <= prox_max] or cands
    br = {j: F.boundary_ratio(a, regions[j]) for j in close}
    best = max(br.values())
    if best <= 0:
        return [min(close, key=lambda j: F.proximity(a, regions[j]))]
    return sorted((j for j in close if br[j] >= br_keep * best), key=lambda j: -br[j])


def _resting(a: Region, b: Region, overlap_min: float, gap_tol: float) -> bool:
    """horzSupport: the footprints overlap (either way: one view may see only the front face of the lower
    region) and a's bottom is within gap_tol of b's top; the cheap gap and overlap bounds decide first when
    they can."""
    g_lo, g_hi = F.vertical_gap_bounds(a, b)
    if g_lo > gap_tol or g_hi < -gap_tol or max(F.overlap_bound(a, b), F.overlap_bound(b, a)) < overlap_min:
        return False
    overlap = max(F.horizontal_overlap(a, b), F.horizontal_overlap(b, a))
    return overlap >= overlap_min and abs(F.vertical_gap(a, b)) <= gap_tol


def _sunk(a: Region, b: Region, sink_min: float, sink_overlap: float) -> bool:
    """a stands within b's footprint with its visible bottom below b's rim (b's body top, fringe cut)."""
    rim = b.body_top - FRINGE_TOP
    return a.z_min < rim - sink_min and F.horizontal_overlap(a, b) >= sink_overlap


def _face_tilt(a: Region) -> float:
    """|n_z| of the region's least-variance axis (its face normal for a flat slab); cached."""
    if "face_tilt" not in a.extra:
        q = a.points - a.points.mean(axis=0) if len(a.points) >= 3 else np.zeros((3, 3))
        _, vec = np.linalg.eigh(q.T @ q)
        a.extra["face_tilt"] = float(abs(vec[2, 0]))
    return a.extra["face_tilt"]


def _leans_on(a: Region, b: Region, planarity: float, tilt: tuple[float, float], lean_min: float) -> bool:
    """a is a flat slab tilted from vertical whose top lies further toward b than its bottom."""
    if len(a.points) < 30 or a.planarity < planarity or not tilt[0] <= _face_tilt(a) <= tilt[1]:
        return False
    z = a.points[:, 2]
    lo, hi = np.quantile(z, [0.15, 0.85])
    shift = a.points[z >= hi, :2].mean(axis=0) - a.points[z <= lo, :2].mean(axis=0)
    towards = b.centroid[:2] - a.centroid[:2]
    return float(shift @ towards) >= lean_min * max(float(np.linalg.norm(towards)), 1e-9)


def _support_from_side(regions: dict[int, Region], classes: dict[int, StructureClass], i: int, below: list[int],
                       below_of: dict[int, list[int]], depth_min: float, beta1: float, beta2: float,
                       lean: tuple[float, tuple[float, float], float]) -> list[int]:
    """findRegionsInContact (f_depth), minus regions below and regions i supports, kept if stable (f_stab)
    or when i leans on the region (a tilted slab, ``_leans_on``)."""
    a = regions[i]
    out = []
    for j in sorted(a.boundary_length):
        if j not in regions or j in below or classes.get(j) == StructureClass.FLOOR:
            continue
        if i in below_of.get(j, []):  # discardRegionsSupported: j rests on i
            continue
        b = regions[j]
        # chooseStableRegions (i unstable, j stable) or a lean, tested before the costlier f_depth contact
        if not (F.relative_stability(a, b) == 1 or (classes.get(j) == StructureClass.PROP and _leans_on(a, b, *lean))):
            continue
        if F.depth_boundary(a, b, beta1=beta1, beta2=beta2) >= depth_min:
            out.append(j)
    return out


# Procedure 2's thresholds by name, with their defaults: rules_support's keyword arguments
RULE_THRESHOLDS = {name: p.default for name, p in inspect.signature(rules_support).parameters.items()
                   if p.kind == inspect.Parameter.KEYWORD_ONLY}


def check_rule_thresholds(rule_thresholds: dict | None) -> dict:
    """``rule_thresholds`` as keyword arguments of ``rules_support``; ConfigError naming any unknown name.

    A None value stands for the default: for beta1 and beta2 that is the support model's learned
    f_depth logistic, so a config can list every name without overriding what training learned.
    """
    given = dict(rule_thresholds or {})
    unknown = sorted(set(given) - set(RULE_THRESHOLDS))
    if unknown:
        raise ConfigError(f"inference.rules: unknown threshold(s) {', '.join(map(repr, unknown))}; "
                          f"the known ones are {', '.join(RULE_THRESHOLDS)}")
    return {name: value for name, value in given.items() if value is not None}
