"""Hierarchical Support Inference (thesis 3.1.3) and the pairwise support classifier it uses.

A 3-layer feed-forward network (input, one logistic hidden layer, output) predicts for
a pair (A, B) whether B supports A from below, from the side, contains it, or is not
related. It is trained with scikit-learn (``train_support_mlp``), exported to
``models/support_mlp.npz`` and evaluated here in numpy.
"""

from __future__ import annotations

import logging
import warnings
from collections import deque

import numpy as np

from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference.features import (COLUMN, FAR, FLOOR, PAIR_FEATURES, containment, containment_bound,
                                           depth_betas, horizontal_overlap, overlap_bound, pair_bounds, prepare_sides,
                                           support_features, vertical_gap, vertical_gap_bounds)
from supportmap.inference.regions import Region

log = logging.getLogger(__name__)

NOT_RELATED = 0  # output 0; outputs 1, 2, 3 are SupportType values
# the columns of the costly features the bounds narrow one group at a time
CNT_AB, CNT_BA, GAP = COLUMN["containment_ab"], COLUMN["containment_ba"], COLUMN["vertical_gap"]
OVERLAP_AB, OVERLAP_BA = COLUMN["overlap_ab"], COLUMN["overlap_ba"]


def mlp_probabilities(model: dict, x: np.ndarray) -> np.ndarray:
    """Class probabilities (not related, below, side, contains) of the exported MLP for feature rows ``x``."""
    x = (np.atleast_2d(x) - model["mean"]) / model["scale"]
    h = 1.0 / (1.0 + np.exp(-(x @ model["w1"] + model["b1"])))
    z = h @ model["w2"] + model["b2"]
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=1, keepdims=True)
    out = np.zeros((len(x), 4))
    out[:, model["classes"].astype(int)] = p
    return out


def pair_probabilities(regions: dict[int, Region], pairs: list[tuple[int, int]], model: dict) -> np.ndarray:
    """MLP probabilities for every (supported, supporter) pair, in one batch."""
    if not pairs:
        return np.zeros((0, 4))
    beta1, beta2 = depth_betas(model)
    prepare_sides([(regions[a], regions[b]) for a, b in pairs if b != FLOOR and _touching(regions, a, b)])
    x = np.stack([support_features(regions, a, b, beta1=beta1, beta2=beta2) for a, b in pairs])
    return mlp_probabilities(model, x)


def _touching(regions: dict[int, Region], a: int, b: int) -> bool:
    """True when regions a and b share a boundary: the pairs whose f_depth needs d_perp."""
    return b in regions[a].boundary_length or a in regions[b].boundary_length


