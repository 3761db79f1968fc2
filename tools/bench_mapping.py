"""Benchmark region mapping (T_R) on generated circular scenes for each evidence kind.

Usage:
    .venv/bin/python tools/bench_mapping.py --out /tmp/bench_mapping --scenes 2 --views 12 [--seed 0]
    .venv/bin/python tools/bench_mapping.py --scene-dir SEQ [--scene-dir SEQ ...]

Per-view local labels are the ground-truth labels under a random permutation, so the
mapper cannot use the label values to link views. Reports, per evidence kind
(sift / geometric / both): the share of objects seen in two or more views that get
exactly one global region, pixel purity, and the time to build T_R (features
computed once per view inside, as the pipeline does).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.multiview.mapping import EVIDENCE
from supportmap.multiview.mapping_eval import mapping_scores, permute_labels
from supportmap.multiview.region_table import build_region_table


def perturb(pose: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    """A pose moved by a random translation of ``metres`` and rotation of ``degrees`` (registration error)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    step = rng.normal(size=3)
    out = pose.copy()
    out[:3, :3] = r @ pose[:3, :3]
    out[:3, 3] = pose[:3, 3] + metres * step / np.linalg.norm(step)
    return out


def bench_scene(root: Path, evidences: tuple[str, ...] = EVIDENCE, seed: int = 0,
                pose_noise: tuple[float, float] = (0.0, 0.0)) -> list[dict]:
    """Scores and seconds of build_region_table on one scene for each evidence kind."""
    seq = read_sequence(root)
    if pose_noise != (0.0, 0.0):
        rng = np.random.default_rng(seed)
        for v in seq.views[1:]:
            v.pose = perturb(v.pose, rng, *pose_noise)
    truth = [v.labels for v in seq.views]
    local = [permute_labels(t, seed + i)[0] for i, t in enumerate(truth)]
    rows = []
    for ev in evidences:
        t0 = time.perf_counter()
        table = build_region_table(seq.views, local, circular=seq.circular, evidence=ev)
        dt = time.perf_counter() - t0
        rows.append({"scene": root.name, "views": len(seq.views), "evidence": ev, "seconds": round(dt, 3),
                     **{k: round(v, 4) for k, v in mapping_scores(table, truth, local).items()}})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_mapping"))
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene-dir", type=Path, action="append", default=[])
    ap.add_argument("--evidence", default=",".join(EVIDENCE))
    ap.add_argument("--pose-noise", default="0,0", help="registration error to simulate: metres,degrees")
    args = ap.parse_args()
    noise = tuple(float(x) for x in args.pose_noise.split(","))
    scenes = list(args.scene_dir)
    if not scenes:
        from supportmap.datasets.synthetic import generate_sequence, scene_seed

        for i in range(args.scenes):
            out = args.out / f"scene_{i:03d}"
            if not (out / "camera.json").is_file():
                generate_sequence(out, seed=scene_seed(args.seed, i), n_views=args.views)
            scenes.append(out)
    rows = []
    for root in scenes:
        rows += bench_scene(root, tuple(args.evidence.split(",")), args.seed, noise)
        for r in rows[-len(args.evidence.split(",")):]:
            print(json.dumps(r))
    print("mean over scenes:")
    for ev in args.evidence.split(","):
        sel = [r for r in rows if r["evidence"] == ev]
        print(f"  {ev:10s} unique {np.mean([r['unique_rate'] for r in sel]):.3f}  "
              f"purity {np.mean([r['purity'] for r in sel]):.3f}  "
              f"seconds {np.mean([r['seconds'] for r in sel]):.2f}")


if __name__ == "__main__":
    main()
