"""Benchmark of the physics check (--verify physics) on generated scenes, with and without it.

    supportmap synth --out DIR --scenes 10 --views 10 --seed 9400
    .venv/bin/python tools/bench_physics.py --data DIR --regions labels segment --workers 2 --out bench.json
    (--first-check: the first model, check_support(robust=False), for the before/after comparison)

Per scene and region source (``labels`` = ground-truth regions, ``segment`` = supportmap's own
segmentation), the pipeline runs once without and once with the physics check (the per-view stages
cached between the two), and each result is scored as ``supportmap eval`` scores it
(supportmap/evaluation): type-aware support accuracy (rejected relations left out, as they leave
the graph), and the generator's own simulator replaying each order ("picked undisturbed", counted
over the targets whose true order is non-empty), beside the trivial baseline (every prop on the
table from below, every order empty). Relations the check added are judged against the scene's
physics ground truth (type-aware); cost is the check's CPU seconds per scene. The totals also count the
fragments the check joined into one body (from its warnings).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _config(regions: str, verify: bool, given_poses: bool, sets: tuple[str, ...] = ()):
    """The run's config; ``sets``: extra ``section.key=value`` settings (YAML values), e.g. segmentation.cross_view=false."""
    import yaml

    from supportmap.config import load_config

    over = {"segmentation": {"regions": regions}, "output": {"overlays": False, "report": False, "map": False},
            "verify": {"physics": verify}}
    if given_poses:
        over["pipeline"] = {"use_given_poses": True}
    for item in sets:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise SystemExit(f"--set {item!r}: expected section.key=value")
        over.setdefault(section, {})[name] = yaml.safe_load(value)
    return load_config(**over)


def _added(res, seq, truth_support, floor_ids=()) -> dict:
    """Relations the check added, judged against the ground truth: right (type-aware), wrong."""
    import numpy as np

    from supportmap.evaluation.metrics import majority_labels

    owner = majority_labels([np.asarray(r) for r in res.regions], [seq.views[i].labels for i in res.view_ids],
                            count_missing=False)
    true = {(int(a), int(b)): int(t) for a, b, t in truth_support}
    types = {"below": 1, "side": 2, "containment": 3}
    right = wrong = 0
    wrong_items = []
    for r in res.support["global"]:
        if r.get("physics") != "added":
            continue
        a, b = owner.get(int(r["supported"]), 0), owner.get(int(r["supporter"]), 0)
        b = 0 if b in floor_ids else b   # scene_truth writes the floor as 0
        if a != b and true.get((a, b)) == types[r["type"]]:
            right += 1
        else:
            wrong += 1
            wrong_items.append([a, b, r["type"], true.get((a, b))])
    return {"right": right, "wrong": wrong, "wrong_items": wrong_items}


def _first_check() -> None:
    """Make the pipeline's physics check the first one (check_support(robust=False): one hull per region's
    points, deep overlaps kept from colliding, no re-settle), to measure what the robust model changes."""
    import functools

    from supportmap.multiview import physics

    if not isinstance(physics.check_support, functools.partial):
        physics.check_support = functools.partial(physics.check_support, robust=False)


def bench_scene(scene: str, regions: str, given_poses: bool, cache: str | None, first: bool = False,
                sets: tuple[str, ...] = ()) -> dict:
    """Both runs of one scene, scored."""
    import dataclasses

    if first:
        _first_check()

    from supportmap.datasets.native import read_sequence
    from supportmap.evaluation.batch import memo_replay, nonempty_counts
    from supportmap.evaluation.order_metrics import physics_score
    from supportmap.evaluation.scene import evaluate_result, scene_truth
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(scene)
    truth = scene_truth(seq)
    replay = memo_replay()
    cache_dir = Path(cache) / f"{Path(scene).name}-{regions}" if cache else None
    out = {"scene": scene, "regions": regions}
    for verify in (False, True):
        res = run_pipeline(seq, _config(regions, verify, given_poses, sets), cache_dir=cache_dir)
        scored = dataclasses.replace(res, support={**res.support, "global": [
            r for r in res.support["global"] if r.get("physics") != "rejected"]})
        ev = evaluate_result(seq, scored, truth=truth)
        phys = nonempty_counts(physics_score(scene, ev["orders"], replay=replay), truth["must_remove"])
        row = {"support": ev["support"], "physics": phys, "order_score": ev["order_score"],
               "seconds": res.timings.get("total", 0.0)}
        if verify:
            row["check"] = res.support.get("physics", {})
            row["check_cpu"] = res.cpu_timings.get("physics", 0.0)
            row["check_wall"] = res.timings.get("physics", 0.0)
            row["added"] = _added(res, seq, truth["support"], set(truth["floor_ids"]))
            row["n_props"] = sum(r["class"] == "prop" for r in res.support["regions"])
            row["warnings"] = [w for w in res.warnings if w.startswith("physics")]
        else:
            base = physics_score(scene, {t: [] for t in ev["orders"]}, replay=replay)
            out["baseline_physics"] = nonempty_counts(base, truth["must_remove"])
        out["with" if verify else "without"] = row
    return out


