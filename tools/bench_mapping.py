"""Benchmark region mapping (T_R) on generated circular scenes: accuracy and CPU time.

Usage:
    .venv/bin/python tools/bench_mapping.py --out /tmp/bench_mapping --scenes 2 --views 12 [--seed 0]
    .venv/bin/python tools/bench_mapping.py --data /tmp/D20 --regions labels --poses gt|registered \
        --cache /tmp/bench_mapping_cache [--pose-noise 0.005,1] [--profile]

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
    c = pipeline._Cache(None if cache is None else cache / root.name)
    ids, views, _ = pipeline.screen_views(list(seq.views), list(range(len(seq))))
    est, _, _ = pipeline._register(views, seq.circular and len(ids) == len(seq), config, c)
    keep = [k for k, p in enumerate(est) if p is not None]
    views = [dataclasses.replace(views[k], pose=est[k]) for k in keep]
    local = [pipeline._view_stage(v, ids[k], config, c)[0] for k, v in zip(keep, views)]
    truth = [v.labels for v in views]
    return [dataclasses.replace(v, labels=None) for v in views], local, truth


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
    args = ap.parse_args()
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
