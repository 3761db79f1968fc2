"""Checks on a registered sequence: views that disagree with their neighbours, intrinsics that do not fit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from supportmap.datasets.types import View
from supportmap.registration.features import ViewFeatures, match_features
from supportmap.registration.fusion import grid_world_points
from supportmap.registration.pairwise import PairReport, free_space_violation, overlap_fraction
from supportmap.registration.ransac import ransac_rigid


def grid_surface(view: View, stride: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (Nx3) and int16 colours (Nx3) of the depth readings on a ``stride`` pixel grid."""
    ok = view.depth[::stride, ::stride] > 0
    return grid_world_points(view, None, ok, stride), view.color[::stride, ::stride][ok].astype(np.int16)


def pair_agreement(view_a: View, view_b: View, pose_a: np.ndarray, pose_b: np.ndarray, stride: int = 4,
                   margin: float = 0.03, colour_tolerance: int = 40,
                   surface_b: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, int]:
    """Share of b's surface points landing on a's surface (within ``margin``) whose colours also agree.

    Returns (colour agreement among the geometrically agreeing points, how many agree geometrically);
    colours are compared after a per-channel gain (auto exposure), within ``colour_tolerance`` of 255.
    A view of another scene can align its floor and walls with the sequence (FPFH finds that), but the
    colours of what it shows then disagree. ``surface_b``: ``grid_surface(view_b, stride)``, when known.
    """
    pts, col = grid_surface(view_b, stride) if surface_b is None else surface_b
    rel = np.linalg.inv(pose_a) @ pose_b
    p = pts @ rel[:3, :3].T + rel[:3, 3]
    ka = view_a.intrinsics
    front = p[:, 2] > 1e-6
    zs = np.where(front, p[:, 2], 1.0)
    u = np.rint(p[:, 0] * ka.fx / zs + ka.cx).astype(int)
    v = np.rint(p[:, 1] * ka.fy / zs + ka.cy).astype(int)
    h, w = view_a.depth.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, zz, col = u[inside], v[inside], p[inside, 2], col[inside]
    d = view_a.depth[v, u]
    geo = (d > 0) & (np.abs(zz - d) < margin)
    n = int(geo.sum())
    if n == 0:
        return 0.0, 0
    ca, cb = view_a.color[v[geo], u[geo]].astype(np.float64), col[geo].astype(np.float64)
    gain = np.median(ca, axis=0) / np.maximum(np.median(cb, axis=0), 1.0)  # exposure differs between frames
    diff = np.abs(ca - cb * gain).max(axis=1)
    return float(np.mean(diff < colour_tolerance)), n


def pair_colour_agreement(view_i: View, view_j: View, transform: np.ndarray, min_points: int = 200,
                          surfaces: tuple | None = None) -> float | None:
    """Colour agreement of a registered pair (``transform`` = pose of j in i's frame), the lower of both ways.

    None when the views share fewer than ``min_points`` surface points under the transform.
    ``surfaces``: ``(grid_surface(view_i), grid_surface(view_j))``, when known (each view is in several pairs).
    """
    eye = np.eye(4)
    si, sj = (None, None) if surfaces is None else surfaces
    a, na = pair_agreement(view_i, view_j, eye, transform, surface_b=sj)
    b, nb = pair_agreement(view_j, view_i, transform, eye, surface_b=si)
    if min(na, nb) < min_points:
        return None
    return min(a, b)


def colour_outliers(scores: dict, median: float, factor: float = 4.0, floor: float = 0.15) -> dict:
    """The entries of ``scores`` (None = unknown) whose disagreement 1 - s exceeds ``factor`` times the median's.

    The median disagreement is the sequence's own level of colour noise (sensor noise, blur, colour and
    depth out of register: ~0.02 on generated views, ~0.15 on 7-Scenes); a wrong alignment or a view of
    another scene disagrees several times more (measured 0.26 against 0.02). ``floor``: never flag less.
    """
    limit = max(factor * (1.0 - median), floor)
    return {k: s for k, s in scores.items() if s is not None and 1.0 - s > limit}


