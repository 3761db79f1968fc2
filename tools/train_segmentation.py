"""Train the segmentation merge classifier on generated scenes and ship it as an .npz.

    .venv/bin/python tools/train_segmentation.py --data DIR [--out inference/models/segmentation_merge.npz]
    .venv/bin/python tools/train_segmentation.py --generate 40 --views 2 --seed 100

The shipped model: scenes of generate_dataset(out, 16, 2, seed=100) and
generate_dataset(out, 24, 2, seed=200) in one folder, then --data that --seed 100.

DIR holds native scene folders with labels (e.g. from `generate_dataset`). The
scenes used for training must not be the ones measured by bench_segmentation.py
(use another --seed there). Training is deterministic for a given --seed.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.inference.merge import MODEL_PATH, fit_merge_classifier, gbt_probability, save_merge_model
from supportmap.inference.segmentation import merge_training_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="folder of labelled native scene folders")
    ap.add_argument("--generate", type=int, default=0, help="generate this many scenes instead of --data")
    ap.add_argument("--views", type=int, default=2, help="generated scenes: views per scene")
    ap.add_argument("--seed", type=int, default=100, help="generation and training seed")
    ap.add_argument("--out", type=Path, default=MODEL_PATH)
    args = ap.parse_args()

    root = args.data
    if args.generate:
        from supportmap.datasets.synthetic import generate_dataset

        root = Path(tempfile.mkdtemp(prefix="train_seg_"))
        generate_dataset(root, args.generate, args.views, args.seed, frontal=False, workers=1)
    if root is None:
        ap.error("give --data or --generate")
    seqs = [read_sequence(p.parent) for p in sorted(root.glob("*/camera.json"))]
    # the steps of train_merge_model, kept apart to report the training accuracy
    pairs = [merge_training_pairs(v) for s in seqs for v in s.views if v.labels is not None]
    X = np.concatenate([p[0] for p in pairs])
    y = np.concatenate([p[1] for p in pairs])
    model = fit_merge_classifier(X, y, seed=args.seed, dull_colors=True)
    save_merge_model(model, args.out)
    acc = float(np.mean((gbt_probability(model, X) > 0.5) == y))
    print(f"{len(seqs)} scenes, {X.shape[0]} segment pairs ({y.mean():.2f} same object), "
          f"training accuracy {acc:.3f}; wrote {args.out}")


if __name__ == "__main__":
    main()
