"""Pairwise registration: SIFT + RANSAC initial transform, ICP refinement, FPFH global fallback."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from supportmap.datasets.types import View
from supportmap.registration.features import ViewFeatures, match_features
from supportmap.registration.icp import IcpTarget, point_to_plane_icp
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.ransac import ransac_rigid_models

reg = o3d.pipelines.registration


@dataclass
class PairReport:
    """One registered pair: ``transform`` is the pose of view j in view i's camera frame (P_j = P_i T)."""

    i: int
    j: int
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    inliers: int = 0
    fitness: float = 0.0
    rmse: float = 0.0
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    failed: bool = True
    method: str = "sift-icp"
    matches: int = 0
    violation: float = 0.0  # fraction of co-visible points in the other view's free space
    reason: str = ""
    # the SIFT matches (into j, into i) and the ratio test they passed, kept for later checks (not in as_json)
    match_index: np.ndarray | None = field(default=None, repr=False, compare=False)
    match_ratio: float = 0.0

    def as_json(self) -> dict:
        """The pair as a JSON-ready dict (registration.json)."""
        return {"i": self.i, "j": self.j, "method": self.method, "failed": self.failed,
                "matches": self.matches, "inliers": self.inliers, "fitness": round(self.fitness, 4),
                "rmse": round(self.rmse, 5), "violation": round(self.violation, 4), "reason": self.reason,
                "transform": np.round(self.transform, 7).tolist()}


