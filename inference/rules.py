"""Multiple Object Support Inference: the thesis' Procedure 2 (3.1.2), step by step, on the features of 2.5."""

from __future__ import annotations

import numpy as np

from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference import features as F
from supportmap.inference.hierarchical import floor_region
from supportmap.inference.regions import FRINGE_TOP, Region


def rules_support(regions: dict[int, Region], classes: dict[int, StructureClass], *,
                  overlap_min: float = 0.1, gap_tol: float = 0.03, prox_max: float = 1.5,
                  br_keep: float = 0.35, cnt_min: float = 0.25, depth_min: float = 0.5,
                  sink_min: float = 0.01, sink_overlap: float = 0.8,
                  beta1: float = -150.0, beta2: float = 4.5, lean_planarity: float = 0.9,
                  lean_tilt: tuple[float, float] = (0.15, 0.6), lean_min: float = 0.015) -> list[SupportRelation]:
    """Support relations of every region by Procedure 2 (local ids; supporter 0 = the unseen floor).

    overlap_min: share of the supported footprint over the supporter for "horzSupport";
    gap_tol: 3 cm vertical slack for resting contact (Kinect noise plus the hidden contact strip);
    prox_max: f_p < 1 means close (2.5.1), 1.5 leaves room for large supporters' radii;
    br_keep: supporters below keep if their f_br is at least this share of the best f_br
    (several supporters are allowed: support by multiple objects);
    cnt_min: f_cnt above which support is containment (a quarter: one view sees mostly the part
    of a contained object that sticks out of its container); depth_min: f_depth above which two
    regions are in contact; sink_min, sink_overlap: a region whose footprint lies within a prop's
    (sink_overlap) and whose visible bottom is 1 cm (sink_min, about the rim noise) below that prop's
    rim comes out of it, so it is contained even when only its top shows above the rim (f_cnt small).
    lean_planarity, lean_tilt, lean_min: a flat slab (planarity >= 0.9) whose face is tilted from
    vertical (|n_z| of its face normal within 0.15-0.6, about 9-37 degrees) and whose top lies at least
    1.5 cm further toward a touching region than its bottom leans on it: it is supported from the side
    even where the stability test of eq. 2.5 passes (its foot is seen in front of its centroid; measured
    on the leaning books of 20 generated scenes).
    """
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
                       lean: tuple[float, tuple[float, float], float] = (0.9, (0.15, 0.6), 0.015)) -> list[int]:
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
