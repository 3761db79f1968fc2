"""Region mapping between two views (thesis 4.3.1), with SIFT and 3D-overlap evidence.

For a pair (A, B): each region of A is matched into B (SIFT matches of its
keypoints, outliers removed by RANSAC or, for registered views, by the poses;
filtered by match count and share), and each region of B into A. Registered
views add geometric evidence the thesis did not have: the regions' 3D points
in the common (world) frame, projected into the other view, vote for the region
that view sees at the same depth (co-visibility). The two directions
are then reconciled as in 4.3.1: mutual matches kept, a one-directional match
trusted when the other direction is silent, a region of A that B maps back to a
neighbouring region of A merged with it (a region split in one view), otherwise
the pairing with the larger evidence kept. Unmatched regions of A are omitted
in B; unmatched regions of B are new.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import View
from supportmap.registration.features import ViewFeatures, extract_features, match_features
from supportmap.registration.ransac import ransac_rigid

EVIDENCE = ("sift", "geometric", "both")
DEFAULT_EVIDENCE = "geometric"  # chosen by tools/bench_mapping.py on generated circular scenes
_OFF = 1 << 15  # voxel index offset so that keys are non-negative (16 bits per axis: +-650 m at 2 cm)
_LABEL_BITS = 15  # local ids below 32768 share one int64 with the voxel key


@dataclass
class RegionCues:
    """What region mapping needs from one view, computed once and reused for every pair."""

    labels: np.ndarray
    ids: np.ndarray  # local region ids present (sorted, no 0)
    pose: np.ndarray | None
    features: ViewFeatures | None = None
    kp_labels: np.ndarray | None = None  # local region id under each keypoint (0 = none)
    voxels: np.ndarray | None = None  # Kx2 int64 unique (world voxel key, local id incl. 0)
    points: np.ndarray | None = None  # Nx3 world points of labelled pixels (subsampled)
    point_labels: np.ndarray | None = None  # local id of each point
    depth: np.ndarray | None = None  # the view's depth image (metres, 0 = none)
    intrinsics: object | None = None
    neighbours: set[tuple[int, int]] = field(default_factory=set)
    half_points: np.ndarray | None = None  # points[::2], contiguous
    half_index: np.ndarray | None = None  # 1-based position in ids of each half point's region


@dataclass
class RegionMatch:
    """Correspondence of two views' regions: ``pairs`` (local A, local B), ``omitted`` in B, ``new`` in B."""

    pairs: list[tuple[int, int]]
    omitted: list[int]
    new: list[int]
    scores: dict[tuple[int, int], float] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)

    def b_of(self, a: int) -> list[int]:
        """Regions of B matched to region ``a`` of A."""
        return [j for i, j in self.pairs if i == a]

    def a_of(self, b: int) -> list[int]:
        """Regions of A matched to region ``b`` of B."""
        return [i for i, j in self.pairs if j == b]


