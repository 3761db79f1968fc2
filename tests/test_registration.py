"""Registration: known rigid transforms recovered, real frames against ground truth, failures reported."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import View
from supportmap.registration import fuse_map, register_pair, register_sequence
from supportmap.registration.features import extract_features
from supportmap.registration.metrics import ate_rmse, pose_errors, rpe
from supportmap.registration.pairwise import free_space_violation, geometric_score, view_cloud
from supportmap.registration.ransac import kabsch, kabsch_batch, ransac_rigid, ransac_rigid_models


from conftest import rigid, transform_error  # noqa: E402 - shared test helpers


@pytest.fixture(scope="module")
def kitchen(shared_data):
    """The first 12 7-Scenes kitchen frames (real Kinect, ground-truth poses)."""
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    return load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=12)


def warp_view(view: View, T: np.ndarray, name: str = "warped") -> View:
    """Re-render ``view`` from a camera at pose T (in view's frame): z-buffered forward splat of every pixel."""
    k = view.intrinsics
    v, u = np.nonzero(view.depth > 0)
    z = view.depth[v, u].astype(np.float64)
    pts = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    inv = np.linalg.inv(T)
    q = pts @ inv[:3, :3].T + inv[:3, 3]
    uu = np.rint(q[:, 0] * k.fx / q[:, 2] + k.cx).astype(int)
    vv = np.rint(q[:, 1] * k.fy / q[:, 2] + k.cy).astype(int)
    ok = (q[:, 2] > 0) & (uu >= 0) & (uu < k.width) & (vv >= 0) & (vv < k.height)
    order = np.argsort(-q[ok, 2])  # far first, so near points overwrite them
    iu, iv, iz = uu[ok][order], vv[ok][order], q[ok, 2][order]
    depth = np.zeros_like(view.depth)
    color = np.zeros_like(view.color)
    depth[iv, iu] = iz
    color[iv, iu] = view.color[v[ok][order], u[ok][order]]
    # fill the one-pixel cracks of the forward splat (colour by inpainting, depth by a closing)
    import cv2

    filled = cv2.morphologyEx((depth > 0).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    cracks = filled & (depth == 0)
    color = cv2.inpaint(color, cracks.astype(np.uint8), 2, cv2.INPAINT_TELEA)
    closed = cv2.morphologyEx(depth, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    depth[cracks] = closed[cracks]
    return View(color, depth, k, None, None, name)


# ---------------------------------------------------------------- rigid fits

def test_kabsch_and_batched_kabsch_recover_exact_transforms():
    rng = np.random.default_rng(0)
    T = rigid([0.3, -0.2, 0.5], [0.1, -0.4, 0.25])
    src = rng.normal(size=(50, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(src, dst), T, atol=1e-9)
    r, t = kabsch_batch(np.stack([src[:3], src[3:6]]), np.stack([dst[:3], dst[3:6]]))
    np.testing.assert_allclose(r[1], T[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t[0], T[:3, 3], atol=1e-9)


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(1)
    T = rigid([0.1, 0.7, -0.2], [0.5, 0.0, -0.3])
    src = rng.uniform(-1, 1, size=(200, 3))
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.002, size=src.shape)
    bad = rng.choice(200, 120, replace=False)  # 60 % outliers
    dst[bad] = rng.uniform(-1, 1, size=(120, 3))
    est, mask = ransac_rigid(src, dst, iterations=1000, threshold=0.01, seed=3)
    rot, trans = transform_error(est, T)
    assert rot < 0.1 and trans < 0.0015, (rot, trans)  # measured 0.036 deg, 0.49 mm (2 mm noise on the points)
    good = np.setdiff1d(np.arange(200), bad)
    assert mask[good].mean() > 0.95 and mask[bad].mean() < 0.05


def test_sequential_ransac_finds_the_weaker_true_consensus_under_a_repeated_texture():
    rng = np.random.default_rng(4)
    true = rigid([0.0, 0.6, 0.0], [0.3, 0.0, 0.1])
    # a tiled floor: 30 matches agree on a motion one tile (1.5 m) off, only 15 on the true one
    tile = true @ rigid([0.0, 0.0, 0.0], [1.5, 0.0, 0.0])
    a, b = rng.uniform(-1, 1, size=(15, 3)), rng.uniform(-1, 1, size=(30, 3))
    src = np.concatenate([a, b, rng.uniform(-1, 1, size=(20, 3))])
    dst = np.concatenate([a @ true[:3, :3].T + true[:3, 3], b @ tile[:3, :3].T + tile[:3, 3],
                          rng.uniform(-1, 1, size=(20, 3))])
    models = ransac_rigid_models(src, dst, iterations=1000, threshold=0.01, seed=0, max_models=3, min_inliers=10)
    assert len(models) >= 2
    assert transform_error(models[0][0], tile)[1] < 1e-6 and models[0][1][15:45].all()
    assert transform_error(models[1][0], true)[1] < 1e-6 and models[1][1][:15].all() and not models[1][1][15:].any()
    # the first fit is returned even below min_inliers, for the caller to report
    assert len(ransac_rigid_models(src[:15], dst[:15], 200, 0.01, min_inliers=20)) == 1


def test_geometric_score_prefers_the_true_alignment(kitchen):
    view = kitchen.views[0]
    T = rigid(np.radians([3.0, -6.0, 2.0]), [0.08, -0.03, 0.05])
    cloud = view_cloud(warp_view(view, T), 0.01)
    wrong = T @ rigid([0.0, 0.0, 0.0], [1.5, 0.0, 0.0])
    good, bad = geometric_score(view, cloud, T), geometric_score(view, cloud, wrong)
    assert good > 0.9 and bad < 0.05, (good, bad)  # measured 1.0 / -0.17


# ---------------------------------------------------------------- pairs

def test_pair_recovers_known_transform_on_a_warped_real_frame(kitchen):
    view = kitchen.views[0]
    T = rigid(np.radians([3.0, -6.0, 2.0]), [0.08, -0.03, 0.05])
    other = warp_view(view, T)
    fa, fb = extract_features(view), extract_features(other)
    ca, cb = view_cloud(view, 0.01), view_cloud(other, 0.01)
    rep = register_pair(0, 1, fa, fb, ca, cb, voxel_size=0.01, view_i=view)
    assert not rep.failed, rep.reason
    rot, trans = transform_error(rep.transform, T)
    assert rot < 0.05 and trans < 0.0015, (rot, trans)  # measured 0.019 deg, 0.52 mm
    assert rep.inliers >= 40 and rep.fitness > 0.85, (rep.inliers, rep.fitness)  # measured 80, 0.943
    assert rep.information.shape == (6, 6) and np.all(np.linalg.eigvalsh(rep.information) > 0)


def test_tum_pair_relative_motion_matches_motion_capture(shared_data):
    from supportmap.datasets.loaders.tum import load_tum

    seq = load_tum(shared_data / "tum-fr1-xyz-pair")
    res = register_sequence(seq.views, False, gravity=False)
    est = np.linalg.inv(res.poses[0]) @ res.poses[1]
    truth = np.linalg.inv(seq.views[0].pose) @ seq.views[1].pose
    rot, trans = transform_error(est, truth)
    # the default refines ICP photometrically here (colour and depth registered): measured 0.42 deg / 1.7 mm;
    # ICP alone 0.99 deg / 3.3 mm, Open3D's dense photometric odometry 0.29 deg / 2.2 mm
    assert res.pairs[0].method.endswith("photometric")
    assert rot < 0.6 and trans < 0.0035, (rot, trans)
    icp = register_sequence(seq.views, False, gravity=False, photometric=False)
    rot_icp, _ = transform_error(np.linalg.inv(icp.poses[0]) @ icp.poses[1], truth)
    assert rot < rot_icp - 0.3 and rot_icp < 1.5, (rot, rot_icp)
    res = register_sequence(seq.views, False, gravity=False, photometric_solver="open3d")
    rot, trans = transform_error(np.linalg.inv(res.poses[0]) @ res.poses[1], truth)
    assert rot < 0.45 and trans < 0.0045, (rot, trans)  # measured 0.29 deg / 2.2 mm


def test_pair_without_overlap_is_failed_and_view_reported(kitchen, shared_data):
    from supportmap.datasets.loaders.tum import load_tum

    tum = load_tum(shared_data / "tum-fr1-xyz-pair").views[0]  # a different room altogether
    a = kitchen.views[0]
    rep = register_pair(0, 1, extract_features(a), extract_features(tum), view_cloud(a), view_cloud(tum), view_i=a)
    assert rep.failed and rep.reason
    res = register_sequence([kitchen.views[0], kitchen.views[1], tum], False, global_fallback=True)
    assert res.failed_views == [2]
    assert res.poses[2] is None and res.poses[0] is not None and res.poses[1] is not None
    assert any(tum.name in w for w in res.warnings)
    assert any(p.failed for p in res.pairs if (p.i, p.j) == (1, 2))


def test_free_space_check_flags_a_wrong_alignment(kitchen):
    a = kitchen.views[0]
    pts = a.points()[::50]
    good, n = free_space_violation(a, pts)
    assert good < 0.01 and n > 1000
    shifted = pts - np.array([0.0, 0.0, 0.3])  # 30 cm toward the camera: in front of every surface it saw
    assert free_space_violation(a, shifted)[0] > 0.9


# ---------------------------------------------------------------- sequences

def test_first_six_kitchen_frames_registered_within_18mm_ate(kitchen):
    views = kitchen.views[:6]
    res = register_sequence(views, False)
    gt = [v.pose for v in views]
    assert res.failed_views == []
    assert all(not p.failed for p in res.pairs if p.j == p.i + 1)
    ate = ate_rmse(res.poses, gt)
    assert ate < 0.018, ate  # measured 0.91 cm; the ground truth itself carries ~1 cm
    r_deg, t_m = rpe(res.poses, gt, statistic="median")
    assert r_deg < 1.4 and t_m < 0.025, (r_deg, t_m)  # median; measured 0.68 deg, 1.23 cm
    # gravity: +z of the result is the kitchen's up (7-Scenes gravity-direction.txt, world frame) within 2.5 deg
    g = kitchen.meta.get("gravity_direction")
    if g is not None:
        up_cam0 = views[0].pose[:3, :3].T @ (-np.asarray(g) / np.linalg.norm(g))
        up_est = res.poses[0][:3, :3].T @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(np.clip(up_cam0 @ up_est, -1, 1))) < 2.5  # measured 1.08 deg


def test_unknown_backend_is_a_config_error(kitchen):
    with pytest.raises(ConfigError, match="backend"):
        register_sequence(kitchen.views[:2], False, backend="nope")


def test_kiss_icp_backend_registers_a_pair(kitchen):
    from supportmap.registration.pairwise import icp_source, register_pair_from_poses

    views = kitchen.views[:2]
    res = register_sequence(views, False, backend="kiss-icp", gravity=False)
    assert res.pairs[0].method == "sift-kiss-icp" and not res.pairs[0].failed
    rot, trans = transform_error(np.linalg.inv(res.poses[0]) @ res.poses[1],
                                 np.linalg.inv(views[0].pose) @ views[1].pose)
    assert rot < 1.0 and trans < 0.02
    # the SIFT start above already meets those limits: KISS-ICP must also correct a start 3.8 degrees and
    # 4.1 cm off, on a real frame re-rendered from a known pose (measured: 0.10 degrees, 3.4 mm)
    view = views[0]
    T = rigid(np.radians([3.0, -6.0, 2.0]), [0.08, -0.03, 0.05])
    start = T @ rigid(np.radians([2.5, -2.0, 2.0]), [0.03, -0.02, 0.02])
    rot0, trans0 = transform_error(start, T)
    assert rot0 > 3.5 and trans0 > 0.04
    ci, cj = view_cloud(view, 0.01, 4, 2.5), icp_source(view_cloud(warp_view(view, T), 0.01, 4, 2.5), 5000)
    rep = register_pair_from_poses(0, 1, ci, cj, start, view_i=view, icp_backend="kiss-icp")
    rot, trans = transform_error(rep.transform, T)
    assert not rep.failed and rot < 0.3 and trans < 0.007, (rot, trans)
    assert rot < rot0 / 10 and trans < trans0 / 5


def test_fuse_map_places_views_in_the_world(kitchen):
    views = kitchen.views[:2]
    poses = [v.pose for v in views]
    cloud = fuse_map(views, poses, voxel_size=0.02)
    pts = np.asarray(cloud.points)
    assert len(pts) > 1000 and len(cloud.colors) == len(pts)
    # every fused point lies near a world point of view 0 or 1
    ref = np.concatenate([v.points(world=True)[::20] for v in views])
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ref).query(pts[::10])
    assert np.median(d) < 0.02
    assert len(fuse_map(views, [None, None]).points) == 0


# ---------------------------------------------------------------- metrics

def test_metrics_known_answers():
    rng = np.random.default_rng(2)
    gt = [rigid(rng.normal(size=3) * 0.3, rng.normal(size=3)) for _ in range(8)]
    S = rigid([0.2, 0.1, -0.4], [1.0, 2.0, 3.0])
    est = [S @ p for p in gt]  # the same trajectory in another world frame
    assert ate_rmse(est, gt) < 1e-9
    assert max(rpe(est, gt)) < 1e-6
    rot, trans = pose_errors(est, gt)
    assert rot.max() < 1e-5 and trans.max() < 1e-9
    shifted = [p.copy() for p in gt]
    shifted[3][:3, 3] += [0.0, 0.0, 0.08]
    assert 0.005 < ate_rmse(shifted, gt) < 0.08
    assert np.isclose(rpe(shifted, gt, statistic="mean")[1], 2 * 0.08 / 7, rtol=0.05)
    assert ate_rmse([None] + est[1:], gt) < 1e-9  # lost views are skipped



# ---------------------------------------------------------------- checks

def _bent_features(scale_x: float, seed: int = 5):
    """Two views' matched SIFT points related by a rigid motion, x of both lifted with fx off by 1 / ``scale_x``."""
    from supportmap.registration.features import ViewFeatures
    from supportmap.registration.pairwise import PairReport

    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-0.8, 0.8, 300), rng.uniform(-0.6, 0.6, 300), rng.uniform(1.0, 2.5, 300)])
    T = rigid([0.25, 0.3, -0.2], [0.25, 0.02, 0.05])
    other = (pts - T[:3, 3]) @ T[:3, :3]  # the same points in the second camera
    desc = rng.normal(size=(300, 128)).astype(np.float32)
    feats = [ViewFeatures(np.zeros((300, 2)), p * [scale_x, 1.0, 1.0], desc) for p in (pts, other)]
    return feats, [PairReport(0, 1, matches=300, failed=False)]


