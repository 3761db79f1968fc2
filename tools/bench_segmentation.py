"""Measure segmentation (average best overlap, Hoiem et al.; time per view).

    .venv/bin/python tools/bench_segmentation.py --data DIR [--osd ../shared/data/osd]
    .venv/bin/python tools/bench_segmentation.py --generate 10 --seed 1000 --frontal
    .venv/bin/python tools/bench_segmentation.py --speed /tmp/bench_pipeline/scene_v12_s7 --repeat 3

DIR holds native scene folders (e.g. from `generate_dataset`). Overlap is pooled
over every ground-truth region of at least --min-pixels pixels of every view,
counted over the pixels with a depth reading (labels are 0 elsewhere by contract).
Target detection is measured by tools/bench_detection.py.

--speed SCENE times segment_view over every view of one scene as the pipeline calls
it (up from the view pose, the configured keyword arguments): CPU and wall seconds
in one thread, and wall seconds with two views at once on threads (as the
pipeline runs them; pure-Python sections hold the GIL). Best of --repeat runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.inference.merge import load_merge_model
from supportmap.inference.segmentation import best_overlap, segment_view


def scene_dirs(root: Path) -> list[Path]:
    """Scene folders under ``root`` (folders holding camera.json), sorted."""
    return sorted(p.parent for p in root.glob("*/camera.json"))


def bench_segmentation(seqs: list, model: dict | None, min_pixels: int, max_views: int | None) -> dict:
    """Pooled best overlaps and per-view times over every view of ``seqs``."""
    ious, areas, times, cpu, per_view = [], [], [], [], []
    for seq in seqs:
        for v in seq.views[:max_views]:
            t0, c0 = time.perf_counter(), time.process_time()
            lab = segment_view(v, model=model)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            u, w, per = best_overlap(lab, v.labels, min_pixels=min_pixels, valid=v.valid)
            counts = {i: int(np.sum((v.labels == i) & v.valid)) for i in per}
            ious += list(per.values())
            areas += [counts[i] for i in per]
            per_view.append((u, w, int(lab.max())))
    ious, areas = np.array(ious), np.array(areas)
    return {"views": len(times), "gt_regions": int(ious.size), "unweighted": float(ious.mean()),
            "weighted": float(np.sum(ious * areas) / areas.sum()),
            "per_view_unweighted": float(np.mean([p[0] for p in per_view])),
            "per_view_weighted": float(np.mean([p[1] for p in per_view])),
            "regions_per_view": float(np.mean([p[2] for p in per_view])),
            "ms_median": 1000 * float(np.median(times)), "ms_max": 1000 * float(np.max(times)),
            "cpu_ms_median": 1000 * float(np.median(cpu))}


def bench_speed(scene: Path, model: dict | None, repeat: int) -> dict:
    """Seconds for segment_view over the views of ``scene``: CPU and wall in one thread, wall on two threads."""
    from supportmap.config import Config

    config = Config()
    kw = {**config.segmentation.segment_kwargs(), "seed": config.seed}
    views = [dataclasses.replace(v, labels=None) for v in read_sequence(scene).views]
    ups = [None if v.pose is None else v.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0]) for v in views]

    def one(i: int) -> np.ndarray:
        return segment_view(views[i], up=ups[i], model=model, **kw)

    one(0)  # warm-up: imports, the merge model
    cpu, wall, threads = [], [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(len(views)):
            one(i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(one, range(len(views))))
        threads.append(time.perf_counter() - t0)
    return {"views": len(views), "cpu_s": round(min(cpu), 3), "wall_s": round(min(wall), 3),
            "threads2_wall_s": round(min(threads), 3), "cpu_ms_per_view": round(1000 * min(cpu) / len(views), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="folder of native scene folders")
    ap.add_argument("--generate", type=int, default=0, help="generate this many scenes instead of --data")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--frontal", action="store_true", help="generated scenes: one frontal view each")
    ap.add_argument("--views", type=int, default=1, help="generated scenes: views per scene")
    ap.add_argument("--max-views", type=int, default=None, help="views per scene to segment")
    ap.add_argument("--osd", type=Path, default=None, help="folder of OSD .pcd clouds")
    ap.add_argument("--model", type=Path, default=None, help="merge model (default: the shipped one)")
    ap.add_argument("--no-merge", action="store_true", help="skip the learned merge step")
    ap.add_argument("--min-pixels", type=int, default=200, help="smallest ground-truth region counted")
    ap.add_argument("--speed", type=Path, default=None, help="time segment_view over the views of this scene")
    ap.add_argument("--repeat", type=int, default=3, help="--speed: runs (the best counts)")
    args = ap.parse_args()

    model = {} if args.no_merge else load_merge_model(args.model)
    out: dict = {}
    if args.speed is not None:
        out["speed"] = bench_speed(args.speed, model, args.repeat)
    root = args.data
    if args.generate:
        from supportmap.datasets.synthetic import generate_dataset

        root = Path(tempfile.mkdtemp(prefix="bench_seg_"))
        generate_dataset(root, args.generate, args.views, args.seed, frontal=args.frontal, workers=1)
    if root is not None:
        seqs = [read_sequence(p) for p in scene_dirs(root)]
        out["generated"] = bench_segmentation(seqs, model, args.min_pixels, args.max_views)
    if args.osd is not None:
        from supportmap.datasets.loaders.osd import read_osd_view

        out["osd"] = {}
        for pcd in sorted(args.osd.glob("*.pcd")):
            v = read_osd_view(pcd)
            segment_view(v, model=model)  # warm-up
            t0 = time.perf_counter()
            lab = segment_view(v, model=model)
            ms = 1000 * (time.perf_counter() - t0)
            u, w, _ = best_overlap(lab, v.labels, min_pixels=args.min_pixels, valid=v.valid)
            out["osd"][pcd.stem] = {"unweighted": round(u, 3), "weighted": round(w, 3), "regions": int(lab.max()),
                                   "gt_regions": int(len(np.unique(v.labels)) - 1), "ms": round(ms, 1)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
