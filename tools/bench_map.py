"""Benchmark the fused map: TSDF mesh (build_map + label_map) against the voxel-averaged cloud (fuse_map).

Usage:
    .venv/bin/python tools/bench_map.py --data /tmp/map6000 [--scenes 3] [--seven 12] [--poses]
    .venv/bin/python tools/bench_map.py --data /tmp/map5000 --tune [--voxels 0.006,0.008 --truncs 3,4 \
        --depth-cuts 2,3]                                               # voxel size / truncation / depth cut
    (scenes from: supportmap synth --out /tmp/map6000 --scenes 3 --seed 6000)

Poses are the scenes' ground truth (7-Scenes: the dataset's own). Accuracy is the distance of every mesh
vertex to the true surfaces: the generator's bodies at their settled poses (simulation.xml/.json), as one
ray-casting scene; printed are the median and 90th percentile in millimetres, and the share of the true
surface seen by the views that the mesh covers within 1 cm. Seconds are wall and process CPU of each step.
CPU seconds are those of the whole process (all threads): on a loaded machine wall seconds mostly
measure the wait for a core. Sizes are those of the PLY files the result folder gets (float32, binary).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from supportmap.datasets.native import read_sequence
from supportmap.registration.fusion import fuse_map
from supportmap.registration.tsdf import DEPTH_MAX, TRUNC_VOXELS, VOXEL_SIZE, WEIGHT_THRESHOLD, build_map, label_map
from supportmap.results import write_ply

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def truth_surfaces(scene: Path) -> o3d.t.geometry.RaycastingScene:
    """The true surfaces of a generated scene: every body's mesh at its settled pose."""
    from supportmap.datasets.synthetic.bodies import layout_from_dict
    from supportmap.datasets.synthetic.physics import free_poses, set_state
    from supportmap.datasets.synthetic.render import make_renderer
    from supportmap.datasets.synthetic.replay import load_simulation

    sim, qpos = load_simulation(scene)
    set_state(sim, qpos)
    layout = layout_from_dict(json.loads((scene / "simulation.json").read_text())["layout"])
    return make_renderer(layout.bodies, free_poses(sim)).scene


