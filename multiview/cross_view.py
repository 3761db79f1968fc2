"""Segmentation across views: per-view regions made consistent with every registered view's geometry.

A boundary seen in any view is a boundary, and a surface every view sees as one is one surface. Each
view is worked on a coarse grid (2x2 blocks): its edges (depth steps and concave creases, scaled to the
view's measured depth noise; convex creases are a box's own edges, not boundaries) and the pieces
between them. Every fourth pixel is lifted to the world and projected into the nearest other views
(seen where its depth meets theirs). Two steps, geometric evidence only (never colour):

1. merge: two adjacent regions of a view whose shared boundary there is smooth (neither step nor crease,
   and not too noisy to tell) merge when another view sees both on one piece and one smooth surface,
   and no view sees a step, a crease or two pieces between them (the colour cuts of a printed box);
2. cut (``cut=True``; off by default, not chosen leave-one-domain-out, docs/cross_view.md): a region
   whose points fall, in another view that sees a fair share of them, on two or more pieces of that view
   is cut into those parts (two touching boxes flush in one view, apart in another); pixels that view
   does not see go to the nearest part.

Local ids are renumbered 1..n per view (0 stays "none"), so the region table starts from regions that
agree across views. About 40-65 ms of CPU per view (6 views, 640x480, 4 neighbours each); docs/cross_view.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.types import View


@dataclass(frozen=True)
class CrossViewSettings:
    """Thresholds of ``consistent_segments`` (drawn up on the tune seeds; merge without cut chosen
    leave-one-domain-out among five settings; the step itself is off by default, since it loses picked
    orders on held-out scenes, docs/cross_view.md)."""

    factor: int = 2                 # the geometry is worked out on blocks of factor x factor pixels
    sample_stride: int = 2          # every this many coarse pixels a point is lifted and projected
    neighbours: int = 4             # other views a view is compared with (nearest camera centres)
    depth_tol_m: float = 0.012      # a projected point is seen by a view when within this of its depth ...
    depth_tol_rel: float = 0.02     # ... plus this share of the depth (sensor noise grows with depth)
    jump_m: float = 0.006           # depth step between neighbouring pixels that is a boundary ...
    jump_rel: float = 0.012         # ... plus this share of the depth squared (per metre)
    crease_deg: float = 30.0        # normals turning by more than this, inwards, are a concave crease
    noise_k: float = 4.0            # a step is this many times the view's depth noise (depth_noise) at least
    hole_px: int = 3                # holes up to twice this wide are bridged by the step test
    crease_px: int = 3              # pixel offset of the normals and of the crease test
    min_samples: int = 8            # lifted points of a region a view must see to vote or to cut
    cut: bool = False               # run the cut step: off, not chosen leave-one-domain-out (docs/cross_view.md)
    cut_seen_share: float = 0.2     # a view cuts a region only when it sees this share of its points
    cut_share: float = 0.2          # each part of a cut holds at least this share of the region's seen points
    min_pairs: int = 6              # coarse boundary pixel pairs two regions need to count as adjacent
    apart_share: float = 0.5        # boundary pairs on a step/crease from which two regions are apart
    smooth_share: float = 0.35      # boundary pairs on a step/crease up to which a boundary is smooth
    min_votes: int = 1              # other views that must see two regions as one surface to merge them
    max_merge_share: float = 0.12   # regions over this share of a view's valid pixels (table, walls) never merge

    @classmethod
    def of(cls, settings: "CrossViewSettings | dict | None") -> "CrossViewSettings":
        """Settings from ``None`` (defaults), a dict of field values or the dataclass itself."""
        if settings is None:
            return cls()
        if isinstance(settings, cls):
            return settings
        unknown = set(settings) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"cross-view settings: unknown key(s) {sorted(unknown)}")
        return cls(**settings)


# ---------------------------------------------------------------- one view's geometry

@dataclass
class _ViewGeometry:
    """What one view contributes, at ``factor`` times coarser than the image (``_half`` images).

    The coarse grid keeps the step and crease tests and the projections in budget; cuts are drawn at
    full resolution from the coarse seeds (``_split_region``).
    """

    factor: int
    depth: np.ndarray       # hxw coarse depth (mean of the readings in each block), 0 = none
    edges: np.ndarray       # hxw bool: depth step or concave crease (dilated by one pixel)
    blind: np.ndarray       # hxw bool: too noisy (or no reading) to tell a crease from a smooth surface
    pieces: np.ndarray      # hxw int32: connected parts between edges, across holes (0 = edge or none)
    grid: tuple             # (rows, cols) of the lifted samples, coarse pixels
    world: np.ndarray       # Mx3 world points of the samples
    pose: np.ndarray        # 4x4 camera-to-world
    k: tuple                # fx, fy, cx, cy of the coarse image


def coarse_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Mean of the readings in each ``factor`` x ``factor`` block (0 where the block has none)."""
    h, w = depth.shape[0] // factor, depth.shape[1] // factor
    blocks = depth[:h * factor, :w * factor].reshape(h, factor, w, factor).astype(np.float32)
    cnt = (blocks > 0).sum(axis=(1, 3))
    return np.divide(blocks.sum(axis=(1, 3)), cnt, out=np.zeros((h, w), np.float32), where=cnt > 0)


