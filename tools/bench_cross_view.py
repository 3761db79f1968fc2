"""Measure segmentation across views: objects with exactly one global region, with and without the step.

    .venv/bin/python tools/bench_cross_view.py --data ROOT [--domains printed,geometry] [--scenes 4] \
        [--set cut=1] [--given-poses] [--cache DIR] [--out result.json]

ROOT holds one folder per generator domain (``supportmap synth --domain D --out ROOT/D``, docs/domains.md).
Every scene runs through the pipeline twice with its own segmentation (``--regions segment``): as it is,
and with ``multiview.cross_view.consistent_segments`` inserted after the per-view segmentation and before
the region table (the per-view stage is wrapped here, ``supportmap/pipeline.py`` is not edited). The
support relations of each view are inferred again on the new regions, as the pipeline will do.

Scores (``evaluation.scene.evaluate_result``, as ``supportmap evaluate``): "one region", the share of the
objects seen in two or more views that exactly one global region is assigned to (pooled over scenes:
``mapping.single`` weighted by the scene's object count); type-aware support accuracy and the trivial
baseline beside it (Silberman totals, ``evaluation.batch``); the step's wall time per view.
With --cache, registration and per-view stages are stored there and reused by both runs and later runs.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from supportmap import pipeline
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import StructureClass, View
from supportmap.evaluation.batch import _support_totals, make_config
from supportmap.evaluation.scene import evaluate_result, scene_truth
from supportmap.multiview.cross_view import CrossViewSettings, consistent_segments

DOMAINS = ("printed", "geometry", "sparse", "stereo", "mixed")


def view_support(view: View, labels: np.ndarray, config) -> tuple[dict, list]:
    """Structure classes and support relations (local ids) of one view's regions, as ``pipeline.compute_view``."""
    up = view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    infer_view_support = pipeline._stage("supportmap.inference.support", "infer_view_support")
    model, structure_model = pipeline._stage("supportmap.inference.support", "load_models")(config.inference.models)
    vs = infer_view_support(dataclasses.replace(view, labels=None), labels, method=config.inference.method, up=up,
                            model=model, structure_model=structure_model, max_points=config.inference.max_points)
    return {int(k): StructureClass(c).value for k, c in vs.classes.items()}, sorted(set(vs.relations))


@contextlib.contextmanager
def cross_view_step(settings: CrossViewSettings, seconds: list[float]) -> Iterator[None]:
    """The pipeline with ``consistent_segments`` between the per-view labels and the region table."""
    original = pipeline._per_view

    def per_view(vws, ids, config, cache, tick):
        labels, _, _ = original(vws, ids, config, cache, tick)
        t0 = time.perf_counter()
        labels = consistent_segments(vws, labels, settings)
        seconds.append((time.perf_counter() - t0) / max(len(vws), 1))
        out = [view_support(v, lab, config) for v, lab in zip(vws, labels)]
        return labels, [o[0] for o in out], [o[1] for o in out]

    pipeline._per_view = per_view
    try:
        yield
    finally:
        pipeline._per_view = original


def score_scene(scene: Path, config, settings: CrossViewSettings | None, cache: Path | None,
                seconds: list[float]) -> dict:
    """One scene's evaluation (``evaluate_result``), with the step when ``settings`` is given."""
    seq = read_sequence(scene)
    truth = scene_truth(seq)
    step = cross_view_step(settings, seconds) if settings is not None else contextlib.nullcontext()
    with step:
        res = pipeline.run_pipeline(seq, config, cache_dir=cache)
    return evaluate_result(seq, res, truth=truth)


def totals(evals: list[dict]) -> dict:
    """Pooled one-region share, support accuracy and baseline over scenes."""
    n = sum(e["mapping"]["n_objects"] for e in evals)
    single = sum(e["mapping"]["single"] * e["mapping"]["n_objects"] for e in evals if e["mapping"]["n_objects"])
    sup = _support_totals(evals)
    return {"scenes": len(evals), "objects": n, "one_region": single / n if n else float("nan"),
            "aware": sup["aware"], "baseline_aware": sup["baseline_aware"], "agnostic": sup["agnostic"]}


def parse_settings(items: list[str]) -> dict:
    """``key=value`` pairs as CrossViewSettings fields (numbers)."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = float(value) if "." in value or "e" in value else int(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="folder with one subfolder of scenes per domain")
    ap.add_argument("--domains", default=",".join(DOMAINS))
    ap.add_argument("--scenes", type=int, default=4, help="scenes per domain (the first ones)")
    ap.add_argument("--set", action="append", default=[], help="cross-view setting key=value (repeatable)")
    ap.add_argument("--given-poses", action="store_true", help="use the scenes' poses instead of registering")
    ap.add_argument("--cache", type=Path, help="cache folder for registration and per-view stages")
    ap.add_argument("--no-before", action="store_true", help="skip the run without the step")
    ap.add_argument("--before", type=Path, help="take the runs without the step from this earlier --out file")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    settings = CrossViewSettings.of(parse_settings(args.set))
    earlier = json.loads(args.before.read_text())["domains"] if args.before else {}
    config = make_config({"regions": "segment", "given_poses": args.given_poses})
    rows, report = [], {"settings": dataclasses.asdict(settings), "given_poses": args.given_poses, "domains": {}}
    seconds: list[float] = []
    for domain in [d for d in args.domains.split(",") if d]:
        scenes = sorted(p.parent for p in (args.data / domain).glob("*/camera.json"))[:args.scenes]
        before, after = [], []
        for scene in scenes:
            cache = args.cache / domain / scene.name if args.cache else None
            if not (args.no_before or domain in earlier):
                before.append(score_scene(scene, config, None, cache, seconds=[]))
            after.append(score_scene(scene, config, settings, cache, seconds))
        b, a = (totals(before) if before else earlier.get(domain, {}).get("before")), totals(after)
        report["domains"][domain] = {"before": b, "after": a}
        rows.append((domain, a["scenes"], a["objects"], b, a))
        print(f"{domain}: done", flush=True)
    all_b = [r for r in rows if r[3]]
    print("\n| domain | scenes | objects | one region before | after | type-aware before | after "
          "| baseline before | after |")
    print("|---|---|---|---|---|---|---|---|---|")
    for domain, ns, no, b, a in rows:
        fb = (lambda k: f"{b[k]:.3f}") if b else (lambda k: "-")
        print(f"| {domain} | {ns} | {no} | {fb('one_region')} | {a['one_region']:.3f} | {fb('aware')} | "
              f"{a['aware']:.3f} | {fb('baseline_aware')} | {a['baseline_aware']:.3f} |")
    if rows:
        n = sum(r[2] for r in rows)
        pool = lambda key, k: sum(r[key][k] * r[2] for r in rows if r[key]) / n  # noqa: E731
        print(f"| all (object-weighted) | {sum(r[1] for r in rows)} | {n} | "
              f"{pool(3, 'one_region') if all_b else float('nan'):.3f} | {pool(4, 'one_region'):.3f} | | | | |")
    ms = 1000.0 * float(np.mean(seconds)) if seconds else float("nan")
    print(f"\ncross-view step: {ms:.0f} ms per view (wall, mean over scenes)")
    report["ms_per_view"] = ms
    if args.out:
        args.out.write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
