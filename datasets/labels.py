"""Ground-truth label images as the pipeline may use them (``--regions labels``).

``local_labels`` hides the ground truth's cross-view identity from everything downstream (linking
views is the region mapper's job); ``display_names`` turns global regions back into annotated object
names for the pictures, never for linking views.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from supportmap.datasets.types import SceneAnnotations


def local_labels(labels: np.ndarray, seed: int, view: int, min_pixels: int = 0) -> np.ndarray:
    """Ground-truth labels renumbered to local ids 1..n by a per-view deterministic shuffle.

    The label values are consistent across views; shuffling them per view makes sure nothing
    downstream can link views through them (that is the region mapper's job). Regions smaller
    than ``min_pixels`` become 0.
    """
    lab = np.asarray(labels, dtype=np.int64)
    ids, counts = np.unique(lab[lab > 0], return_counts=True)
    ids = ids[counts >= min_pixels]
    rng = np.random.default_rng([int(seed), int(view)])
    lut = np.zeros(int(lab.max(initial=0)) + 1, np.int32)
    lut[ids] = rng.permutation(len(ids)).astype(np.int32) + 1
    return lut[lab]


def display_names(annotations: SceneAnnotations | None, table: np.ndarray, region_ids: list[int],
                  truth: list[np.ndarray], local: list[np.ndarray]) -> dict[int, str]:
    """Display names of global regions: the annotated object most of its local regions come from.

    ``truth[v]`` is view v's ground-truth label image and ``local[v]`` its local labels made from it by
    ``local_labels`` (a bijection on the ground-truth ids it keeps); ``table`` is T_R as a
    (views, regions) array of local ids. Regions whose sources are not annotated get no name.
    """
    if annotations is None:
        return {}
    known = {o.id: o.name for o in annotations.objects}
    origin = []
    for gt, lab in zip(truth, local):
        m = lab > 0
        inv = np.zeros(int(lab.max(initial=0)) + 1, np.int64)
        inv[lab[m]] = gt[m]          # local ids come from a bijection on ground-truth ids
        origin.append(inv)
    out = {}
    for c, g in enumerate(region_ids):
        src = [int(origin[v][table[v, c]]) for v in range(len(local)) if 0 < table[v, c] < len(origin[v])]
        src = [s for s in src if s in known]
        if src:
            out[g] = known[Counter(src).most_common(1)[0][0]]
    return out
