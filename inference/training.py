"""Training of the structure-class and support classifiers on generated scenes (deterministic).

``supportmap train`` calls ``train_models``; the fits themselves are ``structure.train_structure``,
``hierarchical.train_support_mlp`` and ``fit_depth_logistic`` (f_depth's beta_1, beta_2 of eq. 2.2).
Heavy imports (scikit-learn, the feature code) happen inside the functions: the CLI imports this module.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.datasets.types import Sequence, StructureClass

log = logging.getLogger(__name__)


def find_scenes(data: Path) -> list[Path]:
    """Native scene folders under ``data`` (folders holding camera.json, labels/ and scene.json), sorted."""
    data = Path(data)
    if (data / "camera.json").is_file():
        return [data]
    scenes = sorted(p.parent for p in data.rglob("camera.json")
                    if (p.parent / "labels").is_dir() and (p.parent / "scene.json").is_file()
                    and not any(part.startswith(".") for part in p.parent.relative_to(data).parts))
    if not scenes:
        raise DataFormatError(data, "no scene folders with labels/ and scene.json found")
    return scenes


def training_samples(seq: Sequence, max_views: int | None = None, segmented: bool = False) -> dict[str, list]:
    """Structure rows, support pair rows and boundary distances of every labelled view of ``seq``.

    segmented: also rows from the regions ``segment_view`` finds (``segmented_samples``), so the
    classifiers learn the segmenter's errors (split tables, merged neighbours).
    """
    from supportmap.inference.features import FLOOR
    from supportmap.inference.regions import compute_regions
    from supportmap.inference.structure import region_features

    ann = seq.annotations
    if ann is None or not seq.has_labels:
        raise DataFormatError(seq.root or "<sequence>", "training needs labels/ and scene.json")
    cls = {o.id: o.cls for o in ann.objects}
    floors = {i for i, c in cls.items() if c == StructureClass.FLOOR}
    truth: dict[tuple[int, int], int] = {(r.supported, r.supporter): int(r.type) for r in ann.support}
    out: dict[str, list] = {"sx": [], "sy": [], "px": [], "py": [], "pd": [], "dd": [], "dy": []}
    for view in seq.views[:max_views]:
        regions = compute_regions(view, view.labels)
        ids, x = region_features(regions)
        known = [k for k, i in enumerate(ids) if i in cls]
        out["sx"].extend(x[known])
        out["sy"].extend(cls[ids[k]].value for k in known)
        floor_seen = any(i in floors for i in regions)
        for a in ids:  # every supported-region candidate: the MAP baseline scores all classes
            if cls.get(a) in (None, StructureClass.FLOOR):
                continue
            cands = [b for b in ids if b != a] + ([] if floor_seen else [FLOOR])
            for b in cands:
                if b == FLOOR:
                    t = max((truth.get((a, f), 0) for f in floors), default=0)
                else:
                    t = truth.get((a, b), 0)
                d = _pair_row(out, regions, a, b, t)
                if d is not None and cls.get(a) == StructureClass.PROP:  # contact model of eq. 2.2 (props)
                    out["dd"].append(d)
                    out["dy"].append(int(t > 0 or truth.get((b, a), 0) > 0))
        if segmented:
            for k, v in segmented_samples(view, cls, ann.support).items():
                out[k].extend(v)
    return out


def segmented_samples(view, cls: dict[int, StructureClass], support, *,
                      min_share: float = 0.5) -> dict[str, list]:
    """Structure rows and support pair rows on the regions ``segment_view`` finds in ``view``.

    A segmented region takes the class of its majority ground-truth object when that object
    covers at least ``min_share`` of it (half: the region mostly is that object). Pair labels
    are the ground-truth triplets mapped onto the segmented regions as Silberman et al. score
    them (IoU > 0.25, ``metrics.ground_truth_on_regions``); a supporter region whose majority
    object is the floor stands for the floor (0).
    """
    from supportmap.evaluation import metrics as M
    from supportmap.inference.features import FLOOR
    from supportmap.inference.regions import compute_regions
    from supportmap.inference.segmentation import segment_view
    from supportmap.inference.structure import region_features

    gt_labels = np.asarray(view.labels)
    seg = segment_view(view)
    floors = sorted(i for i, c in cls.items() if c == StructureClass.FLOOR)
    trip = M.as_triplets(support)
    trip[np.isin(trip[:, 1], floors), 1] = FLOOR
    trip = trip[~np.isin(trip[:, 0], floors)]
    gt = M.ground_truth_on_regions(gt_labels, seg, trip)
    regions = compute_regions(view, seg)
    ids, x = region_features(regions)
    ov = M.region_overlap(seg, gt_labels)  # rows: segmented regions, columns: objects
    owner: dict[int, int] = {}
    for k, r in enumerate(ov.gt_ids):
        j = int(np.argmax(ov.intersection[k]))
        if ov.intersection[k, j] >= min_share * ov.gt_area[k] and int(ov.pred_ids[j]) in cls:
            owner[int(r)] = int(ov.pred_ids[j])
    out: dict[str, list] = {"sx": [], "sy": [], "px": [], "py": [], "pd": []}
    for k, i in enumerate(ids):
        if i in owner:
            out["sx"].append(x[k])
            out["sy"].append(cls[owner[i]].value)
    floor_regs = {i for i in ids if i in owner and cls[owner[i]] == StructureClass.FLOOR}
    truth: dict[tuple[int, int], int] = {(int(a), int(b)): int(t) for a, b, t in gt if t > 0}
    labelled = {int(a) for a, _, t in gt if t > 0}
    for a in ids:
        if a not in labelled or a in floor_regs:
            continue
        cands = [b for b in ids if b != a] + ([] if floor_regs else [FLOOR])
        for b in cands:
            _pair_row(out, regions, a, b, truth.get((a, FLOOR if b in floor_regs else b), 0))
    return out


def _pair_row(out: dict[str, list], regions: dict, a: int, b: int, label: int) -> float | None:
    """Append the support pair row of (a, b) to ``out``: features ("px", f_depth at the default betas, redone
    once they are learned), label ("py") and d_perp ("pd", NaN without one); returns that d_perp."""
    from supportmap.inference.features import FLOOR, d_perp, support_features

    d = d_perp(regions[a], regions[b]) if b != FLOOR else None
    out["px"].append(support_features(regions, a, b))
    out["py"].append(label)
    out["pd"].append(np.nan if d is None else d)
    return d


def fit_depth_logistic(d: np.ndarray, y: np.ndarray, *, seed: int = 0) -> tuple[float, float]:
    """beta_1, beta_2 of eq. 2.2 by logistic regression of "in contact" on d_perp (metres); the defaults
    (features.DEPTH_BETA1, DEPTH_BETA2) when the samples hold one class only."""
    from sklearn.linear_model import LogisticRegression

    from supportmap.inference.features import DEPTH_BETA1, DEPTH_BETA2

    if len(set(np.asarray(y).tolist())) < 2:
        return DEPTH_BETA1, DEPTH_BETA2
    clf = LogisticRegression(C=100.0, random_state=seed).fit(np.asarray(d)[:, None] * 100.0, y)  # d in cm
    return float(clf.coef_[0, 0] * 100.0), float(clf.intercept_[0])


def require_train_extra() -> None:
    """ConfigError naming the extra when scikit-learn (the classifiers' fitting) is not installed."""
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise ConfigError("training the classifiers needs scikit-learn: pip install 'supportmap[train]'") from None


def train_models(data: Path, out: Path, seed: int = 0, max_views: int | None = None,
                 segmentation: bool = True, segmented: bool = True) -> dict[str, Path]:
    """Train every model from the scenes under ``data`` and write them into ``out``; returns the files.

    segmentation: also train the segmentation merge model when inference.segmentation offers one;
    segmented: also train the classifiers on segmented regions (``segmented_samples``).
    """
    require_train_extra()   # before reading any scene
    from supportmap.datasets.atomic import atomic_folder
    from supportmap.datasets.native import read_sequence
    from supportmap.inference.features import COLUMN, f_depth
    from supportmap.inference.hierarchical import train_support_mlp
    from supportmap.inference.structure import train_structure

    scenes = find_scenes(data)
    seqs = [read_sequence(p) for p in scenes]
    acc: dict[str, list] = {}
    for seq in seqs:
        for k, v in training_samples(seq, max_views, segmented).items():
            acc.setdefault(k, []).extend(v)
    out = Path(out)
    written: dict[str, Path] = {}
    # every model of one training replaces the folder together: a failure or interrupt leaves the earlier set
    with atomic_folder(out) as tmp:
        if out.is_dir():   # models this training does not retrain (e.g. --no-merge) are kept
            for f in out.iterdir():
                if f.is_file() and not f.name.startswith("."):
                    shutil.copy2(f, tmp / f.name)
        structure = train_structure(np.asarray(acc["sx"]), acc["sy"], seed=seed)
        np.savez(tmp / "structure.npz", **structure)
        written["structure"] = out / "structure.npz"
        beta1, beta2 = fit_depth_logistic(np.asarray(acc["dd"]), np.asarray(acc["dy"]), seed=seed)
        px = np.asarray(acc["px"], float)
        pd = np.asarray(acc["pd"], float)
        # f_depth again with the learned betas (0 where no shared boundary, as features.depth_boundary)
        px[:, COLUMN["depth_boundary"]] = np.where(np.isnan(pd), 0.0, f_depth(np.nan_to_num(pd), beta1, beta2))
        mlp = train_support_mlp(px, np.asarray(acc["py"], int), seed=seed)
        mlp["beta1"], mlp["beta2"] = np.float64(beta1), np.float64(beta2)
        np.savez(tmp / "support_mlp.npz", **mlp)
        written["support_mlp"] = out / "support_mlp.npz"
        try:
            from supportmap.inference.segmentation import train_merge_model
        except ImportError:
            train_merge_model = None
            log.info("inference.segmentation has no train_merge_model; segmentation merge model skipped")
        if segmentation and train_merge_model is not None:
            np.savez(tmp / "segmentation_merge.npz", **train_merge_model(seqs, seed))
            written["segmentation_merge"] = out / "segmentation_merge.npz"
        meta = {"data": Path(data).name, "scenes": [p.name for p in scenes], "seed": seed,
                "segmented_regions": segmented, "structure_samples": len(acc["sy"]),
                "support_pairs": len(acc["py"]), "beta1": beta1, "beta2": beta2,
                "support_labels": {str(t): int(np.sum(np.asarray(acc["py"]) == t)) for t in range(4)}}
        (tmp / "training.json").write_text(json.dumps(meta, indent=1) + "\n")
        written["training"] = out / "training.json"
    return written
