"""Active perception: support and orders against the number of views, views chosen by next-view, at random, evenly.

    .venv/bin/python tools/bench_next_view.py [--data ROOT] [--json b.json] [--plot docs/next_view.png]
    .venv/bin/python tools/bench_next_view.py --tune --data ROOT          # the tuning sets instead
    .venv/bin/python tools/bench_next_view.py --sets printed:6000 --scenes 6 [--steps 5] [--draws 5] [--workers 2]
    .venv/bin/python tools/bench_next_view.py --combine a.json b.json --json ab.json --plot ab.png

The scene sets follow docs/domains.md: by default the reporting sets (``REPORT_SETS``: base at 6500 and
printed at 6000, 6 scenes each), never used to choose anything; ``--tune`` runs the tuning sets
(``TUNE_SETS``: base at 5500 and geometry at 5100) that next-view's weights are chosen on. So printed is
a domain held out of tuning and base is reported on seeds apart from its tuning ones. A set ``D:S`` is
read from ``ROOT/D_S`` (``supportmap synth --domain D --seed S --views 16``), generated there when
missing (in a temporary folder without ``--data``).

Every scene is a ring of 16 views. Each policy starts from view 0 and adds views one at a time:

- next-view: the best of the ring's other views by ``multiview.next_view`` (no target: every prop), scored
  from the result of the views so far with their depth (the ``--seq`` of ``supportmap next-view``);
- random: a random order of the other views (the mean of ``--draws`` draws);
- even: k views evenly spaced around the ring (not incremental: the reference a fixed capture plan gives).

After each step the pipeline runs on the chosen views with ground-truth regions and given poses (view choice
isolated from segmentation and registration) and is scored against scene.json: type-aware support accuracy
(Silberman et al.), the targets with something to remove picked with nothing else disturbed when their order
is replayed in the generator's simulator, and the props hidden from the first view that the result finds
(a region whose majority object is that prop). All 16 views are the ceiling; the trivial baselines (every
prop on the table for support, every order empty for picking) are given beside.
``--regions segment`` runs the pipeline's own segmentation instead of ground-truth regions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np


SETTINGS = {"output": {"map": False, "overlays": False, "report": False},
            "segmentation": {"regions": "labels"}, "pipeline": {"use_given_poses": True}}
REPORT_SETS = (("base", 6500), ("printed", 6000))   # docs/domains.md's reporting seeds: never tuned on
TUNE_SETS = (("base", 5500), ("geometry", 5100))    # the tuning seeds next-view's weights are chosen on


def parse_sets(text: str) -> list[tuple[str, int]]:
    """``base:6500,printed:6000`` as [(domain, dataset seed), ...]."""
    out = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        domain, sep, seed = item.partition(":")
        if not sep or not seed.strip().lstrip("-").isdigit():
            raise SystemExit(f"--sets {item!r}: expected DOMAIN:SEED, e.g. printed:6000")
        out.append((domain.strip(), int(seed)))
    return out


def even_views(n_views: int, k: int) -> list[int]:
    """``k`` views evenly spaced around a ring of ``n_views``, starting at view 0."""
    return sorted({int(round(i * n_views / k)) % n_views for i in range(k)})


class SceneBench:
    """One scene: the pipeline on a set of views, scored (memoised by the set)."""

    def __init__(self, scene: Path, regions: str = "labels") -> None:
        from supportmap.config import load_config
        from supportmap.datasets.native import read_sequence
        from supportmap.evaluation.batch import memo_replay
        from supportmap.evaluation.scene import scene_truth, visible_objects

        self.scene = Path(scene)
        self.seq = read_sequence(scene)
        self.truth = scene_truth(self.seq)
        self.config = load_config(None, **{**SETTINGS, "segmentation": {"regions": regions}})
        self.replay = memo_replay()
        props = {i for i, c in self.truth["classes"].items() if c == "prop"}
        self.hidden = sorted(props - visible_objects(self.seq, 0))   # props the first view does not show
        self.nonempty = {t: v for t, v in self.truth["must_remove"].items() if v}
        self.results: dict[tuple[int, ...], object] = {}
        self.scores: dict[tuple[int, ...], dict] = {}
        self.ranking_seconds: list[float] = []

    def result(self, views: list[int]):
        """The pipeline's result on ``views`` (sorted)."""
        from supportmap.pipeline import run_pipeline

        key = tuple(sorted(views))
        if key not in self.results:
            self.results[key] = run_pipeline(self.seq, self.config, views=list(key))
        return self.results[key]

    def score(self, views: list[int]) -> dict:
        """Support accuracy counts, replayed orders of the targets with something to remove, hidden props found."""
        from supportmap.evaluation import metrics as m
        from supportmap.evaluation.order_metrics import physics_score
        from supportmap.evaluation.scene import pred_relations, predicted_orders, region_classes, support_scores

        key = tuple(sorted(views))
        if key in self.scores:
            return self.scores[key]
        res = self.result(list(key))
        gt = [self.seq.views[i].labels for i in res.view_ids]
        pred = [np.asarray(r) for r in res.regions]
        owner = m.majority_labels(pred, gt, count_missing=False)
        ov = m.region_overlap(pred, gt)
        areas = {int(r): int(a) for r, a in zip(ov.gt_ids, ov.gt_area)}
        relations = pred_relations(res.support.get("global", []))
        sup = support_scores(gt, pred, self.truth, relations, region_classes(res.support))
        orders = predicted_orders(res.orders, relations, owner, areas, self.nonempty)
        phys = physics_score(self.scene, orders, replay=self.replay)
        found = set(owner.values())
        out = {"views": list(key), "aware_correct": sup["counts"]["correct_aware"], "matched": sup["counts"]["num_match"],
               "aware_correct_baseline": sup["baseline_counts"]["correct_aware"],
               "picked": phys["success"], "nonempty": phys["n"],
               "hidden_found": sum(h in found for h in self.hidden), "hidden": len(self.hidden)}
        self.scores[key] = out
        return out

    def next_best(self, views: list[int]) -> int:
        """The ring view that next-view ranks first for the result of ``views``."""
        from supportmap.multiview.next_view import next_view

        res = self.result(views)
        depth = [dataclasses.replace(self.seq.views[i], pose=p, labels=None) for i, p in zip(res.view_ids, res.poses)]
        others = [i for i in range(len(self.seq)) if i not in views]
        t0 = time.perf_counter()
        ranking, _, _ = next_view(res.support, res.orders, res.poses, [self.seq.views[i].pose for i in others],
                                  self.seq.views[0].intrinsics, depth_views=depth)
        self.ranking_seconds.append(time.perf_counter() - t0)
        return others[ranking[0].candidate]