def _check_evidence(evidence: str) -> None:
    if evidence not in EVIDENCE:
        raise ConfigError(f"region-mapping evidence must be one of {EVIDENCE}, got {evidence!r}")


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """Sorted distinct values of a 1-D int array (sort + diff; faster than hashing here)."""
    s = np.sort(values, kind="stable")
    return s[np.concatenate([[True], s[1:] != s[:-1]])] if len(s) else s


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point for the voxel (edge ``voxel_size``) that holds it."""
    idx = np.clip(np.floor(points / voxel_size).astype(np.int64) + _OFF, 0, (1 << 16) - 1)
    return (idx[:, 0] << 32) | (idx[:, 1] << 16) | idx[:, 2]


def region_neighbours(labels: np.ndarray) -> set[tuple[int, int]]:
    """Pairs (i, j), i < j, of regions that touch (4-connectivity, one pixel apart)."""
    pairs = []
    for a, b in ((labels[:, :-1], labels[:, 1:]), (labels[:-1, :], labels[1:, :])):
        m = (a != b) & (a > 0) & (b > 0)
        pairs.append(np.stack([np.minimum(a[m], b[m]), np.maximum(a[m], b[m])], axis=1))
    code = sorted_unique(np.concatenate(pairs).astype(np.int64) @ np.array([1 << 32, 1], dtype=np.int64))
    return set(zip((code >> 32).tolist(), (code & 0xFFFFFFFF).tolist()))


def region_cues(view: View, labels: np.ndarray, evidence: str = DEFAULT_EVIDENCE, voxel_size: float = 0.02,
                stride: int = 3, n_features: int = 1500, features: ViewFeatures | None = None) -> RegionCues:
    """Per-view cache: SIFT keypoints with their region, world voxels with their region, neighbours."""
    _check_evidence(evidence)
    labels = np.asarray(labels).astype(np.int32, copy=False)  # read only: no copy of an int32 image
    if labels.shape != view.depth.shape:
        raise ConfigError(f"view {view.name!r}: label image {labels.shape} does not match depth {view.depth.shape}")
    ids = np.nonzero(np.bincount(labels.ravel()))[0] if labels.size else np.zeros(0, int)
    small = labels[::stride, ::stride]  # every third pixel: ~6 mm apart at 1 m, under the 2 cm voxel
    cues = RegionCues(labels=labels, ids=ids[ids > 0], pose=view.pose, neighbours=region_neighbours(small))
    if evidence in ("sift", "both"):
        f = features if features is not None else extract_features(view, n_features=n_features)
        u = np.clip(np.rint(f.uv[:, 0]).astype(int), 0, labels.shape[1] - 1)
        v = np.clip(np.rint(f.uv[:, 1]).astype(int), 0, labels.shape[0] - 1)
        cues.features, cues.kp_labels = f, labels[v, u]
    if evidence in ("geometric", "both") and view.pose is not None:
        z = view.depth[::stride, ::stride].astype(np.float64)
        rows, cols = np.nonzero(z > 0)
        zz = z[rows, cols]
        k = view.intrinsics
        pts = np.stack([(cols * stride - k.cx) * zz / k.fx, (rows * stride - k.cy) * zz / k.fy, zz], axis=1)
        pts = pts @ view.pose[:3, :3].T + view.pose[:3, 3]
        lab = np.minimum(small[rows, cols].astype(np.int64), (1 << _LABEL_BITS) - 1)
        packed = sorted_unique((voxel_keys(pts, voxel_size) << _LABEL_BITS) | lab)
        cues.voxels = np.stack([packed >> _LABEL_BITS, packed & ((1 << _LABEL_BITS) - 1)], axis=1)
        keep = lab > 0
        cues.points, cues.point_labels = pts[keep], lab[keep]
        cues.half_points = np.ascontiguousarray(cues.points[::2])  # every second point, as the co-visible pass takes
        dense = np.zeros(max(int(cues.ids.max(initial=0)), int(lab.max(initial=0))) + 1, dtype=np.int64)
        dense[cues.ids] = np.arange(1, len(cues.ids) + 1)
        cues.half_index = dense[cues.point_labels[::2]]  # their region's position in ids, 1-based (0 = none)
        cues.depth, cues.intrinsics = view.depth, view.intrinsics
    return cues


def _dense(ids: np.ndarray) -> dict[int, int]:
    """Row/column index of each local id; index 0 is kept for label 0 (no region)."""
    return {0: 0} | {int(i): k + 1 for k, i in enumerate(ids)}


def _index(values: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Dense row/column index (``_dense``) of each local id in ``values``; unknown ids go to 0."""
    lut = np.zeros(max(int(values.max(initial=0)), int(ids.max(initial=0))) + 1, dtype=np.int64)
    lut[ids.astype(np.int64)] = np.arange(1, len(ids) + 1)
    return lut[values.astype(np.int64)]


