"""register_sequence: every view into one gravity-aligned frame (pairs -> pose graph -> gravity)."""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from supportmap.datasets.errors import ConfigError, RegistrationError
from supportmap.datasets.types import View
from supportmap.registration.features import extract_all
from supportmap.registration.fusion import fuse_map
from supportmap.registration.gravity import estimate_gravity
from supportmap.registration.pairwise import (PairReport, icp_source, overlap_fraction, register_pair,
                                              register_pair_from_poses, register_pair_global, view_cloud)
from supportmap.registration.posegraph import connected_views, optimise_pose_graph

log = logging.getLogger(__name__)

BACKENDS = ("sift-icp", "kiss-icp", "colmap")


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

    def as_json(self) -> dict:
        """The per-pair report written as registration.json."""
        return {"backend": self.backend, "failed_views": self.failed_views, "warnings": self.warnings,
                "gravity": np.round(self.gravity, 7).tolist(),
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()},
                "failed_pairs": [[p.i, p.j] for p in self.pairs if p.failed],
                "pairs": [p.as_json() for p in self.pairs]}


def _map(fn, items: list, workers: int) -> list:
    """``[fn(x) for x in items]``, on ``workers`` threads when more than one (Open3D and OpenCV release the GIL)."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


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


def overlap_candidates(views: list[View], clouds: list, poses: dict[int, np.ndarray], done: set[tuple[int, int]],
                       per_view: int = 2, min_overlap: float = 0.3, max_angle_deg: float = 45.0,
                       sample: int = 300) -> list[tuple[int, int]]:
    """Non-adjacent view pairs whose clouds overlap by at least ``min_overlap`` under ``poses``, best first.

    Each view j gets at most ``per_view`` partners i < j - 1 whose optical axes are within
    ``max_angle_deg`` of its own (views from opposite sides see different faces of the pile).
    """
    cos_max = np.cos(np.radians(max_angle_deg))
    pts = {}
    for b in poses:
        p = np.asarray(clouds[b].points)
        pts[b] = p[:: max(1, len(p) // sample)]
    chosen = []
    for b in sorted(poses):
        scored = []
        for a in sorted(poses):
            if a >= b - 1 or (a, b) in done or (b, a) in done or poses[a][:3, 2] @ poses[b][:3, 2] < cos_max:
                continue
            rel = np.linalg.inv(poses[a]) @ poses[b]
            f = overlap_fraction(views[a], pts[b] @ rel[:3, :3].T + rel[:3, 3])
            if f >= min_overlap:
                scored.append((f, a))
        chosen += [(a, b) for f, a in sorted(scored, reverse=True)[:per_view]]
    return chosen


def register_sequence(views: list[View], circular: bool, backend: str = "sift-icp", *,
                      voxel_size: float = 0.01, sift_features: int = 1500, sift_scale: float = 0.5,
                      ratio_test: float = 0.75, relaxed_ratio_test: float = 0.9, ransac_iterations: int = 1000,
                      ransac_threshold: float = 0.02, min_inliers: int = 10, min_fitness: float = 0.2,
                      max_violation: float = 0.15, colored_icp: bool = False, cloud_stride: int = 4,
                      icp_points: int = 5000, max_depth: float = 4.0, icp_stages: tuple[float, ...] = (4.0, 1.5),
                      extra_edges: int = 0, overlap_edges: int = 2, min_overlap: float = 0.3,
                      global_fallback: bool = True, colmap_fallback: bool = False, gravity: bool = True,
                      gravity_voxel_size: float = 0.04, workers: int = 2, seed: int = 0) -> RegistrationResult:
    """Register ``views`` into one frame: poses from view 0 (or the first registered view), then +z up.

    Defaults follow RegistrationConfig (supportmap/config.py), where each threshold's source is noted.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"unknown registration backend {backend!r} (choose one of {', '.join(BACKENDS)})")
    if not views:
        raise RegistrationError("no views to register")
    n = len(views)
    seconds: dict[str, float] = {}
    warnings: list[str] = []
    t_start = time.perf_counter()

    if backend == "colmap":
        from supportmap.registration.colmap import colmap_poses

        raw = colmap_poses(views, seed=seed)
        pairs: list[PairReport] = []
        seconds["colmap"] = time.perf_counter() - t_start
    else:
        # 1. features and clouds, once per view
        t = time.perf_counter()
        feats = extract_all(views, workers=workers, n_features=sift_features, scale=sift_scale)
        seconds["features"] = time.perf_counter() - t
        t = time.perf_counter()
        clouds = _map(lambda v: view_cloud(v, voxel_size, cloud_stride, max_depth), views, workers)
        sources = [icp_source(c, icp_points) for c in clouds]
        seconds["clouds"] = time.perf_counter() - t

        # 2. pairwise registration (adjacent, next-but-one, loop closure)
        t = time.perf_counter()
        icp_backend = "kiss-icp" if backend == "kiss-icp" else "open3d"
        kw = dict(voxel_size=voxel_size, ratio_test=ratio_test, ransac_iterations=ransac_iterations,
                  ransac_threshold=ransac_threshold, min_inliers=min_inliers, min_fitness=min_fitness,
                  colored_icp=colored_icp, seed=seed, icp_backend=icp_backend, icp_stages=icp_stages,
                  max_violation=max_violation)
        todo = candidate_pairs(n, circular, extra_edges)
        pairs = _map(lambda ij: register_pair(ij[0], ij[1], feats[ij[0]], feats[ij[1]], clouds[ij[0]],
                                              sources[ij[1]], view_i=views[ij[0]], **kw), todo, workers)
        seconds["pairs"] = time.perf_counter() - t

        # 3. fallbacks for failed adjacent pairs: looser matching, next-but-one, then FPFH global registration
        t = time.perf_counter()
        done = {(p.i, p.j) for p in pairs}
        relaxed = dict(kw, ratio_test=relaxed_ratio_test, ransac_iterations=5 * ransac_iterations)
        for idx, p in enumerate(pairs):
            if p.failed and (abs(p.j - p.i) == 1 or (p.i, p.j) == (n - 1, 0)):
                q = register_pair(p.i, p.j, feats[p.i], feats[p.j], clouds[p.i], sources[p.j], view_i=views[p.i],
                                  **relaxed)
                if not q.failed:
                    q.method += "-relaxed"
                    pairs[idx] = q
        for p in [p for p in pairs if p.failed and p.j == p.i + 1]:
            k = p.i + 2
            if k < n and (p.i, k) not in done:
                pairs.append(register_pair(p.i, k, feats[p.i], feats[k], clouds[p.i], sources[k], view_i=views[p.i],
                                           **kw))
                done.add((p.i, k))
        if global_fallback:
            for idx, p in enumerate(list(pairs)):
                if p.failed and abs(p.j - p.i) == 1:
                    g = register_pair_global(p.i, p.j, clouds[p.i], clouds[p.j], voxel_size, min_fitness, seed,
                                             colored_icp=colored_icp, view_i=views[p.i],
                                             max_violation=max_violation)
                    if not g.failed:
                        pairs[idx] = g
        seconds["fallbacks"] = time.perf_counter() - t

        # 4. pose graph on the largest connected set of views
        t = time.perf_counter()
        comps = connected_views(n, pairs)
        main = comps[0]
        raw = [None] * n
        if len(main) > 1 or n == 1:
            ref = min(main)
            opt = optimise_pose_graph(main, pairs, ref, voxel_size)
            if overlap_edges > 0 and len(main) > 2:
                # extra edges between other overlapping views, started from the optimised poses
                todo = overlap_candidates(views, sources, opt, {(p.i, p.j) for p in pairs}, overlap_edges,
                                          min_overlap)
                extra = _map(lambda ab: register_pair_from_poses(
                    ab[0], ab[1], clouds[ab[0]], sources[ab[1]], np.linalg.inv(opt[ab[0]]) @ opt[ab[1]],
                    view_i=views[ab[0]], voxel_size=voxel_size, min_fitness=min_fitness, colored_icp=colored_icp,
                    max_violation=max_violation, icp_stages=icp_stages[-1:], icp_backend=icp_backend), todo, workers)
                extra = [p for p in extra if not p.failed]
                if extra:
                    pairs += extra
                    opt = optimise_pose_graph(main, pairs, ref, voxel_size)
            for v, pose in opt.items():
                raw[v] = pose
        else:
            raw = [np.eye(4)] + [None] * (n - 1)
        seconds["pose_graph"] = time.perf_counter() - t
        if colmap_fallback and any(p is None for p in raw):
            from supportmap.registration.colmap import colmap_fill

            t = time.perf_counter()
            raw, w = colmap_fill(views, raw, seed=seed)
            warnings += w
            seconds["colmap"] = time.perf_counter() - t
    for p in pairs:
        if p.failed:
            warnings.append(f"pair {views[p.i].name or p.i} -> {views[p.j].name or p.j} failed: {p.reason}")
    failed = [k for k in range(n) if raw[k] is None]
    for k in failed:
        msg = f"view {views[k].name or k} could not be registered and is left out of the map"
        warnings.append(msg)
        log.warning(msg)

    # 5. gravity: the dominant support plane of the fused cloud becomes +z up
    g = np.eye(4)
    if gravity and len(failed) < n:
        t = time.perf_counter()
        coarse = fuse_map(views, raw, voxel_size=gravity_voxel_size, stride=8)
        g, plane = estimate_gravity(coarse, raw, seed=seed)
        if plane is None:
            warnings.append("no horizontal support plane found; +z taken from the cameras' up direction")
        seconds["gravity"] = time.perf_counter() - t
    poses = [None if p is None else g @ p for p in raw]
    seconds["total"] = time.perf_counter() - t_start
    return RegistrationResult(poses, pairs, failed, warnings, g, seconds, backend)
