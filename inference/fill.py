"""Label-image helpers: nearest-label fill of holes and sequential renumbering."""

from __future__ import annotations

import functools

import numpy as np


def fill_nearest(seg: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """Give every unlabelled valid pixel the label of the nearest labelled pixel (0 off ``valid``; None = all valid).

    Nearest as scipy's exact Euclidean feature transform picks it: among equally near
    pixels the one in the leftmost column, then the topmost row.
    """
    hole = seg == 0
    if hole.all():
        return seg
    seg = np.array(seg, np.int32)
    if hole.any():
        want = np.flatnonzero(hole if valid is None else hole & valid)
        near = _ring_nearest(seg, hole, want)
        if near is None:  # pixels far from any label: the full transform
            from scipy import ndimage

            iv, iu = ndimage.distance_transform_edt(hole, return_distances=False, return_indices=True)
            iv *= seg.shape[1]
            iv += iu
            seg = np.take(seg, iv)  # flat indices into seg
        else:
            seg.ravel()[want] = near
    if valid is not None:
        seg *= np.asarray(valid, bool)
    return seg


@functools.lru_cache(maxsize=8)
def _ring_offsets(r2: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dv, du) with 0 < dv^2 + du^2 <= ``r2``, by distance, then column, then row."""
    r = int(np.sqrt(r2))
    dv, du = (a.ravel() for a in np.mgrid[-r:r + 1, -r:r + 1])
    d2 = dv * dv + du * du
    keep = (d2 > 0) & (d2 <= r2)
    order = np.lexsort((dv[keep], du[keep], d2[keep]))
    return dv[keep][order], du[keep][order]


def _ring_nearest(seg: np.ndarray, hole: np.ndarray, want: np.ndarray, stages: tuple = (2, 8, 32, 72),
                  budget: int = 160_000) -> np.ndarray | None:
    """Labels of the nearest non-hole pixels of the flat pixels ``want`` (scipy's tie order), searched in
    growing discs; None when a disc would test over ``budget`` pixels (the full transform is cheaper then)."""
    h, w = seg.shape
    r = int(np.sqrt(stages[-1]))
    W = w + 2 * r  # padded by the largest disc's radius: no bounds tests
    feature = np.zeros((h + 2 * r, W), bool)
    feature[r:r + h, r:r + w] = ~hole
    labels = np.zeros((h + 2 * r, W), np.int32)
    labels[r:r + h, r:r + w] = seg
    feature, labels = feature.ravel(), labels.ravel()
    v, u = np.divmod(want, w)
    base = ((v + r) * W + (u + r)).astype(np.int32)
    out = np.zeros(want.size, np.int32)
    todo = np.arange(want.size)
    for r2 in stages:
        dv, du = _ring_offsets(r2)
        if todo.size * dv.size > budget:
            return None
        at = base[todo, None] + (dv * W + du).astype(np.int32)
        hit = feature[at]
        first = np.argmax(hit, axis=1)  # the first offset in tie order holding a label, if any
        rows = np.arange(todo.size)
        found = hit[rows, first]
        out[todo[found]] = labels[at[rows[found], first[found]]]
        todo = todo[~found]
        if todo.size == 0:
            return out
    return None


def relabel_sequential(seg: np.ndarray) -> np.ndarray:
    """Labels renumbered 1..n in raster order of first appearance (0 stays 0)."""
    flat = seg.ravel()
    if flat.size == 0:
        return np.zeros(seg.shape, np.int32)
    # a label first appears at the start of a run of equal labels: order the runs' labels instead of the pixels
    starts = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.concatenate([flat[:1], flat[starts]])
    ids, first = np.unique(runs, return_index=True)
    ids = ids[np.argsort(first)]
    ids = ids[ids != 0]
    lut = np.zeros(int(flat.max()) + 1, np.int32)
    lut[ids] = np.arange(1, ids.size + 1, dtype=np.int32)
    return lut[seg]
