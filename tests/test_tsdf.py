"""The TSDF map: a box on a plane fused to a mesh on the true surfaces, labelled per vertex, written as PLY."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from supportmap.datasets.errors import DataFormatError, SupportMapError
from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.registration.tsdf import FusedMap, build_map, label_map
from supportmap.results import Results, read_ply, read_results, write_ply, write_results

K = CameraIntrinsics(320, 240, 280.0, 280.0, 159.5, 119.5)
BOX_MIN, BOX_MAX = np.array([-0.1, -0.08, 0.0]), np.array([0.1, 0.08, 0.12])   # on the plane z = 0
PLANE, BOX = 1, 2                                                                # region ids


def _scene() -> o3d.t.geometry.RaycastingScene:
    """A 1.2 m square plane at z = 0 (geometry 0) and a 20 x 16 x 12 cm box standing on it (geometry 1)."""
    scene = o3d.t.geometry.RaycastingScene()
    plane = o3d.geometry.TriangleMesh.create_box(1.2, 1.2, 0.001).translate((-0.6, -0.6, -0.001))
    box = o3d.geometry.TriangleMesh.create_box(*(BOX_MAX - BOX_MIN)).translate(BOX_MIN)
    for m in (plane, box):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def _look_at(eye, target=(0.0, 0.0, 0.05)) -> np.ndarray:
    """Camera-to-world pose (x right, y down, z forward) at ``eye`` looking at ``target``."""
    from supportmap.datasets.synthetic.render import look_at

    return look_at(np.asarray(eye, float), np.asarray(target, float))


def _render(scene, pose: np.ndarray) -> View:
    """Noise-free depth (camera z, metres), a colour per surface and the region image (as labels)."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1).reshape(-1, 3)
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], d.shape), d @ pose[:3, :3].T], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    geom = hit["geometry_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t)
    depth = np.where(ok, t, 0).astype(np.float32).reshape(K.height, K.width)   # z = 1 rays: t is the z-depth
    labels = np.where(ok, geom + 1, 0).astype(np.int32).reshape(K.height, K.width)
    color = np.zeros((K.height, K.width, 3), np.uint8)
    color[labels == PLANE] = (40, 160, 40)
    color[labels == BOX] = (200, 30, 30)
    return View(color, depth, K, pose=pose, labels=labels)


@pytest.fixture(scope="module")
def scene():
    return _scene()


@pytest.fixture(scope="module")
def views(scene):
    eyes = [(0.7 * np.cos(a), 0.7 * np.sin(a), 0.5) for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    return [_render(scene, _look_at(np.array(e))) for e in eyes]


@pytest.fixture(scope="module")
def fused(views):
    return build_map(views, [v.pose for v in views], voxel_size=0.006, points=False)


def _box_distance(p: np.ndarray) -> np.ndarray:
    """Distance of points outside or on the box to its surface (exact for points outside)."""
    outside = np.maximum(np.maximum(BOX_MIN - p, p - BOX_MAX), 0)
    inside = np.minimum(p - BOX_MIN, BOX_MAX - p).min(1)
    return np.where((outside > 0).any(1), np.linalg.norm(outside, axis=1), inside)


def test_mesh_lies_on_the_box_and_the_plane(fused, scene):
    assert len(fused.vertices) > 5000 and len(fused.triangles) > 5000
    d = scene.compute_distance(o3d.core.Tensor(fused.vertices)).numpy()
    assert np.median(d) < 0.002 and np.percentile(d, 90) < 0.006
    on_box = _box_distance(fused.vertices.astype(np.float64)) < 0.005
    top = on_box & (np.abs(fused.vertices[:, 2] - BOX_MAX[2]) < 0.005)
    assert top.sum() > 200                                       # the box's top face is in the mesh
    assert (np.abs(fused.vertices[~on_box, 2]) < 0.006).mean() > 0.95   # the rest is the plane
    red = fused.colors[top].mean(0)
    assert red[0] > 150 and red[1] < 80                          # the box's colour on its vertices


def test_one_view_alone_gives_its_surface(views, scene):
    one = build_map(views[:1], [views[0].pose], voxel_size=0.006, points=True)
    assert len(one.triangles) > 2000                             # what one view sees is kept (a frontal capture)
    assert np.median(scene.compute_distance(o3d.core.Tensor(one.vertices)).numpy()) < 0.002
    assert len(one.points) > 1000 and one.point_colors.dtype == np.uint8


def test_map_points_from_the_mesh_or_the_pixels(views, scene):
    """The default cloud is the mesh's own vertices; "pixels" voxel-averages the views' pixels, on the same surfaces."""
    mesh = build_map(views[:2], [v.pose for v in views[:2]], voxel_size=0.006)
    np.testing.assert_array_equal(mesh.points, mesh.vertices)
    np.testing.assert_array_equal(mesh.point_colors, mesh.colors)
    pix = build_map(views[:2], [v.pose for v in views[:2]], voxel_size=0.006, points_from="pixels",
                    points_voxel_size=0.01)
    assert len(pix.points) > 1000 and len(pix.points) != len(pix.vertices)
    assert np.median(scene.compute_distance(o3d.core.Tensor(pix.points)).numpy()) < 0.003
    with pytest.raises(SupportMapError, match="points_from"):
        build_map(views[:1], [views[0].pose], points_from="voxels")


def test_label_map_gives_each_surface_its_region(fused, views):
    label_map(fused, views, [v.labels for v in views])
    on_box = _box_distance(fused.vertices.astype(np.float64)) < 0.003
    on_plane = (np.abs(fused.vertices[:, 2]) < 0.003) & (_box_distance(fused.vertices.astype(np.float64)) > 0.02)
    assert (fused.regions[on_box] == BOX).mean() > 0.95
    assert (fused.regions[on_plane] == PLANE).mean() > 0.95
    assert set(np.unique(fused.regions)) <= {0, PLANE, BOX}


def test_label_map_majority_and_occlusion():
    """A vertex takes the id most views give it; a view whose reading lies in front of it does not vote."""
    k = CameraIntrinsics(3, 1, 1.0, 1.0, 1.0, 0.0)
    vert = np.array([[0.0, 0.0, 1.0]], np.float32)              # seen at pixel (1, 0) of every view
    fused = FusedMap(vert, np.zeros((0, 3)), np.zeros((1, 3)))
    depth = np.ones((1, 3), np.float32)
    views = [View(np.zeros((1, 3, 3), np.uint8), depth, k, pose=np.eye(4)) for _ in range(4)]
    views[3] = View(views[3].color, np.full((1, 3), 0.5, np.float32), k, pose=np.eye(4))   # occluded there
    regions = [np.array([[0, 7, 0]]), np.array([[0, 5, 0]]), np.array([[0, 7, 0]]), np.array([[0, 5, 0]])]
    label_map(fused, views, regions)
    assert fused.regions.tolist() == [7]                         # 2 votes for 7, one for 5 (the fourth hidden)
    label_map(fused, views[:2], regions[:2])
    assert fused.regions.tolist() == [5]                         # a tie: the smaller id
    label_map(fused, views, [np.zeros((1, 3), np.int32)] * 4)
    assert fused.regions.tolist() == [0]


def test_ply_round_trip_of_a_labelled_mesh(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 3)).astype(np.float32)
    col = rng.integers(0, 256, (40, 3)).astype(np.uint8)
    reg = rng.integers(0, 70000, 40).astype(np.int32)
    tri = rng.integers(0, 40, (25, 3)).astype(np.int32)
    write_ply(tmp_path / "m.ply", pts, col, reg, tri)
    raw = (tmp_path / "m.ply").read_bytes()
    header = raw[:raw.index(b"end_header\n")].decode().splitlines()
    assert header[:6] == ["ply", "format binary_little_endian 1.0", "element vertex 40", "property float x",
                          "property float y", "property float z"]
    assert header[6:] == ["property uchar red", "property uchar green", "property uchar blue",
                          "property int region", "element face 25", "property list uchar int vertex_indices"]
    assert len(raw) == len("\n".join(header)) + 1 + len(b"end_header\n") + 40 * 19 + 25 * 13
    back = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_array_equal(back.colors, col)
    np.testing.assert_array_equal(back.regions, reg)
    np.testing.assert_array_equal(back.triangles, tri)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(np.asarray(mesh.vertices), pts, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(mesh.triangles), tri)
    write_ply(tmp_path / "p.ply", pts, col)                       # a cloud: no region, no faces
    cloud = read_ply(tmp_path / "p.ply")
    assert cloud.regions is None and cloud.triangles is None
    with pytest.raises(DataFormatError, match="triangle indices"):
        write_ply(tmp_path / "bad.ply", pts, col, reg, tri + 40)
    (tmp_path / "cut.ply").write_bytes(raw[:-5])
    with pytest.raises(DataFormatError, match="truncated"):
        read_ply(tmp_path / "cut.ply")


def test_result_folder_writes_the_mesh_and_the_points(tmp_path, fused):
    pts = np.random.default_rng(0).normal(size=(30, 3)).astype(np.float32)
    mesh = FusedMap(fused.vertices, fused.triangles, fused.colors, np.full(len(fused.vertices), 4),
                    pts, np.full((30, 3), 9, np.uint8))
    res = Results(view_names=["000000"], poses=[np.eye(4)], regions=[np.full((4, 5), 4, np.int32)], region_ids=[4],
                  table=np.ones((1, 1), np.int64), support={"regions": [], "global": []}, orders=[], map=mesh)
    out = write_results(tmp_path / "out", res)
    back = read_results(out)
    assert back.map is not None and len(back.map.triangles) == len(fused.triangles)
    np.testing.assert_array_equal(back.map.regions, 4)
    np.testing.assert_array_equal(back.map_points, pts)           # map_points.ply
    res.map, res.map_points, res.map_colors = None, pts, np.zeros((30, 3), np.uint8)   # points only (as before)
    back = read_results(write_results(tmp_path / "out", res))
    assert back.map is None
    assert (out / "map.ply").read_bytes() == (out / "map_points.ply").read_bytes()


def test_clear_errors_for_no_views_and_mismatched_poses(views):
    with pytest.raises(SupportMapError, match="no views"):
        build_map([], [])
    with pytest.raises(SupportMapError, match="2 views but 1 poses"):
        build_map(views[:2], [views[0].pose])
    empty = build_map(views[:2], [None, None])                   # nothing registered: an empty map
    assert len(empty.vertices) == len(empty.triangles) == len(empty.points) == 0
    with pytest.raises(SupportMapError, match="not a finite 4x4"):
        build_map(views[:1], [np.eye(3)])
    fused = FusedMap(np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3)))
    with pytest.raises(SupportMapError, match="region image of shape"):
        label_map(fused, views[:1], [np.zeros((2, 2), np.int32)])
    with pytest.raises(SupportMapError, match="1 views but 2 region images"):
        label_map(fused, views[:1], [views[0].labels] * 2)
