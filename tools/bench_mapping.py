"""Benchmark region mapping (T_R) on generated circular scenes: accuracy and CPU time.

Usage:
    .venv/bin/python tools/bench_mapping.py --out /tmp/bench_mapping --scenes 2 --views 12 [--seed 0]
    .venv/bin/python tools/bench_mapping.py --data /tmp/D20 --regions labels --poses gt|registered \
        --cache /tmp/bench_mapping_cache [--pose-noise 0.005,1] [--profile]
    # freeze the inputs of build_region_table (as the pipeline calls it), then time / compare tables on them
    .venv/bin/python tools/bench_mapping.py --data /tmp/D20 --regions segment --poses registered \
        --cache /tmp/bench_mapping_cache --save-inputs /tmp/mapping_inputs
    .venv/bin/python tools/bench_mapping.py --inputs /tmp/mapping_inputs --write-reference /tmp/mapping_ref
    .venv/bin/python tools/bench_mapping.py --inputs /tmp/mapping_inputs --reference /tmp/mapping_ref \
        [--workers 1] [--repeat 3]

Per-view local regions come from the pipeline's own per-view stage (``--regions labels``:
ground-truth labels under a per-view shuffle, so the mapper cannot link views by label
value; ``--regions segment``: supportmap's RGB-D segmentation). Poses are the scene's
poses.txt (``gt``) or the pipeline's registration (``registered``); both stages are cached
under ``--cache`` so that repeated runs time the mapping alone. Scores are those of
``supportmap eval``: the share of objects seen in two or more views that get exactly one
global region, and pixel purity. Seconds are wall and process CPU of build_region_table.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import pstats
import time
from pathlib import Path

import numpy as np

from supportmap import pipeline
from supportmap.config import Config
from supportmap.datasets.native import read_sequence
from supportmap.evaluation.metrics import region_mapping_scores
from supportmap.evaluation.scene import multi_view_objects
from supportmap.multiview.region_table import build_region_table
from supportmap.stages import Runner


def perturb(pose: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    """A pose moved by a random translation of ``metres`` and rotation of ``degrees`` (registration error)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    step = rng.normal(size=3)
    out = pose.copy()
    out[:3, :3] = r @ pose[:3, :3]
    out[:3, 3] = pose[:3, 3] + metres * step / np.linalg.norm(step)
    return out


def scene_inputs(root: Path, regions: str = "labels", poses: str = "gt", cache: Path | None = None,
                 config: Config | None = None) -> tuple[list, list[np.ndarray], list[np.ndarray]]:
    """(views without labels, with the chosen poses; local region images; ground-truth labels), as the pipeline."""
    config = config or Config()
    config.segmentation.regions = regions
    config.pipeline.use_given_poses = poses == "gt"
    seq = read_sequence(root)
    runner = Runner.for_config(config, None if cache is None else cache / root.name)
    run = pipeline.register(seq, config, runner)       # screening and registration, as `supportmap run`
    views = run.views
    local = [out[0] for out in runner.each(pipeline.view_stage(config), [(v, i) for i, v in zip(run.ids, views)],
                                           [v.name or str(i) for i, v in zip(run.ids, views)])]
    truth = [v.labels for v in views]
    return [dataclasses.replace(v, labels=None) for v in views], local, truth


def save_inputs(path: Path, views: list, local: list[np.ndarray], truth: list[np.ndarray], circular: bool,
                params: dict) -> Path:
    """Write one scene's build_region_table inputs (depth, poses, intrinsics, local regions, keywords) as .npz."""
    k = views[0].intrinsics
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, depth=np.stack([v.depth for v in views]), poses=np.stack([v.pose for v in views]),
                        labels=np.stack(local), truth=np.stack(truth), names=np.array([v.name for v in views]),
                        intr=np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.depth_scale]),
                        kwargs=json.dumps({**params, "circular": circular}))
    return path


def load_inputs(path: Path) -> tuple[list, list[np.ndarray], list[np.ndarray], dict]:
    """(views without colour, local regions, ground truth, build_region_table keywords) of ``save_inputs``."""
    from supportmap.datasets.types import CameraIntrinsics, View

    d = np.load(path, allow_pickle=False)
    w, h, fx, fy, cx, cy, scale = d["intr"]
    k = CameraIntrinsics(int(w), int(h), float(fx), float(fy), float(cx), float(cy), float(scale))
    color = np.zeros((int(h), int(w), 3), np.uint8)  # region mapping reads depth and poses only
    views = [View(color=color, depth=d["depth"][i], intrinsics=k, pose=d["poses"][i], name=str(d["names"][i]))
             for i in range(len(d["depth"]))]
    return views, list(d["labels"]), list(d["truth"]), json.loads(str(d["kwargs"]))


def table_arrays(table) -> tuple[np.ndarray, np.ndarray]:
    """T_R and its aliases as arrays (rows view, local, global), for an exact comparison."""
    al = sorted((v, loc, g) for (v, loc), g in table.aliases.items())
    return table.table, np.array(al, dtype=np.int64).reshape(-1, 3)


