"""Measure target detection (thesis 2.4, Procedure 1): precision, recall, per object-size bucket, ms per call.

    .venv/bin/python tools/bench_detection.py --data /tmp/D20 [--regions labels|segment] [--max-views 10]
        [--workers 2] [--set key=value ...] [--json out.json]
    .venv/bin/python tools/bench_detection.py --generate 5 --seed 1000 --frontal

Every template object of every scene is searched for in every view (supportmap.evaluation.
detection_eval.detection_counts): present when it has >= --min-pixels labelled pixels, absent
when it has none; the templates of the next scene's props are searched for in every view as
absent objects too. A detection is correct when its mask has IoU >= 0.5 with the true object.
precision = tp / (tp + fp), recall = tp / (tp + fn); buckets split present cases by the
object's visible pixel count. "SIFT alone" (Procedure 1 without the colour cue, colour=false)
is derived from the same calls: it differs only where the colour cue decided. --set overrides
DetectionConfig fields (e.g. --set th_colour=0.7).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from supportmap.config import DetectionConfig
from supportmap.datasets.native import read_sequence
from supportmap.evaluation.detection_eval import detection_counts, precision_recall
from supportmap.inference.detection import load_templates

from scenes import add_scene_arguments, keyword_settings, scene_dirs, scene_root

BUCKETS = (50, 500, 2000, 8000)  # visible pixels of the object: [50, 500), [500, 2000), [2000, 8000), >= 8000


def bench_scene(job: tuple) -> list[dict]:
    """One record per detect_target call over scene ``job[0]`` (absent objects from scene ``job[1]``)."""
    scene, other, overrides, regions, min_pixels, max_views = job
    seq = read_sequence(scene)
    seq.views = seq.views[:max_views]
    absent = {}
    if other is not None and other != scene:
        oseq = read_sequence(other)
        absent = {oid: load_templates(oseq, oid) for oid in sorted(oseq.templates)}
    records: list[dict] = []
    detection_counts(seq, DetectionConfig(**overrides), min_pixels, absent=absent, regions=regions,
                     on_call=records.append)
    for r in records:
        r["scene"] = scene.name
    return records


def summarise(records: list[dict]) -> dict:
    """Counts, precision, recall, per-bucket recall and time per call from per-call records."""
    def counts(rs: list[dict]) -> dict:
        c = {"tp": 0, "fp": 0, "fn": 0, "tn": 0}
        for r in rs:
            if r["present"]:
                c["tp" if r["correct"] else "fn"] += 1
                c["fp"] += int(r["found"] and not r["correct"])
            else:
                c["fp" if r["found"] else "tn"] += 1
        c["precision"], c["recall"] = precision_recall(c)
        return c

    out = counts(records)
    # SIFT alone (Procedure 1, colour=false) gives the same answer wherever SIFT found the object,
    # and "not found" wherever the colour cue decided: derived from the same calls
    sift = [dict(r, found=False, correct=False) if r.get("cue") == "colour" else r for r in records]
    out["sift_only"] = counts(sift)
    out["calls"] = len(records)
    out["ms_per_call"] = 1000 * float(np.mean([r["seconds"] for r in records])) if records else 0.0
    out["cpu_ms_per_call"] = 1000 * float(np.mean([r["cpu_seconds"] for r in records])) if records else 0.0
    present = [r for r in records if r["present"]]
    edges = list(BUCKETS) + [np.inf]
    out["buckets"] = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        rs = [r for r in present if lo <= r["pixels"] < hi]
        c, c0 = counts(rs), counts([r for r in sift if lo <= r["pixels"] < hi and r["present"]])
        out["buckets"][f"{lo}-{hi}"] = {"present": len(rs), "tp": c["tp"], "fp": c["fp"], "recall": c["recall"],
                                        "sift_only_recall": c0["recall"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(ap, seed=1000, views=1, frontal=True)
    ap.add_argument("--scenes", type=int, default=None, help="use only the first N scenes")
    ap.add_argument("--max-views", type=int, default=None, help="views per scene searched")
    ap.add_argument("--regions", choices=("labels", "segment"), default="labels")
    ap.add_argument("--min-pixels", type=int, default=50, help="smallest visible object counted as present")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (at most 2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="DetectionConfig override")
    ap.add_argument("--json", type=Path, default=None, help="write the summary (and per-call records) here")
    args = ap.parse_args()

    overrides = keyword_settings(args.set)
    root = scene_root(args, "bench_det_")
    if root is None:
        ap.error("give --data or --generate")
    scenes = scene_dirs(root)[:args.scenes]
    jobs = [(s, scenes[(i + 1) % len(scenes)], overrides, args.regions, args.min_pixels, args.max_views)
            for i, s in enumerate(scenes)]
    workers = max(1, min(2, args.workers))
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            records = [r for rs in pool.map(bench_scene, jobs) for r in rs]
    else:
        records = [r for job in jobs for r in bench_scene(job)]
    summary = summarise(records)
    summary["config"] = DetectionConfig(**overrides).model_dump()
    summary["data"], summary["regions"], summary["scenes"] = str(root), args.regions, len(scenes)
    print(f"scenes {len(scenes)}  calls {summary['calls']}  regions {args.regions}")
    for name, c in (("SIFT alone", summary["sift_only"]), ("as configured", summary)):
        print(f"{name:>14}: tp {c['tp']} fp {c['fp']} fn {c['fn']} tn {c['tn']}  "
              f"precision {c['precision']:.3f}  recall {c['recall']:.3f}")
    print(f"ms/call {summary['ms_per_call']:.0f} wall, {summary['cpu_ms_per_call']:.0f} cpu")
    print("visible pixels   present    tp    fp  recall  (SIFT alone)")
    for k, b in summary["buckets"].items():
        print(f"{k:>15}  {b['present']:7d} {b['tp']:5d} {b['fp']:5d}  {b['recall']:.3f}  ({b['sift_only_recall']:.3f})")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "records": records}, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
