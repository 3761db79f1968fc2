"""Over-segmentation of the pixel grid: cuts at depth jumps, concave creases, steps and chroma edges.

Objects touch each other along concave edges, while an object's own edges are
convex (the local-convexity idea of Stein et al., CVPR 2014).
"""

from __future__ import annotations

import cv2
import numpy as np

from supportmap.inference.fill import fill_nearest
from supportmap.inference.pixel_grid import channel_planes, kinect_sigma


def _flat_pairs(h: int, w: int, dv: int, du: int) -> tuple[slice, slice]:
    """Flat slices (p, q) of an h x w grid pairing pixel i with i + dv w + du (dv >= 0, dv w + du > 0).

    Contiguous, hence fast; pairs whose partner wraps into another row are dropped by ``_mark_pairs``.
    """
    o = dv * w + du
    n = max(h * w - o, 0)
    return slice(0, n), slice(o, o + n)


def _mark_pairs(edge: np.ndarray, cut: np.ndarray, h: int, w: int, dv: int, du: int) -> None:
    """Mark both ends of the cut pairs of ``_flat_pairs`` on the flat ``edge`` (wrapping pairs are not pairs)."""
    if du:
        full = np.zeros(h * w, bool)
        full[:cut.size] = cut
        cols = full.reshape(h, w)
        if du > 0:
            cols[:, max(w - du, 0):] = False
        else:
            cols[:, :min(-du, w)] = False
        cut = full[:cut.size]
    p, q = _flat_pairs(h, w, dv, du)
    edge[p] |= cut
    edge[q] |= cut


def color_edges(color: np.ndarray, valid: np.ndarray, step: int = 2, chroma: float = 14.0,
                blur: int = 5) -> np.ndarray:
    """Pixels where the chroma (CIE a*, b*) changes by more than ``chroma`` over ``step`` pixels.

    Chroma rather than brightness: shading and the texture of one surface change
    brightness mostly; two objects differ in hue (ΔE ~ 10-15 is a clearly visible
    difference, Sharma 2003).
    """
    rgb = cv2.blur(color, (blur, blur)).astype(np.float32)
    rgb /= 255.0
    _, ca, cb = cv2.split(cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab))
    h, w = valid.shape
    ca, cb, valid = ca.ravel(), cb.ravel(), np.ascontiguousarray(valid).ravel()
    edge = np.zeros(h * w, bool)
    for dv, du in ((0, step), (step, 0)):
        p, q = _flat_pairs(h, w, dv, du)
        da, db = ca[q] - ca[p], cb[q] - cb[p]
        da *= da
        db *= db
        da += db
        cut = np.sqrt(da, out=da) > chroma
        cut &= valid[p]
        cut &= valid[q]
        _mark_pairs(edge, cut, h, w, dv, du)
    return edge.reshape(h, w)


def crease_edges(pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, step: int = 2,
                 jump_rel: float = 0.02, jump_abs: float = 0.006, concave: float = 0.2,
                 step_abs: float = 0.008, step_rel: float = 0.004, n_directions: int = 2,
                 sigma: np.ndarray | None = None) -> np.ndarray:
    """Pixels at a depth discontinuity or a concave crease (boolean grid).

    A pair p, q ``step`` pixels apart is concave when (n_q - n_p) . (x_q - x_p) / |x_q - x_p|
    < -``concave`` (local convexity, Stein et al. 2014); a jump when |z_q - z_p| >
    ``jump_rel`` z + ``jump_abs`` (Kinect noise grows ~ z^2; 2 % covers grazing table views);
    a step when two nearly parallel normals see an offset along them above ``step_abs`` +
    ``step_rel`` z (about three times Kinect's depth noise at 1 m, Khoshelham & Elberink 2012).
    ``sigma``: kinect_sigma of the grid's depths when already computed.
    """
    h, w = ok.shape
    X, Y, Z = (a.ravel() for a in channel_planes(pts))  # flat: pairs are contiguous slices (_flat_pairs)
    NX, NY, NZ = (a.ravel() for a in channel_planes(normals))
    ok = np.ascontiguousarray(ok).ravel()
    edge = np.zeros(h * w, bool)
    directions = ((0, step), (step, 0), (step, step), (step, -step))
    sig = kinect_sigma(Z) if sigma is None else np.ascontiguousarray(sigma).ravel()
    # normals get noisier with depth relative to the pixel spacing: scale the crease test with it
    crease = -concave * np.maximum(1.0, (sig / np.maximum(Z, 1e-3)) / kinect_sigma(np.float32(1.0)))
    jump_floor = 6.0 * sig
    step_thr = np.maximum(step_abs + step_rel * Z, 3.0 * sig)
    for dv, du in directions[:n_directions]:
        p, q = _flat_pairs(h, w, dv, du)  # pairs whose partner falls outside the grid are never cut
        z, zq = Z[p], Z[q]
        both = (z > 0) & (zq > 0)
        dz = zq - z
        jump = np.maximum(z, zq)
        jump *= jump_rel
        jump += jump_abs
        jump = np.abs(dz) > np.maximum(jump, jump_floor[p], out=jump)
        jump &= both
        dx, dy = X[q] - X[p], Y[q] - Y[p]
        nx, ny, nz, mx, my, mz = NX[p], NY[p], NZ[p], NX[q], NY[q], NZ[q]
        dn = dx * dx
        dn += dy * dy
        dn += dz * dz
        dn = np.maximum(np.sqrt(dn, out=dn), 1e-9, out=dn)
        c = (mx - nx) * dx
        c += (my - ny) * dy
        c += (mz - nz) * dz
        c /= dn
        okpq = ok[p] & ok[q]
        conc = c < crease[p]
        conc &= okpq
        conc &= ~jump
        # a step between parallel faces (a flat box on a flat box): offset along the shared normal
        sx, sy, sz = nx + mx, ny + my, nz + mz
        off = sx * dx
        off += sy * dy
        off += sz * dz
        np.abs(off, out=off)
        sn = sx * sx
        sn += sy * sy
        sn += sz * sz
        off /= np.maximum(np.sqrt(sn, out=sn), 1e-9, out=sn)
        par = nx * mx
        par += ny * my
        par += nz * mz
        stepped = par > 0.9
        stepped &= okpq
        stepped &= off > step_thr[p]
        cut = jump | conc
        cut |= stepped
        _mark_pairs(edge, cut, h, w, dv, du)  # both ends of the pair
    return edge.reshape(h, w)


def over_segment(depth: np.ndarray, plane_grid: np.ndarray, edges: np.ndarray,
                 min_segment: int = 15) -> np.ndarray:
    """Connected parts of the non-edge, non-plane pixels, plus the planes; every valid pixel labelled.

    Planes keep labels 1..k; segments follow. Edge pixels and tiny parts take the
    label of the nearest labelled pixel.
    """
    valid = depth > 0
    k = int(plane_grid.max())
    free = plane_grid == 0
    free &= valid
    free &= ~edges
    n, lab = cv2.connectedComponents(free.view(np.uint8), connectivity=4)
    big = np.bincount(lab.ravel(), minlength=n) >= min_segment
    big[0] = False
    remap = np.zeros(n, np.int32)
    remap[big] = np.arange(1, int(big.sum()) + 1) + k
    seg = remap[lab]
    np.copyto(seg, plane_grid, where=plane_grid > 0, casting="unsafe")
    return fill_nearest(seg, valid)
