"""Support, segmentation, region-mapping, structure-class and detection metrics (pure functions).

Support accuracy is a port of Silberman et al.'s evaluator (realwecan/support-inference,
``support/eval_supports.m``, ``support/evaluate_support_predictions.m``,
``support/get_ground_truth_support_relns.m``, ``common/get_region_overlap.m``,
``segmentation/evaluate_segmentation.m``). Support relations are plain ``(N, 3)`` int
arrays of ``[supported, supporter, type]`` rows: supporter 0 = the floor, -1 = hidden;
type 1 = below (Silberman's "vertical"), 2 = side ("horizontal"), 3 = containment, and
0 on the ``[floor_region, 0, 0]`` rows the evaluator adds for floor regions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

# get_ground_truth_support_relns.m: a segmented region stands for a ground-truth
# region when their intersection-over-union exceeds 0.25.
SEG_OVERLAP_THRESHOLD = 0.25
FLOOR = 0
HIDDEN = -1


def as_triplets(relations: Iterable) -> np.ndarray:
    """Any iterable of ``[supported, supporter, type]`` (or SupportRelation) as an ``(N, 3)`` int64 array."""
    rows = [r.as_triplet() if hasattr(r, "as_triplet") else [int(x) for x in r] for r in relations]
    return np.asarray(rows, dtype=np.int64).reshape(-1, 3)


# ---------------------------------------------------------------- region overlap

@dataclass
class RegionOverlap:
    """Pixel overlap between a ground-truth and a predicted region map (ids exclude 0 = none)."""

    gt_ids: np.ndarray
    pred_ids: np.ndarray
    intersection: np.ndarray  # (len(gt_ids), len(pred_ids)) pixel counts
    union: np.ndarray
    gt_area: np.ndarray
    pred_area: np.ndarray

    @property
    def iou(self) -> np.ndarray:
        """Intersection over union, ``(len(gt_ids), len(pred_ids))``."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.union > 0, self.intersection / np.maximum(self.union, 1), 0.0)

    def matches(self, gt_id: int, threshold: float = SEG_OVERLAP_THRESHOLD) -> list[int]:
        """Predicted ids whose IoU with ground-truth region ``gt_id`` exceeds ``threshold``."""
        hit = np.nonzero(self.gt_ids == gt_id)[0]
        if hit.size == 0:
            return []
        return [int(p) for p in self.pred_ids[self.iou[hit[0]] > threshold]]


def region_overlap(gt_regions: np.ndarray | list, pred_regions: np.ndarray | list) -> RegionOverlap:
    """Intersection, union and IoU of every (ground-truth, predicted) region pair (get_region_overlap.m).

    Either argument may be one label image or a list of them (several views of one scene,
    global ids): overlap is pixel counting, so views are simply concatenated.
    """
    g = _flat(gt_regions)
    p = _flat(pred_regions)
    if g.shape != p.shape:
        raise ValueError(f"region maps differ in size: {g.shape} vs {p.shape}")
    gu, gi = np.unique(g, return_inverse=True)
    pu, pi = np.unique(p, return_inverse=True)
    inter = np.bincount(gi * pu.size + pi, minlength=gu.size * pu.size).reshape(gu.size, pu.size)
    gsel, psel = gu != 0, pu != 0
    g_area = inter.sum(axis=1)[gsel]
    p_area = inter.sum(axis=0)[psel]
    inter = inter[np.ix_(gsel, psel)]
    union = g_area[:, None] + p_area[None, :] - inter
    return RegionOverlap(gu[gsel], pu[psel], inter, union, g_area, p_area)


def _flat(maps: np.ndarray | list) -> np.ndarray:
    if isinstance(maps, (list, tuple)):
        return np.concatenate([np.asarray(m).ravel() for m in maps]).astype(np.int64) if maps else np.zeros(0, np.int64)
    return np.asarray(maps).ravel().astype(np.int64)