def organised_grid(view: View, stride: int, max_depth: float,
                   max_depth_step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points and unit normals (facing the camera) on a ``stride`` pixel grid, h x w x 3 each, and the
    mask of grid points that have them: a reading whose four neighbours read within ``max_depth_step`` (relative)
    of it, i.e. away from depth edges; normals from central differences of the grid."""
    k = view.intrinsics
    z = view.depth[::stride, ::stride].astype(np.float64)
    vv, uu = np.mgrid[0:z.shape[0], 0:z.shape[1]] * stride
    pts = np.stack([(uu - k.cx) * z / k.fx, (vv - k.cy) * z / k.fy, z], axis=-1)
    ok = (z > 0) & (z < max_depth)
    zp = np.pad(z, 1)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = zp[dv:dv + z.shape[0], du:du + z.shape[1]]
        ok &= (nb > 0) & (np.abs(nb - z) <= max_depth_step * z)
    pp = np.pad(pts, ((1, 1), (1, 1), (0, 0)), mode="edge")
    nrm = np.cross(pp[1:-1, 2:] - pp[1:-1, :-2], pp[2:, 1:-1] - pp[:-2, 1:-1])
    length = np.linalg.norm(nrm, axis=-1)
    ok &= length > 0
    nrm = nrm / np.where(length > 0, length, 1.0)[..., None]
    nrm[np.einsum("hwi,hwi->hw", nrm, pts) > 0] *= -1   # normals face the camera at the origin
    return pts, nrm, ok


def grid_points_normals(view: View, stride: int = 4, max_depth: float = 4.0,
                        max_depth_step: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, normals and colours of the grid points :func:`organised_grid` keeps, as flat arrays."""
    pts, nrm, ok = organised_grid(view, stride, max_depth, max_depth_step)
    return pts[ok], nrm[ok], view.color[::stride, ::stride][ok]


def view_cloud(view: View, voxel_size: float = 0.01, stride: int = 4, max_depth: float = 4.0) -> o3d.geometry.PointCloud:
    """Voxel-downsampled coloured camera-frame cloud of a view, with normals oriented to the camera."""
    p, nrm, col = grid_points_normals(view, stride, max_depth)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    pc.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    pc = pc.voxel_down_sample(voxel_size)
    pc.normalize_normals()
    return pc


def icp_source(cloud: o3d.geometry.PointCloud, max_points: int = 5000) -> o3d.geometry.PointCloud:
    """An evenly thinned copy of ``cloud`` with at most about ``max_points`` points (the ICP source side)."""
    k = int(np.ceil(len(cloud.points) / max(1, max_points)))
    return cloud.uniform_down_sample(k) if k > 1 else cloud


def free_space_violation(view: View, points: np.ndarray, margin: float = 0.03) -> tuple[float, int]:
    """Fraction of ``points`` (Nx3, in ``view``'s camera frame) that lie in space the view saw as empty.

    A point is co-visible when it projects inside the image onto a depth reading; it
    violates free space when it lies more than ``margin`` in front of that reading.
    A wrong alignment puts many points there; occlusion (points behind) is allowed.
    Returns (violating / co-visible, co-visible count).
    """
    k = view.intrinsics
    z = points[:, 2]
    front = z > 1e-6
    u = np.rint(points[front, 0] * k.fx / z[front] + k.cx).astype(int)
    v = np.rint(points[front, 1] * k.fy / z[front] + k.cy).astype(int)
    h, w = view.depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = view.depth[v[inside], u[inside]]
    zz = z[front][inside]
    seen = d > 0
    n = int(seen.sum())
    if n == 0:
        return 1.0, 0
    return float(np.mean(zz[seen] < d[seen] - margin)), n


def overlap_fraction(view: View, points: np.ndarray, margin: float = 0.03) -> float:
    """Fraction of ``points`` (Nx3, in ``view``'s camera frame) that land within ``margin`` of its depth reading."""
    if len(points) == 0:
        return 0.0
    k = view.intrinsics
    z = points[:, 2]
    zs = np.where(z > 1e-6, z, 1.0)
    u = np.rint(points[:, 0] * k.fx / zs + k.cx).astype(int)
    v = np.rint(points[:, 1] * k.fy / zs + k.cy).astype(int)
    h, w = view.depth.shape
    inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = view.depth[v[inside], u[inside]]
    return float(np.sum((d > 0) & (np.abs(z[inside] - d) < margin)) / len(points))


def register_pair_from_poses(i: int, j: int, ci: o3d.geometry.PointCloud, cj: o3d.geometry.PointCloud,
                             init: np.ndarray, view_i: View | None = None, voxel_size: float = 0.01,
                             min_fitness: float = 0.2, colored_icp: bool = False, max_violation: float = 0.15,
                             icp_stages: tuple[float, ...] = (1.5,), icp_backend: str = "open3d",
                             icp_iterations: int = 30, target_icp: IcpTarget | None = None,
                             icp_tolerance: tuple[float, float] = (1e-6, 1e-6)) -> PairReport:
    """An extra pose-graph edge between overlapping views: ICP started from the current pose estimate."""
    report = PairReport(i, j, method="overlap-icp")
    return finish_pair(report, ci, cj, init, voxel_size, colored_icp, min_fitness, icp_backend, icp_stages, view_i,
                       max_violation, icp_iterations, target_icp, icp_tolerance)


def refine_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
               voxel_size: float = 0.01, colored: bool = False, iterations: int = 30,
               stages: tuple[float, ...] = (4.0, 1.5), relative_fitness: float = 1e-6,
               relative_rmse: float = 1e-6, target_icp: IcpTarget | None = None):
    """Coarse-to-fine point-to-plane (or coloured) ICP of source onto target from ``init``.

    With ``target_icp`` (the target's cached KD-tree, ``icp.icp_target``) point-to-plane ICP runs in
    ``icp.point_to_plane_icp`` (same steps as Open3D's, no KD-tree rebuilt per call, stops when it stops
    moving); otherwise Open3D's. ``relative_fitness`` / ``relative_rmse``: Open3D's stopping test.
    """
    result = None
    t = init
    # 4 voxels then 1.5 voxels: the SIFT start is within a few centimetres (Kinect noise ~1 cm);
    # 30 iterations per stage: 15 raised the 40-frame 7-Scenes ATE from 3.5 to 4.1 cm, 10 in the coarse
    # stage alone to 6.1 cm; running the coarse stage on a 1500-point source raised it from 3.0 to 3.3 cm
    for dist in np.asarray(stages) * voxel_size:
        crit = reg.ICPConvergenceCriteria(relative_fitness=relative_fitness, relative_rmse=relative_rmse,
                                          max_iteration=iterations)
        if target_icp is not None and not colored:
            result = point_to_plane_icp(np.asarray(source.points), target_icp, dist, t, iterations,
                                        relative_fitness=relative_fitness, relative_rmse=relative_rmse)
        elif colored:
            result = reg.registration_colored_icp(source, target, dist, t,
                                                  reg.TransformationEstimationForColoredICP(), crit)
        else:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
            result = reg.registration_icp(source, target, dist, t, est, crit)
        t = result.transformation
    return result


def information_from_correspondences(target: o3d.geometry.PointCloud, correspondences: np.ndarray) -> np.ndarray:
    """6x6 information matrix of an aligned pair from its (source, target) correspondences.

    The same matrix as Open3D's ``get_information_matrix_from_point_clouds`` at the ICP's final
    correspondence distance (sum of G^T G, G = [-[p]x | I] at each target point p), without its
    second nearest-neighbour search.
    """
    p = np.asarray(target.points)[correspondences[:, 1]] if len(correspondences) else np.zeros((0, 3))
    x, y, z = p.T
    o, one = np.zeros(len(p)), np.ones(len(p))
    g = np.concatenate([np.column_stack([o, z, -y, one, o, o]), np.column_stack([-z, o, x, o, one, o]),
                        np.column_stack([y, -x, o, o, o, one])])
    return g.T @ g


