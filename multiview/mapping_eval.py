"""Scoring a region-mapping table against ground-truth object labels, and test inputs made from them."""

from __future__ import annotations

import numpy as np

from supportmap.multiview.region_table import RegionTable


def permute_labels(labels: np.ndarray, seed: int) -> tuple[np.ndarray, dict[int, int]]:
    """Relabel a global-id image with random local ids 1..n; returns (local image, local -> global)."""
    ids = np.unique(labels)
    ids = ids[ids > 0]
    perm = np.random.default_rng(seed).permutation(len(ids)) + 1
    lut = np.zeros(int(labels.max(initial=0)) + 1, dtype=np.int32)
    lut[ids] = perm
    return lut[labels], {int(p): int(g) for p, g in zip(perm, ids)}


def mapping_scores(table: RegionTable, truth: list[np.ndarray], local: list[np.ndarray],
                   min_pixels: int = 100) -> dict[str, float]:
    """Unique-id rate (objects in >= 2 views with exactly one global region) and pixel purity.

    Each (view, local region) is assigned the truth object covering most of its pixels;
    regions under ``min_pixels`` are ignored.
    """
    owner: dict[int, set[int]] = {}  # truth object -> predicted global ids
    seen: dict[int, set[int]] = {}  # truth object -> views
    mass: dict[int, dict[int, int]] = {}  # predicted gid -> truth object -> pixels
    for v, (t, l) in enumerate(zip(truth, local)):
        sel = (l > 0) & (t > 0)
        pairs, counts = np.unique(np.stack([l[sel], t[sel]], axis=1), axis=0, return_counts=True)
        for loc in np.unique(pairs[:, 0]) if len(pairs) else []:
            rows = pairs[:, 0] == loc
            total = counts[rows].sum()
            if total < min_pixels:
                continue
            obj = int(pairs[rows][np.argmax(counts[rows]), 1])
            gid = table.global_of(v, int(loc))
            owner.setdefault(obj, set()).add(gid)
            seen.setdefault(obj, set()).add(v)
            for o, c in zip(pairs[rows, 1], counts[rows]):
                mass.setdefault(gid, {}).setdefault(int(o), 0)
                mass[gid][int(o)] += int(c)
    multi = [o for o, vs in seen.items() if len(vs) >= 2]
    unique = sum(len(owner[o]) == 1 and 0 not in owner[o] for o in multi)
    pure = sum(max(m.values()) for g, m in mass.items() if g)
    total = sum(sum(m.values()) for g, m in mass.items() if g)
    return {
        "objects_multi_view": float(len(multi)),
        "unique_rate": unique / len(multi) if multi else 1.0,
        "purity": pure / total if total else 1.0,
        "n_global": float(table.n_global),
        "n_objects": float(len(seen)),
    }
