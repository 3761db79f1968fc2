"""Target detection counts over a labelled sequence (thesis 2.4; precision and recall in the sense of 3.3, 3.4).

Every template object of a sequence is searched for in every view. A view where the
object shows at least ``min_pixels`` labelled pixels is a *present* case; a view where
it shows none, or a template of an object of another scene, is an *absent* case;
views showing 1..min_pixels-1 pixels of the object are not counted.
"""

from __future__ import annotations

import inspect
import time
from typing import Callable, Literal, Mapping

import numpy as np

from supportmap.config import DetectionConfig
from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.datasets.types import Sequence, View
from supportmap.inference.detection import detect_target, load_templates

MIN_IOU = 0.5  # a detection is "in the right place" at IoU >= 0.5 with the true object (PASCAL VOC rule)


def detection_kwargs(config: DetectionConfig | None) -> dict:
    """The keyword arguments of detect_target taken from a DetectionConfig (defaults when None)."""
    params = (config or DetectionConfig()).model_dump()
    accepted = inspect.signature(detect_target).parameters
    return {k: v for k, v in params.items() if k in accepted}


def view_regions(view: View, regions: Literal["labels", "segment"] = "labels",
                 min_region: int = 50) -> np.ndarray:
    """The segmentation detection merges: ground-truth regions (``labels``) or segment_view (``segment``)."""
    from supportmap.inference.segmentation import regions_from_labels, segment_view

    if regions == "labels":
        return regions_from_labels(view.labels, min_region)[0]
    if regions == "segment":
        return segment_view(view)
    raise ConfigError(f"unknown regions {regions!r} for detection (labels or segment)")


def correct_detection(mask: np.ndarray | None, true: np.ndarray, min_iou: float = MIN_IOU) -> bool:
    """True when the detected ``mask`` overlaps the ``true`` object mask with IoU >= ``min_iou``."""
    if mask is None or not true.any():
        return False
    inter = float(np.count_nonzero(mask & true))
    union = float(np.count_nonzero(mask | true))
    return union > 0 and inter / union >= min_iou


def detection_counts(seq: Sequence, config: DetectionConfig | None = None, min_pixels: int = 50, *,
                     absent: Mapping[int, list[np.ndarray]] | None = None,
                     regions: Literal["labels", "segment"] = "labels", min_iou: float = MIN_IOU,
                     on_call: Callable[[dict], None] | None = None) -> dict:
    """Run detect_target for every template object in every view of ``seq``; count the outcomes.

    Cases, per (view, object): *present* when the object has >= ``min_pixels`` labelled
    pixels in the view; *absent* when it has none, and for every entry of ``absent``
    (templates of objects of another scene, keyed by any id) in every view.

    - tp: present, found, and the detected mask has IoU >= ``min_iou`` with the true object;
    - fp: found while absent, or present and found with IoU < ``min_iou`` (the wrong place);
    - fn: present and not found, or found in the wrong place (such a call counts as fp and fn);
    - tn: absent and not found.

    So precision = tp / (tp + fp) and recall = tp / (tp + fn). ``calls`` counts detect_target
    calls, ``seconds`` / ``cpu_seconds`` their summed wall / process time. ``on_call`` (if given)
    receives one dict per call (view, object, present, pixels, found, correct, cue, score, seconds).
    """
    kw = detection_kwargs(config)
    out = {"tp": 0, "fp": 0, "fn": 0, "tn": 0, "calls": 0, "seconds": 0.0, "cpu_seconds": 0.0}
    if not seq.templates:
        return out
    if not seq.has_labels:
        raise DataFormatError(seq.root or "sequence", "views without labels/: detection cannot be scored")
    own = {oid: load_templates(seq, oid) for oid in sorted(seq.templates)}
    cases = [(oid, tpl, True) for oid, tpl in own.items()]
    cases += [(-int(k), tpl, False) for k, tpl in sorted((absent or {}).items())]
    for vi, view in enumerate(seq.views):
        labels = view_regions(view, regions, min_pixels)
        for oid, templates, same_scene in cases:
            true = view.labels == oid if same_scene else np.zeros(view.shape, bool)
            pixels = int(np.count_nonzero(true))
            if 0 < pixels < min_pixels:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            det = detect_target(view, labels, templates, **kw)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            out["calls"] += 1
            out["seconds"] += dt
            out["cpu_seconds"] += dc
            present = pixels >= min_pixels
            ok = bool(det.found and correct_detection(det.mask, true, min_iou))
            if present:
                out["tp" if ok else "fn"] += 1
                out["fp"] += int(det.found and not ok)
            else:
                out["fp" if det.found else "tn"] += 1
            if on_call is not None:
                on_call({"view": vi, "object": oid, "present": present, "pixels": pixels,
                         "found": bool(det.found), "correct": ok, "cue": det.cue if det.found else "",
                         "score": float(det.score), "seconds": dt, "cpu_seconds": dc})
    return out


def precision_recall(counts: Mapping[str, float]) -> tuple[float, float]:
    """(precision, recall) from detection_counts' tp / fp / fn (0.0 when undefined)."""
    tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
    return (tp / (tp + fp) if tp + fp else 0.0), (tp / (tp + fn) if tp + fn else 0.0)
