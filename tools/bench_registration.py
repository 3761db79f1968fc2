"""Registration benchmark: supportmap's backends vs Open3D's RGB-D odometry and multiway-registration recipes.

Runs on the first 12 and all 40 7-Scenes kitchen frames, the TUM fr1/xyz pair,
(optionally) generated 10-view circular scenes and the scenes of a generated data set
(per-scene ATE), and prints markdown tables. Seconds are wall clock; CPU seconds
(all threads) are given beside them, as wall time is inflated on a shared machine.

    .venv/bin/python tools/bench_registration.py [--frames 12,40] [--colmap] [--synthetic 5] [--scenes /tmp/D20]
    .venv/bin/python tools/bench_registration.py --frames 12 --quick     # supportmap's default only, 3 runs
    .venv/bin/python tools/bench_registration.py --frames 12,40 --kitchen-from 12 --sparse 20 --circle4 5 --process

``--sparse N``: the generator's sparse domain at its reporting seed (docs/domains.md: 6200, 8 views at most),
``--circle4 N``: 4-view circles 90 degrees apart (seeds 300..), both beside Open3D's odometry and multiway
recipe; ``--kitchen-from K``: the 7-Scenes frames start at frame K (frames 0-11 were used for tuning);
``--process``: whole-process seconds of ``supportmap register`` against a process running Open3D's odometry
(``--repeat N``: N alternating pairs of runs, medians and the median of the per-pair ratios, as one pair's
ratio moves by 0.2 on a shared machine); ``--frames "" --no-tum --process`` runs that alone.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from supportmap.registration import register_sequence
from supportmap.registration.metrics import ate_rmse, pose_errors, rotation_angle_deg, rpe

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
reg = o3d.pipelines.registration


def _intr(view) -> o3d.camera.PinholeCameraIntrinsic:
    k = view.intrinsics
    return o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)


def _rgbd(view) -> o3d.geometry.RGBDImage:
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(view.color)), o3d.geometry.Image(view.depth.astype(np.float32)),
        depth_scale=1.0, depth_trunc=4.0, convert_rgb_to_intensity=True)


def open3d_odometry(views) -> list[np.ndarray]:
    """Open3D chained RGB-D odometry, hybrid (photometric + geometric) term."""
    poses = [np.eye(4)]
    imgs = [_rgbd(v) for v in views]
    for a in range(len(views) - 1):
        ok, t, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            imgs[a + 1], imgs[a], _intr(views[a]), np.eye(4),
            o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), o3d.pipelines.odometry.OdometryOption())
        poses.append(poses[-1] @ (t if ok else np.eye(4)))
    return poses


def open3d_multiway(views, voxel: float = 0.05, seed: int = 0) -> list[np.ndarray]:
    """Open3D's multiway-registration recipe: FPFH + RANSAC, point-to-plane ICP, pose graph with a loop edge."""
    o3d.utility.random.seed(seed)
    pcs = []
    for v in views:
        pc = o3d.geometry.PointCloud.create_from_rgbd_image(_rgbd(v), _intr(v)).voxel_down_sample(voxel / 5)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel / 5 * 2, max_nn=30))
        down = pc.voxel_down_sample(voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2, max_nn=30))
        feat = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 5, max_nn=100))
        pcs.append((pc, down, feat))
    n = len(views)
    edges = [(a, a + 1) for a in range(n - 1)] + [(n - 1, 0)]
    graph = reg.PoseGraph()
    odo = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odo))
    for s, t in edges:  # register source s onto target t
        (ps, ds, fs), (pt, dt, ft) = pcs[s], pcs[t]
        g = reg.registration_ransac_based_on_feature_matching(
            ds, dt, fs, ft, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        fine = voxel / 5
        icp = reg.registration_icp(ps, pt, 1.5 * fine, g.transformation, reg.TransformationEstimationPointToPlane())
        info = reg.get_information_matrix_from_point_clouds(ps, pt, 1.5 * fine, icp.transformation)
        if t == s + 1:
            odo = icp.transformation @ odo
            graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odo)))
        graph.edges.append(reg.PoseGraphEdge(s, t, icp.transformation, info, uncertain=t != s + 1))
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(),
                            reg.GlobalOptimizationOption(max_correspondence_distance=1.5 * voxel / 5,
                                                         edge_prune_threshold=0.25, reference_node=0))
    return [np.asarray(nd.pose) for nd in graph.nodes]


