"""Measure segmentation across views: objects with exactly one global region, with and without the step.

    .venv/bin/python tools/bench_cross_view.py --data ROOT [--domains printed,geometry] [--scenes 4] \
        [--set cut=1] [--given-poses] [--cache DIR] [--store DIR] [--out result.json]
    .venv/bin/python tools/bench_cross_view.py --lodo --tune TROOT --data RROOT [--scenes 4] \
        [--cache DIR] [--store DIR] [--out lodo.json]
    .venv/bin/python tools/bench_cross_view.py --failures --data TROOT [--domains printed] [--cache DIR]

ROOT holds one folder per generator domain (``supportmap synth --domain D --out ROOT/D``, docs/domains.md).
Every scene runs through the pipeline with its own segmentation (``--regions segment``), without and with
``segmentation.cross_view`` (``multiview.cross_view.consistent_segments`` between the per-view segmentation
and the region table, the changed views' support inferred again: ``pipeline.cross_view_stage``). Threshold
variants (``--set``, the ``SETTINGS`` of --lodo) reach the step through ``consistent_segments``' settings.

Scores (``evaluation.scene.evaluate_result``, as ``supportmap evaluate``): "one region", the share of the
objects seen in two or more views that exactly one global region is assigned to (pooled over scenes:
``mapping.single`` weighted by the scene's object count); type-aware support accuracy and the trivial
baseline beside it (Silberman totals, ``evaluation.batch``); the step's wall time per view.

--lodo: the leave-one-domain-out choice of docs/domains.md among ``SETTINGS``. Every setting runs on the tune
seeds (TROOT: printed 5000, geometry 5100, sparse 5200, stereo 5300) and the report seeds (RROOT: 6000+ and
mixed 6400). For each held-out domain d of printed, geometry, sparse, stereo the setting best on the tune
scenes of the other three (pooled one-region count, then pooled type-aware accuracy; ties keep the earlier,
simpler setting) is reported on d's report seed, beside "off" and the trivial baseline. Mixed is report only:
it gets the setting chosen on all four tune domains. The overall pick is the setting best on the held-out
report figures of the settings chosen (the docs say which it is).

--failures lists, under the configured default, the objects without exactly one global region and why
(``failures``: swallowed by another object's region, cut inside a view, or one region per view but
different ones across views), with counts per domain, furniture/support surfaces apart from props.

With --cache, registration and per-view stages are stored there and reused by every run; with --store, each
(scene, setting) score is stored as one JSON file and reused when the setting is unchanged (runs can be split
over processes).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.evaluation.batch import _support_totals, make_config
from supportmap.evaluation.scene import evaluate_result, scene_truth
from supportmap.multiview import cross_view
from supportmap.multiview.cross_view import CrossViewSettings

DOMAINS = ("printed", "geometry", "sparse", "stereo", "mixed")
TUNABLE = ("printed", "geometry", "sparse", "stereo")

# the settings --lodo chooses among (None = the step off); dicts of CrossViewSettings fields
SETTINGS: dict[str, dict | None] = {
    "off": None,
    "merge": {"cut": False},
    "merge+cut": {"cut": True},
    "merge, 2 votes": {"cut": False, "min_votes": 2},
    "merge+cut, strict cut": {"cut": True, "cut_seen_share": 0.4, "cut_share": 0.3},
}


def score_scene(scene: Path, config, settings: dict | None, cache: Path | None) -> dict:
    """One scene's scores (``evaluate_result``'s mapping and support counts), with the step when
    ``settings`` is given (a dict of CrossViewSettings fields), and the step's wall seconds per view."""
    seq = read_sequence(scene)
    truth = scene_truth(seq)
    seconds: list[float] = []
    original = cross_view.consistent_segments
    if settings is not None:
        full = dataclasses.asdict(CrossViewSettings.of(settings))
        config = config.model_copy(deep=True)
        config.segmentation.cross_view = True
        config.segmentation.cross_view_cut = bool(full["cut"])

        def timed(views, labels, _ignored=None):
            t0 = time.perf_counter()
            out = original(views, labels, full)
            seconds.append((time.perf_counter() - t0) / max(len(views), 1))
            return out

        cross_view.consistent_segments = timed   # pipeline.cross_view_stage imports it at call time
    try:
        from supportmap.pipeline import run_pipeline

        res = run_pipeline(seq, config, cache_dir=cache)
    finally:
        cross_view.consistent_segments = original
    e = evaluate_result(seq, res, truth=truth)
    return {"mapping": {k: e["mapping"][k] for k in ("n_objects", "single")},
            "support": {k: e["support"][k] for k in ("counts", "baseline_counts", "prf")},
            "seconds_per_view": float(np.mean(seconds)) if seconds else None}