def summarise(rows: list[dict]) -> dict:
    """Totals over scenes for one region source."""
    def ratio(a, b):
        return a / b if b else float("nan")

    out = {"n_scenes": len(rows)}
    for key in ("without", "with"):
        sup = [r[key]["support"] for r in rows]
        match = sum(s["counts"]["num_match"] for s in sup)
        out[key] = {
            "aware": ratio(sum(s["counts"]["correct_aware"] for s in sup), match),
            "agnostic": ratio(sum(s["counts"]["correct_agnostic"] for s in sup), match),
            "picked_nonempty": [sum(r[key]["physics"]["success_nonempty"] for r in rows),
                                sum(r[key]["physics"]["n_nonempty"] for r in rows)],
            "picked_all": [sum(r[key]["physics"]["success"] for r in rows), sum(r[key]["physics"]["n"] for r in rows)],
        }
        out[key]["picked_nonempty_rate"] = ratio(*out[key]["picked_nonempty"])
    out["baseline_aware"] = ratio(sum(r["without"]["support"]["baseline_counts"]["correct_aware"] for r in rows),
                                  sum(r["without"]["support"]["baseline_counts"]["num_match"] for r in rows))
    out["baseline_picked_nonempty"] = [sum(r["baseline_physics"]["success_nonempty"] for r in rows),
                                       sum(r["baseline_physics"]["n_nonempty"] for r in rows)]
    right = sum(r["with"]["added"]["right"] for r in rows)
    wrong = sum(r["with"]["added"]["wrong"] for r in rows)
    out["added"] = {"right": right, "wrong": wrong, "wrong_share": ratio(wrong, right + wrong)}
    verdicts: dict[str, int] = {}
    for r in rows:
        for v, n in r["with"]["check"].get("verdicts", {}).items():
            verdicts[v] = verdicts.get(v, 0) + n
    out["verdicts"] = verdicts
    out["unavailable"] = sum(not r["with"]["check"].get("available", False) for r in rows)
    out["repaired_orders"] = sum(r["with"]["check"].get("orders_repaired", 0) for r in rows)
    groups = [g for r in rows for w in r["with"].get("warnings", []) if "joined into one body" in w
              for g in re.findall(r"\[([0-9, ]+)\] as", w)]
    out["joined"] = {"bodies": len(groups), "fragments": sum(len(g.split(",")) for g in groups)}
    cpu = sorted(r["with"]["check_cpu"] for r in rows)
    out["check_cpu_s"] = {"mean": sum(cpu) / len(cpu), "median": cpu[len(cpu) // 2], "max": cpu[-1]}
    out["check_wall_s_mean"] = sum(r["with"]["check_wall"] for r in rows) / len(rows)
    out["props_mean"] = sum(r["with"]["n_props"] for r in rows) / len(rows)
    return out


def markdown(summary: dict) -> str:
    """The with/without table of docs/physics.md."""
    lines = ["| regions | measure | without | with --verify physics | baseline |", "|---|---|---:|---:|---:|"]
    for regions, s in summary.items():
        w, v = s["without"], s["with"]
        lines.append(f"| {regions} | support, type-aware % | {100 * w['aware']:.1f} | {100 * v['aware']:.1f} | "
                     f"{100 * s['baseline_aware']:.1f} |")
        bn = s["baseline_picked_nonempty"]
        lines.append(f"| {regions} | picked undisturbed, targets with something to remove | "
                     f"{100 * w['picked_nonempty_rate']:.1f} ({w['picked_nonempty'][0]}/{w['picked_nonempty'][1]}) | "
                     f"{100 * v['picked_nonempty_rate']:.1f} ({v['picked_nonempty'][0]}/{v['picked_nonempty'][1]}) | "
                     f"{100 * bn[0] / max(bn[1], 1):.1f} ({bn[0]}/{bn[1]}) |")
        a = s["added"]
        lines.append(f"| {regions} | relations added by physics that are wrong | – | "
                     f"{a['wrong']}/{a['right'] + a['wrong']} | – |")
        lines.append(f"| {regions} | check CPU s per scene (mean / max; {s['props_mean']:.1f} props) | – | "
                     f"{s['check_cpu_s']['mean']:.2f} / {s['check_cpu_s']['max']:.2f} | – |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="folder of generated scenes (scene_000, ...)")
    ap.add_argument("--regions", nargs="+", default=["labels", "segment"], choices=["labels", "segment"])
    ap.add_argument("--given-poses", action="store_true", help="take poses.txt instead of registering")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None, help="per-view stage cache folder (reused between runs)")
    ap.add_argument("--out", default=None, help="write per-scene rows and totals as JSON here")
    ap.add_argument("--markdown", default=None, help="write the with/without table here")
    ap.add_argument("--first-check", action="store_true",
                    help="run the first physics check (check_support robust=False) instead of the robust one")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config setting for both runs (repeatable), e.g. segmentation.cross_view=false")
    args = ap.parse_args(argv)
    scenes = sorted(str(p) for p in Path(args.data).iterdir() if (p / "scene.json").is_file())
    t0 = time.perf_counter()
    jobs = [(s, r) for r in args.regions for s in scenes]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(bench_scene, [s for s, _ in jobs], [r for _, r in jobs],
                             [args.given_poses] * len(jobs), [args.cache] * len(jobs),
                             [args.first_check] * len(jobs), [tuple(args.set)] * len(jobs)))
    summary = {r: summarise([x for x in rows if x["regions"] == r]) for r in args.regions}
    table = markdown(summary)
    print(json.dumps(summary, indent=1))
    print(table)
    print(f"{len(scenes)} scenes, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1, default=str))
    if args.markdown:
        Path(args.markdown).write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