def row(name: str, poses, gt, seconds: tuple[float, float]) -> str:
    rd, rt = rpe(poses, gt)                       # RMSE, as TUM's and evo's tools
    md, mt = rpe(poses, gt, statistic="median")
    lost = sum(p is None for p in poses)
    return (f"| {name} | {100 * ate_rmse(poses, gt):.1f} | {rd:.2f} / {100 * rt:.1f} ({md:.2f} / {100 * mt:.1f}) | "
            f"{seconds[0]:.2f} | "
            f"{seconds[1]:.2f} | {lost} |")


def timed(fn, *a, **kw):
    """fn(*a, **kw) and its (wall, CPU) seconds."""
    t, c = time.perf_counter(), time.process_time()
    out = fn(*a, **kw)
    return out, (time.perf_counter() - t, time.process_time() - c)


def bench_kitchen(n: int, colmap: bool, quick: bool = False, start: int = 0) -> None:
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    views = load_sevenscenes(DATA / "sevenscenes-kitchen", max_views=start + n).views[start:]
    gt = [v.pose for v in views]
    register_sequence(views[:2], False)  # warm-up: first-call library initialisation is not registration time
    print(f"\n### 7-Scenes kitchen, {n} frames from frame {start}\n")
    print("| method | ATE cm | RPE RMSE deg / cm (median) | seconds | CPU seconds | lost views |\n"
          "|---|---|---|---|---|---|")
    ours, s_ours = timed(register_sequence, views, False)
    print(row("supportmap sift-icp (default)", ours.poses, gt, s_ours))
    if quick:
        for _ in range(2):
            again, s = timed(register_sequence, views, False)
            print(row("supportmap sift-icp (default), again", again.poses, gt, s))
        print("\nsift-icp stages (wall s): " + ", ".join(f"{k} {v:.2f}" for k, v in ours.seconds.items()))
        return
    # 7-Scenes colour and depth are not registered, so the default leaves the photometric step out
    for solver in ("sparse", "open3d"):
        photo, s = timed(register_sequence, views, False, photometric=True, photometric_solver=solver)
        print(row(f"supportmap sift-icp + photometric forced on ({solver})", photo.poses, gt, s))
    kiss, s = timed(register_sequence, views, False, "kiss-icp")
    print(row("supportmap kiss-icp", kiss.poses, gt, s))
    if colmap:
        cm, s = timed(register_sequence, views, False, "colmap")
        print(row("supportmap colmap (pycolmap SfM, depth scale)", cm.poses, gt, s))
    odo, s_odo = timed(open3d_odometry, views)
    print(row("Open3D RGB-D odometry (hybrid)", odo, gt, s_odo))
    mw, s_mw = timed(open3d_multiway, views)
    print(row("Open3D multiway (FPFH+RANSAC, ICP, pose graph)", mw, gt, s_mw))
    print(f"\nratios theirs / sift-icp: odometry ATE {ate_rmse(odo, gt) / ate_rmse(ours.poses, gt):.1f}, "
          f"CPU time {s_odo[1] / s_ours[1]:.1f}; multiway ATE {ate_rmse(mw, gt) / ate_rmse(ours.poses, gt):.1f}, "
          f"CPU time {s_mw[1] / s_ours[1]:.1f}. sift-icp stages (wall s): "
          + ", ".join(f"{k} {v:.2f}" for k, v in ours.seconds.items()))