def coarse_labels(labels: np.ndarray, factor: int) -> np.ndarray:
    """The label of each block's first pixel (the coarse grid's pixel (r, c) is pixel (r, c) * factor)."""
    h, w = labels.shape[0] // factor, labels.shape[1] // factor
    return np.ascontiguousarray(labels[:h * factor:factor, :w * factor:factor])


def _shifted(axis: int, start: int, stop: int) -> tuple:
    return tuple(slice(start, stop) if ax == axis else slice(None) for ax in range(2))


def geometric_edges(z: np.ndarray, k: tuple, s: CrossViewSettings) -> np.ndarray:
    """Pixels of depth image ``z`` (intrinsics ``k`` = fx, fy, cx, cy) on a depth step or a concave crease.

    Convex creases (a box's edges) are not boundaries: one object's faces meet convexly, two touching
    objects meet in a step or a concave crease (the convexity test of Stein et al., LCCP). Dilated by
    one pixel, so that a region boundary a pixel off the edge still meets it.
    """
    z = z.astype(np.float32)
    edges = np.zeros(z.shape, bool)
    # Kinect-like sensors leave a few pixels without reading behind an occluding contour (the projector's
    # shadow): small holes take the farther side's depth, so that the step across them is seen
    filled = z
    for axis in (0, 1):
        filled = np.where(filled > 0, filled,
                          ndimage.maximum_filter1d(filled, size=2 * s.hole_px + 1, axis=axis))
    ok = filled > 0
    noise = depth_noise(z)
    thr = s.jump_m + max(s.jump_rel, s.noise_k * np.sqrt(2.0) * noise) * filled * filled
    w = 2   # over two pixels: a sensed or rendered occluding contour often spreads over two
    for axis in (0, 1):
        n = z.shape[axis]
        a, b = _shifted(axis, w, n), _shifted(axis, 0, n - w)
        d = np.abs(filled[a] - filled[b])
        d[~(ok[a] & ok[b])] = 0.0
        # a step stands out of the differences beside it: a face seen at a grazing angle does not
        near = np.zeros_like(d)
        near[_shifted(axis, w, n - w)] = d[_shifted(axis, 0, n - 2 * w)]
        near[_shifted(axis, 0, n - 2 * w)] = np.maximum(near[_shifted(axis, 0, n - 2 * w)], d[_shifted(axis, w, n - w)])
        step = (d > np.maximum(thr[a], thr[b])) & (d > 2.0 * near)
        for shift in range(w + 1):
            edges[_shifted(axis, shift, n - w + shift)] |= step
    edges |= _concave_creases(z, k, s, noise)
    return ndimage.binary_dilation(edges, iterations=1)


def depth_noise(z: np.ndarray) -> float:
    """The depth noise of image ``z`` as sigma / depth^2 (1/m), from the second differences along rows.

    Robust (median absolute value; object contours are few): structured-light and stereo noise grow with
    depth squared, so one number per view scales the step and crease tests to the sensor.
    """
    a, b, c = z[:, :-2], z[:, 1:-1], z[:, 2:]
    ok = (a > 0) & (b > 0) & (c > 0)
    if not ok.any():
        return 0.0
    dd = np.abs(a[ok] - 2.0 * b[ok] + c[ok]) / (b[ok] * b[ok])
    return float(1.4826 * np.median(dd) / np.sqrt(6.0))


