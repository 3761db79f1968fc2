"""Wide-baseline pairs by the scene's structure: both views levelled on their support plane, then (yaw, x, y).

Once each view's support plane (``gravity.find_support_plane``) is rotated onto z = 0, two views of one
table differ by a turn about the vertical and a shift along the table: three unknowns. They are searched
exhaustively: for every yaw step, the plane-projected occupancy of what stands on the table (height
bands of the points above the plane) of one view is correlated with the other's by FFT, and the best
shifts are kept. Each hypothesis is scored by how well each view's depth explains the other (overlap on
the other's surface minus points in its free space); the best few are refined by projective point-to-plane alignment and the winner
must beat every clearly different one, or the pair is failed as ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from supportmap.datasets.types import View
from supportmap.registration.gravity import find_support_plane, rotation_between
from supportmap.registration.icp import IcpTarget, icp_target
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import (PairReport, finish_pair, free_space_violation, organised_grid,
                                             overlap_fraction)

# height bands above the support plane (metres): what stands on the table, sliced so that a box top
# correlates with a box top, not with the side of a taller prop
BANDS = (0.012, 0.04, 0.08, 0.15, 0.3, 0.6)


@dataclass
class LevelledView:
    """A view levelled on its support plane: camera -> levelled 4x4 (plane z = 0, +z up) and its band grids."""

    level: np.ndarray
    points: np.ndarray   # Nx3 levelled points above the plane, within the bands


def level_view(cloud: o3d.geometry.PointCloud, seed: int = 0, min_layer: float = 0.05,
               min_layer_points: int = 200) -> LevelledView | None:
    """The view's support plane as a levelling transform, or None when the view shows no plane to trust."""
    pts = np.asarray(cloud.points)
    found = find_support_plane(pts, np.array([0.0, -1.0, 0.0]), np.zeros(3), seed=seed)
    if found is None:
        return None
    n, d = found.plane[:3], found.plane[3]
    lev = np.eye(4)
    lev[:3, :3] = rotation_between(n, np.array([0.0, 0.0, 1.0]))
    lev[2, 3] = d          # (R p)_z = n . p, so z = n . p + d: the plane at z = 0
    q = pts @ lev[:3, :3].T + lev[:3, 3]
    # the plane found is the largest (often the floor); what the objects stand on is the densest level
    # layer above it (a table top), when one holds a fair share of the points
    hist, edges = np.histogram(q[:, 2], bins=np.arange(0.05, 2.0, 0.01))
    top = int(np.argmax(hist)) if len(hist) else 0
    if len(hist) and hist[top] >= max(min_layer_points, min_layer * len(q)):
        near = np.abs(q[:, 2] - (edges[top] + 0.005)) < 0.01
        lev[2, 3] -= float(np.median(q[near, 2]))
        q[:, 2] -= float(np.median(q[near, 2]))
    keep = (q[:, 2] > BANDS[0]) & (q[:, 2] < BANDS[-1])
    return LevelledView(lev, q[keep])


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _raster(points: np.ndarray, origin: np.ndarray, cell: float, size: int, blur: float) -> np.ndarray:
    """Band-by-band occupancy grids (bands x size x size) of levelled points, blurred by ``blur`` cells."""
    ij = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
    band = np.searchsorted(BANDS, points[:, 2]) - 1
    ok = (ij >= 0).all(axis=1) & (ij < size).all(axis=1) & (band >= 0) & (band < len(BANDS) - 1)
    grid = np.zeros((len(BANDS) - 1, size, size))
    np.add.at(grid, (band[ok], ij[ok, 0], ij[ok, 1]), 1.0)
    grid = np.minimum(grid, 3.0)   # a wall of points in one cell does not outweigh the footprint
    return ndimage.gaussian_filter(grid, sigma=(0, blur, blur)) if blur > 0 else grid


