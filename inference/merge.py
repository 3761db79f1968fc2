"""Learned merging of adjacent segments: boundary features and a boosted-tree classifier as arrays.

Plays the role of the thesis' boosted boundary classifier (2.3, after Hoiem et
al.): for every pair of adjacent segments it predicts the probability that
both belong to one object; pairs above a threshold are merged, and features are
recomputed for a few rounds. The classifier is scikit-learn gradient boosting
exported to plain arrays (``.npz``), evaluated here with numpy alone.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from supportmap.datasets.errors import DataFormatError, NotBuiltError

MODEL_PATH = Path(__file__).resolve().parent / "models" / "segmentation_merge.npz"

FEATURES = (
    "log_boundary", "boundary_frac", "jump_mean", "jump_frac", "conc_mean", "conc_frac", "convex_frac",
    "color_boundary", "color_region", "normal_dot", "coplanar", "log_area_min", "log_area_max",
    "plane_any", "depth", "chroma_region", "centroid_gap",
)


def _lab(color: np.ndarray) -> np.ndarray:
    """CIE Lab of an RGB uint8 image as float32 (L in 0..100)."""
    return cv2.cvtColor(color.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def pair_features(seg: np.ndarray, pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, color: np.ndarray,
                  n_planes: int, offset: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent segment pairs (P x 2, a < b) and their boundary features (P x len(FEATURES)).

    Features pair pixels straddling the boundary ``offset`` pixels deep on each side:
    depth jump, convexity (n_q - n_p) . d / |d|, colour difference; plus region-level
    colour, normal, coplanarity and size terms. Segments 1..``n_planes`` are planes.
    """
    h, w = seg.shape
    k = int(seg.max()) + 1
    lab = _lab(color)
    z = pts[..., 2]
    flat = seg.ravel()
    # region statistics by bincount
    area = np.bincount(flat, minlength=k).astype(np.float64)
    okf = ok.ravel()
    cnt_n = np.bincount(flat, weights=okf, minlength=k)
    sum_p = np.stack([np.bincount(flat, weights=pts[..., i].ravel() * okf, minlength=k) for i in range(3)], 1)
    sum_n = np.stack([np.bincount(flat, weights=normals[..., i].ravel(), minlength=k) for i in range(3)], 1)
    sum_c = np.stack([np.bincount(flat, weights=lab[..., i].ravel(), minlength=k) for i in range(3)], 1)
    cen = sum_p / np.maximum(cnt_n, 1)[:, None]
    mn = sum_n / np.maximum(np.linalg.norm(sum_n, axis=1), 1e-9)[:, None]
    mc = sum_c / np.maximum(area, 1)[:, None]
    rad = np.sqrt(np.maximum(np.stack([np.bincount(flat, weights=(pts[..., i].ravel() ** 2) * okf, minlength=k)
                                       for i in range(3)], 1).sum(1) / np.maximum(cnt_n, 1) - (cen ** 2).sum(1), 0))

    keys, jump, conc, dcol, zb = [], [], [], [], []
    perim = np.zeros(k)
    for dv, du in ((0, 1), (1, 0)):
        a = seg[: h - dv, : w - du]
        b = seg[dv:, du:]
        diff = a != b
        np.add.at(perim, a[diff], 1)
        np.add.at(perim, b[diff], 1)
        m = diff & (a > 0) & (b > 0)
        vv, uu = np.nonzero(m)
        # straddling pixels offset deep on each side, clipped to the image
        pv, pu = np.clip(vv - dv * (offset - 1), 0, h - 1), np.clip(uu - du * (offset - 1), 0, w - 1)
        qv, qu = np.clip(vv + dv * offset, 0, h - 1), np.clip(uu + du * offset, 0, w - 1)
        sa, sb = a[vv, uu], b[vv, uu]
        good = (seg[pv, pu] == sa) & (seg[qv, qu] == sb) & ok[pv, pu] & ok[qv, qu]
        xp, xq = pts[pv, pu], pts[qv, qu]
        d = xq - xp
        c = np.sum((normals[qv, qu] - normals[pv, pu]) * d, axis=1) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        zz = np.maximum(np.maximum(xp[:, 2], xq[:, 2]), 1e-3)
        lo, hi = np.minimum(sa, sb), np.maximum(sa, sb)
        keys.append(lo.astype(np.int64) * k + hi)
        jump.append(np.where(good, np.minimum(np.abs(xq[:, 2] - xp[:, 2]) / zz, 0.2), np.nan))
        conc.append(np.where(good, c, np.nan))
        dcol.append(np.linalg.norm(lab[pv, pu] - lab[qv, qu], axis=1))
        zb.append(z[vv, uu])
    if not keys or sum(x.size for x in keys) == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, len(FEATURES)))
    keys = np.concatenate(keys)
    jump, conc, dcol, zb = (np.concatenate(x) for x in (jump, conc, dcol, zb))
    uk, inv = np.unique(keys, return_inverse=True)
    n = uk.size
    pairs = np.stack([uk // k, uk % k], axis=1)
    cnt = np.bincount(inv, minlength=n).astype(np.float64)
    gj = ~np.isnan(jump)
    cnt_g = np.maximum(np.bincount(inv, weights=gj, minlength=n), 1)

    def gmean(x: np.ndarray) -> np.ndarray:
        return np.bincount(inv, weights=np.where(gj, x, 0.0), minlength=n) / cnt_g

    jz = np.nan_to_num(jump)
    cz = np.nan_to_num(conc)
    A, B = pairs[:, 0], pairs[:, 1]
    gap = np.linalg.norm(cen[A] - cen[B], axis=1) / np.maximum(rad[A] + rad[B], 1e-3)
    coplanar = 0.5 * (np.abs(np.sum(mn[A] * (cen[B] - cen[A]), 1)) + np.abs(np.sum(mn[B] * (cen[A] - cen[B]), 1)))
    chroma = np.linalg.norm(mc[A, 1:] - mc[B, 1:], axis=1)
    X = np.stack([
        np.log(cnt),
        cnt / np.maximum(np.minimum(perim[A], perim[B]), 1),
        gmean(jz),
        gmean((jz > 0.02).astype(float)),
        gmean(np.clip(cz, -1, 1)),
        gmean((cz < -0.2).astype(float)),
        gmean((cz > 0.2).astype(float)),
        np.bincount(inv, weights=dcol, minlength=n) / cnt,
        np.linalg.norm(mc[A] - mc[B], axis=1),
        np.abs(np.sum(mn[A] * mn[B], 1)),
        np.minimum(coplanar, 0.5),
        np.log(np.minimum(area[A], area[B])),
        np.log(np.maximum(area[A], area[B])),
        ((A <= n_planes) | (B <= n_planes)).astype(float),
        np.bincount(inv, weights=zb, minlength=n) / cnt,
        chroma,
        np.minimum(gap, 5.0),
    ], axis=1)
    return pairs, X


# ---------------------------------------------------------------- boosted trees as arrays

def export_gbt(clf) -> dict[str, np.ndarray]:
    """A fitted sklearn GradientBoostingClassifier (binary) as padded node arrays."""
    trees = [e[0].tree_ for e in clf.estimators_]
    m = max(t.node_count for t in trees)
    T = len(trees)
    feat = np.full((T, m), -2, np.int32)
    thr = np.zeros((T, m))
    left = np.full((T, m), -1, np.int32)
    right = np.full((T, m), -1, np.int32)
    val = np.zeros((T, m))
    for i, t in enumerate(trees):
        c = t.node_count
        feat[i, :c], thr[i, :c] = t.feature, t.threshold
        left[i, :c], right[i, :c] = t.children_left, t.children_right
        val[i, :c] = t.value[:, 0, 0]
    prior = float(np.clip(clf.init_.class_prior_[1], 1e-6, 1 - 1e-6))
    return {"feature": feat, "threshold": thr, "left": left, "right": right, "value": val,
            "init": np.array(np.log(prior / (1 - prior))), "learning_rate": np.array(clf.learning_rate),
            "depth": np.array(max(int(t.max_depth) for t in trees)),
            "feature_names": np.array(FEATURES)}


def gbt_probability(model: dict[str, np.ndarray], X: np.ndarray) -> np.ndarray:
    """P(same object) for each row of ``X`` from an exported boosted-tree model."""
    if X.shape[0] == 0:
        return np.zeros(0)
    feat, thr, left, right, val = (model[k] for k in ("feature", "threshold", "left", "right", "value"))
    T = feat.shape[0]
    node = np.zeros((T, X.shape[0]), np.int64)
    rows = np.arange(T)[:, None]
    for _ in range(int(model["depth"])):
        f = feat[rows, node]
        leaf = f < 0
        go_left = X[np.arange(X.shape[0])[None, :], np.maximum(f, 0)] <= thr[rows, node]
        nxt = np.where(go_left, left[rows, node], right[rows, node])
        node = np.where(leaf, node, nxt)
    raw = float(model["init"]) + float(model["learning_rate"]) * val[rows, node].sum(axis=0)
    return 1.0 / (1.0 + np.exp(-raw))


def fit_merge_classifier(X: np.ndarray, y: np.ndarray, seed: int = 0, n_estimators: int = 120,
                         max_depth: int = 3, min_samples_leaf: int = 10,
                         dull_colors: bool = False) -> dict[str, np.ndarray]:
    """Fit gradient boosting on pair features and labels (1 = same object) and export it.

    ``dull_colors`` adds a copy of the different-object pairs with their colour
    differences shrunk (x 0.1-0.6): generated props differ in hue far more than
    real ones, and the copy makes the classifier ask for geometric evidence too.
    """
    from sklearn.ensemble import GradientBoostingClassifier

    if X.shape[0] < 10 or len(np.unique(y)) < 2:
        raise NotBuiltError(f"cannot train the merge classifier: {X.shape[0]} pairs, classes {np.unique(y)}")
    if dull_colors:
        rng = np.random.default_rng(seed)
        neg = X[y == 0].copy()
        cols = [FEATURES.index(f) for f in ("color_boundary", "color_region", "chroma_region")]
        neg[:, cols] *= rng.uniform(0.1, 0.6, size=(neg.shape[0], 1))
        X, y = np.concatenate([X, neg]), np.concatenate([y, np.zeros(neg.shape[0], y.dtype)])
    clf = GradientBoostingClassifier(n_estimators=n_estimators, max_depth=max_depth, learning_rate=0.1,
                                     subsample=0.8, min_samples_leaf=min_samples_leaf, random_state=seed)
    clf.fit(X, y)
    return export_gbt(clf)


def save_merge_model(model: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write a merge model as .npz (no pickle)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **model)
    return path


def load_merge_model(path: str | Path | None = None) -> dict[str, np.ndarray]:
    """Load a merge model (default: the one shipped in inference/models/segmentation_merge.npz)."""
    path = Path(path) if path is not None else MODEL_PATH
    if not path.is_file():
        raise NotBuiltError(f"{path}: merge model not found (run tools/train_segmentation.py)")
    try:
        with np.load(path, allow_pickle=False) as z:
            model = {k: z[k] for k in z.files}
    except (ValueError, OSError) as exc:
        raise DataFormatError(path, f"not a merge model ({exc})") from None
    missing = {"feature", "threshold", "left", "right", "value", "init", "learning_rate", "depth"} - set(model)
    if missing:
        raise DataFormatError(path, f"merge model lacks {sorted(missing)}")
    if "feature_names" in model and tuple(model["feature_names"].tolist()) != FEATURES:
        raise DataFormatError(path, "merge model was trained on other features; retrain it")
    return model


# ---------------------------------------------------------------- merging

def merge_pairs(seg: np.ndarray, pairs: np.ndarray, prob: np.ndarray, threshold: float,
                cannot: float = 0.05) -> np.ndarray:
    """Union the segments of pairs with ``prob`` > ``threshold``, most probable first; returns the merged grid.

    A merge is refused when it would join two segments whose own pair is below
    ``cannot`` (stops chains such as table - leg - floor from fusing two objects).
    """
    k = int(seg.max()) + 1
    parent = np.arange(k)
    sel = prob > threshold
    order = np.argsort(-prob[sel], kind="stable")
    forbid = pairs[prob < cannot]
    for a, b in pairs[sel][order]:  # loop over candidate merges (tens), not pixels
        ra, rb = _root(parent, a), _root(parent, b)
        if ra == rb:
            continue
        if forbid.size:
            roots = _roots(parent)
            fa, fb = roots[forbid[:, 0]], roots[forbid[:, 1]]
            if np.any(((fa == ra) & (fb == rb)) | ((fa == rb) & (fb == ra))):
                continue
        parent[max(ra, rb)] = min(ra, rb)
    return _roots(parent)[seg]


def _roots(parent: np.ndarray) -> np.ndarray:
    """The root of every node of a union-find forest (vectorised pointer jumping)."""
    r = parent.copy()
    while True:
        nxt = r[r]
        if np.array_equal(nxt, r):
            return r
        r = nxt


def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return int(i)