def sift_counts(a: RegionCues, b: RegionCues, ratio: float = 0.75, inlier_threshold: float = 0.03,
                ransac_iterations: int = 300, seed: int = 0) -> np.ndarray:
    """(1+nA)x(1+nB) counts of verified SIFT matches from A's keypoints into B's, by region."""
    ia, ib = _dense(a.ids), _dense(b.ids)
    counts = np.zeros((len(ia), len(ib)), dtype=np.int64)
    if a.features is None or b.features is None:
        return counts
    m = match_features(b.features, a.features, ratio=ratio)[:, ::-1]  # query A, one match per A keypoint
    if len(m) == 0:
        return counts
    pa, pb = a.features.points[m[:, 0]], b.features.points[m[:, 1]]
    if a.pose is not None and b.pose is not None:  # registered: the poses are the geometric check
        wa = pa @ a.pose[:3, :3].T + a.pose[:3, 3]
        wb = pb @ b.pose[:3, :3].T + b.pose[:3, 3]
        ok = np.linalg.norm(wa - wb, axis=1) < inlier_threshold
    else:
        _, ok = ransac_rigid(pa, pb, iterations=ransac_iterations, threshold=inlier_threshold, seed=seed)
    la, lb = a.kp_labels[m[ok, 0]], b.kp_labels[m[ok, 1]]
    np.add.at(counts, (_index(la, a.ids), _index(lb, b.ids)), 1)
    return counts