def bench_tum() -> None:
    from supportmap.datasets.loaders.tum import load_tum

    from supportmap.datasets.loaders.tum import interpolate_poses, read_groundtruth

    root = DATA / "tum-fr1-xyz-pair"
    seq = load_tum(root)
    truth = np.linalg.inv(seq.views[0].pose) @ seq.views[1].pose
    # the loader puts the ground truth at the colour times; the depth images were taken 12-15 ms earlier
    at_depth = interpolate_poses(*read_groundtruth(root / "freiburg1_xyz-groundtruth.txt"),
                                 seq.meta["depth_timestamps"])
    truth_depth = np.linalg.inv(at_depth[0]) @ at_depth[1]
    gap = np.linalg.inv(truth) @ truth_depth
    print("\n### TUM fr1/xyz pair: relative motion vs motion capture\n")
    print(f"(ground truth at the colour times; at the depth times it differs by {rotation_angle_deg(gap[:3, :3]):.2f} "
          f"deg / {1000 * np.linalg.norm(gap[:3, 3]):.1f} mm: the last column)\n")
    print("| method | translation error mm | rotation error deg | seconds | CPU seconds | error at depth times mm / deg |"
          "\n|---|---|---|---|---|---|")
    for label, name, kw in (("sift-icp (default: + sparse photometric)", "sift-icp", {}),
                            ("sift-icp + Open3D photometric", "sift-icp", {"photometric_solver": "open3d"}),
                            ("sift-icp, no photometric (ICP only)", "sift-icp", {"photometric": False}),
                            ("kiss-icp", "kiss-icp", {})):
        res, s = timed(register_sequence, seq.views, False, name, gravity=False, **kw)
        est = np.linalg.inv(res.poses[0]) @ res.poses[1]
        e, ed = np.linalg.inv(truth) @ est, np.linalg.inv(truth_depth) @ est
        print(f"| supportmap {label} | {1000 * np.linalg.norm(e[:3, 3]):.1f} | "
              f"{rotation_angle_deg(e[:3, :3]):.2f} | {s[0]:.2f} | {s[1]:.2f} | "
              f"{1000 * np.linalg.norm(ed[:3, 3]):.1f} / {rotation_angle_deg(ed[:3, :3]):.2f} |")
    odo, s = timed(open3d_odometry, seq.views)
    e, ed = np.linalg.inv(truth) @ odo[1], np.linalg.inv(truth_depth) @ odo[1]
    print(f"| Open3D RGB-D odometry (hybrid) | {1000 * np.linalg.norm(e[:3, 3]):.1f} | "
          f"{rotation_angle_deg(e[:3, :3]):.2f} | {s[0]:.2f} | {s[1]:.2f} | "
          f"{1000 * np.linalg.norm(ed[:3, 3]):.1f} / {rotation_angle_deg(ed[:3, :3]):.2f} |")


def bench_synthetic(n_scenes: int, n_views: int = 10) -> None:
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence

    print(f"\n### Synthetic circular scenes ({n_scenes} scenes x {n_views} views)\n")
    print("| backend | median rot deg | median trans mm | scenes with no view lost | mean seconds | "
          "mean CPU seconds |\n|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        seqs = [read_sequence(generate_sequence(Path(tmp) / f"s{k}", seed=100 + k, n_views=n_views))
                for k in range(n_scenes)]
        for name in ("sift-icp", "kiss-icp"):
            rots, trans, complete, secs = [], [], 0, []
            for seq in seqs:
                res, s = timed(register_sequence, seq.views, seq.circular, name)
                r, t = pose_errors(res.poses, [v.pose for v in seq.views])
                rots += list(r)
                trans += list(t)
                complete += not res.failed_views
                secs.append(s)
            print(f"| {name} | {np.median(rots):.2f} | {1000 * np.median(trans):.1f} | "
                  f"{100 * complete / n_scenes:.0f} % | {np.mean([w for w, _ in secs]):.2f} | "
                  f"{np.mean([c for _, c in secs]):.2f} |")


