"""Single-view support inference on generated scenes: the thesis' Table 3.4 (ground-truth and segmented regions).

    .venv/bin/python tools/bench_inference.py --data DIR [--models inference/models]
        [--methods rules,hierarchical,map] [--limit N] [--out FILE.json] [--seg-cache DIR] [--calls]
    .venv/bin/python tools/bench_inference.py --speed /tmp/bench_pipeline/scene_v12_s7 \
        [--methods hierarchical,rules] [--regions segment|labels] [--repeat 3]

Accuracy in the Silberman sense on both region sets (supportmap.evaluation.metrics): ground-truth
triplets are mapped to the regions (identity on ground-truth regions, IoU > 0.25 on segmented
ones), floor regions become supporter 0 with a ``[floor, 0, 0]`` row, and each region's first
(most likely) predicted relation is scored: right (type-agnostic) when its supporter is one of
the region's true supporters, right (type-aware) when the type matches too. The trivial
baseline puts every prop on the largest predicted furniture region and the rest on the floor.
--speed SCENE times ``infer_view_support`` (regions, structure classes, support) over every view of
one scene as the pipeline calls it (gravity from the scene's poses; segmented labels computed once
with the default settings and not timed, or the ground-truth labels renumbered per view): CPU
seconds (time.process_time, single thread) and wall seconds of the fastest of --repeat runs.

Per-view time is CPU time (time.process_time) of segmentation + region features + structure classes +
inference on the segmented view; the stage medians split it (segmentation, regions = compute_regions,
classes = classify_structure, inference per method).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from supportmap.inference.training import find_scenes
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import StructureClass, SupportRelation
from supportmap.evaluation import metrics as M
from supportmap.inference.hierarchical import hierarchical_support
from supportmap.inference.regions import compute_regions
from supportmap.inference.segmentation import segment_view
from supportmap.inference.structure import classify_structure, load_model
from supportmap.inference.support import infer_support_calls


def first_relations(relations: list[SupportRelation]) -> list[SupportRelation]:
    """Each region's first (most likely) relation: one prediction per region, as Silberman et al."""
    first: dict[int, SupportRelation] = {}
    for r in relations:
        first.setdefault(r.supported, r)
    return list(first.values())


def table_region(regions, classes) -> int | None:
    """The baseline's table: the predicted furniture region with most pixels."""
    furn = [i for i, c in classes.items() if c == StructureClass.FURNITURE]
    return max(furn, key=lambda i: regions[i].n_pixels) if furn else None


def segmented_truth(gt_labels: np.ndarray, seg: np.ndarray, truth_support: np.ndarray,
                    floor_ids: list[int]) -> np.ndarray:
    """Ground-truth triplets on the regions of ``seg`` (IoU > 0.25, floor = supporter 0)."""
    return M.ground_truth_on_regions(gt_labels, seg, truth_support, gt_labels, floor_ids)


def true_classes(gt_labels: np.ndarray, seg: np.ndarray, cls: dict[int, StructureClass]) -> dict[int, str]:
    """Structure class of each segmented region: the class of its majority ground-truth object."""
    maj = M.majority_labels(seg, gt_labels, count_missing=False)
    return {r: cls[o].value for r, o in maj.items() if o in cls}


def view_scores(regions, classes, relations, gt: np.ndarray) -> M.SupportCounts:
    """Silberman counts of one view's predictions against mapped ground truth ``gt``."""
    floors = [i for i, c in classes.items() if c == StructureClass.FLOOR]
    pred = M.floor_to_zero([r.as_triplet() for r in first_relations(relations)], floors)
    return M.evaluate_support_predictions(gt, pred)