def mlp_margins(model: dict, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Least amount by which the not-related logit beats each other class's logit (rows x other classes)
    over every feature vector between ``lo`` and ``hi``; -inf when the model has no not-related class.

    Interval arithmetic through the one hidden layer: each logistic unit lies between its values
    at the extreme pre-activations, and each logit difference is taken at its worst corner of
    that box of hidden values.
    """
    classes = model["classes"].astype(int).tolist()
    if NOT_RELATED not in classes:
        return np.full((len(lo), 3), -np.inf)
    c = ((lo + hi) / 2 - model["mean"]) / model["scale"]
    r = (hi - lo) / 2 / model["scale"]
    pre_c, pre_r = c @ model["w1"] + model["b1"], r @ np.abs(model["w1"])
    h_lo, h_hi = 1.0 / (1.0 + np.exp(-(pre_c - pre_r))), 1.0 / (1.0 + np.exp(-(pre_c + pre_r)))
    h_c, h_r = (h_lo + h_hi) / 2, (h_hi - h_lo) / 2
    k0 = classes.index(NOT_RELATED)
    d = model["w2"][:, [k0]] - np.delete(model["w2"], k0, axis=1)  # hidden x (other classes)
    return h_c @ d - h_r @ np.abs(d) + (model["b2"][k0] - np.delete(model["b2"], k0))


def mlp_surely_unrelated(model: dict, lo: np.ndarray, hi: np.ndarray, *, margin: float = 1e-6) -> np.ndarray:
    """Rows whose MLP output is "not related" for every feature vector between ``lo`` and ``hi``.

    margin: the not-related logit must win by far more than rounding.
    """
    return (mlp_margins(model, lo, hi) > margin).all(axis=1) if len(lo) else np.zeros(0, bool)


def _exact_overlaps(regions: dict[int, Region], a: int, b: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Set the horizontal overlaps of a near pair's bounds to their values."""
    ra, rb = regions[a], regions[b]
    lo[OVERLAP_AB] = hi[OVERLAP_AB] = horizontal_overlap(ra, rb)
    lo[OVERLAP_BA] = hi[OVERLAP_BA] = horizontal_overlap(rb, ra)


def _exact_containment(regions: dict[int, Region], a: int, b: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Set f_cnt (both ways) of a near pair's bounds to its values."""
    ra, rb = regions[a], regions[b]
    lo[CNT_AB] = hi[CNT_AB] = containment(ra, rb)
    lo[CNT_BA] = hi[CNT_BA] = containment(rb, ra)


def _box_bounds(regions: dict[int, Region], a: int, b: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Narrow a near pair's f_cnt, vertical gap and overlap bounds by box tests on the points (no hull, no tree)."""
    ra, rb = regions[a], regions[b]
    hi[CNT_AB] = min(hi[CNT_AB], containment_bound(ra, rb))
    hi[CNT_BA] = min(hi[CNT_BA], containment_bound(rb, ra))
    lo[GAP], hi[GAP] = vertical_gap_bounds(ra, rb)
    hi[OVERLAP_AB] = min(hi[OVERLAP_AB], overlap_bound(ra, rb))
    hi[OVERLAP_BA] = min(hi[OVERLAP_BA], overlap_bound(rb, ra))


def _exact_gap(regions: dict[int, Region], a: int, b: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Set the vertical gap of a near pair's bounds to its value."""
    lo[GAP] = hi[GAP] = vertical_gap(regions[a], regions[b])


# the costly features in the order they are computed for the pairs not decided yet (cheapest, most
# decisive first: measured on the 12-view benchmark scene; box tests over all pairs at once were slower)
STEPS = (_box_bounds, _exact_overlaps, _exact_containment, _exact_gap)


def related_probabilities(regions: dict[int, Region], pairs: list[tuple[int, int]],
                          model: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MLP probabilities of the pairs that may be related, which rows those are, and a lower bound of
    every row's not-related probability (its value on exact rows).

    A pair whose feature bounds (features.pair_bounds, then box tests and the costly features but
    f_depth, one group at a time, STEPS) already make the classifier say "not related" whatever the
    remaining features are gets the row [1, 0, 0, 0]: its argmax is the one ``pair_probabilities``
    gives. Outputs are those of the classifier on every feature; only the work differs.
    """
    n = len(pairs)
    prob, exact = np.zeros((n, 4)), np.zeros(n, bool)
    prob[:, NOT_RELATED] = 1.0
    if n == 0:
        return prob, exact, np.ones(0)
    beta1, beta2 = depth_betas(model)
    lo, hi = pair_bounds(regions, pairs, beta1=beta1, beta2=beta2)
    todo = np.flatnonzero(~mlp_surely_unrelated(model, lo, hi))
    for step in STEPS:  # f_depth, the costliest, is left to pair_probabilities
        for k in todo:
            if pairs[k][1] != FLOOR and (lo[k, COLUMN["proximity"]] <= FAR or lo[k, COLUMN["touching"]]):
                # a near pair: its costly features are open
                step(regions, pairs[k][0], pairs[k][1], lo[k], hi[k])
        todo = todo[~mlp_surely_unrelated(model, lo[todo], hi[todo])]
    margins = mlp_margins(model, lo, hi)
    p0_low = 1.0 / (1.0 + np.exp(-margins).sum(axis=1))
    if len(todo):
        prob[todo] = pair_probabilities(regions, [pairs[k] for k in todo], model)
        exact[todo] = True
        p0_low[todo] = prob[todo, NOT_RELATED]
    return prob, exact, p0_low


def most_probable_relation(regions: dict[int, Region], pairs: list[tuple[int, int]], model: dict,
                           prob: np.ndarray, exact: np.ndarray, p0_low: np.ndarray, *,
                           margin: float = 1e-9) -> int:
    """Row of the pair least likely to be unrelated, as ``argmax(1 - p_not_related)`` over all pairs.

    Rows not computed yet (``exact`` False) are computed when their bound ``p0_low`` leaves them
    a chance (within ``margin``) to win; ``prob`` and ``exact`` are filled in place.
    """
    best = (1.0 - prob[exact, NOT_RELATED]).max() if exact.any() else -np.inf
    need = np.flatnonzero(~exact & (1.0 - p0_low >= best - margin))
    if best <= margin:  # a near-zero winner could tie with rows left at p = 1: compute them all
        need = np.flatnonzero(~exact)
    if len(need):
        prob[need] = pair_probabilities(regions, [pairs[k] for k in need], model)
        exact[need] = True
    return int((1.0 - prob[:, NOT_RELATED]).argmax())


def train_support_mlp(x: np.ndarray, y: np.ndarray, *, seed: int = 0, hidden: int | None = None,
                      max_iter: int = 600) -> dict[str, np.ndarray]:
    """Fit the support MLP (logistic hidden units, cross-entropy, deterministic) and export its weights.

    hidden: the thesis keeps hidden nodes at a tenth of the training set size; capped at 32 here.
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPClassifier

    x = np.asarray(x, float)
    y = np.asarray(y, int)
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    hidden = hidden or int(np.clip(len(x) // 10, 4, 32))
    clf = MLPClassifier(hidden_layer_sizes=(hidden,), activation="logistic", solver="adam", alpha=1e-3,
                        learning_rate_init=0.01, max_iter=max_iter, random_state=seed, tol=1e-5)
    with warnings.catch_warnings():  # a small training set may stop at max_iter; the weights are still usable
        warnings.simplefilter("ignore", ConvergenceWarning)
        clf.fit((x - mean) / scale, y)
    if clf.n_iter_ >= max_iter:
        log.info("support MLP stopped at max_iter=%d (loss %.4f)", max_iter, clf.loss_)
    w2, b2 = clf.coefs_[1], clf.intercepts_[1]
    if w2.shape[1] == 1:  # two classes: sklearn keeps one logit; make it a two-way softmax
        w2, b2 = np.hstack([np.zeros_like(w2), w2]), np.concatenate([[0.0], b2])
    return {"w1": clf.coefs_[0], "b1": clf.intercepts_[0], "w2": w2, "b2": b2, "mean": mean, "scale": scale,
            "classes": clf.classes_.astype(np.int64), "features": np.asarray(PAIR_FEATURES)}


def floor_region(classes: dict[int, StructureClass], regions: dict[int, Region]) -> int:
    """The visible floor region (largest one classified floor), or FLOOR (0) when none is visible."""
    floors = [i for i, c in classes.items() if c == StructureClass.FLOOR and i in regions]
    return max(floors, key=lambda i: regions[i].n_pixels) if floors else FLOOR


def hierarchical_support(regions: dict[int, Region], classes: dict[int, StructureClass], target: int,
                         model: dict) -> tuple[list[SupportRelation], int]:
    """Breadth-first support inference from ``target`` (3.1.3): relations found and classifier calls.

    Only graspable regions (props) take part; each dequeued region O_s is paired with every
    other graspable region except its parents and grandparents, so no loop can form.
    """
    graspable = sorted(i for i, c in classes.items() if c == StructureClass.PROP and i in regions)
    if target not in graspable:
        graspable.append(target)
    parents: dict[int, set[int]] = {target: set()}
    queue = deque([target])
    relations: list[SupportRelation] = []
    calls = 0
    while queue:
        s = queue.popleft()
        banned = set(parents[s])
        for p in parents[s]:
            banned |= parents.get(p, set())
        others = [o for o in graspable if o != s and o not in banned]
        if not others:
            continue
        # every feature, no bounds: few pairs per call and features cached across calls, so bounds cost more
        prob = pair_probabilities(regions, [(o, s) for o in others], model)
        calls += len(others)
        for o, p in zip(others, prob):
            k = int(p.argmax())
            if k == NOT_RELATED:
                continue
            relations.append(SupportRelation(o, s, SupportType(k)))
            if o not in parents:
                parents[o] = set()
                queue.append(o)
            parents[o].add(s)
    return relations, calls


def pairwise_support(regions: dict[int, Region], classes: dict[int, StructureClass],
                     model: dict) -> tuple[list[SupportRelation], int]:
    """The classifier over all pairs: every prop against every other region (and the unseen floor).

    A prop the classifier finds no supporter for gets its most probable one, so that every
    region is explained (as in Silberman et al.); structure and furniture stand on the floor.
    """
    floor = floor_region(classes, regions)
    props: list[tuple[int, list[int]]] = []  # (prop, its candidate supporters) in region order
    for i in sorted(regions):
        c = classes.get(i, StructureClass.PROP)
        if c == StructureClass.PROP:
            props.append((i, [j for j in sorted(regions) if j != i] + ([FLOOR] if floor == FLOOR else [])))
    # every prop's candidates in one batch (rows are independent), then each prop's share
    pairs_all = [(i, j) for i, cands in props for j in cands]
    prob_all, exact_all, p0_all = related_probabilities(regions, pairs_all, model)
    calls, start, done = len(pairs_all), 0, {}
    for i, cands in props:
        rows = slice(start, start + len(cands))
        start += len(cands)
        prob = prob_all[rows]
        found = [(j, int(p.argmax())) for j, p in zip(cands, prob) if p.argmax() != NOT_RELATED]
        if not found and cands:
            k = most_probable_relation(regions, pairs_all[rows], model, prob, exact_all[rows], p0_all[rows])
            found = [(cands[k], 1 + int(prob[k, 1:].argmax()))]
        # strongest first, so the first relation of a region is its most likely supporter
        score = {j: 1.0 - prob[cands.index(j), NOT_RELATED] for j, _ in found}
        done[i] = [SupportRelation(i, j, SupportType(t)) for j, t in sorted(found, key=lambda jt: -score[jt[0]])]
    relations: list[SupportRelation] = []
    for i in sorted(regions):  # region order; structure and furniture stand on the floor
        c = classes.get(i, StructureClass.PROP)
        if c == StructureClass.PROP:
            relations += done[i]
        elif c != StructureClass.FLOOR:
            relations.append(SupportRelation(i, floor, SupportType.BELOW))
    return relations, calls


def union_support(regions: dict[int, Region], classes: dict[int, StructureClass],
                  model: dict) -> tuple[list[SupportRelation], int]:
    """Hierarchical inference run from every prop as target; the union of relations and total calls."""
    seen: dict[tuple[int, int], SupportRelation] = {}
    calls = 0
    for t in sorted(i for i, c in classes.items() if c == StructureClass.PROP and i in regions):
        rels, n = hierarchical_support(regions, classes, t, model)
        calls += n
        for r in rels:
            seen.setdefault((r.supported, r.supporter), r)
    return list(seen.values()), calls