def focal_scale_fit(feats: list[ViewFeatures], pairs: list[PairReport], ratio_test: float = 0.75,
                    ransac_iterations: int = 200, ransac_threshold: float = 0.02, max_pairs: int = 4,
                    scales: tuple[float, ...] = (0.7, 0.77, 0.85, 0.92, 1.0, 1.08, 1.18, 1.3, 1.43),
                    seed: int = 0, probe_gain: float = 1.05) -> dict[str, tuple[float, int, int]]:
    """Which scale of fx (and of fy) makes the SIFT matches of the best pairs most rigid.

    The 3D points of matched keypoints are re-lifted with the focal length scaled by s (x or y
    divided by s) and RANSAC's inlier count summed over up to ``max_pairs`` pairs with the most
    matches. Wrong intrinsics bend the back-projected geometry, so the count peaks away from
    s = 1. The scales next to 1 are tried first: when neither beats s = 1 by ``probe_gain`` the
    count peaks at 1 and the other scales are skipped (measured: correct intrinsics within 1 % of
    the count at 1 on 7-Scenes and generated scenes, fx off by 1.3 gives 1.10 at the next scale).
    Returns {"fx": (best scale, inliers at best, inliers at 1), "fy": ...}.
    """
    chosen = sorted(((p.matches, p.i, p.j) for p in pairs if p.matches >= 20), reverse=True)[:max_pairs]
    # the matches a pair kept from its own registration, when made with the same ratio test
    kept = {(p.i, p.j): p.match_index for p in pairs
            if getattr(p, "match_index", None) is not None and p.match_ratio == ratio_test}
    matched = []
    for _, i, j in chosen:
        m = kept[i, j] if (i, j) in kept else match_features(feats[j], feats[i], ratio_test)
        if len(m) >= 20:
            matched.append((feats[j].points[m[:, 0]], feats[i].points[m[:, 1]]))

    def count(axis: int, s: float) -> int:
        total = 0
        for k, (a, b) in enumerate(matched):
            a2, b2 = a.copy(), b.copy()
            a2[:, axis] /= s
            b2[:, axis] /= s
            total += int(ransac_rigid(a2, b2, ransac_iterations, ransac_threshold, seed + k)[1].sum())
        return total

    one = scales.index(1.0)
    out = {}
    at_one = count(0, 1.0)    # s = 1 changes neither axis: one count serves fx and fy
    for axis, name in ((0, "fx"), (1, "fy")):
        counts = {one: at_one}
        near = [k for k in (one - 1, one + 1) if 0 <= k < len(scales)]
        counts.update({k: count(axis, scales[k]) for k in near})
        if any(counts[k] >= probe_gain * max(counts[one], 1) for k in near):
            counts.update({k: count(axis, s) for k, s in enumerate(scales) if k not in counts})
        best = max(sorted(counts), key=lambda k: (counts[k], k == one))  # ties: the given focal length
        out[name] = (float(scales[best]), counts[best], counts[one])
    return out


def focal_scale_findings(feats: list[ViewFeatures], pairs: list[PairReport], ratio_test: float = 0.75,
                         ransac_threshold: float = 0.02, seed: int = 0, min_gain: float = 1.25,
                         min_inliers: int = 30, max_pairs: int = 2) -> list[tuple[str, float, int, int]]:
    """(fx or fy, scale, inliers at it, inliers at 1) where the SIFT matches fit a rigid motion clearly better
    with that focal length scaled than with camera.json's (``focal_scale_fit``); [] when the intrinsics fit."""
    out = []
    # 2 pairs (the two with most matches): the same peak as 4 on 7-Scenes and generated scenes, half the cost
    for name, (scale, best, at_one) in focal_scale_fit(feats, pairs, ratio_test, ransac_threshold=ransac_threshold,
                                                       max_pairs=max_pairs, seed=seed).items():
        # measured: fx off by 1.3 gives 1.5-2x the inliers at the right scale; correct intrinsics (synthetic,
        # 7-Scenes) peak at 1.0 or within 1 % of its count
        if scale != 1.0 and best >= min_inliers and best >= min_gain * max(at_one, 1):
            out.append((name, scale, best, at_one))
    return out