def finish_pair(report: PairReport, ci: o3d.geometry.PointCloud, cj: o3d.geometry.PointCloud, init: np.ndarray,
                voxel_size: float, colored: bool, min_fitness: float, icp_backend: str,
                icp_stages: tuple[float, ...] = (4.0, 1.5), view_i: View | None = None,
                max_violation: float = 0.15, icp_iterations: int = 30, target_icp: IcpTarget | None = None,
                icp_tolerance: tuple[float, float] = (1e-6, 1e-6)) -> PairReport:
    """ICP-refine ``init`` (view j into view i), fill fitness, RMSE and information, decide failure.

    ``target_icp``: view i's cached ICP target (``icp.icp_target``); ``icp_tolerance``: ICP's
    (relative_fitness, relative_rmse) stopping test.
    """
    info = None
    if icp_backend == "kiss-icp":
        from supportmap.registration.kiss import kiss_refine

        t = kiss_refine(np.asarray(cj.points), np.asarray(ci.points), init, voxel_size)
        ev = reg.evaluate_registration(cj, ci, 1.5 * voxel_size, t)
        fitness, rmse = ev.fitness, ev.inlier_rmse
    else:
        res = refine_icp(cj, ci, init, voxel_size, colored, icp_iterations, icp_stages, *icp_tolerance,
                         target_icp=target_icp)
        t, fitness, rmse = np.asarray(res.transformation), res.fitness, res.inlier_rmse
        if np.isclose(icp_stages[-1], 1.5):  # the last stage's correspondences are those of the information
            info = information_from_correspondences(ci, np.asarray(res.correspondence_set))
    report.transform = t
    report.fitness = float(fitness)
    report.rmse = float(rmse)
    report.information = (reg.get_information_matrix_from_point_clouds(cj, ci, 1.5 * voxel_size, t)
                          if info is None else info)
    violation = 0.0
    if view_i is not None:
        pts = np.asarray(cj.points) @ t[:3, :3].T + t[:3, 3]
        violation, _ = free_space_violation(view_i, pts)
    report.violation = float(violation)
    if report.fitness < min_fitness:
        report.failed = True
        report.reason = f"ICP fitness {report.fitness:.2f} below {min_fitness}"
    elif violation > max_violation:
        report.failed = True
        report.reason = f"{violation:.0%} of the points fall in space view {report.i} saw as empty"
    else:
        report.failed = False
        report.reason = ""
    return report


def geometric_score(view_i: View, cj: o3d.geometry.PointCloud, transform: np.ndarray, sample: int = 1500) -> float:
    """How well view j's cloud under ``transform`` lands on view i's depth: overlap minus free-space violation."""
    p = np.asarray(cj.points)
    p = p[:: max(1, len(p) // sample)] @ transform[:3, :3].T + transform[:3, 3]
    return overlap_fraction(view_i, p) - free_space_violation(view_i, p)[0]


def register_pair(i: int, j: int, fi: ViewFeatures, fj: ViewFeatures, ci: o3d.geometry.PointCloud,
                  cj: o3d.geometry.PointCloud, voxel_size: float = 0.01, ratio_test: float = 0.75,
                  ransac_iterations: int = 1000, ransac_threshold: float = 0.02, min_inliers: int = 10,
                  min_fitness: float = 0.2, colored_icp: bool = False, seed: int = 0,
                  icp_backend: str = "open3d", icp_stages: tuple[float, ...] = (4.0, 1.5),
                  view_i: View | None = None, max_violation: float = 0.15, ransac_models: int = 3,
                  icp_iterations: int = 30, target_icp: IcpTarget | None = None,
                  icp_tolerance: tuple[float, float] = (1e-6, 1e-6)) -> PairReport:
    """SIFT matches lifted to 3D, RANSAC over Kabsch fits, then ICP: view j registered into view i.

    Up to ``ransac_models`` consensus sets are found by sequential RANSAC (a repeated texture
    gives a strong wrong one); with ``view_i`` the one whose cloud lands best on view i's
    depth (``geometric_score``) is refined, otherwise the largest.
    """
    report = PairReport(i, j, method="sift-icp" if icp_backend == "open3d" else "sift-kiss-icp")
    m = match_features(fj, fi, ratio_test)
    report.matches = len(m)
    report.match_index, report.match_ratio = m, ratio_test
    if len(m) < 3:
        report.reason = f"only {len(m)} SIFT matches"
        return report
    models = ransac_rigid_models(fj.points[m[:, 0]], fi.points[m[:, 1]], ransac_iterations, ransac_threshold,
                                 seed + 7919 * i + j, max_models=ransac_models if view_i is not None else 1,
                                 min_inliers=min_inliers)
    report.inliers = int(models[0][1].sum())
    if report.inliers < min_inliers:
        report.transform = models[0][0]
        report.reason = f"{report.inliers} RANSAC inliers below {min_inliers}"
        return report
    if len(models) > 1:
        scores = [geometric_score(view_i, cj, t) for t, _ in models]
        models = [models[int(np.argmax(scores))]]
    t0, mask = models[0]
    report.inliers = int(mask.sum())
    return finish_pair(report, ci, cj, t0, voxel_size, colored_icp, min_fitness, icp_backend, icp_stages, view_i,
                       max_violation, icp_iterations, target_icp, icp_tolerance)


def fpfh(cloud: o3d.geometry.PointCloud, voxel_size: float) -> reg.Feature:
    """FPFH descriptors of a cloud (radius 5 voxels, as in Open3D's global registration recipe)."""
    return reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_size, max_nn=100))