def bench_scenes(root: Path) -> None:
    """Per-scene ATE, lost views and times over every native scene folder under ``root``."""
    from supportmap.datasets.native import read_sequence

    print(f"\n### Scenes under {root}\n")
    print("| scene | views | ATE mm | max rotation error deg | lost views | seconds | CPU seconds |\n"
          "|---|---|---|---|---|---|---|")
    ates = []
    for d in sorted(p for p in root.iterdir() if (p / "camera.json").exists()):
        seq = read_sequence(d)
        res, s = timed(register_sequence, seq.views, seq.circular)
        gt = [v.pose for v in seq.views]
        r, _ = pose_errors(res.poses, gt)
        ates.append(ate_rmse(res.poses, gt))
        print(f"| {d.name} | {len(seq.views)} | {1000 * ates[-1]:.1f} | {r.max():.2f} | {res.failed_views} | "
              f"{s[0]:.2f} | {s[1]:.2f} |")
    print(f"\nmedian ATE {1000 * np.median(ates):.1f} mm, max {1000 * np.max(ates):.1f} mm over {len(ates)} scenes")


def _poses_ok(poses, gt, deg: float = 1.0, metres: float = 0.01) -> bool:
    """Every view kept and within ``deg`` / ``metres`` of the truth (after the rigid alignment of pose_errors)."""
    if any(p is None for p in poses):
        return False
    r, t = pose_errors(poses, gt)
    return bool(r.max() < deg and t.max() < metres)


def bench_sparse_set(label: str, seqs: list) -> None:
    """Per method: scenes with every view within 1 deg / 1 cm, median / max ATE, views lost or off, seconds."""
    print(f"\n### {label} ({len(seqs)} scenes)\n")
    print("| method | scenes all views within 1 deg / 1 cm | median ATE cm | max ATE cm | views left out | "
          "views kept but > 1 deg / 1 cm off | views kept > 5 cm off | largest kept view error deg, cm | mean s | "
          "mean CPU s |\n|---|---|---|---|---|---|---|---|---|---|")
    methods = (("supportmap sift-icp (default)", lambda s: register_sequence(s.views, s.circular).poses),
               ("Open3D RGB-D odometry (hybrid)", lambda s: open3d_odometry(s.views)),
               ("Open3D multiway (FPFH+RANSAC, ICP, pose graph)", lambda s: open3d_multiway(s.views)))
    failing_by_method = "none"
    for name, fn in methods:
        ok, ates, lost, off, far, worst, secs, failing = 0, [], 0, 0, 0, (0.0, 0.0), [], []
        for k, seq in enumerate(seqs):
            poses, sec = timed(fn, seq)
            gt = [v.pose for v in seq.views]
            secs.append(sec)
            good = _poses_ok(poses, gt)
            ok += good
            ates.append(ate_rmse(poses, gt))
            lost += sum(p is None for p in poses)
            r, t = pose_errors(poses, gt)
            off += int(np.sum((r >= 1.0) | (t >= 0.01)))
            far += int(np.sum(t > 0.05))
            worst = (max(worst[0], float(t.max())), max(worst[1], float(r.max())))
            if not good:
                left = [i for i, p in enumerate(poses) if p is None]
                failing.append(f"{k}: max {r.max():.2f} deg / {100 * t.max():.2f} cm" + (f", left out {left}"
                                                                                       if left else ""))
        print(f"| {name} | {ok} of {len(seqs)} | {100 * np.median(ates):.2f} | {100 * np.max(ates):.2f} | {lost} | "
              f"{off} | {far} | {worst[1]:.2f} / {100 * worst[0]:.2f} | {np.mean([w for w, _ in secs]):.2f} | "
              f"{np.mean([c for _, c in secs]):.2f} |")
        if name.startswith("supportmap"):
            failing_by_method = "; ".join(failing) or "none"
    print(f"\nsupportmap's scenes not all within 1 deg / 1 cm: {failing_by_method}")


def bench_sparse(n_scenes: int, circles: int) -> None:
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.datasets.synthetic.writer import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        if n_scenes:
            paths = generate_dataset(Path(tmp) / "sparse", n_scenes, 8, 6200, domain="sparse", templates=0)
            bench_sparse_set("Sparse domain, reporting seed 6200 (3-8 views, 30-120 degrees apart)",
                             [read_sequence(p) for p in paths])
        if circles:
            seqs = [read_sequence(generate_sequence(Path(tmp) / f"c{k}", seed=300 + k, n_views=4, templates=0))
                    for k in range(circles)]
            bench_sparse_set("4-view circles, 90 degrees apart (seeds 300..)", seqs)