def yaw_hypotheses(a: LevelledView, b: LevelledView, yaw_step_deg: float = 3.0, cell: float = 0.02,
                   size: int = 128, per_yaw: int = 2, keep: int = 12) -> list[np.ndarray]:
    """Levelled motions M (b's levelled frame -> a's) with the best plane-projected correlation, best first."""
    if len(a.points) < 30 or len(b.points) < 30:
        return []
    centre_a = np.median(a.points[:, :2], axis=0)
    origin = centre_a - cell * size / 2
    # only a's grid is blurred (by 1.4 cells, the blur of both at 1 cell): b's grid is rebuilt per yaw
    fa = np.fft.rfft2(_raster(a.points, origin, cell, size, 1.4))
    centre_b = np.median(b.points[:, :2], axis=0)
    found = []
    for theta in np.radians(np.arange(0.0, 360.0, yaw_step_deg)):
        r = _yaw(theta)
        q = (b.points - np.append(centre_b, 0.0)) @ r.T + np.append(centre_a, 0.0)
        fb = np.fft.rfft2(_raster(q, origin, cell, size, 0.0))
        corr = np.fft.irfft2((fa * np.conj(fb)).sum(axis=0), s=(size, size))
        flat = np.argsort(corr, axis=None)[::-1]
        taken = []
        for idx in flat[:50]:
            di, dj = np.unravel_index(idx, corr.shape)
            if any(abs(di - ti) + abs(dj - tj) < 4 for ti, tj in taken):
                continue
            taken.append((di, dj))
            # circular shift -> signed shift in cells
            si = di - size if di > size // 2 else di
            sj = dj - size if dj > size // 2 else dj
            shift = np.array([si, sj], float) * cell
            m = np.eye(4)
            m[:3, :3] = r
            m[:2, 3] = centre_a + shift - r[:2, :2] @ centre_b
            found.append((float(corr[di, dj]), m))
            if len(taken) >= per_yaw:
                break
    found.sort(key=lambda x: -x[0])
    return [m for _, m in found[:keep]]


def two_way_score(view_i: View, view_j: View, pi: np.ndarray, pj: np.ndarray, transform: np.ndarray,
                  margin: float = 0.03) -> float:
    """Overlap (within ``margin``) minus twice the free-space violation of j's points in view i and of i's
    points in view j, summed: how well each view's depth explains the other."""
    inv = np.linalg.inv(transform)
    qj = pj @ transform[:3, :3].T + transform[:3, 3]
    qi = pi @ inv[:3, :3].T + inv[:3, 3]
    return (overlap_fraction(view_i, qj, margin) - 2 * free_space_violation(view_i, qj)[0]
            + overlap_fraction(view_j, qi, margin) - 2 * free_space_violation(view_j, qi)[0])


def levelled_icp(source: np.ndarray, source_normals: np.ndarray, target: IcpTarget, init: np.ndarray,
                 up: np.ndarray, stages: tuple[float, ...] = (0.05, 0.03), iterations: int = 20,
                 max_normal_deg: float = 45.0) -> np.ndarray:
    """Nearest-neighbour point-to-plane ICP turning only about ``up`` (yaw and a shift): the wide basin.

    A correspondence counts only when the two normals agree within ``max_normal_deg``.
    ``projective_refine`` then settles it without nearest-neighbour's bias.
    """
    cos_max = np.cos(np.radians(max_normal_deg))
    up = up / np.linalg.norm(up)
    ux = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])
    trans = np.asarray(init, float).copy()
    for dist in stages:
        for _ in range(iterations):
            p = source @ trans[:3, :3].T + trans[:3, 3]
            d, idx = target.tree.query(p, distance_upper_bound=dist)
            ok = d < dist
            ok[ok] &= np.einsum("ij,ij->i", source_normals[ok] @ trans[:3, :3].T, target.normals[idx[ok]]) > cos_max
            if ok.sum() < 10:
                return trans
            s, q, nq = p[ok], target.points[idx[ok]], target.normals[idx[ok]]
            r = np.einsum("ij,ij->i", s - q, nq)
            w = np.where(np.abs(r) <= dist, (1.0 - (r / dist) ** 2) ** 2, 0.0)
            jac = np.column_stack([np.cross(s, nq) @ up, nq - np.outer(nq @ up, up)])
            jw = jac * w[:, None]
            x = np.linalg.lstsq(jw.T @ jac + 1e-9 * np.eye(4), -(jw.T @ r), rcond=None)[0]
            upd = np.eye(4)
            upd[:3, :3] = np.eye(3) + np.sin(x[0]) * ux + (1 - np.cos(x[0])) * ux @ ux
            upd[:3, 3] = x[1:] - (x[1:] @ up) * up    # no move off the plane: both heights are known
            trans = upd @ trans
            if abs(x[0]) < 1e-5 and np.linalg.norm(x[1:]) < 1e-5:
                break
    return trans


@dataclass
class SurfaceGrid:
    """A view's organised camera-frame points and unit normals on a ``stride`` pixel grid (NaN: none)."""

    points: np.ndarray   # h x w x 3
    normals: np.ndarray  # h x w x 3
    fx: float
    fy: float
    cx: float
    cy: float


def surface_grid(view: View, stride: int = 2, max_depth: float = 2.5, max_step: float = 0.03) -> SurfaceGrid:
    """``SurfaceGrid`` of a view: normals from central differences, none across depth edges."""
    k = view.intrinsics
    pts, nrm, ok = organised_grid(view, stride, max_depth, max_step)
    pts[~ok] = np.nan
    nrm[~ok] = np.nan
    return SurfaceGrid(pts, nrm, k.fx / stride, k.fy / stride, (k.cx) / stride, (k.cy) / stride)


