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
from supportmap.inference.features import FLOOR, PAIR_FEATURES, pair_features
from supportmap.inference.regions import Region

log = logging.getLogger(__name__)

NOT_RELATED = 0  # output 0; outputs 1, 2, 3 are SupportType values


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
    kw = {"beta1": float(model["beta1"]), "beta2": float(model["beta2"])} if "beta1" in model else {}
    x = np.stack([pair_features(regions, a, b, **kw) for a, b in pairs])
    return mlp_probabilities(model, x)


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
    relations: list[SupportRelation] = []
    calls = 0
    for i in sorted(regions):
        c = classes.get(i, StructureClass.PROP)
        if c == StructureClass.FLOOR:
            continue
        if c != StructureClass.PROP:
            relations.append(SupportRelation(i, floor, SupportType.BELOW))
            continue
        cands = [j for j in sorted(regions) if j != i]
        if floor == FLOOR:
            cands.append(FLOOR)
        prob = pair_probabilities(regions, [(i, j) for j in cands], model)
        calls += len(cands)
        found = [(j, int(p.argmax())) for j, p in zip(cands, prob) if p.argmax() != NOT_RELATED]
        if not found and cands:
            k = int((1.0 - prob[:, NOT_RELATED]).argmax())
            found = [(cands[k], 1 + int(prob[k, 1:].argmax()))]
        # strongest first, so the first relation of a region is its most likely supporter
        score = {j: 1.0 - prob[cands.index(j), NOT_RELATED] for j, _ in found}
        for j, t in sorted(found, key=lambda jt: -score[jt[0]]):
            relations.append(SupportRelation(i, j, SupportType(t)))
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
