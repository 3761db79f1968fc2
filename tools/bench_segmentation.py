"""Measure segmentation (average best overlap, Hoiem et al.; time per view).

    .venv/bin/python tools/bench_segmentation.py --data DIR [--osd ../shared/data/osd]
    .venv/bin/python tools/bench_segmentation.py --generate 10 --seed 1000 --frontal
    .venv/bin/python tools/bench_segmentation.py --speed /tmp/bench_pipeline/scene_v12_s7 --repeat 3
    .venv/bin/python tools/bench_segmentation.py --domains ROOT [--lodo MODELS] --osd ../shared/data/osd

--domains ROOT scores every domain folder ROOT/<domain>/ (scenes of `supportmap synth --domain <domain>`
at the domain's report seed, docs/domains.md) and the OSD clouds: best overlap pooled per domain and
"one region", the share of objects (props; OSD: everything but the table) that exactly one region
is assigned to (each region goes to the object it overlaps most; region_mapping_scores). With
--lodo MODELS each domain is segmented with MODELS/<domain>.npz (trained without it,
tools/train_segmentation.py --lodo) and the rest (mixed, base, OSD) with MODELS/all.npz.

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
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.inference.merge import load_merge_model
from supportmap.inference.segmentation import best_overlap, segment_view

from scenes import add_scene_arguments, keyword_settings, scene_dirs, scene_root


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


def _objects(seq_dir: Path) -> set[int] | None:
    """Ids of the props of a generated scene (scene.json), None when it has no scene.json."""
    p = seq_dir / "scene.json"
    if not p.is_file():
        return None
    return {int(o["id"]) for o in json.loads(p.read_text())["objects"] if o.get("class") == "prop"}


def score_view(lab: np.ndarray, v, objects: set[int] | None, min_pixels: int) -> dict:
    """Best overlaps ({truth id: IoU}, areas) and the objects with exactly one region of one segmented view."""
    from supportmap.evaluation.metrics import region_mapping_scores

    _, _, per = best_overlap(lab, v.labels, min_pixels=min_pixels, valid=v.valid)
    truth = np.where(v.valid, v.labels, 0)
    seen = {i for i in per if objects is None or i in objects}
    m = region_mapping_scores([lab], [truth], objects=seen) if seen else {"single": float("nan"), "n_objects": 0}
    return {"per": per, "areas": {i: int(np.sum(truth == i)) for i in per},
            "single": round(m["single"] * m["n_objects"]), "objects": m["n_objects"]}


def pooled(scores: list[dict]) -> dict:
    """Pooled best overlap (weighted, unweighted) and the share of objects with one region over ``scores``."""
    ious = np.array([x for s in scores for x in s["per"].values()])
    areas = np.array([s["areas"][i] for s in scores for i in s["per"]])
    n_obj = sum(s["objects"] for s in scores)
    return {"views": len(scores), "gt_regions": int(ious.size),
            "weighted": round(float(np.sum(ious * areas) / max(areas.sum(), 1)), 3),
            "unweighted": round(float(ious.mean()) if ious.size else float("nan"), 3),
            "one_region": round(sum(s["single"] for s in scores) / max(n_obj, 1), 3), "objects": n_obj}


def bench_domains(root: Path | None, osd: Path | None, model_for, min_pixels: int, kwargs: dict) -> dict:
    """The domain matrix: pooled scores per domain folder of ``root`` and over the OSD clouds.

    ``model_for(name)`` gives the merge model for a domain name ("osd" for the real clouds).
    """
    out: dict = {}
    for d in sorted(p for p in (root.iterdir() if root else []) if p.is_dir()):
        model = model_for(d.name)
        scores = []
        for sd in scene_dirs(d):
            objects = _objects(sd)
            for v in read_sequence(sd).views:
                scores.append(score_view(segment_view(v, model=model, **kwargs), v, objects, min_pixels))
        out[d.name] = pooled(scores)
    if osd is not None:
        from supportmap.datasets.loaders.osd import TABLE_ID, read_osd_view

        model = model_for("osd")
        scores = {}
        for pcd in sorted(osd.glob("*.pcd")):
            v = read_osd_view(pcd)
            objects = {int(i) for i in np.unique(v.labels) if i not in (0, TABLE_ID)}
            scores[pcd.stem] = score_view(segment_view(v, model=model, **kwargs), v, objects, min_pixels)
        out["osd"] = pooled(list(scores.values()))
        out["osd"]["per_view"] = {k: {kk: vv for kk, vv in pooled([s]).items() if kk != "views"}
                                  for k, s in scores.items()}
        out["osd"]["min_object"] = round(min(x for s in scores.values() for x in s["per"].values()), 3)
    return out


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
    add_scene_arguments(ap, seed=1000, views=1, frontal=True)
    ap.add_argument("--max-views", type=int, default=None, help="views per scene to segment")
    ap.add_argument("--osd", type=Path, default=None, help="folder of OSD .pcd clouds")
    ap.add_argument("--model", type=Path, default=None, help="merge model (default: the shipped one)")
    ap.add_argument("--no-merge", action="store_true", help="skip the learned merge step")
    ap.add_argument("--min-pixels", type=int, default=200, help="smallest ground-truth region counted")
    ap.add_argument("--speed", type=Path, default=None, help="time segment_view over the views of this scene")
    ap.add_argument("--repeat", type=int, default=3, help="--speed: runs (the best counts)")
    ap.add_argument("--domains", type=Path, default=None, help="folder of domain folders of scenes (matrix)")
    ap.add_argument("--lodo", type=Path, default=None, help="--domains: folder of <domain>.npz and all.npz")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--domains: a segment_view keyword argument (repeatable), e.g. chroma=0")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args()

    model = {} if args.no_merge else load_merge_model(args.model)
    out: dict = {}
    if args.domains is not None:
        kwargs = keyword_settings(args.set)

        def model_for(name: str) -> dict | None:
            if args.lodo is None or args.no_merge:
                return model
            p = args.lodo / f"{name}.npz"
            return load_merge_model(p if p.is_file() else args.lodo / "all.npz")

        out = {"domains": bench_domains(args.domains, args.osd, model_for, args.min_pixels, kwargs),
               "set": kwargs, "lodo": None if args.lodo is None else str(args.lodo)}
        print(json.dumps(out, indent=1))
        if args.out is not None:
            args.out.write_text(json.dumps(out, indent=1) + "\n")
        return
    if args.speed is not None:
        out["speed"] = bench_speed(args.speed, model, args.repeat)
    root = scene_root(args, "bench_seg_")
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