def lookup_on_rays(grid: SurfaceGrid, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's point and normal on the ray of each of ``p`` (Nx3, its camera frame), and which have one."""
    z = np.where(p[:, 2] > 1e-6, p[:, 2], 1.0)
    u = np.rint(p[:, 0] * grid.fx / z + grid.cx).astype(np.int64)
    v = np.rint(p[:, 1] * grid.fy / z + grid.cy).astype(np.int64)
    h, w = grid.points.shape[:2]
    ok = (p[:, 2] > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    q = np.full_like(p, np.nan)
    n = np.full_like(p, np.nan)
    q[ok], n[ok] = grid.points[v[ok], u[ok]], grid.normals[v[ok], u[ok]]
    return q, n, ok & np.isfinite(q[:, 0])


def projective_refine(grid_i: SurfaceGrid, grid_j: SurfaceGrid, init: np.ndarray, up: np.ndarray,
                      stages: tuple[float, ...] = (0.03, 0.02, 0.012), iterations: int = 15,
                      max_normal_deg: float = 30.0, sample: int = 2500) -> np.ndarray:
    """Refine a level pair (yaw about ``up``, shift along the plane) by projective point-to-plane alignment.

    Each view's points are looked up on the other view's pixel ray (as KinectFusion associates), both
    ways at once: a surface one view saw and the other did not falls behind the other's surface and
    is not pulled onto a neighbouring face, which biases nearest-neighbour ICP by centimetres
    between views 90 degrees apart. Height and tilt stay as the two support planes fixed them.
    """
    cos_max = np.cos(np.radians(max_normal_deg))
    up = up / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    ux = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])

    def flat(g: SurfaceGrid) -> tuple[np.ndarray, np.ndarray]:
        p, n = g.points.reshape(-1, 3), g.normals.reshape(-1, 3)
        keep = np.flatnonzero(np.isfinite(p[:, 0]))
        keep = keep[:: max(1, len(keep) // sample)]
        return p[keep], n[keep]

    pj, nj = flat(grid_j)
    pi, ni = flat(grid_i)
    trans = np.asarray(init, float).copy()
    for dist in stages:
        for _ in range(iterations):
            inv = np.linalg.inv(trans)
            # j's points in i, on i's rays: moving point T p_j against i's surface
            a = pj @ trans[:3, :3].T + trans[:3, 3]
            an = nj @ trans[:3, :3].T
            qa, na, oka = lookup_on_rays(grid_i, a)
            # i's points in j, on j's rays: the j surface found there, moved by T, against p_i
            b = pi @ inv[:3, :3].T + inv[:3, 3]
            qb, nb, okb = lookup_on_rays(grid_j, b)
            mb = qb[okb] @ trans[:3, :3].T + trans[:3, 3]
            mbn = nb[okb] @ trans[:3, :3].T
            moving = np.concatenate([a[oka], mb])
            fixed = np.concatenate([qa[oka], pi[okb]])
            normal = np.concatenate([na[oka], mbn])
            agree = np.concatenate([np.einsum("ij,ij->i", an[oka], na[oka]),
                                    np.einsum("ij,ij->i", mbn, ni[okb])]) > cos_max
            r = np.einsum("ij,ij->i", moving - fixed, normal)
            use = agree & (np.linalg.norm(moving - fixed, axis=1) < dist)
            if use.sum() < 20:
                return trans
            s, n, r = moving[use], normal[use], r[use]
            w = (1.0 - (r / dist) ** 2) ** 2
            jac = np.column_stack([np.cross(s, n) @ up, n @ e1, n @ e2])
            jw = jac * w[:, None]
            try:
                x = np.linalg.solve(jw.T @ jac + 1e-9 * np.eye(3), -(jw.T @ r))
            except np.linalg.LinAlgError:
                return trans
            upd = np.eye(4)
            upd[:3, :3] = np.eye(3) + np.sin(x[0]) * ux + (1 - np.cos(x[0])) * ux @ ux
            upd[:3, 3] = x[1] * e1 + x[2] * e2
            trans = upd @ trans
            if abs(x[0]) < 2e-6 and np.hypot(x[1], x[2]) < 2e-5:
                break
    return trans


def snap_level(li: LevelledView, lj: LevelledView, transform: np.ndarray) -> np.ndarray:
    """``transform`` (j into i) made level: the yaw and shift along the plane kept, tilt and height from the planes."""
    m = li.level @ transform @ np.linalg.inv(lj.level)
    yaw = np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1])
    flat = np.eye(4)
    flat[:3, :3] = _yaw(yaw)
    flat[:2, 3] = m[:2, 3]
    return np.linalg.inv(li.level) @ flat @ lj.level