def speed(scene: Path, methods: list[str], regions: str, repeat: int) -> dict:
    """CPU and wall seconds of infer_view_support over all views of ``scene`` (fastest of ``repeat`` runs)."""
    import dataclasses

    from supportmap.config import Config
    from supportmap.inference.support import infer_view_support
    from supportmap.pipeline import local_labels

    seg = Config().segmentation
    seq = read_sequence(scene)
    items = []
    for k, view in enumerate(seq.views):
        up = None if view.pose is None else view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        bare = dataclasses.replace(view, labels=None)
        labels = local_labels(view.labels, 0, k, seg.min_region_pixels) if regions == "labels" else \
            segment_view(bare, up=up, **{**seg.segment_kwargs(), "seed": 0})
        items.append((bare, labels, up))
    out = {"scene": str(scene), "views": len(items), "regions": regions}
    for m in methods:
        infer_view_support(*items[0][:2], method=m, up=items[0][2])  # models loaded outside the timing
        runs = []
        for _ in range(repeat):
            c, w = time.process_time(), time.perf_counter()
            n = sum(len(infer_view_support(v, lab, method=m, up=up).relations) for v, lab, up in items)
            runs.append((time.process_time() - c, time.perf_counter() - w))
        out[m] = {"cpu_s": min(r[0] for r in runs), "wall_s": min(r[1] for r in runs), "relations": n}
        print(f"{m}: {len(items)} views ({regions} regions), CPU {out[m]['cpu_s']:.3f} s, "
              f"wall {out[m]['wall_s']:.3f} s (fastest of {repeat}); {n} relations")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--speed", type=Path, default=None, metavar="SCENE",
                    help="time infer_view_support over the views of this scene instead (see above)")
    ap.add_argument("--regions", choices=("segment", "labels"), default="segment", help="with --speed")
    ap.add_argument("--repeat", type=int, default=3, help="with --speed")
    ap.add_argument("--models", type=Path, default=None, help="folder with structure.npz and support_mlp.npz")
    ap.add_argument("--methods", default="rules,hierarchical,map")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--out", "--json", dest="out", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--seg-cache", type=Path, default=None, help="reuse / store segmentations here (.npz)")
    ap.add_argument("--calls", action="store_true",
                    help="also count hierarchical classifier calls from every prop as target (GT regions)")
    args = ap.parse_args()
    if args.speed is not None:
        res = speed(args.speed, args.methods.split(","), args.regions, args.repeat)
        if args.out:
            args.out.write_text(json.dumps(res, indent=1) + "\n")
        return
    if args.data is None:
        ap.error("--data DIR (or --speed SCENE) is required")
    smodel = load_model("structure", args.models / "structure.npz" if args.models else None)
    mmodel = load_model("support_mlp", args.models / "support_mlp.npz" if args.models else None)
    methods = args.methods.split(",")
    rows = methods + ["baseline"]
    counts = {(m, s): M.SupportCounts(0, 0, 0) for m in rows for s in ("gt", "seg")}
    cls_acc = {"gt": [0, 0], "seg": [0, 0]}
    times: dict[str, list[float]] = {m: [] for m in methods}
    seg_score = {"weighted": [], "unweighted": []}
    n_regions = {"gt": [], "seg": []}
    calls = {"all_pairs": [], "one_target": [], "n_props": []}
    stage: dict[str, list[float]] = {"segmentation": [], "regions": [], "classes": [], "features_and_classes": []}
    stage.update({f"inference_{m}": [] for m in methods})
    scenes = find_scenes(args.data)[: args.limit]
    for scene in scenes:
        seq = read_sequence(scene)
        ann = seq.annotations
        view = seq.views[0]
        gt_labels = np.asarray(view.labels)
        cls = {o.id: o.cls for o in ann.objects}
        floor_ids = sorted(i for i, c in cls.items() if c == StructureClass.FLOOR)
        support = M.as_triplets(ann.support)
        support[np.isin(support[:, 1], floor_ids), 1] = 0
        support = support[~np.isin(support[:, 0], floor_ids)]
        cache = args.seg_cache / f"{scene.name}.npz" if args.seg_cache else None
        t0 = time.process_time()
        if cache is not None and cache.is_file():
            with np.load(cache) as z:
                seg, t_seg = z["seg"], float(z["seconds"])
        else:
            seg = segment_view(view)
            t_seg = time.process_time() - t0
            if cache is not None:
                cache.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(cache, seg=seg, seconds=t_seg)
        s = M.segmentation_overlap(gt_labels, seg)
        seg_score["weighted"].append(s["weighted"])
        seg_score["unweighted"].append(s["unweighted"])
        for kind, labels in (("gt", gt_labels), ("seg", seg)):
            t1 = time.process_time()
            regions = compute_regions(view, labels)
            t_reg = time.process_time() - t1
            classes = classify_structure(regions, smodel)
            t_feat = time.process_time() - t1
            n_regions[kind].append(len(regions))
            if kind == "seg":
                stage["segmentation"].append(t_seg)
                stage["regions"].append(t_reg)
                stage["classes"].append(t_feat - t_reg)
                stage["features_and_classes"].append(t_feat)
            if kind == "gt":
                gt = M.ground_truth_on_regions(gt_labels, gt_labels, support, gt_labels, floor_ids)
                tcls = {i: cls[i].value for i in regions if i in cls}
            else:
                gt = segmented_truth(gt_labels, seg, support, floor_ids)
                tcls = true_classes(gt_labels, seg, cls)
            a = M.structure_class_accuracy({i: classes[i] for i in regions}, tcls)
            cls_acc[kind][0] += a["correct"]
            cls_acc[kind][1] += a["n"]
            for m in methods:
                for r in regions.values():
                    r.extra.clear()  # every method from the same cold feature cache
                t2 = time.process_time()
                rels, _ = infer_support_calls(regions, classes, m, None, mmodel, smodel)
                if kind == "seg":
                    t_inf = time.process_time() - t2
                    times[m].append(t_seg + t_feat + t_inf)
                    stage[f"inference_{m}"].append(t_inf)
                counts[m, kind] = counts[m, kind] + view_scores(regions, classes, rels, gt)
                if m == "hierarchical" and kind == "gt" and args.calls:
                    props = [i for i, c in classes.items() if c == StructureClass.PROP]
                    calls["all_pairs"].append(_)
                    calls["n_props"].append(len(props))
                    calls["one_target"].extend(hierarchical_support(regions, classes, t, mmodel)[1] for t in props)
            seen = {i: c.value for i, c in classes.items()}
            counts["baseline", kind] = counts["baseline", kind] + M.evaluate_support_predictions(
                gt, M.baseline_support(seen, table_region(regions, classes)))
    res = {"scenes": len(scenes), "data": str(args.data),
           "mean_regions": {k: statistics.mean(v) if v else 0 for k, v in n_regions.items()},
           "segmentation": {k: float(np.mean(v)) for k, v in seg_score.items()},
           "structure_accuracy": {k: c / max(n, 1) for k, (c, n) in cls_acc.items()},
           "structure_regions": {k: n for k, (_, n) in cls_acc.items()},
           "support": {m: {s: {**vars(counts[m, s]), "agnostic": counts[m, s].agnostic,
                               "aware": counts[m, s].aware} for s in ("gt", "seg")} for m in rows},
           "ms_per_view": {m: {"median": 1e3 * statistics.median(ts), "max": 1e3 * max(ts)}
                           for m, ts in times.items() if ts},
           "ms_stage_median": {k: 1e3 * statistics.median(v) for k, v in stage.items() if v}}
    print(f"{len(scenes)} scenes ({args.data}); regions per view: ground truth "
          f"{res['mean_regions']['gt']:.1f}, segmented {res['mean_regions']['seg']:.1f}; segmentation overlap "
          f"weighted {res['segmentation']['weighted']:.3f}, unweighted {res['segmentation']['unweighted']:.3f}\n")
    print("| method | GT regions agnostic % | GT regions aware % | segmented agnostic % | segmented aware % |")
    print("|---|---|---|---|---|")
    for m in rows:
        g, s = counts[m, "gt"], counts[m, "seg"]
        name = "trivial baseline" if m == "baseline" else m
        print(f"| {name} | {100 * g.agnostic:.1f} | {100 * g.aware:.1f} | {100 * s.agnostic:.1f} | {100 * s.aware:.1f} |")
    print(f"\nscored regions: ground truth {counts[rows[0], 'gt'].num_match}, segmented "
          f"{counts[rows[0], 'seg'].num_match}")
    print(f"structure classes: ground-truth regions {100 * res['structure_accuracy']['gt']:.1f}% of "
          f"{cls_acc['gt'][1]}, segmented regions {100 * res['structure_accuracy']['seg']:.1f}% of {cls_acc['seg'][1]}")
    for m, t in res["ms_per_view"].items():
        print(f"time {m}: median {t['median']:.0f} ms, max {t['max']:.0f} ms per view "
              "(CPU: segmentation + features + inference)")
    if res["ms_stage_median"]:
        print("stage medians (segmented view, CPU): " + ", ".join(f"{k} {v:.1f} ms"
                                                               for k, v in res["ms_stage_median"].items()))
    if calls["all_pairs"]:
        res["classifier_calls"] = {k: float(np.mean(v)) for k, v in calls.items() if v}
        print("hierarchical classifier calls per view (GT regions): all pairs {all_pairs:.1f}, breadth-first "
              "from one target {one_target:.1f} (props {n_props:.1f})".format(**res["classifier_calls"]))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
