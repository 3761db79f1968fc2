"""Train the segmentation merge classifier on generated scenes and ship it as an .npz.

    .venv/bin/python tools/train_segmentation.py --data DIR [--out inference/models/segmentation_merge.npz]
    .venv/bin/python tools/train_segmentation.py --generate 40 --views 2 --seed 100
    .venv/bin/python tools/train_segmentation.py --lodo ROOT --out-dir MODELS [--set chroma=0]

--lodo ROOT: ROOT/<domain>/ holds each tunable domain's scenes at its tune seed (docs/domains.md,
`supportmap synth --domain <domain> --seed <5000 + 100 k>`); writes MODELS/<domain>.npz trained on
every other domain (leave-one-domain-out) and MODELS/all.npz trained on all of them (for mixed,
base and real frames). bench_segmentation.py --domains ... --lodo MODELS scores them.

The shipped model: scenes of generate_dataset(out, 16, 2, seed=100) and
generate_dataset(out, 24, 2, seed=200) in one folder, then --data that --seed 100.

DIR holds native scene folders with labels (e.g. from `generate_dataset`). The
scenes used for training must not be the ones measured by bench_segmentation.py
(use another --seed there). Training is deterministic for a given --seed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from supportmap.datasets.native import read_sequence
from supportmap.inference.merge import LEGACY_FEATURES, MODEL_PATH, fit_merge_classifier, gbt_probability, save_merge_model
from supportmap.inference.segmentation import merge_training_pairs

from scenes import add_scene_arguments, keyword_settings, scene_dirs, scene_root


def domain_pairs(root: Path, kwargs: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Pair features and labels of every labelled view, per domain folder of ``root``."""
    out = {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        seqs = [read_sequence(p) for p in scene_dirs(d)]
        pairs = [merge_training_pairs(v, **kwargs) for s in seqs for v in s.views if v.labels is not None]
        out[d.name] = (np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs]))
    return out


def train_lodo(root: Path, out_dir: Path, seed: int, kwargs: dict, loud: bool = False,
               extra: Path | None = None, n_features: int | None = None) -> None:
    """MODELS/<domain>.npz without that domain's scenes, MODELS/all.npz with every domain's."""
    pairs = domain_pairs(root, kwargs)
    more = domain_pairs(extra, kwargs) if extra is not None else {}  # never held out (e.g. base scenes)
    for held in [*pairs, None]:
        use = [d for d in pairs if d != held]
        X = np.concatenate([pairs[d][0] for d in use] + [m[0] for m in more.values()])
        y = np.concatenate([pairs[d][1] for d in use] + [m[1] for m in more.values()])
        model = fit_merge_classifier(X[:, :n_features], y, seed=seed, dull_colors=True, loud_colors=loud)
        path = save_merge_model(model, out_dir / f"{held or 'all'}.npz")
        use += list(more)
        print(f"{path.name}: trained on {', '.join(use)}: {X.shape[0]} pairs ({y.mean():.2f} same object)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(ap, seed=100, views=2, data="folder of labelled native scene folders",
                        seed_help="generation and training seed")
    ap.add_argument("--out", type=Path, default=MODEL_PATH)
    ap.add_argument("--lodo", type=Path, default=None, help="folder of domain folders (tune seeds)")
    ap.add_argument("--out-dir", type=Path, default=None, help="--lodo: where the models go")
    ap.add_argument("--extra", type=Path, default=None,
                    help="--lodo: folder of domain folders always trained on (e.g. base scenes)")
    ap.add_argument("--loud-colors", action="store_true",
                    help="add same-object pairs with different-object colour differences (fit_merge_classifier)")
    ap.add_argument("--legacy-features", action="store_true",
                    help="--lodo: train on the first 17 features only (those of models before the geometric ones)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a merge_training_pairs keyword argument (repeatable), e.g. chroma=0")
    args = ap.parse_args()
    kwargs = keyword_settings(args.set)
    if args.lodo is not None:
        train_lodo(args.lodo, args.out_dir or ap.error("--lodo needs --out-dir"), args.seed, kwargs,
                   args.loud_colors, args.extra, len(LEGACY_FEATURES) if args.legacy_features else None)
        return

    root = scene_root(args, "train_seg_")
    if root is None:
        ap.error("give --data or --generate")
    seqs = [read_sequence(p) for p in scene_dirs(root)]
    # the steps of train_merge_model, kept apart to report the training accuracy
    pairs = [merge_training_pairs(v, **kwargs) for s in seqs for v in s.views if v.labels is not None]
    X = np.concatenate([p[0] for p in pairs])
    y = np.concatenate([p[1] for p in pairs])
    model = fit_merge_classifier(X, y, seed=args.seed, dull_colors=True, loud_colors=args.loud_colors)
    save_merge_model(model, args.out)
    acc = float(np.mean((gbt_probability(model, X) > 0.5) == y))
    print(f"{len(seqs)} scenes, {X.shape[0]} segment pairs ({y.mean():.2f} same object), "
          f"training accuracy {acc:.3f}; wrote {args.out}")


if __name__ == "__main__":
    main()
