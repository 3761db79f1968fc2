"""Single-view support inference on generated scenes with ground-truth regions: accuracy and time per method.

    .venv/bin/python tools/bench_inference.py --data DIR [--models inference/models] [--methods rules,hierarchical,map]

Type-agnostic / type-aware accuracy in the Silberman sense: a supported region is right when
its predicted (first, most likely) supporter is one of its true supporters (with the right
type). The baseline puts every prop on the table and everything else on the floor.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from supportmap.commands.train import find_scenes
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference.features import FLOOR
from supportmap.inference.hierarchical import hierarchical_support, union_support
from supportmap.inference.regions import compute_regions
from supportmap.inference.structure import classify_structure, load_model
from supportmap.inference.support import infer_support_calls


def truth_for_view(ann, regions) -> dict[int, set[tuple[int, int]]]:
    """True (supporter, type) sets of every visible supported region; an unseen floor becomes FLOOR (0)."""
    floors = {o.id for o in ann.objects if o.cls == StructureClass.FLOOR}
    floor_seen = any(f in regions for f in floors)
    out: dict[int, set[tuple[int, int]]] = {}
    for r in ann.support:
        if r.supported not in regions:
            continue
        s = FLOOR if (r.supporter in floors and not floor_seen) else r.supporter
        out.setdefault(r.supported, set()).add((s, int(r.type)))
    return out


def score(relations: list[SupportRelation], truth: dict[int, set[tuple[int, int]]]) -> tuple[int, int, int]:
    """(regions scored, type-agnostic right, type-aware right) using each region's first relation."""
    first: dict[int, SupportRelation] = {}
    for r in relations:
        first.setdefault(r.supported, r)
    agn = awr = 0
    for i, true in truth.items():
        p = first.get(i)
        if p is None:
            continue
        agn += any(p.supporter == s for s, _ in true)
        awr += (p.supporter, int(p.type)) in true
    return len(truth), agn, awr


def baseline(regions, classes, ann) -> list[SupportRelation]:
    """Every prop on the table, everything else on the floor."""
    tables = [o.id for o in ann.objects if o.name == "table" and o.id in regions]
    floors = [i for i, c in classes.items() if c == StructureClass.FLOOR]
    floor = floors[0] if floors else FLOOR
    out = []
    for i, c in classes.items():
        if c == StructureClass.PROP and tables:
            out.append(SupportRelation(i, tables[0], SupportType.BELOW))
        elif c != StructureClass.FLOOR:
            out.append(SupportRelation(i, floor, SupportType.BELOW))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--models", type=Path, default=None, help="folder with structure.npz and support_mlp.npz")
    ap.add_argument("--methods", default="rules,hierarchical,map")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    smodel = load_model("structure", args.models / "structure.npz" if args.models else None)
    mmodel = load_model("support_mlp", args.models / "support_mlp.npz" if args.models else None)
    methods = args.methods.split(",")
    tally = {m: [0, 0, 0] for m in methods + ["baseline", "rules+gt-classes"]}
    props_tally = {m: [0, 0, 0] for m in tally}
    cls_right = cls_total = 0
    times: dict[str, list[float]] = {m: [] for m in methods}
    calls = {"pairs": [], "union": [], "target": [], "n_props": []}
    n_regions = []
    scenes = find_scenes(args.data)[: args.limit]
    for scene in scenes:
        seq = read_sequence(scene)
        ann = seq.annotations
        view = seq.views[0]
        t0 = time.process_time()
        regions = compute_regions(view, view.labels)
        classes = classify_structure(regions, smodel)
        t_regions = time.process_time() - t0
        n_regions.append(len(regions))
        gt_cls = {o.id: o.cls for o in ann.objects}
        cls_total += sum(1 for i in regions if i in gt_cls)
        cls_right += sum(1 for i in regions if i in gt_cls and classes[i] == gt_cls[i])
        truth = truth_for_view(ann, regions)
        prop_truth = {i: t for i, t in truth.items() if gt_cls.get(i) == StructureClass.PROP}
        for m in methods:
            for r in regions.values():
                r.extra.clear()  # time every method from the same cold feature cache
            t1 = time.process_time()
            rels, n = infer_support_calls(regions, classes, m, None, mmodel, smodel)
            times[m].append(t_regions + time.process_time() - t1)
            s = score(rels, truth)
            tally[m] = [a + b for a, b in zip(tally[m], s)]
            props_tally[m] = [a + b for a, b in zip(props_tally[m], score(rels, prop_truth))]
            if m == "hierarchical":
                calls["pairs"].append(n)
                props = [i for i, c in classes.items() if c == StructureClass.PROP]
                calls["n_props"].append(len(props))
                calls["union"].append(union_support(regions, classes, mmodel)[1])
                calls["target"].extend(hierarchical_support(regions, classes, t, mmodel)[1] for t in props)
        extra = {"baseline": baseline(regions, classes, ann),
                 "rules+gt-classes": infer_support_calls(regions, {i: gt_cls.get(i, classes[i]) for i in regions},
                                                         "rules")[0]}
        for m, rels in extra.items():
            tally[m] = [a + b for a, b in zip(tally[m], score(rels, truth))]
            props_tally[m] = [a + b for a, b in zip(props_tally[m], score(rels, prop_truth))]
    res = {"scenes": len(scenes), "mean_regions": statistics.mean(n_regions) if n_regions else 0,
           "structure_accuracy": cls_right / max(cls_total, 1), "support": {}, "ms_per_view": {}}
    print(f"{len(scenes)} scenes, {res['mean_regions']:.1f} regions per view (ground-truth labels)")
    print(f"structure classes: {100 * res['structure_accuracy']:.1f}% of {cls_total} regions")
    print(f"{'method':<20}{'agnostic %':>12}{'aware %':>10}{'regions':>9}   props: {'agnostic %':>10}"
          f"{'aware %':>9}{'props':>7}")
    for m, (n, agn, awr) in tally.items():
        pn, pagn, pawr = props_tally[m]
        res["support"][m] = {"n": n, "type_agnostic": agn / max(n, 1), "type_aware": awr / max(n, 1),
                             "props": {"n": pn, "type_agnostic": pagn / max(pn, 1), "type_aware": pawr / max(pn, 1)}}
        print(f"{m:<20}{100 * agn / max(n, 1):>12.1f}{100 * awr / max(n, 1):>10.1f}{n:>9}   props: "
              f"{100 * pagn / max(pn, 1):>10.1f}{100 * pawr / max(pn, 1):>9.1f}{pn:>7}")
    for m, ts in times.items():
        res["ms_per_view"][m] = {"median": 1e3 * statistics.median(ts), "max": 1e3 * max(ts)}
        print(f"time {m}: median {1e3 * statistics.median(ts):.0f} ms, max {1e3 * max(ts):.0f} ms per view "
              "(CPU time: regions + classes + inference)")
    if calls["pairs"]:
        res["classifier_calls"] = {k: float(np.mean(v)) for k, v in calls.items() if v}
        print("hierarchical classifier calls per view: all pairs {pairs:.1f}, union over props {union:.1f}, "
              "one target {target:.1f} (props {n_props:.1f})".format(**res["classifier_calls"]))
    big = [k for k, n in enumerate(n_regions) if n >= 15]
    if big:
        res["ms_per_view_15_regions"] = {m: 1e3 * statistics.median([ts[k] for k in big]) for m, ts in times.items()}
        print(f"views with >= 15 regions ({len(big)}): median ms " +
              ", ".join(f"{m} {v:.0f}" for m, v in res["ms_per_view_15_regions"].items()))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