def _concave_creases(z: np.ndarray, k: tuple, s: CrossViewSettings, noise: float) -> np.ndarray:
    """Pixels between two points ``crease_px`` apart whose normals turn inwards by over ``crease_deg``.

    Tested only where the depth noise (``noise`` * z^2) tilts a normal by under half of ``crease_deg``
    over the test's baseline: beyond that a noisy sensor draws creases everywhere.
    """
    fx, fy, cx, cy = k
    h, w = z.shape
    u = (np.arange(w, dtype=np.float32) - cx) / fx
    v = (np.arange(h, dtype=np.float32) - cy) / fy
    p = np.stack([z * u[None, :], z * v[:, None], z])          # 3 x h x w: one plane per coordinate (fast)
    o = s.crease_px
    # the normal's tilt from noise: depth noise across a baseline of o pixels (o * z / fx metres)
    ok = crease_testable(z, fx, s, noise)
    dx = p[:, o:-o, 2 * o:] - p[:, o:-o, :-2 * o]
    dy = p[:, 2 * o:, o:-o] - p[:, :-2 * o, o:-o]
    n = np.zeros_like(p)
    n[:, o:-o, o:-o] = (dx[1] * dy[2] - dx[2] * dy[1], dx[2] * dy[0] - dx[0] * dy[2], dx[0] * dy[1] - dx[1] * dy[0])
    okn = np.zeros_like(ok)
    okn[o:-o, o:-o] = ok[o:-o, 2 * o:] & ok[o:-o, :-2 * o] & ok[2 * o:, o:-o] & ok[:-2 * o, o:-o] & ok[o:-o, o:-o]
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    facing = np.where(n[0] * p[0] + n[1] * p[1] + n[2] * p[2] > 0, -1.0, 1.0).astype(np.float32)   # to the camera
    n *= np.divide(facing, norm, out=np.zeros_like(norm), where=norm > 0)
    turn = 2.0 * np.sin(np.radians(s.crease_deg) / 2.0)
    crease = np.zeros_like(ok)
    for axis in (0, 1):
        size = z.shape[axis]
        a, b = _shifted(axis, 0, size - o), _shifted(axis, o, size)
        dn = [n[c][a] - n[c][b] for c in range(3)]
        dp = [p[c][a] - p[c][b] for c in range(3)]
        ldn = np.sqrt(dn[0] * dn[0] + dn[1] * dn[1] + dn[2] * dn[2])
        ldp = np.sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2])
        # concave: the normals turn towards each other along the displacement (LCCP's sign test), by more
        # than crease_deg, and mostly along it (noise turns them any way)
        concave = okn[a] & okn[b] & (ldn > turn) & (dn[0] * dp[0] + dn[1] * dp[1] + dn[2] * dp[2] < -0.5 * ldn * ldp)
        for shift in range(o + 1):   # the pixels between the test's two ends, where the crease is
            crease[_shifted(axis, shift, size - o + shift)] |= concave
    return crease


def crease_testable(z: np.ndarray, fx: float, s: CrossViewSettings, noise: float) -> np.ndarray:
    """Pixels where the depth noise (``noise`` * z^2 across ``crease_px`` pixels) tilts a normal by under
    half of ``crease_deg``: only there can a boundary be told smooth."""
    return (z > 0) & (np.sqrt(2.0) * noise * z * fx / s.crease_px < np.tan(np.radians(s.crease_deg / 2.0)))


def _geometry(view: View, s: CrossViewSettings) -> _ViewGeometry:
    f = s.factor
    k = view.intrinsics
    # the coarse pixel (r, c) covers full pixels r*f .. r*f+f-1: its centre is at r*f + (f-1)/2
    kc = (k.fx / f, k.fy / f, (k.cx - (f - 1) / 2.0) / f, (k.cy - (f - 1) / 2.0) / f)
    z = coarse_depth(view.depth, f)
    edges = geometric_edges(z, kc, s)
    blind = ~crease_testable(z, kc[0], s, depth_noise(z))
    # pieces: parts of the image between edges; holes (no reading) join rather than separate them, as a
    # sensor's hole in a dark or glossy face is no evidence of two objects
    pieces, _ = ndimage.label(~edges)
    pieces[z <= 0] = 0
    step = s.sample_stride
    rows, cols = np.nonzero(z[::step, ::step] > 0)
    rows, cols = rows * step, cols * step
    zs = z[rows, cols].astype(np.float64)
    cam = np.stack([(cols - kc[2]) * zs / kc[0], (rows - kc[3]) * zs / kc[1], zs], axis=1)
    pose = np.asarray(view.pose, np.float64)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    return _ViewGeometry(f, z, edges, blind, pieces.astype(np.int32), (rows, cols), world, pose, kc)