def match_agreement(feats_i: ViewFeatures, feats_j: ViewFeatures, transform: np.ndarray, ratio_test: float = 0.9,
                    distance: float = 0.04) -> tuple[int, int]:
    """How many SIFT matches of j into i land within ``distance`` of their partner under ``transform``.

    Returns (agreeing matches, matches). An alignment found from geometry alone (FPFH) is confirmed by
    appearance when some of the keypoints it brings together also look alike: two captures of the
    same table with different objects on it align by FPFH (OSD test16 onto test18: fitness 0.71,
    colours 0.90) but none of their 16 SIFT matches agrees with that alignment within 4 cm.
    """
    m = match_features(feats_j, feats_i, ratio_test)
    if len(m) == 0:
        return 0, 0
    moved = feats_j.points[m[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
    near = np.linalg.norm(moved - feats_i.points[m[:, 1]], axis=1) < distance
    return int(near.sum()), len(m)


@dataclass
class ViewFit:
    """How one view's depth agrees with every other kept view's at the final poses."""

    overlap: dict[int, float]     # other view -> share of this view's points on its surface (both ways, the larger)
    violation: dict[int, float]   # other view -> share of co-visible points in the other's free space (the larger way)

    def partners(self, min_overlap: float) -> list[int]:
        """The other views it shares at least ``min_overlap`` of its surface with."""
        return [j for j, f in sorted(self.overlap.items(), key=lambda kv: -kv[1]) if f >= min_overlap]


def view_fits(views: list[View], poses: dict[int, np.ndarray], points: dict[int, np.ndarray] | None = None,
              margin: float = 0.015, sample: int = 1500, min_covisible: int = 50) -> dict[int, ViewFit]:
    """``ViewFit`` of every view in ``poses`` against every other: the per-view check after the global poses.

    A view placed a few centimetres off lands beside the others' surfaces (overlap falls) and in front
    of them (free-space violation rises) in the views it shares the scene with. ``points``: camera-frame
    points per view (sampled here from ``grid_surface`` otherwise); pairs with fewer than ``min_covisible``
    co-visible points carry no violation.
    """
    pts = {}
    for v in poses:
        p = grid_surface(views[v])[0] if points is None else points[v]
        pts[v] = p[:: max(1, len(p) // sample)]
    fits = {v: ViewFit({}, {}) for v in poses}
    order = sorted(poses)
    for a in order:
        for b in order:
            if b <= a:
                continue
            rel = np.linalg.inv(poses[a]) @ poses[b]
            inv = np.linalg.inv(rel)
            b_in_a = pts[b] @ rel[:3, :3].T + rel[:3, 3]
            a_in_b = pts[a] @ inv[:3, :3].T + inv[:3, 3]
            f = max(overlap_fraction(views[a], b_in_a, margin), overlap_fraction(views[b], a_in_b, margin))
            va, na = free_space_violation(views[a], b_in_a, margin)
            vb, nb = free_space_violation(views[b], a_in_b, margin)
            v = max(va if na >= min_covisible else 0.0, vb if nb >= min_covisible else 0.0)
            for x, y in ((a, b), (b, a)):
                fits[x].overlap[y] = f
                fits[x].violation[y] = v
    return fits


def misplaced_views(views: list[View], poses: dict[int, np.ndarray], keep: set[int] | None = None,
                    min_overlap: float = 0.2, max_violation: float = 0.15,
                    fits: dict[int, ViewFit] | None = None) -> dict[int, str]:
    """The views the per-view check leaves out, each with the measured reason; the others keep their poses.

    A view is held when some other kept view shares ``min_overlap`` of its surface at the final poses with
    at most ``max_violation`` of the co-visible points in free space; a view whose depth contradicts
    another's (more than ``max_violation`` in free space) is misplaced. One view is left out at a time,
    the one with most contradicting partners (then the least overlap), and the rest judged again without
    it; ``keep`` (the reference) is never left out, its partner is. ``fits``: ``view_fits`` when known.
    """
    fits = view_fits(views, poses) if fits is None else fits
    alive = set(poses)
    out: dict[int, str] = {}
    while len(alive) > 1:
        judged = {}
        for k in alive:
            f = fits[k]
            others = [j for j in alive if j != k]
            bad = [j for j in others if f.violation[j] > max_violation]
            held = [j for j in others if f.overlap[j] >= min_overlap and f.violation[j] <= max_violation]
            best = max(others, key=lambda j: f.overlap[j])
            if bad:
                worst = max(bad, key=lambda j: f.violation[j])
                judged[k] = (len(bad), -f.overlap[best],
                             f"its depth contradicts view {views[worst].name or worst}'s at the final poses "
                             f"({f.violation[worst]:.0%} of the points they share lie in space the other saw as "
                             "empty): placed wrong")
            elif not held:
                judged[k] = (0, -f.overlap[best],
                             f"no kept view's depth holds its pose (at most {f.overlap[best]:.0%} of its surface "
                             f"on view {views[best].name or best}'s, {min_overlap:.0%} needed): too little overlap")
        # the reference is never left out: of its contradicting partners, the worst goes
        judged = {k: v for k, v in judged.items() if k not in (keep or set())}
        if not judged:
            break
        k = max(sorted(judged), key=lambda k: judged[k][:2])
        out[k] = judged[k][2]
        alive.discard(k)
    return out