def bench_scene(scene: str, steps: int, draws: int, seed: int, regions: str = "labels",
                reuse: dict | None = None) -> dict:
    """Every policy's scores for k = 1..steps views of one scene, and all views.

    ``reuse``: this scene's record from an earlier run with the same steps, draws and regions; its random, even
    and all-view curves are taken as they are (they do not depend on next-view) and only next-view runs.
    """
    from supportmap.evaluation.order_metrics import physics_score

    t0 = time.process_time()
    b = SceneBench(Path(scene), regions)
    n = len(b.seq)
    chosen = [0]
    curves: dict[str, list] = {"next_view": [b.score(chosen)]}
    while len(chosen) < steps:
        chosen = chosen + [b.next_best(chosen)]
        curves["next_view"].append(b.score(chosen))
    if reuse is not None:
        curves.update({p: reuse["curves"][p] for p in ("random", "even", "all")})
        empty = {"success": reuse["picked_empty"], "n": reuse["nonempty"]}
    else:
        rng = np.random.default_rng(seed)
        curves["random"] = []
        for _ in range(draws):
            perm = [0] + [int(x) for x in rng.permutation(np.arange(1, n))]
            curves["random"].append([b.score(perm[:k]) for k in range(1, steps + 1)])
        curves["even"] = [b.score(even_views(n, k)) for k in range(1, steps + 1)]
        curves["all"] = b.score(list(range(n)))
        # the trivial order: nothing removed before the target
        empty = physics_score(b.scene, {t: [] for t in b.nonempty}, replay=b.replay)
    return {"picked_empty": empty["success"], "nonempty": empty["n"],"scene": Path(scene).name, "n_views": n, "curves": curves, "next_view_order": chosen,
            "ranking_seconds": float(np.mean(b.ranking_seconds)) if b.ranking_seconds else 0.0,
            "cpu_seconds": time.process_time() - t0}


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def _totals(rows: list[dict]) -> dict:
    """Accuracy, picked-undisturbed rate and hidden-found rate over the scenes of one (policy, k)."""
    s = {k: sum(r.get(k, 0) for r in rows)
         for k in ("aware_correct", "aware_correct_baseline", "matched", "picked", "nonempty", "hidden_found", "hidden")}
    return {"aware": _ratio(s["aware_correct"], s["matched"]), "picked": _ratio(s["picked"], s["nonempty"]),
            "aware_baseline": _ratio(s["aware_correct_baseline"], s["matched"]),
            "hidden_found": _ratio(s["hidden_found"], s["hidden"]),
            **{f"n_{k}": v for k, v in s.items()}}   # the counts beside the rates


