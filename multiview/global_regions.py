"""Per-view results carried to global regions through the region table T_R (thesis 4.3-4.4).

The structure class of a global region is the majority over the views that see it; a view's support
relations are relabelled from local to global ids; a target given by template images is the global
region under the most confident detection over all views.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from supportmap.datasets.types import StructureClass, SupportRelation, SupportType, View


def majority(values: list[str]) -> str:
    """Most common value; ties broken by name so the result is deterministic."""
    counts = Counter(values)
    return max(sorted(counts), key=lambda v: counts[v])


def global_classes(table: np.ndarray, region_ids: list[int], classes: list[dict]) -> dict[int, str]:
    """Structure class of each global region: the majority over the views that see it (prop when none says).

    ``table`` is T_R as a (views, regions) array of local ids, ``classes[v]`` view v's local id -> class.
    """
    out = {}
    for c, g in enumerate(region_ids):
        votes = [classes[v][int(table[v, c])] for v in range(len(classes)) if int(table[v, c]) in classes[v]]
        out[g] = majority(votes) if votes else StructureClass.PROP.value
    return out


def to_global(rels: list[SupportRelation], lut: np.ndarray) -> list[SupportRelation]:
    """Relabel one view's relations through T_R (``lut``: local id -> global id); relations with an unmapped
    end (or the floor 0) are dropped, as are those that become a region on itself."""
    out = set()
    for r in rels:
        a = int(lut[r.supported]) if 0 < r.supported < len(lut) else 0
        b = int(lut[r.supporter]) if 0 < r.supporter < len(lut) else 0
        if a > 0 and b > 0 and a != b:
            out.add(SupportRelation(a, b, SupportType(r.type)))
    return sorted(out)


def detect_global_region(templates: list[np.ndarray], views: list[View], labels: list[np.ndarray],
                         regions: list[np.ndarray], **detection) -> int | None:
    """The global region under the most confident template detection over all views, or None when no view
    finds it. ``labels`` are the local region images, ``regions`` the global ones; ``detection`` holds
    ``detect_target``'s keywords."""
    from supportmap.inference.detection import detect_target

    best: tuple[float, int] | None = None
    for view, lab, reg in zip(views, labels, regions):
        det = detect_target(view, lab, templates, **detection)
        if not det.found or det.mask is None:
            continue
        ids, counts = np.unique(reg[det.mask & (reg > 0)], return_counts=True)
        if len(ids) and (best is None or det.score > best[0]):
            best = (float(det.score), int(ids[np.argmax(counts)]))
    return None if best is None else best[1]