def project(points: np.ndarray, pose: np.ndarray, k) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel column, row (rounded) and depth of world ``points`` in a camera (pose camera-to-world)."""
    cam = (np.ascontiguousarray(points) - pose[:3, 3]) @ pose[:3, :3]  # world -> camera frame
    z = cam[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    out = []
    for axis, f, c in ((0, k.fx, k.cx), (1, k.fy, k.cy)):
        t = cam[:, axis] * f  # in place from here: x * f / z + c, rounded, as one expression would
        t /= zs
        t += c
        out.append(np.rint(t, out=t).astype(np.int64))
    return out[0], out[1], np.where(front, z, -1.0)


def image_shift(u: np.ndarray, v: np.ndarray, z: np.ndarray, depth: np.ndarray, tolerance: float,
                search: int, n_sample: int = 1000, padded: np.ndarray | None = None,
                min_gain: float = 0.05) -> tuple[int, int]:
    """Image offset (within +-``search`` px) under which most projected depths agree with ``depth``.

    Coarse-to-fine (4 px steps, then 2 and 1 around the best) on an evenly spaced subsample of
    ``n_sample`` points: a small registration error moves a whole view by a few pixels. The
    depth image is padded by ``search`` so that each candidate offset is one gather (``padded``:
    that padded image, when the caller keeps it for several calls). A shift is taken only when it
    agrees on ``min_gain`` more points than none (5 %: measured on generated 12-view scenes).
    """
    return image_shifts([(u, v, z)], depth, tolerance, search, n_sample, padded, min_gain)[0]


def _agreement_bounds(z: np.ndarray, slack: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """float32 (lo, hi) with ``lo <= d <= hi`` exactly when ``abs(float64(d) - z) < slack``, for every float32 d.

    The test is monotone on each side of z, so the depths that pass form one interval of float32
    values; its ends are found from z -+ slack by stepping one float32 at a time. None when a bound
    does not settle (the caller then tests in float64); rows with slack <= 0 pass nothing.
    """
    def ok(d: np.ndarray) -> np.ndarray:
        return np.abs(d.astype(np.float64) - z) < slack

    down, up = np.float32(-np.inf), np.float32(np.inf)
    with np.errstate(over="ignore", invalid="ignore"):
        lo, hi = (z - slack).astype(np.float32), (z + slack).astype(np.float32)
        lo_out, hi_out = np.nextafter(lo, down), np.nextafter(hi, up)
        lo = np.where(ok(lo_out), lo_out, np.where(ok(lo), lo, np.nextafter(lo, up)))  # one float32 either way
        hi = np.where(ok(hi_out), hi_out, np.where(ok(hi), hi, np.nextafter(hi, down)))
        live = slack > 0
        exact = ok(lo) & ok(hi) & ~ok(np.nextafter(lo, down)) & ~ok(np.nextafter(hi, up))
    if not exact[live].all():
        return None
    return np.where(live, lo, up), np.where(live, hi, down)


_NONE = np.zeros(0, dtype=np.int64)
_RING = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)], dtype=np.int64)


def image_shifts(projections: list[tuple[np.ndarray, np.ndarray, np.ndarray]], depth: np.ndarray,
                 tolerance: float, search: int, n_sample: int = 1000, padded: np.ndarray | None = None,
                 min_gain: float = 0.05) -> list[tuple[int, int]]:
    """``image_shift`` of several projections (u, v, z) into one depth image, all candidates in one gather."""
    out = [(0, 0)] * len(projections)
    if search <= 0 or not projections:
        return out
    h, w = depth.shape
    wp = w + 2 * search
    rows, bases, zs = [], [], []
    for r, (u, v, z) in enumerate(projections):
        keep = np.nonzero((z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))[0] if len(z) else _NONE
        if not len(keep):
            continue
        sub = keep[np.linspace(0, len(keep) - 1, min(n_sample, len(keep))).astype(np.int64)]
        rows.append(r)
        bases.append((v[sub] + search) * wp + (u[sub] + search))
        zs.append(z[sub])
    if not rows:
        return out
    m = max(len(b) for b in bases)
    base = np.zeros((len(rows), m), dtype=np.int64)  # padding: index 0 with slack -1 never agrees
    z = np.zeros((len(rows), m))
    slack = np.full((len(rows), m), -1.0)
    for k, (b, zz) in enumerate(zip(bases, zs)):
        base[k, :len(b)], z[k, :len(b)] = b, zz
        slack[k, :len(b)] = tolerance + 0.01 * zz
    flat = (np.pad(depth, search) if padded is None else padded).ravel()  # 0 = no reading, as outside
    rank = 2 * search + 1  # hits first, then the smallest shift (|du| + |dv| <= 2 search), then the first
    bounds = _agreement_bounds(z, slack) if flat.dtype == np.float32 else None

    def hits_of(cands: np.ndarray) -> np.ndarray:
        """Agreeing points of every row under its candidates (P x C x 2); -1 for candidates out of range."""
        ok = np.abs(cands).max(axis=2) <= search
        off = np.where(ok, cands[..., 1] * wp + cands[..., 0], 0)
        d = np.take(flat, base[:, None, :] + off[:, :, None])
        if bounds is not None:  # the same test, on the depth values as stored
            hits = ((d >= bounds[0][:, None, :]) & (d <= bounds[1][:, None, :])).sum(axis=2)
        else:
            hits = (np.abs(d - z[:, None, :]) < slack[:, None, :]).sum(axis=2)
        return np.where(ok, hits, -1)

    def best(cands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        hits = hits_of(cands)
        k = np.argmax(hits * rank - np.abs(cands).sum(axis=2), axis=1)
        return hits[np.arange(len(k)), k], cands[np.arange(len(k)), k]

    grid = np.arange(-search, search + 1, 4)
    coarse = np.concatenate([np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2), [[0, 0]]])
    zero = int(np.nonzero((coarse == 0).all(axis=1))[0][0])
    hits = hits_of(np.broadcast_to(coarse, (len(rows),) + coarse.shape))
    n0 = hits[:, zero]
    k = np.argmax(hits * rank - np.abs(coarse).sum(axis=1), axis=1)
    n, at = hits[np.arange(len(k)), k], coarse[k]
    for step in (2, 1):
        n, at = best(at[:, None, :] + step * _RING)
    # the poses are kept unless a shift is clearly better: on a large plane many shifts agree almost equally
    for r, nn, n00, (du, dv) in zip(rows, n, n0, at):
        if nn > n00 * (1.0 + min_gain):
            out[r] = (int(du), int(dv))
    return out


def projective_counts(a: RegionCues, b: RegionCues, tolerance: float = 0.02, behind: float = 0.0,
                      search: int = 0) -> np.ndarray:
    """(1+nA)x(1+nB) counts of A's region points that B sees at the same depth, by B's region there.

    A's points are projected into B's camera; a point counts only when B's depth at that
    pixel agrees within ``tolerance`` (+1 % of the range for Kinect noise): surfaces that B
    does not see (occluded, or the far side of an object) give no evidence either way.
    With ``behind`` > 0, a point up to ``behind`` metres behind B's surface also counts for
    the region B sees there: the far side of an object is hidden by the object itself.
    With ``search`` > 0, the projection is first shifted by the image offset (within
    +-``search`` pixels) under which most depths agree, absorbing a small registration error.
    """
    counts = np.zeros((len(a.ids) + 1, len(b.ids) + 1), dtype=np.int64)
    if a.points is None or b.depth is None or b.pose is None or not len(a.points):
        return counts
    u, v, z = project(a.points, b.pose, b.intrinsics)
    h, w = b.depth.shape
    du, dv = image_shift(u, v, z, b.depth, tolerance, search)
    u, v = u + du, v + dv
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    pix = v[inside] * w + u[inside]
    z, la = z[inside], a.point_labels[inside]
    zb = b.depth.ravel()[pix]
    slack = tolerance + 0.01 * z
    seen = (zb > 0) & ((np.abs(zb - z) < slack) | ((z > zb) & (z - zb < behind + slack)))
    cell = _index(la[seen], a.ids) * counts.shape[1] + _index(b.labels.ravel()[pix[seen]], b.ids)
    return np.bincount(cell, minlength=counts.size).reshape(counts.shape).astype(np.int64, copy=False)


def _direction(mats: list[tuple[np.ndarray, int]], src_ids: np.ndarray, dst_ids: np.ndarray,
               min_share: float) -> dict[int, tuple[int, float]]:
    """Best destination region of each source region: mean share over the evidences that are not silent."""
    total = np.zeros((len(src_ids) + 1, len(dst_ids) + 1))
    voters = np.zeros(len(src_ids) + 1)
    for counts, min_count in mats:
        rowsum = counts.sum(axis=1)
        live = rowsum >= min_count  # a region with too little evidence is silent, not a non-match
        total[live] += counts[live] / rowsum[live, None]
        voters += live
    out = {}
    for r in np.nonzero(voters[1:] > 0)[0] + 1:
        share = total[r, 1:] / voters[r]
        k = int(np.argmax(share))
        if share[k] >= min_share:
            out[int(src_ids[r - 1])] = (int(dst_ids[k]), float(share[k]))
    return out


def map_two_views(view_a: View | RegionCues, labels_a: np.ndarray | None, view_b: View | RegionCues,
                  labels_b: np.ndarray | None, evidence: str = DEFAULT_EVIDENCE, min_matches: int = 4,
                  min_points: int = 10, min_share: float = 0.5, ratio: float = 0.75,
                  inlier_threshold: float = 0.03, depth_tolerance: float = 0.02, behind: float = 0.0,
                  split_share: float = 0.8, search: int = 12, voxel_size: float = 0.02,
                  seed: int = 0) -> RegionMatch:
    """Region correspondence between views A and B (thesis 4.3.1); views may be given as cached RegionCues.

    min_matches: SIFT matches a region needs before it speaks (thesis: "empirically chosen");
    min_points: co-visible 3D points a region needs (10 of every third pixel ~ a 2x2 cm patch at 1 m);
    min_share: fraction of a region's evidence that must land in one region of the other view (a majority);
    depth_tolerance: depth agreement for co-visibility (2 cm ~ Kinect noise at 1.5 m);
    behind: a point this far behind the other view's surface still votes for the region seen there
    (0 by default: on generated circular scenes any slack merged touching objects);
    search: pixels of image shift tried to absorb registration error (1 deg ~ 9 px at 525 px focal, + 5 mm).
    """
    _check_evidence(evidence)
    a = view_a if isinstance(view_a, RegionCues) else region_cues(view_a, labels_a, evidence, voxel_size)
    b = view_b if isinstance(view_b, RegionCues) else region_cues(view_b, labels_b, evidence, voxel_size)
    mats_ab, mats_ba = [], []
    if evidence in ("sift", "both"):
        s_ab = sift_counts(a, b, ratio, inlier_threshold, seed=seed)
        s_ba = sift_counts(b, a, ratio, inlier_threshold, seed=seed)
        mats_ab.append((s_ab, min_matches))
        mats_ba.append((s_ba, min_matches))
    if evidence in ("geometric", "both"):
        mats_ab.append((projective_counts(a, b, depth_tolerance, behind, search), min_points))
        mats_ba.append((projective_counts(b, a, depth_tolerance, behind, search), min_points))
    a2b = _direction(mats_ab, a.ids, b.ids, min_share)
    b2a = _direction(mats_ba, b.ids, a.ids, min_share)
    return reconcile(a2b, b2a, a.ids, b.ids, a.neighbours, b.neighbours, split_share)


def reconcile(a2b: dict[int, tuple[int, float]], b2a: dict[int, tuple[int, float]], ids_a: np.ndarray,
              ids_b: np.ndarray, neighbours_a: set[tuple[int, int]],
              neighbours_b: set[tuple[int, int]], split_share: float = 0.8) -> RegionMatch:
    """Combine match_{A->B} and match_{B->A} into match_AB by the rules of thesis 4.3.1.

    Two touching regions are merged as one split object only when the evidence of the
    merged one is clear (share >= ``split_share``; 0.8 kept a half-hidden neighbour out).
    """
    pairs: dict[tuple[int, int], float] = {}
    notes: list[str] = []
    for i, (j, s) in a2b.items():  # mutual matches are the robust ones
        if b2a.get(j, (None,))[0] == i:
            pairs[(i, j)] = s + b2a[j][1]
    paired_a = {i for i, _ in pairs}
    for i, (j, s) in sorted(a2b.items()):
        if i in paired_a:
            continue
        k = b2a.get(j, (None, 0.0))[0]
        if k is None:  # B is silent about j: trust A -> B
            pairs[(i, j)] = s
        elif tuple(sorted((i, k))) in neighbours_a and a2b.get(k, (j,))[0] == j and s >= split_share:
            # i and k touch and both point to j: one object split in A, merge
            pairs[(i, j)] = s
            notes.append(f"regions {i} and {k} of A merged (both map to {j} of B)")
        elif s > b2a[j][1]:  # not neighbours: the larger evidence wins
            pairs.pop((k, j), None)
            pairs[(i, j)] = s
            notes.append(f"region {j} of B: {i} of A kept over {k}")
    paired_a = {i for i, _ in pairs}
    for j, (i, s) in sorted(b2a.items()):
        if (i, j) in pairs:
            continue
        k = a2b.get(i, (None, 0.0))[0]
        if k is None and i not in paired_a:  # A is silent about i: trust B -> A
            pairs[(i, j)] = s
            paired_a.add(i)
            continue
        others = [k] if k is not None else [jj for ii, jj in pairs if ii == i]
        others = [o for o in others if b2a.get(o, (i,))[0] == i]  # the partner must point to i as well
        if s >= split_share and any(tuple(sorted((j, o))) in neighbours_b for o in others):  # split in B
            pairs[(i, j)] = s
            notes.append(f"region {j} of B merged with {others} (all map to {i} of A)")
    pa = {i for i, _ in pairs}
    pb = {j for _, j in pairs}
    return RegionMatch(
        pairs=sorted(pairs),
        omitted=[int(i) for i in ids_a if int(i) not in pa],
        new=[int(j) for j in ids_b if int(j) not in pb],
        scores=pairs,
        log=notes,
    )
