"""Refinement: wide pairs levelled and refined projectively, neighbours photometrically (registration step 4);
after the pose graph, captures of views far apart refined all at once and each view checked (step 5a).

The pair refinements keep a pair's transform unless the refinement explains the views better; neither adds
or fails pairs. The global refinement moves every view at once; the per-view check leaves out, by name, a
view whose depth no other view holds or one that contradicts another's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from supportmap.datasets.types import View
from supportmap.registration.consistency import misplaced_views, view_fits
from supportmap.registration.levelled import level_view, lookup_on_rays, refine_wide_pair, surface_grid
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import PairReport, photometric_refine
from supportmap.registration.photometric import photometric_refine_sparse
from supportmap.registration.prepare import PreparedViews
from supportmap.registration.settings import RegistrationSettings
from supportmap.registration.threads import parallel_map

log = logging.getLogger(__name__)


def refine_wide(views: list[View], pairs: list[PairReport], clouds: list, sources: list, min_deg: float,
                seed: int, sample: int = 800) -> None:
    """Level and projectively refine, in place, the successful pairs turned more than ``min_deg``.

    Nearest-neighbour ICP biases pairs 60-115 degrees apart by centimetres; with both views level on
    their support planes the projective refinement (``levelled.refine_wide_pair``) does not.
    """
    wide = [p for p in pairs if not p.failed and not p.method.startswith("levelled")
            and rotation_angle_deg(p.transform[:3, :3]) > min_deg]
    cache: dict[int, tuple] = {}
    for p in wide:
        for k in (p.i, p.j):
            if k not in cache:
                lev = level_view(clouds[k], seed=seed)
                pts = np.asarray(sources[k].points)
                grid = surface_grid(views[k]) if lev is not None else None
                cache[k] = (lev, grid, pts[:: max(1, len(pts) // sample)])
        (li, gi, pi), (lj, gj, pj) = cache[p.i], cache[p.j]
        if li is not None and lj is not None:
            t = refine_wide_pair(views[p.i], views[p.j], li, lj, gi, gj, p.transform, pi, pj)
            if t is not p.transform:
                p.transform, p.method = t, p.method + "-levelled"


def refine_photometric(views: list[View], pairs: list[PairReport], photo_sources: list, solver: str = "sparse",
                       workers: int = 1) -> None:
    """Refine, in place, the neighbouring pairs' transforms by direct photometric alignment.

    ``solver``: "sparse" (``photometric.photometric_refine_sparse``, on ``photo_sources``) or "open3d"
    (Open3D's dense RGB-D odometry). All readings up to the sensor's 4 m: the colour term is not hurt by
    depth noise as ICP is. A pair keeps its ICP transform when the refinement moves too far or fails.
    """
    n = len(views)
    near = [p for p in pairs if not p.failed and (p.j == p.i + 1 or (p.i, p.j) == (n - 1, 0))]

    def refine(p: PairReport) -> tuple[np.ndarray, bool, str]:
        if solver == "sparse":
            r = photometric_refine_sparse(views[p.i], views[p.j], p.transform, source=photo_sources[p.j])
            return r.transform, r.kept, r.reason
        tr, kept = photometric_refine(views[p.i], views[p.j], p.transform)
        return tr, kept, "" if kept else "Open3D's odometry moved too far or failed"

    for p, (tr, kept, why) in zip(near, parallel_map(refine, near, workers)):
        if kept:
            p.transform, p.method = tr, p.method + "-photometric"
        else:
            log.debug("pair %d-%d keeps its ICP transform: %s", p.i, p.j, why)


def refine_pairs(views: list[View], prepared: PreparedViews, pairs: list[PairReport],
                 settings: RegistrationSettings = RegistrationSettings(),
                 seconds: dict[str, float] | None = None) -> None:
    """The refinement steps the settings ask for, in place (``seconds``: "wide_refine", "photometric").

    Wide pairs (more than ``wide_refine_deg``: SIFT's relaxed matches, FPFH) in captures small enough for
    the levelled search; then the neighbours photometrically when ``photometric`` is on.
    """
    s, seconds = settings, {} if seconds is None else seconds
    if s.levelled_views and len(views) <= s.levelled_views:
        t = time.perf_counter()
        refine_wide(views, pairs, prepared.clouds, prepared.sources, s.wide_refine_deg, s.seed)
        seconds["wide_refine"] = time.perf_counter() - t
    if s.photometric is True:
        t = time.perf_counter()
        refine_photometric(views, pairs, prepared.photo_sources, s.photometric_solver, s.workers)
        seconds["photometric"] = time.perf_counter() - t


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp(xi: np.ndarray) -> np.ndarray:
    """4x4 rigid motion of a twist (rotation vector, translation) as a left update."""
    w, t = xi[:3], xi[3:]
    angle = float(np.linalg.norm(w))
    k = _hat(w / angle) if angle > 1e-12 else np.zeros((3, 3))
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    out[:3, 3] = t
    return out


@dataclass
class JointFit:
    """What the joint refinement measured per view at its finest stage, at the final poses."""

    poses: dict[int, np.ndarray]
    points: dict[int, int]                    # associations of the view's points on other views' surfaces
    pair_points: dict[tuple[int, int], int]   # (a, b): a's points that found b's surface
    iterations: int = 0


def _flat_grid(grid, sample: int) -> tuple[np.ndarray, np.ndarray]:
    p, n = grid.points.reshape(-1, 3), grid.normals.reshape(-1, 3)
    keep = np.flatnonzero(np.isfinite(p[:, 0]))
    keep = keep[:: max(1, len(keep) // sample)]
    return p[keep], n[keep]


def joint_refine(views: list[View], poses: dict[int, np.ndarray], reference: int, grids: dict | None = None,
                 stages: tuple[float, ...] = (0.03, 0.02, 0.012), iterations: int = 10,
                 max_normal_deg: float = 30.0, sample: int = 2000, min_pair_points: int = 60,
                 damping: float = 1e-6) -> JointFit:
    """All poses refined at once by projective point-to-plane alignment of every view on every other.

    Each view's points are looked up on every other view's pixel rays at the current poses (as
    KinectFusion associates, ``levelled.projective_refine`` for one pair) and one Gauss-Newton step moves
    all views together (``reference`` fixed), so no pair's bias is chained into the others and a
    pair SIFT never matched still pulls its two views into agreement. A pair of views takes part once
    ``min_pair_points`` of their points find each other's surface (views that share little do not
    pull). Robust (Tukey) weights within each stage's distance; normals must agree within
    ``max_normal_deg``. ``grids``: ``levelled.surface_grid`` of each view, when known; ``damping``: of the
    normal equations' diagonal (Levenberg-Marquardt; 1e-6 is Gauss-Newton: 0.1-1 did not widen the basin).
    """
    order = sorted(poses)
    col = {v: k for k, v in enumerate(order)}
    grids = {} if grids is None else grids
    for v in order:
        if v not in grids:
            grids[v] = surface_grid(views[v])
    flat = {v: _flat_grid(grids[v], sample) for v in order}
    cos_max = np.cos(np.radians(max_normal_deg))
    cur = {v: np.asarray(poses[v], float).copy() for v in order}
    fit = JointFit(cur, {v: 0 for v in order}, {})
    if len(order) < 2:
        return fit
    steps = 0
    for stage, dist in enumerate(stages):
        for _ in range(iterations):
            h = np.zeros((6 * len(order), 6 * len(order)))
            g = np.zeros(6 * len(order))
            counts: dict[tuple[int, int], int] = {}
            for a in order:
                pa, na = flat[a]
                wa = pa @ cur[a][:3, :3].T + cur[a][:3, 3]
                nwa = na @ cur[a][:3, :3].T
                for b in order:
                    if a == b:
                        continue
                    inv = np.linalg.inv(cur[b])
                    q, nq, ok = lookup_on_rays(grids[b], wa @ inv[:3, :3].T + inv[:3, 3])
                    s = q[ok] @ cur[b][:3, :3].T + cur[b][:3, 3]
                    n = nq[ok] @ cur[b][:3, :3].T
                    w = wa[ok]
                    use = (np.einsum("ij,ij->i", nwa[ok], n) > cos_max) & (np.linalg.norm(w - s, axis=1) < dist)
                    counts[a, b] = int(use.sum())
                    if counts[a, b] < min_pair_points:
                        continue
                    w, s, n = w[use], s[use], n[use]
                    r = np.einsum("ij,ij->i", w - s, n)
                    wt = (1.0 - (r / dist) ** 2) ** 2
                    ja = np.column_stack([np.cross(w, n), n])
                    jb = -np.column_stack([np.cross(s, n), n])
                    for x, jx in ((a, ja), (b, jb)):
                        for y, jy in ((a, ja), (b, jb)):
                            h[6 * col[x]:6 * col[x] + 6, 6 * col[y]:6 * col[y] + 6] += (jx * wt[:, None]).T @ jy
                        g[6 * col[x]:6 * col[x] + 6] += (jx * wt[:, None]).T @ r
            free = [k for k in range(6 * len(order)) if k // 6 != col[reference]]
            hf = h[np.ix_(free, free)]
            if not np.any(hf):
                break
            try:
                x = np.linalg.solve(hf + damping * np.diag(np.diag(hf)) + 1e-9 * np.eye(len(free)), -g[free])
            except np.linalg.LinAlgError:
                break
            xi = np.zeros(6 * len(order))
            xi[free] = x
            for v in order:
                cur[v] = _exp(xi[6 * col[v]:6 * col[v] + 6]) @ cur[v]
            steps += 1
            fit.pair_points = counts
            if np.abs(x).max() < 2e-5:
                break
    fit.iterations = steps
    for (a, b), c in fit.pair_points.items():
        fit.points[a] += c
    return fit


def wide_capture(views: list[View], graph: list[np.ndarray | None], pairs: list[PairReport], max_views: int,
                 min_deg: float) -> bool:
    """Whether the global refinement and per-view check run: at most ``max_views`` views, two or more kept,
    and some kept view held only by registered pairs turned more than ``min_deg`` (views far apart).

    A capture whose every view has a near neighbour (a 10-view circle, 36 degrees apart; a video) keeps
    the pose graph's poses: the photometrically refined near pairs are more precise than the joint
    geometric alignment (3-4 mm from the truth when started there).
    """
    kept = {k for k, p in enumerate(graph) if p is not None}
    if not 0 < len(views) <= max_views or len(kept) < 2:
        return False
    turn: dict[int, float] = {}
    for p in pairs:
        if not p.failed and p.i in kept and p.j in kept:
            deg = float(rotation_angle_deg(p.transform[:3, :3]))
            for k in (p.i, p.j):
                turn[k] = min(turn.get(k, 180.0), deg)
    return any(d > min_deg for d in turn.values())


def _contradiction(fits: dict) -> float:
    """Free-space violation summed over the pairs of views (``consistency.view_fits``): lower is better."""
    return sum(v for f in fits.values() for v in f.violation.values())


def refine_global(views: list[View], graph: list[np.ndarray | None], pairs: list[PairReport] | None = None,
                  seconds: dict[str, float] | None = None) -> tuple[list[np.ndarray | None], dict[int, str]]:
    """The pose graph's poses refined all at once (``joint_refine``), then the per-view check
    (``consistency.misplaced_views``): (poses with the views it leaves out set to None, {view: reason}).

    Views far apart: chained wide pairs are each biased by 1-4 cm (nearest-neighbour ICP between views
    60-115 degrees apart), and the pose graph spreads, but does not remove, that bias; the joint
    alignment of every view on every other view's depth does (docs/registration.md). A view the check
    would leave out is first placed again by each of its registered ``pairs`` (those the pose-graph check
    failed included) and kept when the check then passes. ``seconds`` gets "global_refine" and "view_check".
    """
    seconds = {} if seconds is None else seconds
    kept = [k for k, p in enumerate(graph) if p is not None]
    t = time.perf_counter()
    fit = joint_refine(views, {k: graph[k] for k in kept}, kept[0])
    seconds["global_refine"] = time.perf_counter() - t
    t = time.perf_counter()
    before = {k: graph[k] for k in kept}
    fits, fits_before = view_fits(views, fit.poses), view_fits(views, before)
    # the joint alignment starts within a few centimetres; should it ever explain the depth worse than the
    # pose graph did (more points in another view's free space), the pose graph's poses are checked instead
    if _contradiction(fits) > _contradiction(fits_before):
        log.info("global refinement explains the depth worse than the pose graph: its poses are kept")
        fit.poses, fits = before, fits_before
    left_out = misplaced_views(views, fit.poses, keep={kept[0]}, fits=fits)
    poses = fit.poses
    for k in sorted(left_out):
        # before leaving a view out, it is placed by each of its own registered pairs to a view kept (one the
        # pose-graph check failed, as a wrong pair can bend the poses, included), refined with the others and
        # judged again; kept when the check then passes every view
        for p in sorted((p for p in pairs or [] if k in (p.i, p.j) and (not p.failed or p.reason.startswith(
                "disagrees")) and (p.j if p.i == k else p.i) in poses and (p.j if p.i == k else p.i) not in left_out),
                        key=lambda p: -p.fitness):
            other = p.j if p.i == k else p.i
            trial = {v: q for v, q in poses.items() if v not in left_out or v == k}
            trial[k] = poses[other] @ (np.linalg.inv(p.transform) if p.i == k else p.transform)
            again = joint_refine(views, trial, kept[0]).poses
            if not misplaced_views(views, again, keep={kept[0]}):
                log.info("view %s placed again by its pair with view %s", views[k].name or k,
                         views[other].name or other)
                poses = {**poses, **again}
                del left_out[k]
                break
    seconds["view_check"] = time.perf_counter() - t
    out: list[np.ndarray | None] = [None] * len(graph)
    for k in kept:
        if k not in left_out:
            out[k] = poses[k]
    for k, why in left_out.items():
        log.warning("view %s left out by the per-view check: %s", views[k].name or k, why)
    return out, left_out
