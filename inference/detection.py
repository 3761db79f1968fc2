"""Target detection from template images (thesis 2.4, Procedure 1).

SIFT features of each template of the object of interest are matched against
the view, outliers are removed by RANSAC, and the segments holding the inliers
are merged into one target region: segments contributing under TH_CONTRI of
the inliers are dropped, fewer than TH_INLIERS inliers means "not found",
connected blobs farther than TH_DISTANCE pixels from the blob with the most
inliers are dropped, and the rest is merged. The template with the most
inliers wins.

Beyond the thesis, a colour cue takes over when SIFT finds too few inliers (small,
weakly textured props): the segment whose HSV histogram is closest to the templates'
(Bhattacharyya coefficient at least TH_COLOUR) is the target, merged with touching
segments that pass too. Such a detection scores its colour similarity (under 1), so a
SIFT detection (score = inliers >= TH_INLIERS) always ranks above it.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.native import read_color
from supportmap.datasets.types import Sequence, View

log = logging.getLogger(__name__)


@dataclass
class Detection:
    """The target region found in a view (``found`` False when Procedure 1 exits with "no match")."""

    found: bool
    regions: list[int] = field(default_factory=list)  # local label ids merged into the target
    mask: np.ndarray | None = None  # HxW bool, the merged target region
    inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # kept inlier pixels (u, v) in the view
    template_index: int = -1
    score: float = 0.0  # number of kept inliers (SIFT), or the colour similarity in [0, 1] (colour cue)
    cue: str = "sift"  # "sift" (Procedure 1) or "colour" (the histogram cue)


def load_templates(seq: Sequence, obj_id: int) -> list[np.ndarray]:
    """The template images (RGB uint8) of object ``obj_id`` of a sequence (templates/<id>/*.png)."""
    paths = seq.templates.get(int(obj_id))
    if not paths:
        where = (seq.root or Path(".")) / "templates" / str(obj_id)
        raise DataFormatError(where, f"no template images for object {obj_id}")
    return [read_color(p) for p in paths]


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def sift_features(image: np.ndarray, n_features: int = 0, contrast: float = 0.04,
                  upscale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoint positions (N x 2, u v, in ``image`` pixels) and descriptors (N x 128 float32).

    ``contrast`` is SIFT's contrast threshold (Lowe's 0.04 in OpenCV units; lower finds
    more keypoints on weakly textured surfaces); ``upscale`` enlarges the image first
    so that small objects yield keypoints.
    """
    sift = cv2.SIFT_create(nfeatures=n_features, contrastThreshold=contrast)
    gray = _gray(image)
    if upscale != 1.0:
        gray = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_LINEAR)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    pts = np.array([k.pt for k in kps], np.float32)
    if upscale != 1.0:
        pts = (pts + 0.5) / upscale - 0.5
    return pts, desc.astype(np.float32)


_FEATURE_CACHE: OrderedDict = OrderedDict()
_FEATURE_CACHE_SIZE = 64  # a few views and their objects' templates


def _memo(image: np.ndarray, params: tuple, compute):
    """``compute(image)`` remembered by the image's content and ``params`` (a small LRU cache)."""
    img = np.ascontiguousarray(image)
    key = (hashlib.blake2b(img.data, digest_size=16).digest(), img.shape, params)
    hit = _FEATURE_CACHE.get(key)
    if hit is not None:
        _FEATURE_CACHE.move_to_end(key)
        return hit
    out = compute(img)
    _FEATURE_CACHE[key] = out
    if len(_FEATURE_CACHE) > _FEATURE_CACHE_SIZE:
        _FEATURE_CACHE.popitem(last=False)
    return out


def cached_features(image: np.ndarray, contrast: float = 0.04, upscale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """sift_features of ``image``, remembered by content: every template of every object is
    matched against the same view, and every template against many views."""
    return _memo(image, ("sift", float(contrast), float(upscale)),
                 lambda img: sift_features(img, contrast=contrast, upscale=upscale))


def match_template(t_pts: np.ndarray, t_desc: np.ndarray, v_pts: np.ndarray, v_desc: np.ndarray,
                   ratio: float = 0.75, geometry: str = "homography", ransac_px: float = 5.0,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """View positions (n x 2) of the RANSAC inliers among ratio-tested template-to-view SIFT matches,
    and the template-to-view homography when one was fitted (else None).

    ``ratio`` is Lowe's test (Lowe 2004: 0.8; 0.75 is stricter against clutter);
    ``geometry`` is "homography" (planar faces), "fundamental" or "both" (the one with more inliers).
    """
    empty = np.zeros((0, 2), np.float32)
    if t_desc.shape[0] < 2 or v_desc.shape[0] < 2:
        return empty, None
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(t_desc, v_desc, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 4:
        return empty, None
    src = t_pts[[m.queryIdx for m in good]]
    dst = v_pts[[m.trainIdx for m in good]]
    best = np.zeros(0, bool)
    hom = None
    cv2.setRNGSeed(seed)
    if geometry in ("homography", "both"):
        hom, inl = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px, maxIters=2000, confidence=0.995)
        if inl is not None:
            best = inl.ravel().astype(bool)
    if geometry in ("fundamental", "both") and len(good) >= 8:
        _, inl = cv2.findFundamentalMat(src, dst, cv2.FM_RANSAC, ransac_px / 2, 0.995)
        if inl is not None and inl.ravel().astype(bool).sum() > best.sum():
            best = inl.ravel().astype(bool)
            hom = None
    if geometry not in ("homography", "fundamental", "both"):
        raise ValueError(f"unknown geometry {geometry!r} (homography, fundamental or both)")
    dst = dst[best] if best.size else dst[:0]
    # several template points may land on one view point: count each view point once
    return (np.unique(np.round(dst, 1), axis=0) if dst.size else dst), hom


def plausible_homography(hom: np.ndarray, template_shape: tuple[int, ...], view_shape: tuple[int, int],
                         max_share: float = 0.25) -> bool:
    """True when ``hom`` maps the template's frame to a convex quadrilateral covering under
    ``max_share`` of the view (degenerate fits to a handful of stray matches are not)."""
    h, w = template_shape[:2]
    quad = cv2.perspectiveTransform(np.array([[[0, 0], [w, 0], [w, h], [0, h]]], np.float64), hom)[0]
    if not np.all(np.isfinite(quad)):
        return False
    area = cv2.contourArea(quad.astype(np.float32))
    return bool(cv2.isContourConvex(quad.astype(np.float32)) and 0 < area < max_share * view_shape[0] * view_shape[1])


def template_footprint(template: np.ndarray, hom: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The view pixels covered by the template's object (its non-black pixels) mapped by ``hom``."""
    mask = (_gray(template) > 0).astype(np.uint8)
    return cv2.warpPerspective(mask, hom, (shape[1], shape[0]), flags=cv2.INTER_NEAREST) > 0


# Procedure 1's thresholds, the thesis' values (2.4): a segment must hold 10 % of the inliers (TH_CONTRI), a
# match at least 7 inliers (TH_INLIERS), a blob lie within 100 pixels of the best one at 640 x 480 (TH_DISTANCE)
TH_CONTRI = 0.1
TH_INLIERS = 7
TH_DISTANCE = 100.0


def merge_inlier_segments(labels: np.ndarray, inliers: np.ndarray, th_contri: float = TH_CONTRI,
                          th_inliers: int = TH_INLIERS, th_distance: float = TH_DISTANCE,
                          footprint: np.ndarray | None = None, min_cover: float = 0.3) -> Detection:
    """Procedure 1: the target region from the inliers (u, v) of one template and a segmented image.

    th_contri, th_inliers, th_distance: TH_CONTRI, TH_INLIERS, TH_DISTANCE of Procedure 1.
    Beyond the thesis: with a ``footprint`` (the template mapped by its homography), a
    segment is also dropped when under ``min_cover`` of its area lies inside it (a
    table holding a few inliers along an object's rim is not part of the object).
    """
    n = int(inliers.shape[0])
    if n < th_inliers:
        return Detection(False, score=float(n), inliers=inliers)
    h, w = labels.shape
    u = np.clip(np.round(inliers[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(inliers[:, 1]).astype(int), 0, h - 1)
    seg_of = labels[v, u]
    # {S_k}: segments containing inliers; contri{S_k} = ns_k / n; discard under TH_CONTRI
    ids, ns = np.unique(seg_of[seg_of > 0], return_counts=True)
    keep = ids[ns / n >= th_contri]
    if footprint is not None and keep.size:
        area = np.bincount(labels.ravel(), minlength=int(keep.max()) + 1)
        inside = np.bincount(labels[footprint], minlength=area.size)
        keep = keep[inside[keep] >= min_cover * area[keep]]
    if keep.size == 0:
        return Detection(False, score=0.0, inliers=inliers[:0])
    mask = np.isin(labels, keep)
    # {CC_k}: connected blobs of the remaining segments; CC_max holds the most inliers
    n_cc, cc = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    in_mask = mask[v, u]
    cc_of = cc[v, u][in_mask]
    counts = np.bincount(cc_of, minlength=n_cc)
    counts[0] = 0
    cmax = int(np.argmax(counts))
    # d_k: minimum pixel distance of each blob to CC_max; discard blobs with d_k > TH_DISTANCE
    dist = cv2.distanceTransform((cc != cmax).astype(np.uint8), cv2.DIST_L2, 5)
    from scipy import ndimage

    d_k = np.asarray(ndimage.minimum(dist, cc, index=np.arange(n_cc)))
    blobs = np.flatnonzero(d_k <= th_distance)
    blobs = blobs[blobs > 0]
    mask = np.isin(cc, blobs)
    regions = sorted(int(s) for s in np.unique(labels[mask]) if s > 0)
    kept = in_mask.copy()
    kept[in_mask] = np.isin(cc_of, blobs)
    final = inliers[kept]
    # "Update n": the merged region must still hold TH_INLIERS inliers
    if final.shape[0] < th_inliers:
        return Detection(False, score=float(final.shape[0]), inliers=final)
    return Detection(True, regions, mask, final, -1, float(final.shape[0]))


# ---------------------------------------------------------------- the colour cue

COLOUR_BINS = (36, 16, 8)  # hue x saturation x value; finer than 18 x 8 x 1, which confuses absent
# objects of a similar hue with present ones (tools/bench_detection.py on generated scenes)


def _colour_bins(image: np.ndarray, bins: tuple[int, int, int] = COLOUR_BINS) -> np.ndarray:
    """The HSV histogram bin of every pixel of an RGB image (HxW int32)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.int32)
    nh, ns, nv = bins
    h = np.minimum(hsv[..., 0] * nh // 180, nh - 1)
    return (h * ns + hsv[..., 1] * ns // 256) * nv + hsv[..., 2] * nv // 256


def colour_histogram(image: np.ndarray, mask: np.ndarray | None = None,
                     bins: tuple[int, int, int] = COLOUR_BINS) -> np.ndarray:
    """Normalised HSV histogram of the pixels of ``image`` under ``mask`` (default: its non-black pixels)."""
    if mask is None:
        mask = _gray(image) > 0
    hist = np.bincount(_colour_bins(image, bins)[mask], minlength=int(np.prod(bins))).astype(np.float64)
    return hist / max(hist.sum(), 1.0)


def region_histograms(image: np.ndarray, labels: np.ndarray,
                      bins: tuple[int, int, int] = COLOUR_BINS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(region ids, pixel counts, R x B normalised HSV histograms) of the labelled regions of ``image``."""
    nb = int(np.prod(bins))
    sel = labels > 0
    ids, inv = np.unique(labels[sel], return_inverse=True)
    pixel_bins = _memo(image, ("bins", tuple(bins)), lambda img: _colour_bins(img, bins))
    flat = inv.ravel() * nb + pixel_bins[sel]
    hist = np.bincount(flat, minlength=ids.size * nb).reshape(ids.size, nb).astype(np.float64)
    counts = hist.sum(1)
    return ids, counts.astype(np.int64), hist / np.maximum(counts, 1.0)[:, None]


def effective_colours(hist: np.ndarray) -> float:
    """exp(entropy) of a normalised histogram: the number of equally filled bins it amounts to."""
    p = hist[hist > 0]
    return float(np.exp(-np.sum(p * np.log(p))))


def colour_detection(view: View, labels: np.ndarray, templates: list[np.ndarray], th_colour: float = 0.6,
                     min_pixels: int = 30, max_share: float = 0.25, min_valid: float = 0.5,
                     max_colours: float = 100.0, bins: tuple[int, int, int] = COLOUR_BINS) -> Detection:
    """The colour cue: the segment most similar in HSV histogram to a template, with its touching look-alikes.

    Similarity is the Bhattacharyya coefficient sum(sqrt(p q)) (1 = same histogram); a segment
    needs at least ``th_colour`` (measured: present props >= 0.59, absent ones mostly < 0.53),
    ``min_pixels`` pixels, under ``max_share`` of the view (not a floor, wall or table top) and a
    depth reading on ``min_valid`` of its pixels. Look-alike segments (score >= ``th_colour``)
    connected to the best one are merged into it, as Procedure 1 merges segments. Only
    templates of a few dominant colours speak (``max_colours`` effective bins; measured:
    generated props 7-21, multi-coloured noise textures 560-1020): colour says nothing
    about an object printed in every colour.
    """
    tpl = [colour_histogram(t, bins=bins) for t in templates]
    speaks = [i for i, h in enumerate(tpl) if effective_colours(h) <= max_colours]
    ids, counts, hist = region_histograms(view.color, labels, bins)
    if ids.size == 0 or not speaks:
        return Detection(False, cue="colour")
    tpl = np.stack([tpl[i] for i in speaks])
    sim = np.sqrt(hist) @ np.sqrt(tpl).T  # R x T Bhattacharyya coefficients
    best_t = np.argmax(sim, axis=1)
    score = sim[np.arange(ids.size), best_t]
    valid = np.bincount(np.searchsorted(ids, labels[(labels > 0) & view.valid]), minlength=ids.size)
    ok = (counts >= min_pixels) & (counts < max_share * labels.size) & (valid >= min_valid * counts)
    score = np.where(ok, score, 0.0)
    b = int(np.argmax(score))
    if score[b] < th_colour:
        return Detection(False, score=0.0, cue="colour")
    look_alike = ids[score >= th_colour]
    _, cc = cv2.connectedComponents(np.isin(labels, look_alike).astype(np.uint8), connectivity=8)
    mask = np.isin(cc, np.unique(cc[labels == ids[b]]))
    regions = sorted(int(r) for r in np.unique(labels[mask]) if r > 0)
    return Detection(True, regions, mask, np.zeros((0, 2)), speaks[int(best_t[b])], float(score[b]), cue="colour")


def detect_target(view: View, labels: np.ndarray, templates: list[np.ndarray], th_contri: float = TH_CONTRI,
                  th_inliers: int = TH_INLIERS, th_distance: float = TH_DISTANCE, *, ratio: float = 0.85,
                  geometry: str = "homography", ransac_px: float = 5.0, contrast: float = 0.01,
                  upscale: float = 2.0, min_cover: float = 0.3, colour: bool = True, th_colour: float = 0.6,
                  seed: int = 0) -> Detection:
    """Detect the object of ``templates`` in ``view`` over the segmentation ``labels`` (Procedure 1).

    Every template is tried; the one whose merged region keeps the most inliers wins.
    ``th_distance`` is in pixels of the view; ``min_cover`` > 0 adds the footprint check of
    merge_inlier_segments (0 = Procedure 1 alone). ``ratio``, ``contrast`` and ``upscale``
    (SIFT on weakly textured, small props) were measured on generated scenes with
    tools/bench_detection.py; the thesis used dense SIFT. When no template
    keeps ``th_inliers`` inliers and ``colour`` is on, the colour cue decides (colour_detection
    with ``th_colour``).
    """
    if labels.shape != view.shape:
        raise DataFormatError(view.name or "view", f"labels {labels.shape} do not match the view {view.shape}")
    v_pts, v_desc = cached_features(view.color, contrast=contrast, upscale=upscale)
    best = Detection(False)
    for i, tpl in enumerate(templates):
        t_pts, t_desc = cached_features(tpl, contrast=contrast)
        inl, hom = match_template(t_pts, t_desc, v_pts, v_desc, ratio=ratio, geometry=geometry,
                                  ransac_px=ransac_px, seed=seed)
        foot = None
        if hom is not None and inl.shape[0] >= th_inliers:
            if not plausible_homography(hom, tpl.shape, labels.shape):
                inl = inl[:0]  # a degenerate fit: no match
            elif min_cover > 0:
                foot = template_footprint(tpl, hom, labels.shape)
        det = merge_inlier_segments(labels, inl, th_contri, th_inliers, th_distance, foot, min_cover)
        det.template_index = i
        if (det.found, det.score) > (best.found, best.score):
            best = det
    if not best.found and colour:
        det = colour_detection(view, labels, templates, th_colour)
        if det.found:
            return det
    return best
