"""Single-view support accuracy on NYU Depth v2 with Silberman et al.'s labels, scored as their evaluator does."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Sequence as Seq

from supportmap.datasets.types import Sequence, View
from supportmap.evaluation import metrics as m

log = logging.getLogger(__name__)


def evaluate_nyu(path: str | Path, options: dict | None = None, indices: Seq[int] | None = None,
                 progress: Callable[[dict], None] | None = None) -> dict:
    """Run the pipeline on each labelled image alone and total the support counts (eval_supports.m)."""
    from supportmap.datasets.loaders import nyu
    from supportmap.evaluation.batch import make_config, summarise
    from supportmap.evaluation.scene import pred_relations, region_classes
    from supportmap.pipeline import run_pipeline

    options = dict(options or {})
    config = make_config(options)
    floor = nyu.read_floor_class_id(path)
    scenes = []
    t0 = time.perf_counter()
    for frame in nyu.iter_frames(path, indices):
        t = time.perf_counter()
        name = f"nyu-{frame.index + 1:04d}"
        try:
            if frame.support.shape[0] == 0:
                raise ValueError("no support labels for this image")
            intr = nyu.intrinsics_for(frame.depth.shape[1], frame.depth.shape[0])
            view = View(frame.color, frame.depth, intr, None, frame.regions, name)
            res = run_pipeline(Sequence([view], intr, False), config)
            classes = region_classes(res.support)
            floor_pred = [r for r, c in classes.items() if c == "floor"]
            gt = m.ground_truth_on_regions(frame.regions, res.regions[0], frame.support, frame.labels, [floor])
            pred = m.floor_to_zero([r.as_triplet() for r in pred_relations(res.support.get("global", []))],
                                   floor_pred)
            counts = m.evaluate_support_predictions(gt, pred)
            areas = {r: int((res.regions[0] == r).sum()) for r in classes}
            furniture = [r for r, c in classes.items() if c == "furniture" and areas[r] > 0]
            table = max(furniture, key=areas.get) if furniture else None
            base = m.evaluate_support_predictions(gt, m.baseline_support(classes, table))
            ev = {"support": {"counts": vars(counts), "baseline_counts": vars(base),
                              "prf": m.relation_prf(gt, pred), "agnostic": counts.agnostic, "aware": counts.aware}}
            for key in ("order_score", "order_baseline"):
                ev[key] = {"n": 0, "correct": 0, "n_nonempty": 0, "correct_nonempty": 0}
            ev.update(segmentation=m.segmentation_overlap(frame.regions, res.regions[0]),
                      mapping={"single": float("nan"), "purity": float("nan")},
                      structure={"correct": 0, "n": 0})
            r = {"scene": name, "name": name, "ok": True, "multi": ev, "seconds": time.perf_counter() - t}
        except Exception as exc:  # noqa: BLE001 - one image failing does not stop the benchmark
            r = {"scene": name, "name": name, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        scenes.append(r)
        if progress:
            progress(r)
    summary = summarise(scenes)
    if "multi" in summary:  # each image is one view: its "fused" result is the single-view result
        summary["single"] = summary.pop("multi")
        summary["single"]["n_views"] = summary["n_ok"]
    return {"data": str(path), "options": {**options, "nyu": True}, "scenes": scenes,
            "summary": summary, "seconds": time.perf_counter() - t0}
