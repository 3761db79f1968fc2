"""Region geometry and the pairwise support features (eqs. 2.1-2.5) on hand-built geometry with known values."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.inference import features as F
from supportmap.inference.regions import Region, compute_regions, estimate_up, gravity_rotation


# ---------------------------------------------------------------- hand-built geometry

def look_at(eye, target) -> np.ndarray:
    """Camera-to-world pose of a camera at ``eye`` looking at ``target`` (world +z up, image y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def render_boxes(boxes, eye=(0.0, -1.2, 1.0), target=(0.0, 0.0, 0.15), size=(240, 320), f=300.0) -> View:
    """Ray-cast boxes ``(id, centre, half_extents[, yaw_or_rotation])`` into a View with pose and labels."""
    h, w = size
    intr = CameraIntrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2, 1000.0)
    pose = look_at(eye, target)
    v, u = np.mgrid[0:h, 0:w]
    dirs_c = np.stack([(u - intr.cx) / f, (v - intr.cy) / f, np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs = dirs_c @ pose[:3, :3].T
    best = np.full(len(dirs), np.inf)
    lab = np.zeros(len(dirs), np.int32)
    for box in boxes:
        bid, c, he = box[0], np.asarray(box[1], float), np.asarray(box[2], float)
        rot = np.eye(3) if len(box) < 4 else np.asarray(box[3], float)
        o = (pose[:3, 3] - c) @ rot
        d = dirs @ rot
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-he - o) / d, (he - o) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best[hit], lab[hit] = tmin[hit], bid
    depth = np.where(np.isfinite(best), best * dirs_c[:, 2], 0.0).reshape(h, w).astype(np.float32)
    color = np.full((h, w, 3), 128, np.uint8)
    return View(color, depth, intr, pose, lab.reshape(h, w), "hand-built")


def rot_x(deg: float) -> np.ndarray:
    """Rotation about the world x axis."""
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


FLOOR_BOX = (1, (0.0, 0.0, -0.05), (2.0, 2.0, 0.05))
WALL_BOX = (2, (0.0, 1.0, 0.5), (2.0, 0.05, 1.0))


def region_from_points(rid: int, pts: np.ndarray) -> Region:
    """A Region built directly from a point set (no image), for the purely 3D features."""
    from supportmap.inference.regions import _extent, _planarity

    pts = np.asarray(pts, float)
    c = pts.mean(axis=0)
    zlo = pts[:, 2].min()
    return Region(rid, len(pts), (0, 0, 1, 1), np.arange(len(pts)), pts, c,
                  float(np.linalg.norm(pts - c, axis=1).max()), 0, {}, {}, {},
                  pts[pts[:, 2] <= zlo + 0.01], float(zlo), float(pts[:, 2].max()), 0.0,
                  np.array([0.0, 0.0, 1.0]), _planarity(pts), _extent(pts), np.zeros(2), False,
                  camera=np.array([0.0, -5.0, 1.0]))


def box_points(centre, half, n=12) -> np.ndarray:
    """A solid grid of points filling a box."""
    axes = [np.linspace(c - h, c + h, n) for c, h in zip(centre, half)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


# ---------------------------------------------------------------- eq. 2.1 proximity

def test_proximity_known_value():
    a = region_from_points(1, [[0, 0, 0], [1, 0, 0]])  # centroid (0.5,0,0), radius 0.5
    b = region_from_points(2, [[3, 0, 0], [5, 0, 0]])  # centroid (4,0,0), radius 1
    assert F.proximity(a, b) == pytest.approx(3.5 / 1.5)
    c = region_from_points(3, [[0.6, 0, 0], [1.4, 0, 0]])  # touching: f_p < 1
    assert F.proximity(a, c) == pytest.approx(0.5 / 0.9)


# ---------------------------------------------------------------- eq. 2.4 containment

def test_containment_known_fraction():
    container = region_from_points(1, box_points((0, 0, 0.5), (0.5, 0.5, 0.5), n=7))  # cube z in [0, 1]
    xs = np.linspace(-0.2, 0.2, 5)
    zs = np.linspace(0.1, 1.9, 10)  # 10 heights; the 5 with z < 1 fall inside
    pts = np.stack(np.meshgrid(xs, [0.0], zs, indexing="ij"), -1).reshape(-1, 3)
    item = region_from_points(2, pts)
    assert F.containment(item, container) == pytest.approx(0.5)
    assert F.containment(container, item) == 0.0  # the item's hull is a flat sheet: nothing inside


# ---------------------------------------------------------------- eq. 2.5 relative stability

def test_relative_stability_upright_versus_overhanging():
    upright = region_from_points(1, box_points((0, 0, 0.2), (0.1, 0.1, 0.2)))
    # a slab whose base is at x in [0, 0.05] but whose mass leans out to x = 0.6
    base = box_points((0.025, 0, 0.005), (0.025, 0.05, 0.005), n=5)
    arm = box_points((0.4, 0, 0.3), (0.2, 0.05, 0.05), n=8)
    leaning = region_from_points(2, np.concatenate([base, arm]))
    assert F.is_stable(upright) and not F.is_stable(leaning)
    assert F.relative_stability(leaning, upright) == 1
    assert F.relative_stability(upright, leaning) == -1
    assert F.relative_stability(upright, upright) == 0


# ---------------------------------------------------------------- Silberman et al. features

def test_overlap_and_vertical_gap():
    table = region_from_points(1, box_points((0, 0, 0.7), (0.5, 0.5, 0.0), n=20))  # a plane at z = 0.7
    cup = region_from_points(2, box_points((0.25, 0.0, 0.75), (0.04, 0.04, 0.05)))
    off = region_from_points(3, box_points((0.8, 0.0, 0.75), (0.04, 0.04, 0.05)))  # beyond the edge
    assert F.horizontal_overlap(cup, table) == 1.0
    assert F.horizontal_overlap(off, table) == 0.0
    assert F.vertical_gap(cup, table) == pytest.approx(0.0, abs=1e-6)
    assert F.height_difference(cup, table) == pytest.approx(0.05)


# ---------------------------------------------------------------- image-space features on rendered boxes

def test_boundary_ratio_on_label_rectangles():
    h, w = 60, 80
    lab = np.zeros((h, w), np.int32)
    lab[10:30, 10:30] = 1  # 20x20 square: 76 boundary pixels
    lab[30:50, 10:50] = 2  # below it, shares its bottom row of 20 pixels
    depth = np.ones((h, w), np.float32)
    intr = CameraIntrinsics(w, h, 100.0, 100.0, w / 2, h / 2)
    view = View(np.zeros((h, w, 3), np.uint8), depth, intr, np.eye(4), lab)
    regions = compute_regions(view, lab, boundary_px=1)
    assert regions[1].perimeter == 76
    assert F.boundary_ratio(regions[1], regions[2]) == pytest.approx(20 / 76)
    assert regions[2].boundary_length[1] == 21  # 8-neighbours: one diagonal touch


def test_depth_boundary_contact_versus_depth_edge():
    # box 3 resting on box 4 (contact); box 5 floating 15 cm in front of the wall (depth edge)
    view = render_boxes([FLOOR_BOX, WALL_BOX,
                         (4, (-0.3, 0.3, 0.1), (0.1, 0.1, 0.1)), (3, (-0.3, 0.3, 0.25), (0.06, 0.06, 0.05)),
                         (5, (0.35, 0.8, 0.5), (0.08, 0.05, 0.08))])
    regions = compute_regions(view, view.labels)
    assert F.d_perp(regions[3], regions[4]) < 0.008  # measured 4.1 mm
    assert F.depth_boundary(regions[3], regions[4]) > 0.9  # measured 0.980
    assert F.d_perp(regions[5], regions[2]) > 0.05  # measured 8.8 cm
    assert F.depth_boundary(regions[5], regions[2]) < 0.01  # measured 0.0002
    assert F.depth_boundary(regions[3], regions[5]) == 0.0  # no shared boundary
    fv = F.support_features(regions, 3, 4)
    assert fv.shape == (len(F.PAIR_FEATURES),)
    assert fv[F.PAIR_FEATURES.index("vertical_gap")] == pytest.approx(0.0, abs=0.008)  # measured 3.8 mm


def test_region_geometry_in_gravity_frame():
    view = render_boxes([FLOOR_BOX, (3, (0.0, 0.0, 0.1), (0.1, 0.1, 0.1))])
    regions = compute_regions(view, view.labels)
    box = regions[3]
    assert box.z_min == pytest.approx(0.0, abs=0.01) and box.z_max == pytest.approx(0.2, abs=0.01)
    assert box.ground_z == pytest.approx(0.0, abs=0.01)
    assert abs(regions[1].normal[2]) > 0.99  # the floor is horizontal
    assert box.hull is not None and len(box.points) <= 2000
    assert F.is_stable(box)
    # without a pose the frame comes from the dominant plane: same heights up to an offset
    up = estimate_up(View(view.color, view.depth, view.intrinsics, None, view.labels))
    assert up @ np.linalg.inv(view.pose[:3, :3]) @ [0, 0, 1] == pytest.approx(1.0, abs=1e-3)
    no_pose = compute_regions(View(view.color, view.depth, view.intrinsics, None, view.labels), view.labels)
    assert no_pose[3].z_max - no_pose[3].ground_z == pytest.approx(0.2, abs=0.01)
    assert gravity_rotation(up) @ up == pytest.approx([0, 0, 1])


def test_segmentation_fringe_does_not_make_a_table_a_container():
    # a table top whose region kept a fringe of the box resting on it (pixels of the box's sides)
    top = box_points((0, 0, 0.7), (0.5, 0.5, 0.0), n=30)
    fringe = np.concatenate([box_points((x, 0, 0.76), (0.0, 0.04, 0.03), n=3) for x in (-0.041, 0.041)] +
                            [box_points((0, y, 0.76), (0.04, 0.0, 0.03), n=3) for y in (-0.041, 0.041)])
    assert len(fringe) < 0.05 * len(top)  # a fringe of a few boundary pixels
    table = region_from_points(1, np.concatenate([top, fringe]))
    box = region_from_points(2, box_points((0.0, 0.0, 0.75), (0.04, 0.04, 0.05)))
    assert table.body_top == pytest.approx(0.72)
    assert F.containment(box, table) < 0.1  # without the fringe trim the hull swallows the box
    assert F.vertical_gap(box, table) >= -0.021  # the fringe is cut at body_top (2 cm above the top)
    # a real container keeps its rim: a bottle standing in an open basket stays contained
    walls = np.concatenate([box_points((0, 0, 0.005), (0.1, 0.1, 0.005), n=10),
                            box_points((0, 0.1, 0.08), (0.1, 0.0, 0.08), n=10),
                            box_points((0, -0.1, 0.08), (0.1, 0.0, 0.08), n=10),
                            box_points((0.1, 0, 0.08), (0.0, 0.1, 0.08), n=10),
                            box_points((-0.1, 0, 0.08), (0.0, 0.1, 0.08), n=10)])
    basket = region_from_points(3, np.random.default_rng(0).permutation(walls))  # no aliasing in subsampling
    bottle = region_from_points(4, box_points((0, 0, 0.1), (0.03, 0.03, 0.09)))
    assert F.containment(bottle, basket) > 0.6


# ---------------------------------------------------------------- fast paths give the reference answers

def test_sorted_percentile_matches_numpy():
    from supportmap.inference.regions import sorted_percentile, sorted_quantile

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 5, 17, 2000):
        x = rng.normal(size=(n, 3)) * 0.3
        s = np.sort(x, axis=0)
        for q in ((1.0, 99.0), (2.0, 98.0), (95.0,), (0.0, 100.0)):  # to rounding: numpy's lerp is its own
            np.testing.assert_allclose(sorted_percentile(s, q), np.percentile(x, q, axis=0), rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(sorted_percentile(s[:, 0], q), np.percentile(x[:, 0], q), rtol=1e-12,
                                       atol=1e-15)
        assert sorted_quantile(s[:, 1], 0.25) == pytest.approx(np.quantile(x[:, 1], 0.25), rel=1e-12, abs=1e-15)
        assert sorted_percentile(s[:, 2], 95.0) == pytest.approx(np.percentile(x[:, 2], 95.0), rel=1e-12,
                                                                 abs=1e-15)  # the scalar path


def test_containment_matches_brute_force_hull_test():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(5)
    container = region_from_points(1, rng.normal(size=(800, 3)) * [0.2, 0.1, 0.15] + [0, 0, 0.3])
    item = region_from_points(2, rng.uniform(-0.4, 0.4, size=(600, 3)) + [0.1, 0, 0.3])
    body = container.hull_points
    expected = np.mean(Delaunay(body).find_simplex(item.points[:: max(1, len(item.points) // 500)]) >= 0)
    assert 0.05 < expected < 0.6
    assert F.containment(item, container) == pytest.approx(expected, abs=0.01)
    far = region_from_points(3, item.points + [5.0, 0, 0])  # nothing near the hull: 0 without a hull
    assert F.containment(far, container) == 0.0


def test_boundary_distance_is_symmetric_and_lazy_points_match_pixels():
    view = render_boxes([FLOOR_BOX, WALL_BOX, (4, (-0.3, 0.3, 0.1), (0.1, 0.1, 0.1)),
                         (3, (-0.3, 0.3, 0.25), (0.06, 0.06, 0.05))])
    regions = compute_regions(view, view.labels)
    a, b = regions[3], regions[4]
    assert set(a.border) == set(a.boundary_length) and 4 in a.border
    assert len(a.border[4]) <= a.boundary_length[4]
    # a's border with b lies on the contact: 5 cm below a's centre, right above b's top face (z = 0.2)
    assert np.median(a.border[4][:, 2]) == pytest.approx(0.2, abs=0.01)
    assert np.all(np.abs(b.band[3][:, 2] - 0.2) < 0.03)  # b's band beside the contact: its top face
    d_ab = F.d_perp(a, b)
    for r in regions.values():
        r.extra.clear()
    assert F.d_perp(b, a) == pytest.approx(d_ab, rel=1e-12, abs=1e-15)  # one value, whichever side asks


# ---------------------------------------------------------------- closed-form plane fits (d_perp)

def test_plane_eigen_matches_eigh_on_planes_lines_and_blobs():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(300, 12, 3))
    pts[:100, :, 2] *= 1e-3  # near-planar patches: a well-defined normal
    pts[100:200, :, 1:] *= 1e-4  # near-lines: two small eigenvalues close together (the eigh fallback)
    q = pts - pts.mean(axis=1, keepdims=True)
    scatter = q.transpose(0, 2, 1) @ q
    ev, normal = F._plane_eigen(scatter)
    ev_ref, vec_ref = np.linalg.eigh(scatter)
    assert np.allclose(ev, ev_ref, rtol=0, atol=1e-10 * ev_ref[:, 2:].max())
    assert np.all(np.diff(ev, axis=1) >= -1e-12)
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    # the normal of a near-planar patch is its z axis, as eigh finds it
    assert np.allclose(np.abs((normal[:100] * vec_ref[:100, :, 0]).sum(axis=1)), 1.0, atol=1e-12)
    assert np.all(np.abs(normal[:100, 2]) > 0.99)
    # an exactly degenerate (isotropic) scatter falls back to eigh and still gives a unit vector
    ev_i, n_i = F._plane_eigen(np.eye(3)[None] * 2.0)
    assert np.allclose(ev_i, 2.0) and np.isclose(np.linalg.norm(n_i), 1.0)


def test_compute_regions_counts_valid_points_with_holes_and_negative_labels():
    view = render_boxes([FLOOR_BOX, (4, (0.0, 0.3, 0.1), (0.1, 0.1, 0.1)), (3, (0.0, 0.3, 0.25), (0.06, 0.06, 0.05))])
    labels = view.labels.astype(np.int32).copy()
    depth = view.depth.copy()
    depth[::3, ::2] = 0.0  # holes in every region
    labels[-5:] = -1  # negative labels count as none (on floor pixels with depth)
    view.depth[:] = depth
    assert np.count_nonzero((labels < 0) & (depth > 0)) > 100
    regions = compute_regions(view, labels, max_points=10**6)
    for rid, r in regions.items():
        mask = (labels == rid) & (depth > 0)
        assert len(r.points) == int(mask.sum())
        assert r.n_pixels == int((labels == rid).sum())
        assert np.array_equal(r.pixels, np.flatnonzero(labels == rid))  # raster order within the region
        # the points are exactly those valid pixels, back-projected through the pose
        row, col = np.nonzero(mask)
        z = depth[row, col].astype(float)
        cam = np.stack([(col - view.intrinsics.cx) * z / view.intrinsics.fx,
                        (row - view.intrinsics.cy) * z / view.intrinsics.fy, z], axis=1)
        assert np.allclose(r.points, cam @ view.pose[:3, :3].T + view.pose[:3, 3], atol=1e-9)
    assert set(regions) == {int(i) for i in np.unique(labels) if i > 0}