def _seen_pixels(src: _ViewGeometry, dst: _ViewGeometry, s: CrossViewSettings) -> np.ndarray:
    """For every sample of ``src``: the flat coarse pixel where ``dst`` sees that point, else -1.

    Seen: in front of ``dst``'s camera, inside its image, and within the depth tolerance of its reading
    there (farther: hidden behind something; nearer: ``dst`` looks past it).
    """
    r, t = dst.pose[:3, :3], dst.pose[:3, 3]
    cam = (src.world - t) @ r
    fx, fy, cx, cy = dst.k
    z = cam[:, 2]
    out = np.full(len(z), -1, np.int64)
    front = np.nonzero(z > 1e-6)[0]
    u = np.round(cam[front, 0] * fx / z[front] + cx).astype(np.int64)
    v = np.round(cam[front, 1] * fy / z[front] + cy).astype(np.int64)
    h, w = dst.depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx, u, v = front[inside], u[inside], v[inside]
    d = dst.depth[v, u].astype(np.float64)
    seen = (d > 0) & (np.abs(d - z[idx]) < s.depth_tol_m + s.depth_tol_rel * z[idx])
    out[idx[seen]] = v[seen] * w + u[seen]
    return out


def _lookup(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``image`` at flat ``pixels`` (-1 where a pixel is -1)."""
    out = np.full(len(pixels), -1, np.int64)
    ok = pixels >= 0
    out[ok] = image.ravel()[pixels[ok]]
    return out


def boundary_stats(labels: np.ndarray, edges: np.ndarray,
                   blind: np.ndarray | None = None) -> dict[tuple[int, int], tuple[int, int, int]]:
    """(a, b) with a < b -> (boundary pixel pairs, those on a step or crease, those in ``blind`` pixels).

    Over 1- and 2-pixel neighbours: region boundaries often leave a pixel unlabelled between them.
    """
    blind = np.zeros(labels.shape, bool) if blind is None else blind
    keys, on_edge, unseen = [], [], []
    m = int(labels.max()) + 1
    for axis in (0, 1):
        for off in (1, 2):
            a, b = _shifted(axis, off, labels.shape[axis]), _shifted(axis, 0, labels.shape[axis] - off)
            la, lb = labels[a], labels[b]
            sel = (la != lb) & (la > 0) & (lb > 0)
            lo, hi = np.minimum(la[sel], lb[sel]), np.maximum(la[sel], lb[sel])
            keys.append(lo.astype(np.int64) * m + hi)
            on_edge.append(edges[a][sel] | edges[b][sel])
            unseen.append(blind[a][sel] | blind[b][sel])
    keys = np.concatenate(keys)
    uniq, inv = np.unique(keys, return_inverse=True)
    total = np.bincount(inv, minlength=len(uniq))
    edge_n = np.bincount(inv, weights=np.concatenate(on_edge).astype(float), minlength=len(uniq))
    blind_n = np.bincount(inv, weights=np.concatenate(unseen).astype(float), minlength=len(uniq))
    return {(int(k // m), int(k % m)): (int(t), int(e), int(u)) for k, t, e, u in zip(uniq, total, edge_n, blind_n)}


def _relation(stats: dict, a: int, b: int, s: CrossViewSettings) -> str:
    """'apart', 'smooth' or 'unknown' for regions ``a`` and ``b`` of one view, from their shared boundary."""
    if a == b:
        return "smooth"
    total, on_edge, blind = stats.get((min(a, b), max(a, b)), (0, 0, 0))
    if total < s.min_pairs:
        return "unknown"
    share = on_edge / total
    if share >= s.apart_share:
        return "apart"
    # smooth: tested and found neither step nor crease (a noisy sensor cannot tell)
    return "smooth" if share <= s.smooth_share and blind <= 0.5 * total else "unknown"


# ---------------------------------------------------------------- the two steps

def _merge_view(lab: np.ndarray, region_of: np.ndarray, stats: dict, others: list[tuple[np.ndarray, np.ndarray, dict]],
                s: CrossViewSettings) -> np.ndarray:
    """One view's labels with smooth-bounded regions merged where the other views see one surface.

    ``others``: per neighbouring view, the geometric piece and the region it sees each grid sample on
    (0 = on an edge or unlabelled, -1 = not seen) and its boundary statistics. A pair merges when its
    boundary here is smooth, at least one other view sees both on one piece and on one region or two
    regions with a smooth boundary, and no view sees them on two pieces or across a step or crease.
    """
    valid = max(int(np.count_nonzero(lab)), 1)
    sizes = np.bincount(lab.ravel())
    parent = np.arange(len(sizes))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    dominant = [(_dominant(region_of, pieces, s), _dominant(region_of, labels, s), st)
                for pieces, labels, st in others]
    for p, q in sorted(stats):
        if _relation(stats, p, q, s) != "smooth" or max(sizes[p], sizes[q]) > s.max_merge_share * valid:
            continue
        one = apart = 0
        for pieces, labels, st in dominant:
            if not (pieces.get(p) and pieces.get(q) and labels.get(p) and labels.get(q)):
                continue
            rel = _relation(st, labels[p], labels[q], s)
            if pieces[p] != pieces[q] or rel == "apart":
                apart += 1
            elif rel == "smooth":
                one += 1
        if one >= s.min_votes and not apart:
            parent[find(p)] = find(q)
    roots = np.array([find(x) for x in range(len(sizes))])
    roots[0] = 0
    return roots[lab]


def _dominant(region_of: np.ndarray, seen: np.ndarray, s: CrossViewSettings) -> dict[int, int]:
    """Region -> the id (piece or region) another view sees most of its samples on; too few seen: left out."""
    ok = (region_of > 0) & (seen > 0)
    if not ok.any():
        return {}
    m = int(seen.max()) + 1
    keys, counts = np.unique(region_of[ok].astype(np.int64) * m + seen[ok], return_counts=True)
    regions, pieces = keys // m, keys % m
    totals = np.bincount(regions, weights=counts)
    out: dict[int, int] = {}
    best: dict[int, int] = {}
    for r, pc, c in zip(regions.tolist(), pieces.tolist(), counts.tolist()):
        if c > best.get(r, 0):
            best[r], out[r] = c, pc
    return {r: pc for r, pc in out.items() if totals[r] >= s.min_samples}


def _cut_view(lab: np.ndarray, grid: tuple, seen: list[np.ndarray], s: CrossViewSettings) -> np.ndarray:
    """One view's labels (full resolution) with each region cut where another view sees its points on
    separate pieces (``seen``: per neighbouring view, the piece of every sample; ``grid`` in coarse pixels)."""
    lab = lab.copy()
    rows, cols = grid[0] * s.factor, grid[1] * s.factor
    largest = s.max_merge_share * max(int(np.count_nonzero(lab)), 1)
    for sn in seen:
        region_of = lab[rows, cols].astype(np.int64)
        sizes = np.bincount(lab.ravel())
        own = np.bincount(region_of, minlength=len(sizes))
        ok = (region_of > 0) & (sn > 0)
        if not ok.any():
            continue
        m = int(sn.max()) + 1
        keys, counts = np.unique(region_of[ok] * m + sn[ok], return_counts=True)
        regions, pieces = keys // m, keys % m
        seen_n = np.bincount(regions, weights=counts, minlength=len(sizes))
        for r in np.unique(regions):
            # a view that sees only a corner of the region has too little of it to cut it; support
            # surfaces and walls are left whole (other objects' shadows cut them in pieces)
            if sizes[r] > largest or seen_n[r] < max(s.min_samples, s.cut_seen_share * own[r]):
                continue
            mine = regions == r
            big = pieces[mine][counts[mine] >= max(s.min_samples, s.cut_share * seen_n[r])]
            if len(big) < 2:
                continue
            keep = np.nonzero((region_of == r) & np.isin(sn, big))[0]
            lab = _split_region(lab, int(r), rows[keep], cols[keep], sn[keep], int(lab.max()) + 1)
    return lab


def _split_region(lab: np.ndarray, region: int, rows: np.ndarray, cols: np.ndarray, part: np.ndarray,
                  next_id: int) -> np.ndarray:
    """``region``'s pixels relabelled by the part of their nearest seed (seeds: pixels with a known part)."""
    mask = lab == region
    rr, cc = np.nonzero(mask)
    r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
    seeds = np.zeros((r1 - r0, c1 - c0), np.int64)
    ids = {int(p): (region if i == 0 else next_id + i - 1) for i, p in enumerate(np.unique(part))}
    seeds[rows - r0, cols - c0] = [ids[int(p)] for p in part]
    _, (ir, ic) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
    near = seeds[ir, ic]
    box = lab[r0:r1, c0:c1]
    inside = mask[r0:r1, c0:c1]
    box[inside] = near[inside]
    return lab


# ---------------------------------------------------------------- entry point

def _check(views: list[View], labels: list[np.ndarray]) -> None:
    if len(views) != len(labels):
        raise DataFormatError("cross-view segmentation", f"{len(views)} views but {len(labels)} label images")
    for i, (v, lab) in enumerate(zip(views, labels)):
        name = v.name or f"view {i}"
        if v.pose is None:
            raise DataFormatError(name, "cross-view segmentation needs registered views (pose is None)")
        if np.shape(lab) != v.shape:
            raise DataFormatError(name, f"label image is {np.shape(lab)}, the depth image {v.shape}")
        if not np.issubdtype(np.asarray(lab).dtype, np.integer):
            raise DataFormatError(name, f"label image must be integer, not {np.asarray(lab).dtype}")


def _renumber(lab: np.ndarray) -> np.ndarray:
    """Ids 1..n in raster order of first pixel (as segment_view numbers them); 0 stays 0."""
    flat = lab.ravel()
    ids, first = np.unique(flat, return_index=True)
    order = ids[np.argsort(first)]
    order = order[order != 0]
    lut = np.zeros(int(flat.max()) + 1, np.int32)
    lut[order] = np.arange(1, len(order) + 1, dtype=np.int32)
    return lut[lab]


def nearest_views(views: list[View], k: int) -> list[list[int]]:
    """For each view, the ``k`` other views with the nearest camera centres (ties by index)."""
    centres = np.array([v.pose[:3, 3] for v in views])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return [[int(j) for j in np.argsort(row, kind="stable")[:k] if np.isfinite(row[j])] for row in d]


def consistent_segments(views: list[View], labels: list[np.ndarray],
                        settings: CrossViewSettings | dict | None = None) -> list[np.ndarray]:
    """Per-view label images (int32, 0 = none) made consistent across registered ``views``.

    ``views`` carry camera-to-world poses (+z up) and depth in metres; ``labels`` are their local
    regions (``segment_view``). Regions are merged where other views see one smooth surface and cut
    where another view sees a step or concave crease between their parts (module docstring).
    """
    _check(views, labels)
    s = CrossViewSettings.of(settings)
    labels = [np.asarray(lab, np.int32) for lab in labels]
    if len(views) < 2:   # nothing to compare with
        return [_renumber(lab) for lab in labels]
    merged, cut = _merge_and_cut(views, labels, s)
    return [_renumber(lab) for lab in cut]


def _merge_and_cut(views: list[View], labels: list[np.ndarray],
                   s: CrossViewSettings) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every view's labels after the merge step, and after the cut step that follows it."""
    geo = [_geometry(v, s) for v in views]
    nbrs = nearest_views(views, s.neighbours)
    # where each view's grid samples are seen by its neighbours: the regions' changes do not move them
    pixels = [[_seen_pixels(geo[a], geo[b], s) for b in nbrs[a]] for a in range(len(views))]
    pieces = [[_lookup(geo[b].pieces, px) for b, px in zip(nbrs[a], pixels[a])] for a in range(len(views))]
    coarse = [coarse_labels(lab, s.factor) for lab in labels]
    stats = [boundary_stats(lab, g.edges, g.blind) for lab, g in zip(coarse, geo)]
    merged = []
    for a in range(len(views)):
        others = [(pc, _lookup(coarse[b], px), stats[b]) for b, px, pc in zip(nbrs[a], pixels[a], pieces[a])]
        merged.append(_merge_view(labels[a], coarse[a][geo[a].grid], stats[a], others, s))
    cut = [_cut_view(lab, g.grid, pc, s) for lab, g, pc in zip(merged, geo, pieces)] if s.cut else merged
    return merged, cut
