"""Point-to-plane ICP on a cached KD-tree: Open3D's transforms reproduced, known motions recovered."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from supportmap.datasets.errors import ConfigError
from supportmap.registration import register_sequence
from supportmap.registration.icp import _euler_to_matrix, icp_target, point_to_plane_icp
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import icp_source, refine_icp, view_cloud

reg = o3d.pipelines.registration


@pytest.fixture(scope="module")
def kitchen_pair(shared_data):
    """7-Scenes kitchen frames 0 and 1: target cloud, ICP source and the ground-truth relative pose."""
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    a, b = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=2).views
    return view_cloud(a, 0.01, 4, 2.5), icp_source(view_cloud(b, 0.01, 4, 2.5), 5000), np.linalg.inv(a.pose) @ b.pose


def _corner(rng: np.random.Generator, n: int = 3000) -> o3d.geometry.PointCloud:
    """Points on three orthogonal, bumpy faces (no sliding direction), with normals."""
    u = rng.uniform(0, 0.5, (n, 2))
    face = rng.integers(0, 3, n)
    p = np.zeros((n, 3))
    for f in range(3):
        m = face == f
        axes = [a for a in range(3) if a != f]
        p[np.ix_(m, axes)] = u[m]
        p[m, f] = 0.01 * np.sin(20 * u[m, 0]) * np.cos(15 * u[m, 1])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p + [0, 0, 1.0]))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    return pc


def test_euler_matrix_matches_rotation_zyx():
    x = np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    t = _euler_to_matrix(x)
    ref = Rotation.from_euler("ZYX", x[2::-1]).as_matrix()  # Rz(x2) Ry(x1) Rx(x0)
    np.testing.assert_allclose(t[:3, :3], ref, atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], x[3:])


def test_known_motion_recovered_on_a_corner():
    rng = np.random.default_rng(3)
    target = _corner(rng)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.015]).as_matrix()
    truth[:3, 3] = [0.01, -0.008, 0.012]
    # source = target points moved by truth^-1, so ICP must return truth
    src = (np.asarray(target.points) - truth[:3, 3]) @ truth[:3, :3]
    res = point_to_plane_icp(src, icp_target(target), 0.05, np.eye(4), iterations=50)
    d = np.linalg.inv(truth) @ res.transformation
    assert np.linalg.norm(d[:3, 3]) < 1e-4 and rotation_angle_deg(d[:3, :3]) < 0.01
    assert res.fitness > 0.99 and res.inlier_rmse < 1e-3
    assert res.iterations < 50  # stopped once settled


def test_same_transform_as_open3d_on_real_frames(kitchen_pair):
    ci, cj, gt = kitchen_pair
    init = gt.copy()
    init[:3, 3] += [0.01, -0.006, 0.008]
    target = icp_target(ci)
    for dist in (0.04, 0.015):
        crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=30)
        ref = reg.registration_icp(cj, ci, dist, init, reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist)),
                                   crit)
        mine = point_to_plane_icp(np.asarray(cj.points), target, dist, init, 30)
        d = np.linalg.inv(ref.transformation) @ mine.transformation
        assert np.linalg.norm(d[:3, 3]) < 1e-4 and rotation_angle_deg(d[:3, :3]) < 0.01
        assert abs(mine.fitness - ref.fitness) < 1e-3
        assert abs(len(mine.correspondence_set) - len(ref.correspondence_set)) <= 5
        init = ref.transformation


def test_refine_icp_with_cached_target_matches_open3d(kitchen_pair):
    ci, cj, gt = kitchen_pair
    ref = refine_icp(cj, ci, gt, 0.01)
    mine = refine_icp(cj, ci, gt, 0.01, target_icp=icp_target(ci))
    d = np.linalg.inv(ref.transformation) @ mine.transformation
    assert np.linalg.norm(d[:3, 3]) < 1e-4 and rotation_angle_deg(d[:3, :3]) < 0.01
    # the correspondences index the target's points, as Open3D's
    corr = np.asarray(mine.correspondence_set)
    assert corr[:, 1].max() < len(ci.points) and corr[:, 0].max() < len(cj.points)


def test_unknown_icp_solver_raises():
    with pytest.raises(ConfigError, match="ICP solver"):
        register_sequence([], False, icp_solver="gicp")


def test_sequence_poses_match_open3d_solver(shared_data):
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    views = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=4).views
    kw = dict(workers=1, check_intrinsics=False, icp_tolerance=(1e-6, 1e-6))
    ref = register_sequence(views, False, icp_solver="open3d", **kw)
    mine = register_sequence(views, False, icp_solver="scipy", **kw)
    assert ref.failed_views == mine.failed_views == []
    for a, b in zip(ref.poses, mine.poses):
        d = np.linalg.inv(a) @ b
        assert np.linalg.norm(d[:3, 3]) < 1e-4 and rotation_angle_deg(d[:3, :3]) < 0.01