def summarise(per_scene: list[dict], steps: int, draws: int) -> dict:
    """Per policy and number of views the totals over scenes (random: the mean over draws of each draw's totals)."""
    table: dict[str, list] = {"next_view": [], "random": [], "even": []}
    for k in range(steps):
        table["next_view"].append(_totals([s["curves"]["next_view"][k] for s in per_scene]))
        table["even"].append(_totals([s["curves"]["even"][k] for s in per_scene]))
        per_draw = [_totals([s["curves"]["random"][d][k] for s in per_scene]) for d in range(draws)]
        table["random"].append({m: float(np.nanmean([p[m] for p in per_draw])) for m in per_draw[0]})
    table["all"] = _totals([s["curves"]["all"] for s in per_scene])
    n_targets = sum(s.get("nonempty", 0) for s in per_scene)
    table["empty_orders"] = {"picked": _ratio(sum(s.get("picked_empty", 0) for s in per_scene), n_targets),
                             "n_picked": sum(s.get("picked_empty", 0) for s in per_scene), "n_nonempty": n_targets}
    out = {"table": table, "views": list(range(1, steps + 1))}
    if steps >= 3:
        nv, rnd, full = table["next_view"][2]["picked"], table["random"][2]["picked"], table["all"]["picked"]
        out["targets"] = {"gap_closed_at_3": _ratio(nv - rnd, full - rnd) if full != rnd else float("nan"),
                          "gap_closed_at_3_ok": bool(full == rnd or nv - rnd >= 0.5 * (full - rnd))}
        if steps >= 5:
            out["targets"]["next_view_3_vs_even_5"] = [nv, table["even"][4]["picked"]]
            out["targets"]["next_view_3_not_below_even_5_ok"] = bool(nv >= table["even"][4]["picked"])
    return out