def majority_labels(regions: np.ndarray | list, labels: np.ndarray | list, count_missing: bool = True) -> dict[int, int]:
    """The most frequent label under each region (get_labels_from_regions.m).

    With ``count_missing`` the unlabelled value 0 competes like any label, as in the MATLAB
    code (``imgLabels + 1``); ties go to the smaller label (MATLAB's ``max``). Without it, a
    region takes its most frequent non-zero label (0 only when it has none).
    """
    r, lab = _flat(regions), _flat(labels)
    if r.shape != lab.shape:
        raise ValueError(f"region and label maps differ in size: {r.shape} vs {lab.shape}")
    ru, ri = np.unique(r, return_inverse=True)
    lu, li = np.unique(lab, return_inverse=True)
    counts = np.bincount(ri * lu.size + li, minlength=ru.size * lu.size).reshape(ru.size, lu.size)
    if not count_missing:
        counts[:, lu == 0] = 0
    best = np.where(counts.max(axis=1) > 0, lu[np.argmax(counts, axis=1)], 0)
    return {int(rid): int(b) for rid, b in zip(ru, best) if rid != 0}


# ---------------------------------------------------------------- support accuracy (Silberman et al.)

def ground_truth_on_regions(gt_regions: np.ndarray | list, seg_regions: np.ndarray | list,
                            gt_support: np.ndarray, pixel_labels: np.ndarray | list | None = None,
                            floor_labels: Iterable[int] = (),
                            threshold: float = SEG_OVERLAP_THRESHOLD) -> np.ndarray:
    """Ground-truth triplets re-expressed on segmented regions (get_ground_truth_support_relns.m).

    Every segmented region overlapping the supported ground-truth region by IoU > ``threshold``
    inherits the relation, paired with every segmented region overlapping the supporter
    (floor 0 and hidden -1 supporters are kept as they are). When any relation survives,
    each segmented region whose majority ``pixel_labels`` value (unlabelled pixels compete, as
    in get_labels_from_regions.m) is in ``floor_labels`` gets a ``[region, 0, 0]`` row. Rows are sorted by region id (stable, like MATLAB's sort).
    """
    gt_support = as_triplets(gt_support)
    ov = region_overlap(gt_regions, seg_regions)
    rows: list[list[int]] = []
    for a, b, t in gt_support:
        objs = ov.matches(int(a), threshold)
        if not objs:
            continue
        if b <= 0:
            rows.extend([o, int(b), int(t)] for o in objs)
            continue
        sups = ov.matches(int(b), threshold)
        # meshgrid(objs, sups)(:) runs over supporters fastest within each object column
        rows.extend([o, s, int(t)] for o in objs for s in sups)
    if not rows:
        return np.zeros((0, 3), dtype=np.int64)
    floor_labels = set(int(f) for f in floor_labels)
    if pixel_labels is not None and floor_labels:
        maj = majority_labels(seg_regions, pixel_labels)
        rows.extend([r, 0, 0] for r, lab in sorted(maj.items()) if lab in floor_labels)
    out = np.asarray(rows, dtype=np.int64)
    return out[np.argsort(out[:, 0], kind="stable")]


@dataclass
class SupportCounts:
    """evaluate_support_predictions.m: predictions on labelled regions and how many are right."""

    num_match: int
    correct_agnostic: int
    correct_aware: int
    num_missing: int = 0  # truly supported regions without any predicted row (not in the MATLAB evaluator)

    def __add__(self, other: "SupportCounts") -> "SupportCounts":
        return SupportCounts(self.num_match + other.num_match, self.correct_agnostic + other.correct_agnostic,
                             self.correct_aware + other.correct_aware, self.num_missing + other.num_missing)

    @property
    def strict_agnostic(self) -> float:
        """Type-agnostic accuracy that also counts a supported region left without a prediction as wrong."""
        n = self.num_match + self.num_missing
        return self.correct_agnostic / n if n else float("nan")

    @property
    def strict_aware(self) -> float:
        """Type-aware accuracy that also counts a supported region left without a prediction as wrong."""
        n = self.num_match + self.num_missing
        return self.correct_aware / n if n else float("nan")

    @property
    def agnostic(self) -> float:
        """Type-agnostic accuracy in [0, 1] (NaN when nothing was matched)."""
        return self.correct_agnostic / self.num_match if self.num_match else float("nan")

    @property
    def aware(self) -> float:
        """Type-aware accuracy in [0, 1] (NaN when nothing was matched)."""
        return self.correct_aware / self.num_match if self.num_match else float("nan")