def frozen(args: argparse.Namespace) -> None:
    """Time build_region_table on saved inputs; write or check reference tables (same T_R, aliases, log)."""
    files = sorted(args.inputs.glob("*.npz"))
    differ = 0
    walls, cpus, mains = [], [], []
    for f in files:
        views, local, _, params = load_inputs(f)
        params.update(json.loads(args.params))
        best = None
        for _ in range(args.repeat):
            t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
            table = build_region_table(views, local, workers=args.workers, **params)
            run = (time.perf_counter() - t0, time.process_time() - c0, time.thread_time() - m0)
            best = run if best is None or run[1] < best[1] else best
        walls.append(best[0]), cpus.append(best[1]), mains.append(best[2])
        t, al = table_arrays(table)
        row = {"inputs": f.stem, "n_global": int(t.shape[1]), "seconds": round(best[0], 3), "cpu": round(best[1], 3),
               "main_thread": round(best[2], 3)}
        if args.write_reference:
            args.write_reference.mkdir(parents=True, exist_ok=True)
            np.savez(args.write_reference / f.name, table=t, aliases=al, log=np.array(table.log, dtype=str))
        if args.reference:
            ref = np.load(args.reference / f.name, allow_pickle=False)
            same = ref["table"].shape == t.shape and bool((ref["table"] == t).all()) and \
                ref["aliases"].shape == al.shape and bool((ref["aliases"] == al).all())
            row["same_table"] = same
            row["same_log"] = list(ref["log"]) == list(table.log)
            differ += not same
        print(json.dumps(row), flush=True)
    print(f"{len(files)} inputs, workers={args.workers}: mean seconds {np.mean(walls):.3f} cpu {np.mean(cpus):.3f} "
          f"main thread {np.mean(mains):.3f}" + (f"; tables differing from the reference: {differ}"
                                                  if args.reference else ""))


def map_scene(views: list, local: list[np.ndarray], truth: list[np.ndarray], circular: bool,
              profile: cProfile.Profile | None = None, **params) -> dict:
    """Build T_R on one scene; eval scores with wall and CPU seconds."""
    t0, c0 = time.perf_counter(), time.process_time()
    if profile is not None:
        profile.enable()
    table = build_region_table(views, local, circular=circular, **params)
    if profile is not None:
        profile.disable()
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    pred = [table.relabel(v, lab) for v, lab in enumerate(local)]
    s = region_mapping_scores(pred, truth, objects=multi_view_objects(truth))
    n_obj = s["n_objects"]
    return {"views": len(views), "single": round(s["single"], 4), "purity": round(s["purity"], 4),
            "n_objects": n_obj, "split_or_lost": int(round((1 - s["single"]) * n_obj)),
            "n_global": table.n_global, "seconds": round(dt, 3), "cpu": round(dc, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_mapping"))
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, help="folder of native scenes (instead of generating)")
    ap.add_argument("--scene-dir", type=Path, action="append", default=[])
    ap.add_argument("--regions", default="labels", choices=("labels", "segment"))
    ap.add_argument("--poses", default="gt", choices=("gt", "registered"))
    ap.add_argument("--cache", type=Path, default=None, help="registration / per-view cache folder")
    ap.add_argument("--evidence", default="geometric")
    ap.add_argument("--label-seed", type=int, default=None, help="config seed (shuffles the local ids per view)")
    ap.add_argument("--pose-noise", default="0,0", help="registration error to simulate: metres,degrees")
    ap.add_argument("--params", default="{}", help="JSON of extra build_region_table keyword arguments")
    ap.add_argument("--profile", action="store_true", help="cProfile the mapping, print the top entries")
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--save-inputs", type=Path, help="write each scene's build_region_table inputs here (.npz)")
    ap.add_argument("--inputs", type=Path, help="time build_region_table on inputs saved by --save-inputs")
    ap.add_argument("--reference", type=Path, help="with --inputs: compare the tables to those saved here")
    ap.add_argument("--write-reference", type=Path, help="with --inputs: save the tables here")
    ap.add_argument("--workers", type=int, default=2, help="build_region_table threads (the caller's included)")
    ap.add_argument("--repeat", type=int, default=1, help="with --inputs: runs per input, the least CPU kept")
    args = ap.parse_args()
    if args.inputs is not None:
        frozen(args)
        return
    noise = tuple(float(x) for x in args.pose_noise.split(","))
    scenes = list(args.scene_dir)
    if args.data is not None:
        scenes += sorted(p for p in args.data.iterdir() if (p / "camera.json").is_file())
    if not scenes:
        from supportmap.datasets.synthetic import generate_sequence, scene_seed

        for i in range(args.scenes):
            out = args.out / f"scene_{i:03d}"
            if not (out / "camera.json").is_file():
                generate_sequence(out, seed=scene_seed(args.seed, i), n_views=args.views)
            scenes.append(out)
    prof = cProfile.Profile() if args.profile else None
    rows = []
    for root in scenes:
        config = Config()
        if args.label_seed is not None:
            config.seed = args.label_seed
        views, local, truth = scene_inputs(root, args.regions, args.poses, args.cache, config)
        if noise != (0.0, 0.0):
            rng = np.random.default_rng(args.seed)
            views = [views[0]] + [dataclasses.replace(v, pose=perturb(v.pose, rng, *noise)) for v in views[1:]]
        circular = read_sequence(root).circular
        if args.save_inputs is not None:
            save_inputs(args.save_inputs / f"{root.name}_{args.regions}.npz", views, local, truth,
                        circular and len(views) == len(read_sequence(root)),
                        {**config.mapping.model_dump(), "seed": config.seed, "evidence": args.evidence,
                         **json.loads(args.params)})
        row = {"scene": root.name, **map_scene(views, local, truth, circular and len(views) > 2, prof,
                                               evidence=args.evidence, **json.loads(args.params))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    n = sum(r["n_objects"] for r in rows)
    bad = sum(r["split_or_lost"] for r in rows)
    print(f"{args.regions}/{args.poses} noise={args.pose_noise}: exactly-one {1 - bad / max(n, 1):.4f} "
          f"({n - bad}/{n} objects; mean of scenes {np.mean([r['single'] for r in rows]):.4f})  "
          f"purity {np.mean([r['purity'] for r in rows]):.4f}  "
          f"seconds/scene {np.mean([r['seconds'] for r in rows]):.3f} cpu {np.mean([r['cpu'] for r in rows]):.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if prof is not None:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