def markdown(summary: dict) -> str:
    """The table of docs/next_view.md."""
    t = summary["table"]
    pct = lambda x: "–" if x != x else f"{100 * x:.1f}"  # noqa: E731
    lines = ["| views | support aware: next-view / random / even | picked undisturbed: next-view / random / even "
             "| hidden found: next-view / random / even |", "|---|---|---|---|"]
    for k, v in enumerate(summary["views"]):
        cells = [" / ".join(pct(t[p][k][m]) for p in ("next_view", "random", "even"))
                 for m in ("aware", "picked", "hidden_found")]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    a = t["all"]
    lines.append(f"| all 16 | {pct(a['aware'])} | {pct(a['picked'])} ({a['n_picked']}/{a['n_nonempty']}) "
                 f"| {pct(a['hidden_found'])} ({a['n_hidden_found']}/{a['n_hidden']}) |")
    e = t.get("empty_orders")
    if e:
        lines.append(f"| trivial (all views) | {pct(a['aware_baseline'])} (every prop on the table) | "
                     f"{pct(e['picked'])} ({e['n_picked']}/{e['n_nonempty']}, every order empty) | – |")
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    """Three panels (support, picked undisturbed, hidden found) against the number of views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, ks = summary["table"], summary["views"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (m, title) in zip(axes, (("aware", "support accuracy, type-aware"),
                                     ("picked", "targets with something to remove\npicked undisturbed"),
                                     ("hidden_found", "props hidden from view 0, found"))):
        for p, style in (("next_view", "o-"), ("random", "s--"), ("even", "^:")):
            ax.plot(ks, [100 * t[p][k][m] for k in range(len(ks))], style, label=p.replace("_", "-"))
        ax.axhline(100 * t["all"][m], color="grey", lw=1, label="all 16 views")
        base = {"aware": t["all"].get("aware_baseline"), "picked": t.get("empty_orders", {}).get("picked")}.get(m)
        if base is not None and base == base:
            ax.axhline(100 * base, color="grey", lw=1, ls=":", label="trivial baseline")
        ax.set_xlabel("views")
        ax.set_title(title, fontsize=10)
        ax.set_xticks(ks)
        ax.set_ylabel("%")
    axes[1].legend(fontsize=8)
    if summary.get("sets"):
        fig.suptitle("scenes: " + ", ".join(f"{d} seed {k}" for d, k in summary["sets"]), fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def run_set(root: Path | None, domain: str, seed: int, args: argparse.Namespace) -> dict:
    """One scene set: its folder (generated when missing), every scene benched, summarised."""
    t0 = time.perf_counter()
    tmp = None
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_next_view_")
        data = Path(tmp.name)
    else:
        data = Path(root) / f"{domain}_{seed}"
    scenes = sorted(str(p) for p in data.glob("scene_*") if (p / "camera.json").is_file())
    if not scenes:
        subprocess.run([sys.executable, "-m", "supportmap.cli", "-q", "synth", "--out", str(data), "--scenes",
                        str(args.scenes), "--views", str(args.views), "--seed", str(seed), "--domain", domain,
                        "--templates", "0", "--workers", str(args.workers)], check=True)
        scenes = sorted(str(p) for p in data.glob("scene_*") if (p / "camera.json").is_file())
    scenes = scenes[:args.scenes]
    earlier = {}
    for f in args.reuse or []:
        r = json.loads(Path(f).read_text())
        if r.get("regions", "labels") != args.regions:
            raise SystemExit(f"--reuse {f}: a run with --regions {r.get('regions', 'labels')}, not {args.regions}")
        for run in r.get("runs", [r]):
            if (run.get("domain", "base"), run["seed"]) == (domain, seed):
                earlier.update({s["scene"]: s for s in run["per_scene"]
                                if len(s["curves"]["even"]) == args.steps and len(s["curves"]["random"]) == args.draws})
    reuse = [earlier.get(Path(sc).name) for sc in scenes]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        per_scene = list(pool.map(bench_scene, scenes, [args.steps] * len(scenes), [args.draws] * len(scenes),
                                  [seed + i for i in range(len(scenes))], [args.regions] * len(scenes), reuse))
    if tmp is not None:
        tmp.cleanup()
    print(f"{domain} seed {seed}: {len(scenes)} scenes, {time.perf_counter() - t0:.0f} s wall, "
          f"{sum(s['cpu_seconds'] for s in per_scene):.0f} CPU s in the scene workers", flush=True)
    return {"domain": domain, "seed": seed, "per_scene": per_scene,
            "ranking_seconds_mean": float(np.mean([s["ranking_seconds"] for s in per_scene])),
            "cpu_seconds_scenes": sum(s["cpu_seconds"] for s in per_scene),
            "wall_seconds": time.perf_counter() - t0, "summary": summarise(per_scene, args.steps, args.draws)}


def combine(runs: list[dict], args: argparse.Namespace) -> dict:
    """The scenes of several sets summarised together, with each set's own summary beside."""
    per_scene = [dict(s, scene=f"{r.get('domain', 'base')}_{r['seed']}/{s['scene']}") for r in runs for s in r["per_scene"]]
    summary = summarise(per_scene, args.steps, args.draws)
    summary.update({"command": " ".join(sys.argv), "regions": args.regions,
                    "sets": [[r.get("domain", "base"), r["seed"]] for r in runs],
                    "per_set": [{"domain": r.get("domain", "base"), "seed": r["seed"],
                                 **summarise(r["per_scene"], args.steps, args.draws)} for r in runs],
                    "scenes": [s["scene"] for s in per_scene], "per_scene": per_scene,
                    "cpu_seconds_scenes": sum(r.get("cpu_seconds_scenes", 0.0) for r in runs),
                    "ranking_seconds_mean": float(np.mean([r.get("ranking_seconds_mean", 0.0) for r in runs]))})
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="folder holding a DOMAIN_SEED folder of scenes per set (scene_* of "
                    "`supportmap synth --views 16`), generated there when missing (default: a temporary folder)")
    ap.add_argument("--sets", type=parse_sets, default=None,
                    help="DOMAIN:SEED,... (default: " + ",".join(f"{d}:{k}" for d, k in REPORT_SETS) + ")")
    ap.add_argument("--tune", action="store_true",
                    help="the tuning sets " + ",".join(f"{d}:{k}" for d, k in TUNE_SETS) + " instead")
    ap.add_argument("--scenes", type=int, default=6, help="scenes per set")
    ap.add_argument("--views", type=int, default=16, help="ring views per generated scene")
    ap.add_argument("--regions", default="labels", choices=("labels", "segment"),
                    help="ground-truth regions (view choice isolated) or the pipeline's own segmentation")
    ap.add_argument("--steps", type=int, default=5, help="views added up to this many")
    ap.add_argument("--draws", type=int, default=5, help="random draws")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write the numbers here")
    ap.add_argument("--plot", type=Path, help="write the figure here (PNG)")
    ap.add_argument("--combine", type=Path, nargs="+", help="summarise the scenes of earlier --json files together")
    ap.add_argument("--reuse", type=Path, nargs="+", help="earlier --json files: their random, even and all-view "
                    "curves of the same scenes are kept and only next-view runs (they do not depend on it)")
    args = ap.parse_args()
    if args.combine:
        runs = []
        for f in args.combine:
            r = json.loads(Path(f).read_text())
            runs += r["runs"] if "runs" in r else [r]
        _report(combine(runs, args), args)
        return
    sets = args.sets or (list(TUNE_SETS) if args.tune else list(REPORT_SETS))
    split = "tune" if args.tune else "report"
    for domain, seed in sets:
        if (6000 <= seed < 7000) != (split == "report"):
            print(f"note: {domain} seed {seed} is not a {split} seed of docs/domains.md", file=sys.stderr)
    t0 = time.perf_counter()
    runs = [run_set(args.data, d, k, args) for d, k in sets]
    summary = combine(runs, args)
    summary.update({"split": split, "wall_seconds": time.perf_counter() - t0,
                    "runs": [{k: v for k, v in r.items() if k != "summary"} for r in runs]})
    summary.pop("per_scene")   # each set's scenes are under "runs"
    _report(summary, args)


def _report(summary: dict, args: argparse.Namespace) -> None:
    """Print the table and the targets; write the JSON and the figure when asked."""
    for part in summary.get("per_set", []):
        print(f"{part['domain']} seed {part['seed']}: {json.dumps(part.get('targets', {}))}")
    print(markdown(summary))
    print(json.dumps(summary.get("targets", {})))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1, default=float) + "\n")
    if args.plot:
        plot(summary, args.plot)


if __name__ == "__main__":
    main()