def evaluate_support_predictions(true: np.ndarray, pred: np.ndarray) -> SupportCounts:
    """Count predictions whose supporter is any true supporter of the region (type-agnostic / -aware).

    Port of evaluate_support_predictions.m: predictions for regions without a label are
    dropped; each remaining predicted row is right (agnostic) when ``[region, supporter]``
    is among the true rows, and right (aware) when the first such true row has its type.
    Accuracy over a dataset is the sum of correct rows over the sum of ``num_match``
    (eval_supports.m). ``num_missing`` counts the truly supported regions (type > 0) with no
    predicted row at all: the MATLAB code never sees them (its methods predict one supporter per
    region), but a method that abstains would otherwise look more accurate; see ``strict_*``.
    """
    true, pred = as_triplets(true), as_triplets(pred)
    pred = pred[np.isin(pred[:, 0], true[:, 0])]
    supported = np.unique(true[true[:, 2] > 0, 0])
    missing = int(np.count_nonzero(~np.isin(supported, pred[:, 0])))
    agn = aware = 0
    for region, sup, typ in pred:
        hit = true[(true[:, 0] == region) & (true[:, 1] == sup)]
        if hit.shape[0]:
            agn += 1
            aware += int(hit[0, 2] == typ)
    return SupportCounts(int(pred.shape[0]), agn, aware, missing)


def relation_prf(true: np.ndarray, pred: np.ndarray, type_aware: bool = False) -> dict[str, float]:
    """Relation-level precision, recall and F1 over distinct ``(supported, supporter[, type])`` pairs.

    The ``[floor_region, 0, 0]`` rows (type 0) are bookkeeping of the evaluator, not relations,
    and are left out on both sides.
    """
    cols = 3 if type_aware else 2

    def as_set(rows: np.ndarray) -> set[tuple[int, ...]]:
        rows = as_triplets(rows)
        rows = rows[rows[:, 2] != 0]
        return {tuple(int(x) for x in r[:cols]) for r in rows}

    t, p = as_set(true), as_set(pred)
    tp = len(t & p)
    precision = tp / len(p) if p else float("nan")
    recall = tp / len(t) if t else float("nan")
    f1 = 2 * tp / (len(t) + len(p)) if (t or p) else float("nan")
    return {"tp": tp, "n_true": len(t), "n_pred": len(p), "precision": precision, "recall": recall, "f1": f1}


def floor_to_zero(relations: np.ndarray, floor_ids: Iterable[int]) -> np.ndarray:
    """Rewrite supporters that are floor regions as 0 (Silberman's floor) and add ``[floor, 0, 0]`` rows."""
    rel = as_triplets(relations).copy()
    floor_ids = sorted(set(int(f) for f in floor_ids))
    if floor_ids:
        rel[np.isin(rel[:, 1], floor_ids), 1] = FLOOR
        rel = rel[~np.isin(rel[:, 0], floor_ids)]
        rel = np.vstack([rel, [[f, 0, 0] for f in floor_ids]])
    return rel


def baseline_support(classes: Mapping[int, str], table_id: int | None) -> np.ndarray:
    """The trivial baseline: every prop supported by the table from below, everything else by the floor.

    Floor regions get ``[floor, 0, 0]`` so the baseline predicts a row for every region, as
    Silberman et al.'s methods do (the accuracy denominators then match).
    """
    rows = []
    for rid, cls in sorted(classes.items()):
        cls = getattr(cls, "value", cls)
        if cls == "floor":
            rows.append([rid, 0, 0])
        elif cls == "prop" and table_id is not None and rid != table_id:
            rows.append([rid, table_id, 1])
        else:
            rows.append([rid, 0, 1])
    return as_triplets(rows)