def bench_process(n: int = 12, start: int = 12, repeat: int = 1) -> None:
    """Whole-process wall / CPU seconds: ``supportmap register`` against Open3D's chained odometry in a process."""
    import resource
    import subprocess
    import sys

    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    exe = Path(sys.executable).parent / "supportmap"
    odo_code = ("import sys; sys.path.insert(0, %r); from bench_registration import open3d_odometry; "
                "from supportmap.datasets.loaders.sevenscenes import load_sevenscenes; "
                "v = load_sevenscenes(%r, max_views=%d).views[%d:]; open3d_odometry(v)"
                % (str(Path(__file__).parent), str(DATA / "sevenscenes-kitchen"), start + n, start))

    def run(cmd: list[str]) -> tuple[float, float]:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.perf_counter() - t, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    views = load_sevenscenes(DATA / "sevenscenes-kitchen", max_views=start + n).views[start:]
    pairs = []
    for i in range(max(1, repeat)):
        with tempfile.TemporaryDirectory() as tmp:
            ours = run([str(exe), "-q", "register", str(DATA / "sevenscenes-kitchen"), "--out", f"{tmp}/out",
                        "--start", str(start), "--max-views", str(n)])
        odo = run([sys.executable, "-c", odo_code])
        pairs.append((ours, odo))
    ours = tuple(float(np.median([p[0][k] for p in pairs])) for k in range(2))
    odo = tuple(float(np.median([p[1][k] for p in pairs])) for k in range(2))
    print(f"\n### Whole process, {n} 7-Scenes frames from frame {start} ({views[0].shape[1]}x{views[0].shape[0]})\n")
    print("| process | wall s | CPU s |\n|---|---|---|")
    print(f"| supportmap register | {ours[0]:.2f} | {ours[1]:.2f} |")
    print(f"| Open3D chained RGB-D odometry (python -c) | {odo[0]:.2f} | {odo[1]:.2f} |")
    print(f"\nratio supportmap / Open3D odometry: wall {ours[0] / odo[0]:.2f}, CPU {ours[1] / odo[1]:.2f}")
    if len(pairs) > 1:
        cpu = sorted(o[1] / d[1] for o, d in pairs)
        print(f"{len(pairs)} pairs (medians above); CPU ratio per pair: median {np.median(cpu):.2f}, "
              f"range {cpu[0]:.2f}-{cpu[-1]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="12,40", help="comma-separated numbers of 7-Scenes frames")
    ap.add_argument("--colmap", action="store_true", help="also run the pycolmap backend (slow)")
    ap.add_argument("--synthetic", type=int, default=0, help="number of generated 10-view scenes")
    ap.add_argument("--scenes", type=Path, default=None, help="a folder of native scenes: per-scene ATE")
    ap.add_argument("--quick", action="store_true", help="7-Scenes: supportmap's default only (3 runs), no TUM")
    ap.add_argument("--kitchen-from", type=int, default=0, help="first 7-Scenes frame of the runs below 40 frames")
    ap.add_argument("--sparse", type=int, default=0, help="number of sparse-domain scenes (reporting seed 6200)")
    ap.add_argument("--circle4", type=int, default=0, help="number of 4-view 90-degree circles")
    ap.add_argument("--process", action="store_true", help="whole-process times on 12 frames from --kitchen-from")
    ap.add_argument("--repeat", type=int, default=1, help="--process: alternating pairs of runs (medians)")
    ap.add_argument("--no-tum", action="store_true", help="leave out the TUM pair")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    for n in (int(x) for x in args.frames.split(",") if x):
        bench_kitchen(n, args.colmap, args.quick, args.kitchen_from if n + args.kitchen_from <= 40 else 0)
    if not args.quick and not args.no_tum:
        bench_tum()
    if args.sparse or args.circle4:
        bench_sparse(args.sparse, args.circle4)
    if args.process:
        bench_process(12, args.kitchen_from, args.repeat)
    if args.synthetic:
        bench_synthetic(args.synthetic)
    if args.scenes is not None:
        bench_scenes(args.scenes)


if __name__ == "__main__":
    main()