def register_pair_global(i: int, j: int, ci: o3d.geometry.PointCloud, cj: o3d.geometry.PointCloud,
                         voxel_size: float = 0.01, min_fitness: float = 0.2, seed: int = 0,
                         max_iterations: int = 100000, global_voxel: float = 0.05,
                         colored_icp: bool = False, view_i: View | None = None,
                         max_violation: float = 0.15, min_points: int = 20) -> PairReport:
    """Fallback: FPFH + RANSAC global registration (Open3D) on coarse clouds, then ICP.

    A coarse cloud with fewer than ``min_points`` points or without normals (an empty or degenerate
    view: no depth, a collapsed focal length) fails the pair with its reason: FPFH needs both.
    """
    report = PairReport(i, j, method="fpfh-ransac")
    o3d.utility.random.seed(int(seed + 7919 * i + j))
    si, sj = ci.voxel_down_sample(global_voxel), cj.voxel_down_sample(global_voxel)
    for k, pc in ((i, si), (j, sj)):
        if len(pc.points) >= min_points:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * global_voxel, max_nn=30))
        if len(pc.points) < min_points or not pc.has_normals():
            report.reason = (f"view {k} has {len(pc.points)} points at {global_voxel * 100:g} cm for global "
                             f"registration (at least {min_points} with normals needed)")
            return report
    dist = 1.5 * global_voxel
    res = reg.registration_ransac_based_on_feature_matching(
        sj, si, fpfh(sj, global_voxel), fpfh(si, global_voxel), True, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(max_iterations, 0.999))
    report.inliers = len(res.correspondence_set)
    return finish_pair(report, ci, cj, np.asarray(res.transformation), voxel_size, colored_icp, min_fitness, "open3d",
                       view_i=view_i, max_violation=max_violation)


def _rgbd_image(view: View, max_depth: float, scale: float = 1.0) -> o3d.geometry.RGBDImage:
    """Open3D RGB-D image (intensity + metric depth) of a view, resized by ``scale``."""
    color, depth = view.color, view.depth.astype(np.float32)
    if scale != 1.0:
        size = (int(round(view.intrinsics.width * scale)), int(round(view.intrinsics.height * scale)))
        color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)  # no mixing across depth edges
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(np.ascontiguousarray(depth)),
        depth_scale=1.0, depth_trunc=max_depth, convert_rgb_to_intensity=True)


def photometric_refine(view_i: View, view_j: View, init: np.ndarray, max_depth: float = 4.0, max_shift: float = 0.02,
                       max_turn_deg: float = 2.0, scale: float = 0.5) -> tuple[np.ndarray, bool]:
    """Dense photometric RGB-D odometry (Open3D, colour term) of j into i started from ``init``.

    Kept only when it stays within ``max_shift`` metres and ``max_turn_deg`` of ``init`` (photometric
    alignment converges only from close; a larger move is a divergence); ``scale``: images resized
    (0.5 = a quarter of the pixels). Returns (transform, kept).
    The reference for ``photometric.photometric_refine_sparse`` (``photometric_solver="open3d"``): TUM fr1
    pair rotation error 0.99 -> 0.29 degrees (sparse 0.42), generated scenes median ATE 2.8 -> 1.3 mm
    (sparse 0.9) at about 4 times the sparse one's CPU time.
    """
    k = view_i.intrinsics
    w, h = int(round(k.width * scale)), int(round(k.height * scale))
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, k.fx * scale, k.fy * scale, (k.cx + 0.5) * scale - 0.5,
                                             (k.cy + 0.5) * scale - 0.5)
    odo = o3d.pipelines.odometry
    ok, t, _ = odo.compute_rgbd_odometry(_rgbd_image(view_j, max_depth, scale), _rgbd_image(view_i, max_depth, scale),
                                         intr, np.asarray(init, dtype=np.float64),
                                         odo.RGBDOdometryJacobianFromColorTerm(), odo.OdometryOption())
    if not ok:
        return init, False
    d = np.linalg.inv(init) @ t
    turn = float(rotation_angle_deg(d[:3, :3]))
    if np.linalg.norm(d[:3, 3]) > max_shift or turn > max_turn_deg:
        return init, False
    return np.asarray(t), True
