"""Rendering by ray casting (Open3D RaycastingScene): z-depth, global labels, textured Lambert colour."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from supportmap.datasets.synthetic.bodies import Body, quat_to_rot
from supportmap.datasets.synthetic.scanned import body_uv, geom_vertices, load_mesh, mesh_kind
from supportmap.datasets.synthetic.textures import make_texture
from supportmap.datasets.types import CameraIntrinsics

LIGHT = np.array([0.35, -0.45, 1.0]) / np.linalg.norm([0.35, -0.45, 1.0])  # overhead key light, world frame
AMBIENT, KEY, HEAD = 0.3, 0.45, 0.35  # shading weights: ambient, key light, light at the camera
FACE_SHIFT = 67  # texels between the texture windows of a body's six faces when each face has its own print


@dataclass(frozen=True)
class Lighting:
    """A key light of any direction and strength with optional cast shadows (the base light is LIGHT, no shadows)."""

    direction: tuple[float, float, float]  # unit vector towards the light, world frame
    ambient: float = AMBIENT
    key: float = KEY
    head: float = HEAD
    shadows: bool = True


def geom_mesh(kind: str, size: tuple[float, ...]) -> o3d.geometry.TriangleMesh:
    """A closed triangle mesh of one primitive, centred at its origin (cylinders along z)."""
    if kind == "box":
        hx, hy, hz = size
        m = o3d.geometry.TriangleMesh.create_box(2 * hx, 2 * hy, 2 * hz)
        m.translate((-hx, -hy, -hz))
    elif kind == "cylinder":
        m = o3d.geometry.TriangleMesh.create_cylinder(size[0], 2 * size[1], resolution=32, split=1)
    elif kind == "sphere":
        m = o3d.geometry.TriangleMesh.create_sphere(size[0], resolution=16)
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    return m


def body_mesh(body: Body) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (body frame) and triangles of all geoms of ``body`` merged."""
    verts, tris, n = [], [], 0
    for g in body.geoms:
        if mesh_kind(g) is not None:  # a scanned mesh: its own triangles, scaled
            v0, t0 = geom_vertices(g), load_mesh(mesh_kind(g)).triangles
        else:
            m = geom_mesh(g.kind, g.size)
            v0, t0 = np.asarray(m.vertices), np.asarray(m.triangles)
        v = _mul(v0, quat_to_rot(g.quat).T) + np.asarray(g.pos)
        verts.append(v)
        tris.append(t0 + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(tris)


@dataclass
class Renderer:
    """A ray-casting scene of bodies at fixed poses, with one texture per body."""

    scene: o3d.t.geometry.RaycastingScene
    ids: np.ndarray  # geometry index -> global id
    rot: np.ndarray  # geometry index -> 3x3 body-to-world rotation
    trans: np.ndarray  # geometry index -> body position
    atlas: np.ndarray  # geometry index -> texture (T x T x 3)
    texel: np.ndarray  # metres per texel
    specular: np.ndarray  # bool per geometry
    face_shift: np.ndarray | None = None  # texels per geometry between face windows (None = one print for all)
    uv: dict[int, tuple[np.ndarray, np.ndarray]] | None = None  # geometry index -> (corner UVs, texture): scanned


def make_renderer(bodies: list[Body], poses: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                  textures: dict[int, np.ndarray] | None = None,
                  face_prints: set[int] | frozenset[int] = frozenset()) -> Renderer:
    """Build the ray-casting scene of ``bodies`` (poses {id: (pos, quat)} override the bodies' own).

    ``face_prints``: ids of bodies whose six faces each show their own window of the texture.
    """
    scene = o3d.t.geometry.RaycastingScene()
    ids, rots, trans, atlas = [], [], [], []
    uv = {}
    for b in bodies:
        mapped = body_uv(b)
        if mapped is not None:
            uv[len(ids)] = mapped
        pos, quat = (poses or {}).get(b.id, (np.asarray(b.pos), np.asarray(b.quat)))
        r = quat_to_rot(quat)
        v, t = body_mesh(b)
        v = _mul(v, r.T) + np.asarray(pos)
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(t.astype(np.int32))
        scene.add_triangles(mesh)
        ids.append(b.id)
        rots.append(r)
        trans.append(np.asarray(pos, dtype=np.float64))
        atlas.append(textures[b.id] if textures and b.id in textures else make_texture(b))
    shift = np.asarray([FACE_SHIFT if b.id in face_prints else 0 for b in bodies], np.int64)
    return Renderer(scene, np.asarray(ids, np.int32), np.asarray(rots), np.asarray(trans), np.stack(atlas),
                    np.asarray([b.texel for b in bodies]), np.asarray([b.specular for b in bodies]),
                    shift if shift.any() else None, uv or None)


def _mul(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Row vectors ``v`` (N x 3) times ``m`` (3 x k) without BLAS (its threads stall on a busy machine)."""
    return np.einsum("ni,ij->nj", v, m.astype(v.dtype))


@lru_cache(maxsize=8)
def _pixel_dirs(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Camera-frame ray directions (z = 1) of every pixel, row-major, float32."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    return d.reshape(-1, 3)


def camera_rays(intr: CameraIntrinsics, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and world directions of every pixel; directions have camera-frame z = 1, so t = z-depth."""
    d = _mul(_pixel_dirs(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy), pose[:3, :3].T)
    o = np.broadcast_to(pose[:3, 3].astype(np.float32), d.shape)
    return o, d


@dataclass
class Frame:
    """One rendered view before sensor noise."""

    color: np.ndarray  # HxWx3 float32 0..1
    depth: np.ndarray  # HxW float32 metres, 0 = no surface
    labels: np.ndarray  # HxW int32 global ids, 0 = nothing
    cos_view: np.ndarray  # HxW cosine between the surface normal and the ray back to the camera
    specular: np.ndarray  # HxW bool, surface is glossy
    shadow: np.ndarray | None = None  # HxW bool, surface not lit by the depth camera's projector


def render(r: Renderer, intr: CameraIntrinsics, pose: np.ndarray, projector: float | None = None,
           light: Lighting | None = None) -> Frame:
    """Cast one ray per pixel from camera-to-world ``pose`` and shade the hits.

    ``projector``: offset in metres along the camera's x axis of a structured-light projector
    (Kinect v1: 0.075 m) or of a stereo pair's second camera; hits it cannot see are marked in
    ``Frame.shadow``. ``light``: the key light (None = the base overhead LIGHT without shadows).
    """
    o, d = camera_rays(intr, pose)
    ans = r.scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], axis=1)))
    t = ans["t_hit"].numpy()
    gidx = ans["geometry_ids"].numpy()
    hit = np.flatnonzero(np.isfinite(t) & (gidx != o3d.t.geometry.RaycastingScene.INVALID_ID))
    n_pix = intr.width * intr.height
    g = gidx[hit].astype(np.int64)
    th = t[hit]
    dh = d[hit]
    n_w = ans["primitive_normals"].numpy()[hit]
    p = pose[:3, 3].astype(np.float32) + dh * th[:, None]
    tex = np.empty((hit.size, 3), np.float32)
    size = r.atlas.shape[1]
    if r.uv:
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        bary = ans["primitive_uvs"].numpy()[hit]
    for k in np.unique(g):
        sel = g == k
        if r.uv and int(k) in r.uv:  # a scanned mesh: its texture through the OBJ's UV map
            tex[sel] = _uv_colour(*r.uv[int(k)], prim[sel], bary[sel])
            continue
        rot = r.rot[k].astype(np.float32)
        local = _mul(p[sel] - r.trans[k].astype(np.float32), rot)
        n_l = _mul(n_w[sel], rot)
        # triplanar projection: the two body-frame coordinates across the dominant normal axis
        ax = np.argmax(np.abs(n_l), axis=1)
        a = np.where(ax == 0, local[:, 1], local[:, 0])
        b = np.where(ax == 2, local[:, 1], local[:, 2])
        tu = np.floor(a / r.texel[k]).astype(np.int64)
        tv = np.floor(b / r.texel[k]).astype(np.int64)
        if r.face_shift is not None and r.face_shift[k]:
            face = 2 * ax + (n_l[np.arange(ax.size), ax] > 0)  # which of the six faces: its own print
            tu = tu + r.face_shift[k] * face
            tv = tv + (r.face_shift[k] // 2) * face
        tex[sel] = r.atlas[k][tv % size, tu % size]
    cos_h = np.abs(np.einsum("ni,ni->n", n_w, dh)) / np.linalg.norm(dh, axis=1)
    if light is None:
        shade = AMBIENT + KEY * np.clip(_mul(n_w, LIGHT[:, None])[:, 0], 0.0, 1.0) + HEAD * cos_h
    else:
        shade = _lit(r, p, n_w, cos_h, light)
    col = tex * shade[:, None]
    spec_h = r.specular[g]
    col += np.where(spec_h, 0.6 * cos_h ** 40, 0.0)[:, None]  # Phong highlight facing the camera
    color = np.full((n_pix, 3), 0.12, np.float32)
    color[hit] = np.clip(col, 0.0, 1.0)
    depth = np.zeros(n_pix, np.float32)
    depth[hit] = th
    labels = np.zeros(n_pix, np.int32)
    labels[hit] = r.ids[g]
    cos_view = np.zeros(n_pix, np.float32)
    cos_view[hit] = cos_h
    spec = np.zeros(n_pix, bool)
    spec[hit] = spec_h
    h, w = intr.height, intr.width
    shadow = None
    if projector is not None:
        src = (pose[:3, 3] + projector * pose[:3, 0]).astype(np.float32)
        back = np.concatenate([p, src - p], axis=1)  # from each hit towards the projector, t in [0, 1]
        occluded = r.scene.test_occlusions(o3d.core.Tensor(back), tnear=2e-3, tfar=0.999).numpy()
        shadow = np.zeros(n_pix, bool)
        shadow[hit] = occluded
        shadow = shadow.reshape(h, w)
    return Frame(color.reshape(h, w, 3), depth.reshape(h, w), labels.reshape(h, w), cos_view.reshape(h, w),
                 spec.reshape(h, w), shadow)


def _uv_colour(corner_uv: np.ndarray, image: np.ndarray, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Texture colours at ray hits: barycentric (u, v) in triangles ``prim`` interpolate the corners' UVs
    (point = (1 - u - v) p0 + u p1 + v p2, Open3D's convention); UVs wrap, v counts up from the bottom (OBJ)."""
    c = corner_uv[prim]
    w0 = (1.0 - bary[:, 0] - bary[:, 1])[:, None]
    st = w0 * c[:, 0] + bary[:, 0:1] * c[:, 1] + bary[:, 1:2] * c[:, 2]
    h, w = image.shape[:2]
    col = np.floor(st[:, 0] * w).astype(np.int64) % w
    row = np.floor((1.0 - st[:, 1]) * h).astype(np.int64) % h
    return image[row, col]


def _lit(r: Renderer, p: np.ndarray, n_w: np.ndarray, cos_h: np.ndarray, light: Lighting) -> np.ndarray:
    """Shading weights under ``light``; a hit that sees something between it and the light is in shadow."""
    ldir = np.asarray(light.direction, np.float32) / np.float32(np.linalg.norm(light.direction))
    lam = np.clip(_mul(n_w, ldir[:, None])[:, 0], 0.0, 1.0)
    if light.shadows and p.shape[0]:
        facing = np.flatnonzero(lam > 0)
        rays = np.concatenate([p[facing], np.broadcast_to(ldir, (facing.size, 3))], axis=1)
        occluded = r.scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)),
                                           tnear=2e-3, tfar=10.0).numpy()
        lam[facing[occluded]] = 0.0
    return light.ambient + light.key * lam + light.head * cos_h


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world pose (x right, y down, z forward) of a camera at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def circle_poses(centre: np.ndarray, n_views: int, rng: np.random.Generator, radius: float = 1.05,
                 height: float = 0.6, jitter: float = 0.03, start: float | None = None) -> list[np.ndarray]:
    """Views ordered around a circle about ``centre`` at ``height`` above it, each looking at the pile."""
    start = float(rng.uniform(0, 2 * np.pi)) if start is None else start
    out = []
    for k in range(n_views):
        ang = start + 2 * np.pi * k / n_views + float(rng.normal(0, jitter))
        rad = radius + float(rng.normal(0, jitter))
        eye = np.asarray(centre) + np.array([rad * np.cos(ang), rad * np.sin(ang), height + float(rng.normal(0, jitter))])
        target = np.asarray(centre) + rng.normal(0, jitter, 3) * np.array([1, 1, 0.5])
        out.append(look_at(eye, target))
    return out


def frontal_pose(centre: np.ndarray, rng: np.random.Generator, distance: float = 0.95, height: float = 0.55,
                 jitter: float = 0.03) -> np.ndarray:
    """One view from the front (-y side) of the table, looking down at the pile (the thesis' first dataset)."""
    eye = np.asarray(centre) + np.array([float(rng.normal(0, jitter)), -distance, height + float(rng.normal(0, jitter))])
    return look_at(eye, np.asarray(centre) + np.array([0.0, 0.0, -0.05]))