def distances(surfaces: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (metres) of each point to the surfaces."""
    if len(points) == 0:
        return np.zeros(0)
    return surfaces.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def seen_truth(surfaces: o3d.t.geometry.RaycastingScene, views: list, depth_max: float, stride: int = 4) -> np.ndarray:
    """Points of the true surfaces the views see (noise-free ray casts of every ``stride``-th pixel)."""
    out = []
    for v in views:
        k = v.intrinsics
        uu, vv = np.meshgrid(np.arange(0, k.width, stride), np.arange(0, k.height, stride))
        d = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu, float)], -1).reshape(-1, 3)
        dw = d @ v.pose[:3, :3].T
        rays = np.concatenate([np.broadcast_to(v.pose[:3, 3], dw.shape), dw], 1).astype(np.float32)
        t = surfaces.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        ok = np.isfinite(t) & (t < depth_max)
        out.append(rays[ok, :3] + rays[ok, 3:] * t[ok, None])
    return np.concatenate(out)


def grid_regions(view) -> np.ndarray:
    """A stand-in region image for data without labels: 64-pixel squares, each its own id."""
    h, w = view.depth.shape
    vv, uu = np.mgrid[0:h, 0:w]
    return ((vv // 64) * 100 + uu // 64 + 1).astype(np.int32)


def timed(fn, *args, **kwargs):
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t, time.process_time() - c


def ply_sizes(fused, cloud) -> tuple[float, float, float]:
    """MB of map.ply (mesh), map_points.ply, and today's map.ply (the fuse_map cloud), as written."""
    with tempfile.TemporaryDirectory() as tmp:
        write_ply(Path(tmp, "m.ply"), fused.vertices, fused.colors, fused.regions, fused.triangles)
        write_ply(Path(tmp, "p.ply"), fused.points, fused.point_colors)
        write_ply(Path(tmp, "c.ply"), np.asarray(cloud.points), np.asarray(cloud.colors) * 255)
        return tuple(Path(tmp, n).stat().st_size / 1e6 for n in ("m.ply", "p.ply", "c.ply"))


def bench(name: str, views: list, regions: list, surfaces=None, circular: bool | None = None, **params) -> dict:
    """One row: times of fuse_map and of the TSDF map, sizes, and (with ``surfaces``) vertex accuracy.

    With ``circular`` (True/False, not None) also the CPU seconds of registering the views (register_sequence).
    """
    poses = [v.pose for v in views]
    cloud, t_fuse, c_fuse = timed(fuse_map, views, poses, voxel_size=0.005, stride=3)
    fused, t_build, c_build = timed(build_map, views, poses, points=False, **params)
    _, t_label, c_label = timed(label_map, fused, views, regions)
    pts, t_pts, c_pts = timed(fuse_map, views, poses, voxel_size=0.005, stride=3)
    fused.points, fused.point_colors = np.asarray(pts.points), np.asarray(pts.colors) * 255
    row = {"name": name, "views": len(views), "vertices": len(fused.vertices), "triangles": len(fused.triangles),
           "fuse_s": t_fuse, "fuse_cpu": c_fuse, "tsdf_s": t_build, "tsdf_cpu": c_build, "label_s": t_label,
           "label_cpu": c_label, "labelled": float((fused.regions > 0).mean()) if len(fused.regions) else 0.0}
    row["mesh_mb"], row["points_mb"], row["cloud_mb"] = ply_sizes(fused, cloud)
    row["map_cpu"] = c_build + c_label + c_pts
    if circular is not None:
        from supportmap.registration import register_sequence

        _, _, row["poses_cpu"] = timed(register_sequence, [dataclasses.replace(v, pose=None) for v in views], circular)
    if surfaces is not None:
        d = distances(surfaces, fused.vertices)
        row["median_mm"], row["p90_mm"] = 1000 * float(np.median(d)), 1000 * float(np.percentile(d, 90))
        row["cloud_median_mm"] = 1000 * float(np.median(distances(surfaces, np.asarray(cloud.points))))
        truth = seen_truth(surfaces, views, params.get("depth_max", DEPTH_MAX))
        mesh = o3d.t.geometry.RaycastingScene()
        if len(fused.triangles):
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(fused.vertices)
            m.triangle.indices = o3d.core.Tensor(fused.triangles)
            mesh.add_triangles(m)
            row["coverage"] = float((distances(mesh, truth) < 0.01).mean())
        else:
            row["coverage"] = 0.0
    return row


def synthetic_rows(data: Path, scenes: int, poses: bool = False, **params) -> list[dict]:
    rows = []
    for scene in sorted(p for p in data.iterdir() if (p / "simulation.json").is_file())[:scenes]:
        seq = read_sequence(scene)
        views = seq.views
        rows.append(bench(scene.name, views, [v.labels for v in views], truth_surfaces(scene),
                          seq.circular if poses else None, **params))
    return rows


def seven_rows(n: int, poses: bool = False, **params) -> list[dict]:
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    views = load_sevenscenes(DATA / "sevenscenes-kitchen", max_views=n).views[:n]
    return [bench(f"7-Scenes kitchen {len(views)}", views, [grid_regions(v) for v in views],
                  circular=False if poses else None, **params)]


def print_table(rows: list[dict]) -> None:
    """The rows as a markdown table; then, where measured, the map's CPU seconds against the poses'."""
    print("| scene | views | vertices | median mm | p90 mm | cover 1cm | fuse_map CPU s (wall) | TSDF CPU s (wall) "
          "| label CPU s (wall) | map.ply MB | map_points.ply MB | today's map.ply MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        acc = (f"{r['median_mm']:.1f} | {r['p90_mm']:.1f} | {r['coverage']:.2f}" if "median_mm" in r
               else "- | - | -")
        print(f"| {r['name']} | {r['views']} | {r['vertices']} | {acc} | {r['fuse_cpu']:.2f} ({r['fuse_s']:.2f}) | "
              f"{r['tsdf_cpu']:.2f} ({r['tsdf_s']:.2f}) | {r['label_cpu']:.2f} ({r['label_s']:.2f}) | "
              f"{r['mesh_mb']:.1f} | {r['points_mb']:.1f} | {r['cloud_mb']:.1f} |")
    for r in rows:
        if "poses_cpu" in r:
            print(f"{r['name']}: map (mesh + labels + points) {r['map_cpu']:.2f} CPU s, "
                  f"register_sequence {r['poses_cpu']:.2f} CPU s")


def tune(data: Path, scenes: int, voxels: list[float], truncs: list[float], cuts: list[float],
         weights: list[float]) -> None:
    """Accuracy and time over a small grid of voxel size, truncation, depth cut and weight threshold (median
    over scenes)."""
    seqs = [(s, read_sequence(s).views, truth_surfaces(s))
            for s in sorted(p for p in data.iterdir() if (p / "simulation.json").is_file())[:scenes]]
    print("| voxel mm | trunc voxels | depth cut m | weight > | median mm | p90 mm | cover 1cm | TSDF CPU s |")
    print("|---|---|---|---|---|---|---|---|")
    for vs, tr, dm, wt in itertools.product(voxels, truncs, cuts, weights):
        med, p90, cov, sec = [], [], [], []
        for _, views, surfaces in seqs:
            fused, _, t = timed(build_map, views, [v.pose for v in views], voxel_size=vs, trunc_voxels=tr,
                                depth_max=dm, weight_threshold=wt, points=False)
            d = distances(surfaces, fused.vertices)
            truth = seen_truth(surfaces, views, dm, stride=8)
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(fused.vertices)
            m.triangle.indices = o3d.core.Tensor(fused.triangles)
            mesh = o3d.t.geometry.RaycastingScene()
            mesh.add_triangles(m)
            med.append(np.median(d))
            p90.append(np.percentile(d, 90))
            cov.append((distances(mesh, truth) < 0.01).mean())
            sec.append(t)
        print(f"| {vs * 1000:.0f} | {tr:.0f} | {dm:.1f} | {wt:g} | {1000 * np.median(med):.1f} "
              f"| {1000 * np.median(p90):.1f} "
              f"| {np.median(cov):.2f} | {np.median(sec):.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="folder of generated scenes (supportmap synth)")
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--seven", type=int, default=0, help="also the first N 7-Scenes kitchen frames")
    ap.add_argument("--tune", action="store_true", help="grid over voxel size / truncation / depth cut")
    ap.add_argument("--poses", action="store_true", help="also time registering the views (register_sequence)")
    ap.add_argument("--voxels", default="0.004,0.006,0.008", help="--tune: voxel sizes (m)")
    ap.add_argument("--truncs", default="3,4,6", help="--tune: truncations (voxels)")
    ap.add_argument("--depth-cuts", default="2.0,2.5,3.0", help="--tune: depth cuts (m)")
    ap.add_argument("--weights", default="1", help="--tune: weight thresholds (a vertex needs more observations)")
    ap.add_argument("--voxel", type=float, default=VOXEL_SIZE)
    ap.add_argument("--trunc", type=float, default=TRUNC_VOXELS)
    ap.add_argument("--depth-max", type=float, default=DEPTH_MAX)
    ap.add_argument("--weight", type=float, default=WEIGHT_THRESHOLD)
    a = ap.parse_args()
    if a.tune:
        floats = lambda text: [float(x) for x in text.split(",")]   # noqa: E731
        tune(a.data, a.scenes, floats(a.voxels), floats(a.truncs), floats(a.depth_cuts), floats(a.weights))
        return
    params = {"voxel_size": a.voxel, "trunc_voxels": a.trunc, "depth_max": a.depth_max, "weight_threshold": a.weight}
    rows = synthetic_rows(a.data, a.scenes, a.poses, **params) if a.data else []
    if a.seven:
        rows += seven_rows(a.seven, a.poses, **params)
    print_table(rows)


if __name__ == "__main__":
    main()