def refine_wide_pair(view_i: View, view_j: View, li: LevelledView, lj: LevelledView, grid_i: SurfaceGrid,
                     grid_j: SurfaceGrid, transform: np.ndarray, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """A registered wide pair made level and refined projectively, when that explains both depths better."""
    t = projective_refine(grid_i, grid_j, snap_level(li, lj, transform), li.level[2, :3])
    if two_way_score(view_i, view_j, pi, pj, t) >= two_way_score(view_i, view_j, pi, pj, transform):
        return t
    return transform


def _differs(a: np.ndarray, b: np.ndarray, deg: float = 10.0, metres: float = 0.1) -> bool:
    d = np.linalg.inv(a) @ b
    return float(rotation_angle_deg(d[:3, :3])) > deg or float(np.linalg.norm(d[:3, 3])) > metres


def register_pair_levelled(i: int, j: int, view_i: View, view_j: View, li: LevelledView | None,
                           lj: LevelledView | None, ci: o3d.geometry.PointCloud, cj: o3d.geometry.PointCloud,
                           cj_source: o3d.geometry.PointCloud, grid_i: SurfaceGrid, grid_j: SurfaceGrid, *,
                           voxel_size: float = 0.01,
                           min_fitness: float = 0.2, max_violation: float = 0.15, refine: int = 3,
                           min_margin: float = 0.1, target_icp: IcpTarget | None = None,
                           icp_tolerance: tuple[float, float] = (1e-4, 1e-5), sample: int = 800) -> PairReport:
    """View j into view i by the exhaustive levelled search, ICP-refined; failed when no plane, or ambiguous.

    ``min_margin``: the winner's two-way score must beat that of every refined hypothesis more than 5 degrees
    / 5 cm from it by this much (a wrong turn that explains the depth as well is not a registration).
    """
    report = PairReport(i, j, method="levelled-icp")
    if li is None or lj is None:
        report.reason = f"view {i if li is None else j} shows no support plane to level the pair on"
        return report
    hyps = yaw_hypotheses(li, lj)
    if not hyps:
        report.reason = "too few points above the support plane to search the pair's turn"
        return report
    pi = np.asarray(ci.points)
    pi = pi[:: max(1, len(pi) // sample)]
    pj = np.asarray(cj_source.points)
    pj = pj[:: max(1, len(pj) // sample)]
    cands = [np.linalg.inv(li.level) @ m @ lj.level for m in hyps]
    scored = sorted(((two_way_score(view_i, view_j, pi, pj, t), k) for k, t in enumerate(cands)), reverse=True)
    refined: list[tuple[float, PairReport]] = []
    target_icp = icp_target(ci) if target_icp is None else target_icp
    up_i = li.level[2, :3]   # the levelled +z in view i's camera frame
    every = max(1, len(cj_source.points) // 2500)
    src_pts, src_nrm = np.asarray(cj_source.points)[::every], np.asarray(cj_source.normals)[::every]
    for _, k in scored[:refine]:
        t = levelled_icp(src_pts, src_nrm, target_icp, cands[k], up_i)
        t = projective_refine(grid_i, grid_j, t, up_i)
        # scored (fitness, RMSE, information, free space) at the fine distance, without moving it again
        r = finish_pair(PairReport(i, j, method="levelled"), ci, cj_source, t, voxel_size, False,
                        min_fitness, "open3d", (1.5,), view_i, max_violation, 0, target_icp, icp_tolerance)
        refined.append((two_way_score(view_i, view_j, pi, pj, r.transform), r))
    refined.sort(key=lambda x: -x[0])
    best_score, best = refined[0]
    rivals = [(s, r) for s, r in refined[1:] if _differs(r.transform, best.transform)]
    if not best.failed:
        inv = np.linalg.inv(best.transform)
        vj = free_space_violation(view_j, pi @ inv[:3, :3].T + inv[:3, 3])[0]
        if vj > max_violation:
            best.failed = True
            best.reason = f"{vj:.0%} of the points fall in space view {j} saw as empty"
        elif rivals and best_score - rivals[0][0] < min_margin:
            turn = float(rotation_angle_deg((np.linalg.inv(best.transform) @ rivals[0][1].transform)[:3, :3]))
            best.failed = True
            best.reason = (f"ambiguous levelled search: a turn {turn:.0f} degrees away explains the depth almost "
                           f"as well (score {rivals[0][0]:.2f} against {best_score:.2f})")
    return best
