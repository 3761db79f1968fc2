"""register_sequence: every view into one gravity-aligned frame, as a few named stages.

Per-view preparation (``prepare``) -> candidate pairs and pairwise registration (here) -> fallbacks
(``fallbacks``) -> refinement (``refine``) -> pose graph with the edge check (``posegraph``) -> for views
far apart, the global refinement and per-view check (``refine.refine_global``) -> gravity (here). Each
stage is a public function on plain data; ``RegistrationSettings`` (``settings``) names every number;
warnings are written by ``diagnosis.registration_warnings``.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from supportmap.datasets.errors import RegistrationError
from supportmap.datasets.types import View
from supportmap.registration.consistency import focal_scale_findings
from supportmap.registration.diagnosis import registration_warnings, unrelated_error
from supportmap.registration.fallbacks import fallback_pairs, pair_colour
from supportmap.registration.fusion import fuse_map
from supportmap.registration.gravity import estimate_gravity, given_gravity
from supportmap.registration.pairwise import PairReport
from supportmap.registration.posegraph import pose_graph_poses
from supportmap.registration.prepare import PreparedViews, prepare_views, register_view_pair
from supportmap.registration.refine import refine_global, refine_pairs, wide_capture
from supportmap.registration.settings import (BACKENDS, RegistrationSettings, gravity_keywords, pair_keywords,
                                              pose_graph_keywords)
from supportmap.registration.threads import in_background, parallel_map

__all__ = ["BACKENDS", "RegistrationResult", "RegistrationSettings", "align_gravity", "candidate_pairs",
           "colmap_registration", "register_pairs", "register_sequence"]


@dataclass
class RegistrationResult:
    """Poses (camera-to-world, +z up), the per-pair reports, lost views and timings."""

    poses: list[np.ndarray | None]
    pairs: list[PairReport] = field(default_factory=list)
    failed_views: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    gravity: np.ndarray = field(default_factory=lambda: np.eye(4))
    seconds: dict[str, float] = field(default_factory=dict)
    backend: str = "sift-icp"
    left_out: dict[int, str] = field(default_factory=dict)   # views the per-view check left out: the reason

    def as_json(self) -> dict:
        """The per-pair report written as registration.json."""
        return {"backend": self.backend, "failed_views": self.failed_views, "warnings": self.warnings,
                "left_out": [{"view": k, "reason": why} for k, why in self.left_out.items()],
                "gravity": np.round(self.gravity, 7).tolist(),
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()},
                "failed_pairs": [[p.i, p.j] for p in self.pairs if p.failed],
                "pairs": [p.as_json() for p in self.pairs]}


def candidate_pairs(n: int, circular: bool, extra_edges: int = 1) -> list[tuple[int, int]]:
    """Adjacent pairs, pairs up to ``extra_edges`` further apart, and the loop closure last -> first."""
    pairs = [(i, i + 1) for i in range(n - 1)]
    for gap in range(2, 2 + extra_edges):
        pairs += [(i, i + gap) for i in range(n - gap)]
    if circular and n > 2:
        pairs.append((n - 1, 0))
        for gap in range(2, 2 + extra_edges):
            pairs += [(n - gap + k, k) for k in range(gap) if n - gap + k > k + 1]
    return list(dict.fromkeys(pairs))


@contextmanager
def timing(seconds: dict[str, float], key: str) -> Iterator[None]:
    """``seconds[key]``: the wall time of the ``with`` block (a stage's entry in registration.json)."""
    t = time.perf_counter()
    yield
    seconds[key] = time.perf_counter() - t


def register_pairs(views: list[View], prepared: PreparedViews, circular: bool,
                   settings: RegistrationSettings = RegistrationSettings()) -> tuple[list[PairReport], dict]:
    """The candidate pairs (``candidate_pairs``) registered by SIFT + RANSAC + ICP, and their colour scores.

    A registered pair's colour agreement is scored on its thread at once (no idle thread at the end);
    the scores are returned as ``fallbacks.pair_colour``'s cache (id -> (pair, transform, score)).
    """
    keywords = pair_keywords(settings)
    colour_cache: dict = {}

    def registered(ij: tuple[int, int]) -> PairReport:
        p = register_view_pair(views, prepared, *ij, keywords)
        if settings.colour_factor > 0 and not p.failed:
            colour_cache[id(p)] = (p, p.transform, pair_colour(views, p, prepared.surfaces))
        return p

    todo = candidate_pairs(len(views), circular, settings.extra_edges)
    return parallel_map(registered, todo, settings.workers), colour_cache


def colmap_registration(views: list[View], seed: int = 0) -> list[np.ndarray | None]:
    """Raw poses of the views by pycolmap structure-from-motion (the colmap backend); RegistrationError
    when it registers no two of them together."""
    from supportmap.registration.colmap import colmap_poses

    raw = colmap_poses(views, seed=seed)
    n = len(views)
    if n >= 2 and sum(p is not None for p in raw) < 2:
        raise RegistrationError(
            f"pycolmap structure-from-motion registered no two of the {n} views together: they share no "
            "feature matches it could verify. They seem to be unrelated captures (or views too far apart to "
            "overlap); to process them one by one, run `supportmap run DIR --each`")
    return raw


def align_gravity(views: list[View], raw: list[np.ndarray | None], *, enabled: bool = True,
                  gravity_vector: tuple[float, float, float] | None = None, camera_pose=None,
                  voxel_size: float = 0.04, seed: int = 0) -> np.ndarray:
    """4x4 G taking the registration frame to a +z-up world (identity when ``enabled`` is off or no view is left).

    The given down vector or camera pose of view 0 (``gravity.given_gravity``), else the support plane
    of the coarsely fused cloud (``gravity.estimate_gravity``; GravityError, naming both options, when no
    plane can be trusted).
    """
    if gravity_vector is not None or camera_pose is not None:
        return given_gravity(raw, gravity_vector, camera_pose)
    if enabled and any(p is not None for p in raw):
        coarse = fuse_map(views, raw, voxel_size=voxel_size, stride=8)
        return estimate_gravity(coarse, raw, seed=seed)[0]
    return np.eye(4)


def register_sequence(views: list[View], circular: bool, backend: str = "sift-icp",
                      **keywords) -> RegistrationResult:
    """Register ``views`` into one frame: poses from view 0 (or the first registered view), then +z up.

    The keywords are the fields of ``RegistrationSettings`` (an unknown one is a ConfigError); their
    defaults follow RegistrationConfig (supportmap/config.py), where each threshold's source is noted.
    ``workers``: threads of every per-view and per-pair map (``threads``).
    Checks against faulty input: ``overlap_bridges`` links views apart by SIFT overlap whatever their
    file order; ``colour_factor`` fails pairs whose aligned colours disagree (a wrong alignment or a
    view of another scene; 0 = off); ``check_intrinsics`` warns when another fx or fy fits better.
    ``icp_iterations``: per ICP stage of a pair; ``overlap_iterations``: of the one fine stage of an extra
    overlap edge, which starts from the optimised poses (7-Scenes ATE, 40 frames: 2.97 cm at 30, 2.96 at 20,
    3.05 at 15, 3.11 at 10 iterations). ``icp_solver``: "scipy" runs point-to-plane ICP on one KD-tree
    per view, built once (``icp.point_to_plane_icp``, the transforms of Open3D's within 0.01 mm), "open3d"
    calls Open3D's ICP (a KD-tree per call); ``icp_tolerance``: (relative_fitness, relative_rmse), ICP's
    stopping test on the change of fitness and inlier RMSE between iterations: 1e-4 (the inlier count
    unchanged, sources have at most 5000 points) and 10 micrometres stop ICP once it has settled (7-Scenes,
    single thread: ICP CPU -30 %, ATE 12 frames 1.89 -> 1.85 cm, 40 frames 2.96 -> 2.96 cm; 20 generated
    scenes: median ATE 2.2 -> 2.8 mm; Open3D's 1e-6 almost never stops early and reproduces Open3D's ICP;
    3e-4 gave 3.04 cm at 40 frames, 1e-3 in the coarse stage 6.0 cm).
    ``photometric``: refine the neighbouring pairs' ICP transforms by direct photometric alignment
    (``photometric.photometric_refine_sparse``, or Open3D's dense RGB-D odometry with
    ``photometric_solver="open3d"``); "auto" runs it when every view's colour and depth are registered
    (``CameraIntrinsics.depth_registered``), as the refinement compares colour at depth's pixels.
    ``min_view_points``: a view with fewer points in its registration cloud (no depth, a blank frame; a
    generated 640x480 view of a table top has 6835) is left out without trying its pairs, as is a view with
    impossible intrinsics. ``min_confirming_matches``: an FPFH alignment of two views that both have
    SIFT features to judge by is kept only when this many SIFT matches agree with it (views of different
    scenes align their tables and walls by geometry alone). Fewer than 2 views left connected while at
    least 2 had the depth and features to register raises RegistrationError (unrelated captures); a
    registration that keeps less than half its views says so, with the measured cause, as its first warning.
    ``levelled_views``: captures of at most this many views get the levelled wide-baseline search
    (``levelled.register_pair_levelled``) for the failed neighbours of a circular capture and for views still
    apart; ``wide_refine_deg``: registered pairs turned more than this are made level on both support planes
    and refined projectively (``levelled.refine_wide_pair``). In such captures, when some view is held only by
    pairs turned more than ``wide_refine_deg``, every view is then aligned on every other view's depth at once
    (``refine.refine_global``) and each view checked against the others' depth (``consistency.misplaced_views``):
    a view no other view's depth holds, or one whose depth contradicts another's, is left out by name with the
    measured cause (``RegistrationResult.left_out``). Fewer than 2 of 2 or more views placed raises
    RegistrationError with the measured cause. docs/registration.md has the measurements.
    """
    s = RegistrationSettings.from_keywords(backend=backend, **keywords).for_views(views)
    if not views:
        raise RegistrationError("no views to register")
    n = len(views)
    seconds: dict[str, float] = {}
    t_start = time.perf_counter()
    prepared, focal, colmap_notes, left_out = None, [], [], {}
    if s.backend == "colmap":
        raw = graph = colmap_registration(views, s.seed)
        pairs: list[PairReport] = []
        seconds["colmap"] = time.perf_counter() - t_start
    else:
        # 1. per-view preparation: clouds, ICP sources and targets, SIFT features, what each view lacks
        prepared = prepare_views(views, s, seconds)
        # 2. candidate pairs (adjacent, loop closure, ``extra_edges`` further apart) by SIFT + RANSAC + ICP
        with timing(seconds, "pairs"):
            pairs, colour_cache = register_pairs(views, prepared, circular, s)
        # 3. fallbacks: relaxed matching, pairs by overlap, levelled wide-baseline, FPFH global; colour-checked
        with timing(seconds, "fallbacks"):
            pairs = fallback_pairs(views, prepared, pairs, circular, s, colour_cache, seconds)
        # 4. refinement: wide pairs levelled and refined projectively, neighbours photometrically
        refine_pairs(views, prepared, pairs, s, seconds)
        # 5. pose graph with the edge check; beside it, on a thread of its own, the intrinsics check (it
        # reads only the SIFT matches of the pairs registered so far)
        intrinsics = in_background(focal_scale_findings, prepared.feats, list(pairs), s.ratio_test,
                                   s.ransac_threshold, s.seed) if s.check_intrinsics else None
        with timing(seconds, "pose_graph"):
            graph, pairs = pose_graph_poses(views, pairs, prepared.clouds, prepared.sources,
                                            targets=prepared.targets, skip=prepared.unusable,
                                            **pose_graph_keywords(s))
        if intrinsics is not None:
            focal, seconds["intrinsics"] = intrinsics.result()
        # 5a. views far apart: every view aligned on every other at once, then each view checked against the
        # others' depth; a view no depth holds, or one placed wrong, is left out by name
        if wide_capture(views, graph, pairs, s.levelled_views, s.wide_refine_deg):
            graph, left_out = refine_global(views, graph, pairs, seconds)
        # 5b. pycolmap structure-from-motion for the views nothing else registered
        raw = graph
        if s.colmap_fallback and any(p is None for p in graph):
            from supportmap.registration.colmap import colmap_fill

            with timing(seconds, "colmap"):
                raw, colmap_notes = colmap_fill(views, graph, seed=s.seed)
            raw = [None if k in left_out else p for k, p in enumerate(raw)]   # the check's verdict stands
        judged = prepared.evidence.judged
        if n >= 2 and sum(p is not None for p in raw) < 2 and len(judged) >= 2:
            raise unrelated_error(views, judged, pairs, s.min_inliers)
    warnings = registration_warnings(views, circular, pairs, graph, raw,
                                     evidence=None if prepared is None else prepared.evidence,
                                     min_inliers=s.min_inliers, wide_angle_deg=s.wide_angle_deg, focal=focal,
                                     colmap_notes=colmap_notes, left_out=left_out)
    kept = [k for k in range(n) if raw[k] is not None]
    if n >= 2 and len(kept) < 2:
        # one view is no registration: a map needs at least two views placed in one frame
        raise RegistrationError(f"registration placed fewer than 2 of the {n} views, too few for a map: "
                                + warnings[0])
    # 6. gravity: the given down vector or camera pose of view 0, else the support plane of the fused cloud
    t = time.perf_counter()
    g = align_gravity(views, raw, **gravity_keywords(s))
    if s.gravity_vector is None and s.camera_pose is None and s.gravity and any(p is not None for p in raw):
        seconds["gravity"] = time.perf_counter() - t
    poses = [None if p is None else g @ p for p in raw]
    seconds["total"] = time.perf_counter() - t_start
    return RegistrationResult(poses, pairs, [k for k in range(n) if raw[k] is None], warnings, g, seconds,
                              s.backend, {k: left_out[k] for k in sorted(left_out)})


# register_sequence takes **keywords, but shows (and config.RegistrationConfig and the pipeline read) the
# settings' fields with their defaults, as keyword-only parameters
register_sequence.__signature__ = inspect.Signature(
    [inspect.Parameter("views", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation="list[View]"),
     inspect.Parameter("circular", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation="bool"),
     inspect.Parameter("backend", inspect.Parameter.POSITIONAL_OR_KEYWORD, default="sift-icp", annotation="str")]
    + [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=f.type)
       for f in dataclasses.fields(RegistrationSettings) if f.name != "backend"],
    return_annotation="RegistrationResult")