def test_focal_scale_fit_finds_a_wrong_fx_and_skips_the_scan_when_intrinsics_fit(monkeypatch):
    import supportmap.registration.consistency as consistency

    calls = []
    real = consistency.ransac_rigid
    monkeypatch.setattr(consistency, "ransac_rigid", lambda *a, **k: calls.append(1) or real(*a, **k))
    feats, pairs = _bent_features(1 / 1.3)  # camera.json's fx 1.3 times the true one
    fit = consistency.focal_scale_fit(feats, pairs, ransac_threshold=0.01, max_pairs=2)
    assert fit["fx"][0] == 0.77 and fit["fx"][1] > 1.25 * fit["fx"][2], fit
    scanned = len(calls)
    calls.clear()
    feats, pairs = _bent_features(1.0)
    fit = consistency.focal_scale_fit(feats, pairs, ransac_threshold=0.01, max_pairs=2)
    assert fit["fx"][0] == 1.0 and fit["fy"][0] == 1.0
    # correct intrinsics: s = 1 once (it serves both axes), then its two neighbours for fx and for fy
    assert len(calls) == 5 and scanned == 9 + 2, (len(calls), scanned)


def test_twelve_kitchen_frames_with_overlap_edges_within_2cm_ate(kitchen):
    res = register_sequence(kitchen.views, False, check_intrinsics=False)
    gt = [v.pose for v in kitchen.views]
    assert res.failed_views == []
    extra = [p for p in res.pairs if p.method == "overlap-icp"]
    assert len(extra) >= 10 and not any(p.failed for p in extra)  # measured 16 edges
    assert all(abs(p.j - p.i) >= 2 for p in extra)
    assert ate_rmse(res.poses, gt) < 0.021  # measured 1.85-1.89 cm (20 overlap ICP iterations; 1.88 at 30)


def test_information_from_icp_correspondences_equals_open3d(kitchen):
    import open3d as o3d

    from supportmap.registration.pairwise import icp_source, information_from_correspondences, refine_icp

    a, b = kitchen.views[0], kitchen.views[1]
    ca, cb = view_cloud(a, 0.01, 4, 2.5), icp_source(view_cloud(b, 0.01, 4, 2.5), 5000)
    res = refine_icp(cb, ca, np.linalg.inv(a.pose) @ b.pose, 0.01)
    ref = o3d.pipelines.registration.get_information_matrix_from_point_clouds(cb, ca, 0.015, res.transformation)
    mine = information_from_correspondences(ca, np.asarray(res.correspondence_set))
    assert ref[5, 5] > 1000  # correspondences counted on the diagonal
    np.testing.assert_allclose(mine, ref, rtol=1e-9, atol=1e-6)