# ---------------------------------------------------------------- segmentation, mapping, classes, detection

def segmentation_overlap(gt_regions: np.ndarray | list, pred_regions: np.ndarray | list) -> dict[str, float]:
    """Hoiem et al.'s score (evaluate_segmentation.m): best IoU per true region, pixel-weighted and plain mean."""
    ov = region_overlap(gt_regions, pred_regions)
    if ov.gt_ids.size == 0:
        return {"weighted": float("nan"), "unweighted": float("nan"), "n_regions": 0}
    best = ov.iou.max(axis=1) if ov.pred_ids.size else np.zeros(ov.gt_ids.size)
    return {"weighted": float((best * ov.gt_area).sum() / ov.gt_area.sum()),
            "unweighted": float(best.mean()), "n_regions": int(ov.gt_ids.size)}


def region_mapping_scores(pred_regions: list[np.ndarray], gt_labels: list[np.ndarray],
                          objects: Iterable[int] | None = None) -> dict[str, float]:
    """Cross-view region mapping: objects covered by exactly one global region, and region purity.

    Each global predicted region is assigned to the ground-truth object it overlaps most
    (over all views). ``single`` is the fraction of visible objects (``objects``, default all
    seen) that exactly one global region is assigned to; ``purity`` the fraction of labelled
    region pixels that belong to their region's assigned object.
    """
    ov = region_overlap(pred_regions, gt_labels)  # rows: predicted regions, columns: objects
    if ov.gt_ids.size == 0 or ov.pred_ids.size == 0:
        return {"single": float("nan"), "purity": float("nan"), "n_objects": 0, "n_regions": int(ov.gt_ids.size)}
    owner = ov.pred_ids[np.argmax(ov.intersection, axis=1)]
    labelled = ov.intersection.sum(axis=1)
    owner = owner[labelled > 0]
    seen = set(int(o) for o in ov.pred_ids) if objects is None else set(int(o) for o in objects)
    counts = {o: int(np.sum(owner == o)) for o in seen}
    single = sum(1 for c in counts.values() if c == 1) / len(seen) if seen else float("nan")
    purity = float(ov.intersection.max(axis=1).sum() / max(labelled.sum(), 1))
    return {"single": single, "purity": purity, "n_objects": len(seen), "n_regions": int(ov.gt_ids.size)}


def structure_class_accuracy(pred: Mapping[int, str], true: Mapping[int, str]) -> dict[str, float]:
    """Fraction of regions (ids present in both) whose predicted structure class is the true one."""
    keys = sorted(set(pred) & set(true))
    norm = lambda c: getattr(c, "value", c)  # noqa: E731 - StructureClass or plain string
    correct = sum(norm(pred[k]) == norm(true[k]) for k in keys)
    return {"accuracy": correct / len(keys) if keys else float("nan"), "n": len(keys), "correct": correct}


def detection_precision_recall(retrieved: Mapping[int, Iterable], relevant: Mapping[int, Iterable]) -> dict:
    """Per-object precision and recall of detection (thesis eqs. 3.3, 3.4), with their mean and std.

    ``retrieved[obj]`` are the images where ``obj`` was detected, ``relevant[obj]`` the images
    that contain it.
    """
    per = {}
    for obj in sorted(set(retrieved) | set(relevant)):
        got, rel = set(retrieved.get(obj, ())), set(relevant.get(obj, ()))
        tp = len(got & rel)
        per[int(obj)] = {"precision": tp / len(got) if got else 0.0, "recall": tp / len(rel) if rel else 0.0,
                         "tp": tp, "fp": len(got - rel), "fn": len(rel - got)}
    p = np.array([v["precision"] for v in per.values()]) if per else np.zeros(0)
    r = np.array([v["recall"] for v in per.values()]) if per else np.zeros(0)
    return {"per_object": per,
            "mean_precision": float(p.mean()) if p.size else float("nan"),
            "mean_recall": float(r.mean()) if r.size else float("nan"),
            "std_precision": float(p.std()) if p.size else float("nan"),
            "std_recall": float(r.std()) if r.size else float("nan")}