def totals(evals: list[dict]) -> dict:
    """Pooled one-region share (and count), support accuracy and baseline over scenes."""
    n = sum(e["mapping"]["n_objects"] for e in evals)
    single = sum(round(e["mapping"]["single"] * e["mapping"]["n_objects"]) for e in evals if e["mapping"]["n_objects"])
    sup = _support_totals(evals)
    return {"scenes": len(evals), "objects": n, "single": single, "one_region": single / n if n else float("nan"),
            "aware": sup["aware"], "baseline_aware": sup["baseline_aware"], "agnostic": sup["agnostic"]}


def parse_settings(items: list[str]) -> dict:
    """``key=value`` pairs as CrossViewSettings fields (numbers)."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = float(value) if "." in value or "e" in value else int(value)
    return out


def _scenes(root: Path, domain: str, n: int) -> list[Path]:
    return sorted(p.parent for p in (root / domain).glob("*/camera.json"))[:n]


def scores(root: Path, domain: str, n: int, config, settings: dict | None, cache: Path | None,
           store: Path | None, tag: str) -> list[dict]:
    """Per-scene scores of ``settings`` on the first ``n`` scenes of ``root/domain`` (stored ones reused)."""
    full = None if settings is None else dataclasses.asdict(CrossViewSettings.of(settings))
    key = hashlib.sha256(json.dumps([full, config.pipeline.use_given_poses], sort_keys=True).encode()).hexdigest()[:12]
    out = []
    for scene in _scenes(root, domain, n):
        path = store / tag / domain / f"{scene.name}-{key}.json" if store else None
        if path is not None and path.exists():
            out.append(json.loads(path.read_text()))
            continue
        c = cache / tag / domain / scene.name if cache else None
        rec = score_scene(scene, config, settings, c)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(rec, default=float))
        out.append(rec)
    return out


def failures(seq, res, names: dict[int, str]) -> list[dict]:
    """Objects (seen in two or more views) without exactly one global region, and why: "swallowed" (no region
    of their own; ``by``: the owner of the region holding most of them), "split in view" (one view holds
    two of their regions over a tenth of their pixels each), "fragments" (one global region holds the object in
    every view, beside small regions of its own, none over a tenth of its pixels in any view: table legs and
    apron, floor slivers; ``fragment_px``: their pixels over all views) or "split across views" (one large
    region per view, different ones across views)."""
    from supportmap.evaluation import metrics
    from supportmap.evaluation.scene import multi_view_objects

    gt = [seq.views[int(i)].labels for i in res.view_ids]
    pred = [np.asarray(r) for r in res.regions]
    ov = metrics.region_overlap(pred, gt)
    owner = ov.pred_ids[np.argmax(ov.intersection, axis=1)]
    labelled = ov.intersection.sum(axis=1) > 0
    out = []
    for o in multi_view_objects(gt):
        mine = set(ov.gt_ids[(owner == o) & labelled].tolist())
        if len(mine) == 1:
            continue
        rec = {"object": int(o), "name": names.get(int(o), "?"), "regions": len(mine)}
        if not mine:
            col = list(ov.pred_ids).index(o)
            holder = int(np.argmax(ov.intersection[:, col]))
            rec.update(kind="swallowed", by=names.get(int(owner[holder]), str(int(owner[holder]))))
        else:
            within = 0
            large: set[int] = set()   # its regions that hold over a tenth of its pixels in some view
            small_px = 0              # pixels of its regions that never do
            for p, t in zip(pred, gt):
                px = p[t == o]
                if px.size >= 50:
                    ids, cnt = np.unique(px, return_counts=True)
                    big = {int(i) for i, c in zip(ids, cnt) if int(i) in mine and c > 0.1 * px.size}
                    within = max(within, len(big))
                    large |= big
            for p, t in zip(pred, gt):
                px = p[t == o]
                small_px += int(sum(np.count_nonzero(px == i) for i in mine - large))
            if within >= 2:
                rec["kind"] = "split in view"
            elif len(large) == 1:   # one global region everywhere, plus fragments of their own
                rec.update(kind="fragments", fragment_px=small_px)
            else:
                rec["kind"] = "split across views"
        out.append(rec)
    return out


def _better(a: dict, b: dict | None) -> bool:
    """``a`` beats ``b`` on the LODO measure: more objects with one region, then type-aware accuracy."""
    if b is None:
        return True
    if a["single"] * b["objects"] != b["single"] * a["objects"]:
        return a["single"] * b["objects"] > b["single"] * a["objects"]
    return a["aware"] > b["aware"]


def choose_setting(scored: dict, names: list[str], domains: list[str]) -> tuple[str, dict]:
    """The setting of ``names`` best on ``domains`` pooled (``scored[name, domain]``: per-scene scores) by
    ``_better``, with its pooled totals; a tie keeps the earlier name (the simpler setting)."""
    best, best_t = None, None
    for name in names:
        t = totals([e for d in domains for e in scored[name, d]])
        if _better(t, best_t):
            best, best_t = name, t
    return best, best_t


def lodo(args, config) -> dict:
    """The leave-one-domain-out matrix (module docstring)."""
    names = list(SETTINGS)
    if args.only:
        names = [n for n in names if n in args.only.split("|")]
    tune, report = {}, {}
    order = [d for d in args.domains.split(",") if d] if args.splits else list(DOMAINS)   # order of filling --store
    for split in (args.splits or "tune,report").split(","):
        if split == "tune":
            tune = {(s, d): scores(args.tune, d, args.scenes, config, SETTINGS[s], args.cache, args.store, "tune")
                    for d in order if d in TUNABLE for s in names}
        else:
            report = {(s, d): scores(args.data, d, args.scenes, config, SETTINGS[s], args.cache, args.store, "report")
                      for d in order if d in DOMAINS for s in names}
        print(f"{split} seeds done", flush=True)
    if args.only or args.splits:
        return {}
    out = {"settings": {s: SETTINGS[s] for s in names}, "tune": {}, "held_out": {}}
    for s in names:
        out["tune"][s] = {d: totals(tune[s, d]) for d in TUNABLE}
    print("\nTune seeds (5000+), every setting:\n")
    print("| setting | " + " | ".join(f"{d} one region | {d} type-aware" for d in TUNABLE) + " |")
    print("|---|" + "---|---|" * len(TUNABLE))
    for s in names:
        row = out["tune"][s]
        print(f"| {s} | " + " | ".join(f"{row[d]['one_region']:.3f} | {row[d]['aware']:.3f}" for d in TUNABLE) + " |")
    print("\nLeave one domain out: chosen on the tune seeds of the other domains, measured on the held-out "
          "report seed\n")
    print("| held out | chosen | tune one region (others) | objects | one region off | chosen | type-aware off "
          "| chosen | baseline off | chosen |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for held in DOMAINS:
        best, best_t = choose_setting(tune, names, [d for d in TUNABLE if d != held])
        off, chosen = totals(report["off", held]), totals(report[best, held])
        out["held_out"][held] = {"chosen": best, "tune": best_t, "off": off, "report": chosen,
                                 "all": {s: totals(report[s, held]) for s in names}}
        print(f"| {held} | {best} | {best_t['one_region']:.3f} | {chosen['objects']} | {off['one_region']:.3f} | "
              f"{chosen['one_region']:.3f} | {off['aware']:.3f} | {chosen['aware']:.3f} | "
              f"{off['baseline_aware']:.3f} | {chosen['baseline_aware']:.3f} |")
    held = list(TUNABLE)
    chosen_set = sorted({out["held_out"][d]["chosen"] for d in held}, key=names.index)
    pick, _ = choose_setting(report, chosen_set, held)
    lo = totals([e for d in held for e in report[out["held_out"][d]["chosen"], d]])
    off_all = totals([e for d in held for e in report["off", d]])
    out["lodo_pooled"], out["off_pooled"], out["pick"] = lo, off_all, pick
    print(f"| four held out, pooled | | | {lo['objects']} | {off_all['one_region']:.3f} | {lo['one_region']:.3f} | "
          f"{off_all['aware']:.3f} | {lo['aware']:.3f} | {off_all['baseline_aware']:.3f} | "
          f"{lo['baseline_aware']:.3f} |")
    print(f"\nsettings chosen: {chosen_set}; best on the held-out domains overall: {pick}")
    print("\nEvery setting on the report seeds (for reference, nothing chosen on them):\n")
    print("| setting | " + " | ".join(f"{d} one region | {d} type-aware" for d in DOMAINS) + " |")
    print("|---|" + "---|---|" * len(DOMAINS))
    for s in names:
        row = {d: totals(report[s, d]) for d in DOMAINS}
        print(f"| {s} | " + " | ".join(f"{row[d]['one_region']:.3f} | {row[d]['aware']:.3f}" for d in DOMAINS) + " |")
    secs = [e["seconds_per_view"] for v in report.values() for e in v if e["seconds_per_view"]]
    out["ms_per_view"] = 1000.0 * float(np.mean(secs)) if secs else None
    print(f"\ncross-view step: {out['ms_per_view']:.0f} ms per view (wall, mean over the report runs)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="folder with one subfolder of scenes per domain "
                    "(with --lodo: the report seeds)")
    ap.add_argument("--tune", type=Path, help="with --lodo: the tune seeds' folder, one subfolder per domain")
    ap.add_argument("--lodo", action="store_true", help="the leave-one-domain-out choice among SETTINGS")
    ap.add_argument("--failures", action="store_true", help="list the objects without exactly one global region "
                    "under the configured default, and why (swallowed, split in a view, fragments of their own "
                    "beside one region, split across views)")
    ap.add_argument("--only", help="with --lodo: run only these settings ('|'-separated names; fills --store)")
    ap.add_argument("--splits", help="with --lodo: run only these splits in this order (tune,report; fills --store)")
    ap.add_argument("--domains", default=",".join(DOMAINS))
    ap.add_argument("--scenes", type=int, default=4, help="scenes per domain (the first ones)")
    ap.add_argument("--set", action="append", default=[], help="cross-view setting key=value (repeatable)")
    ap.add_argument("--given-poses", action="store_true", help="use the scenes' poses instead of registering")
    ap.add_argument("--cache", type=Path, help="cache folder for registration and per-view stages")
    ap.add_argument("--store", type=Path, help="folder of per-scene scores, reused by later runs")
    ap.add_argument("--no-before", action="store_true", help="skip the run without the step")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    config = make_config({"regions": "segment", "given_poses": args.given_poses})
    if args.failures:
        from collections import Counter

        from supportmap.pipeline import run_pipeline

        cfg = config.model_copy(deep=True)   # the configured default (segmentation.cross_view as it is)
        kinds: Counter = Counter()
        for domain in [d for d in args.domains.split(",") if d]:
            for scene in _scenes(args.data, domain, args.scenes):
                seq = read_sequence(scene)
                objects = json.loads((scene / "scene.json").read_text())["objects"]
                names = {int(o["id"]): o.get("name", "?") for o in objects}
                cache = args.cache / "data" / domain / scene.name if args.cache else None
                res = run_pipeline(seq, cfg, cache_dir=cache)
                for f in failures(seq, res, names):
                    structure = any(w in f["name"] for w in ("floor", "wall", "table", "shelf", "chair", "cupboard"))
                    kinds[domain, "structure" if structure else "prop", f["kind"]] += 1
                    print(domain, scene.name, f, flush=True)
        for key, n in sorted(kinds.items()):
            print(*key, n)
        return
    if args.lodo:
        if args.tune is None:
            ap.error("--lodo needs --tune (the tune seeds' folder)")
        report = lodo(args, config)
    else:
        settings = parse_settings(args.set)
        report = {"settings": dataclasses.asdict(CrossViewSettings.of(settings)), "given_poses": args.given_poses,
                  "domains": {}}
        rows = []
        for domain in [d for d in args.domains.split(",") if d]:
            before = None if args.no_before else totals(
                scores(args.data, domain, args.scenes, config, None, args.cache, args.store, "data"))
            recs = scores(args.data, domain, args.scenes, config, settings, args.cache, args.store, "data")
            after = totals(recs)
            report["domains"][domain] = {"before": before, "after": after,
                                         "ms_per_view": 1000.0 * float(np.mean([r["seconds_per_view"] for r in recs]))}
            rows.append((domain, before, after))
            print(f"{domain}: done", flush=True)
        print("\n| domain | scenes | objects | one region before | after | type-aware before | after "
              "| baseline before | after |")
        print("|---|---|---|---|---|---|---|---|---|")
        for domain, b, a in rows:
            fb = (lambda k: f"{b[k]:.3f}") if b else (lambda k: "-")
            print(f"| {domain} | {a['scenes']} | {a['objects']} | {fb('one_region')} | {a['one_region']:.3f} | "
                  f"{fb('aware')} | {a['aware']:.3f} | {fb('baseline_aware')} | {a['baseline_aware']:.3f} |")
        if rows:
            n = sum(a["objects"] for _, _, a in rows)
            sb = sum(b["single"] for _, b, _ in rows if b) / n if all(b for _, b, _ in rows) else float("nan")
            print(f"| all (object-weighted) | {sum(a['scenes'] for _, _, a in rows)} | {n} | {sb:.3f} | "
                  f"{sum(a['single'] for _, _, a in rows) / n:.3f} | | | | |")
            ms = float(np.mean([report["domains"][d]["ms_per_view"] for d, _, _ in rows]))
            print(f"\ncross-view step: {ms:.0f} ms per view (wall, mean over domains)")
    if args.out and report:
        args.out.write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
