"""The scanned domain: real scanned object meshes (robosuite 1.5.2's textured objects) as props.

robosuite (MIT licence, Stanford Vision and Learning Lab and UT Robot Perception and Learning Lab)
ships six textured scanned objects in ``robosuite/models/assets/objects/meshes``: a bottle, a bread
roll, a soda can, a cereal box, a lemon and a milk bottle, each an OBJ with per-corner UVs and a PNG
texture in ``robosuite/models/assets/textures``. The generator reads these files from the installed
package (never importing robosuite, whose own dependencies are not needed, and never downloading
anything): ``pip install --no-deps 'robosuite==1.5.2'``.

A scanned prop is a body with one geom of kind ``mesh:<name>`` whose ``size`` is the half extents of
the scaled mesh's bounding box (the mesh is centred on that box). It is rendered with its own
triangles and its texture through the OBJ's UV map (render.py), simulated in MuJoCo as the convex
hull of its vertices (physics.py; MuJoCo collides a mesh's convex hull; all six objects are close to
convex, the bottles' necks and the bread's dimples are filled in), and scaled to a plausible size
(a can 10-12 cm tall, a bottle 18-25 cm, a cereal box 20-30 cm, a lemon 6-8 cm long ...).

Arrangements (thesis section 3.2.1 with scanned objects): ``scanned_on_box`` (one or two boxes with a
scanned item standing or lying on top), ``scanned_on_cereal`` (a can or bread roll on a cereal box
lying flat), ``scanned_row`` (2-3 upright cans and bottles side by side), ``scanned_basket`` (a basket
holding 1-2 lemons, bread rolls or cans), ``scanned_leaning`` (a book leaning against an upright
cereal box), ``scanned_occlusion`` (a cereal box hiding a can or bottle behind it) and
``scanned_single``, mixed with the thesis' arrangements (or, with the geometry domain, the geometry
domain's) at about a quarter of the weight. Every scanned scene starts with ``scanned_on_box``.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from supportmap.datasets.errors import SupportMapError
from supportmap.datasets.synthetic.bodies import Body, Geom, SceneLayout, axis_angle_quat, quat_mul, quat_to_rot
from supportmap.datasets.synthetic.layout import (
    ARRANGEMENTS, ARRANGEMENT_WEIGHTS, GAP, PropIds, arrange, arrangement_sizes, basket_geoms, box_geom, prop_body,
    slot_layout,
)
from supportmap.datasets.synthetic.piles import geometry_catalogue, place_geometry

INSTALL_HINT = "pip install --no-deps 'robosuite==1.5.2'"
SOURCE = "robosuite 1.5.2 (MIT): models/assets/objects/meshes, models/assets/textures"
MESH_PREFIX = "mesh:"
TEXTURE_MAX = 256  # texels on the longer side of a shipped texture after area resampling (as textures.py)


@dataclass(frozen=True)
class ScannedKind:
    """One shipped scanned object: its files, its plausible size and its material."""

    obj: str  # OBJ file in objects/meshes
    texture: str  # PNG in textures (the OBJ's material, or robosuite's MJCF material where the OBJ has none)
    size: tuple[float, float]  # metres: range of the measured dimension
    axis: int  # the measured dimension: 0 = length (x of the OBJ), 2 = height (z)
    stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)  # aspect applied before scaling (robosuite's lemon)
    density: float = 400.0
    specular: bool = False


KINDS: dict[str, ScannedKind] = {
    "can": ScannedKind("can.obj", "soda.png", (0.10, 0.12), 2, density=500.0, specular=True),
    "bottle": ScannedKind("bottle.obj", "glass.png", (0.18, 0.25), 2, density=350.0, specular=True),
    "cereal": ScannedKind("cereal.obj", "cereal.png", (0.20, 0.30), 2, density=170.0),
    "lemon": ScannedKind("lemon.obj", "lemon.png", (0.06, 0.08), 0, stretch=(1.5, 1.0, 1.0), density=700.0),
    "milk": ScannedKind("milk.obj", "ceramic.png", (0.18, 0.24), 2, density=600.0, specular=True),
    "bread": ScannedKind("bread.obj", "bread.png", (0.08, 0.12), 0, density=250.0),
}
ROLLING = frozenset({"lemon"})  # props that may roll while settling (as balls do)


@dataclass(frozen=True)
class Mesh:
    """A scanned mesh at the OBJ's own scale (stretch applied), centred on its bounding box, z up."""

    vertices: np.ndarray  # N x 3 metres
    triangles: np.ndarray  # M x 3 vertex indices
    uv: np.ndarray  # M x 3 x 2 texture coordinates of each triangle's corners (OBJ: v up)
    half: np.ndarray  # half extents of the bounding box
    texture: np.ndarray  # H x W x 3 float32 0..1


def assets_root() -> Path:
    """robosuite's ``models/assets`` folder, located without importing robosuite; a clear error without it."""
    spec = importlib.util.find_spec("robosuite")
    roots = list(spec.submodule_search_locations or []) if spec is not None else []
    for root in roots:
        assets = Path(root) / "models" / "assets"
        if (assets / "objects" / "meshes").is_dir():
            return assets
    raise SupportMapError("the scanned domain needs robosuite's scanned object meshes, which are not installed: "
                          f"{INSTALL_HINT} (or `make install`; nothing is downloaded at run time)")


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, triangles (polygons fanned) and per-corner UVs of a Wavefront OBJ file."""
    verts, uvs, tris, corner_uv = [], [], [], []
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise SupportMapError(f"{path}: cannot read the scanned mesh ({exc}); reinstall: {INSTALL_HINT}") from None
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            uvs.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            corners = []
            for item in parts[1:]:
                fields = item.split("/")
                vi = int(fields[0])
                ti = int(fields[1]) if len(fields) > 1 and fields[1] else 0
                corners.append((vi - 1 if vi > 0 else len(verts) + vi, ti - 1 if ti > 0 else len(uvs) + ti))
            for k in range(1, len(corners) - 1):
                tri = (corners[0], corners[k], corners[k + 1])
                tris.append([c[0] for c in tri])
                corner_uv.append([c[1] for c in tri])
    if not verts or not tris or not uvs:
        raise SupportMapError(f"{path}: no vertices, faces or texture coordinates in the scanned mesh")
    v = np.asarray(verts, np.float64)
    t = np.asarray(tris, np.int64)
    uv = np.asarray(uvs, np.float64)[np.asarray(corner_uv, np.int64)]
    if t.max() >= len(v) or t.min() < 0:
        raise SupportMapError(f"{path}: a face refers to a vertex that does not exist")
    return v, t, uv


@lru_cache(maxsize=None)
def load_mesh(kind: str) -> Mesh:
    """The scanned mesh ``kind`` (a name of KINDS) with its texture, read from robosuite's installed files."""
    if kind not in KINDS:
        raise SupportMapError(f"unknown scanned object {kind!r} (known: {', '.join(KINDS)})")
    spec = KINDS[kind]
    root = assets_root()
    v, t, uv = _parse_obj(root / "objects" / "meshes" / spec.obj)
    v = v * np.asarray(spec.stretch)
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = v - (lo + hi) / 2.0
    tex_path = root / "textures" / spec.texture
    img = cv2.imread(str(tex_path), cv2.IMREAD_COLOR)
    if img is None:
        raise SupportMapError(f"{tex_path}: cannot read the scanned object's texture; reinstall: {INSTALL_HINT}")
    scale = TEXTURE_MAX / max(img.shape[:2])
    if scale < 1.0:
        img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale))),
                         interpolation=cv2.INTER_AREA)
    tex = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return Mesh(v, t, uv.astype(np.float32), (hi - lo) / 2.0, tex)


def mesh_kind(geom: Geom) -> str | None:
    """The scanned object of a mesh geom (None for primitives)."""
    return geom.kind[len(MESH_PREFIX):] if geom.kind.startswith(MESH_PREFIX) else None


def geom_vertices(geom: Geom) -> np.ndarray:
    """Vertices of a mesh geom in its own frame, scaled to its half extents."""
    mesh = load_mesh(mesh_kind(geom))
    return mesh.vertices * (np.asarray(geom.size, np.float64) / mesh.half)


def hull_vertices(geom: Geom) -> np.ndarray:
    """The vertices of the convex hull of a mesh geom (what MuJoCo collides), in the geom's frame."""
    from scipy.spatial import ConvexHull

    v = geom_vertices(geom)
    return v[np.sort(ConvexHull(v).vertices)]


def body_uv(body: Body) -> tuple[np.ndarray, np.ndarray] | None:
    """(per-corner UVs of the body's triangles, texture) of a scanned body (one mesh geom); None otherwise."""
    if len(body.geoms) != 1 or mesh_kind(body.geoms[0]) is None:
        return None
    mesh = load_mesh(mesh_kind(body.geoms[0]))
    return mesh.uv, mesh.texture


def scanned_kinds(layout: SceneLayout) -> dict[int, str]:
    """{prop id: scanned object} of the layout's scanned props."""
    return {b.id: mesh_kind(b.geoms[0]) for b in layout.props if len(b.geoms) == 1 and mesh_kind(b.geoms[0])}


# ---------------------------------------------------------------- props

def scanned_body(ids: PropIds, rng: np.random.Generator, kind: str, x: float, y: float, z: float, yaw: float,
                 lying: bool = False, size: float | None = None, max_radius: float | None = None) -> Body:
    """A scanned ``kind`` resting with its lowest point a millimetre above height z, turned by ``yaw``.

    ``lying``: on its side (the OBJ's y axis up: a cereal box flat, a can on its side). ``size``: the
    measured dimension in metres (default: drawn in the kind's range); ``max_radius``: the largest
    horizontal distance of the mesh from its centre (the size shrinks to fit, not below the range).
    """
    spec, mesh = KINDS[kind], load_mesh(kind)
    target = float(rng.uniform(*spec.size)) if size is None else float(size)
    quat = axis_angle_quat((0, 0, 1), yaw)
    if lying:
        quat = quat_mul(quat, axis_angle_quat((1, 0, 0), np.pi / 2))
    rot = quat_to_rot(quat)
    unit = mesh.vertices / (2.0 * mesh.half[spec.axis])  # the mesh at measured dimension 1 m
    world = unit @ rot.T
    if max_radius is not None:
        reach = float(np.max(np.linalg.norm(world[:, :2], axis=1)))
        target = max(spec.size[0], min(target, max_radius / reach))
    half = tuple(float(h) for h in mesh.half * target / (2.0 * mesh.half[spec.axis]))
    low = float(world[:, 2].min()) * target
    body = prop_body(ids, rng, kind, [Geom(f"{MESH_PREFIX}{kind}", half)], (x, y, z - low + GAP), quat,
                     density=spec.density, specular=spec.specular)
    colour = tuple(float(c) for c in mesh.texture.reshape(-1, 3).mean(axis=0))
    return replace(body, name=f"scanned {kind}", color=colour)


def footprint(body: Body) -> tuple[np.ndarray, np.ndarray]:
    """World-frame (x, y, z) minimum and maximum of a scanned body's mesh at its placed pose."""
    v = geom_vertices(body.geoms[0]) @ quat_to_rot(body.quat).T + np.asarray(body.pos)
    return v.min(axis=0), v.max(axis=0)


def _pick(rng: np.random.Generator, kinds: tuple[str, ...], p: tuple[float, ...] | None = None) -> str:
    return str(rng.choice(list(kinds), p=None if p is None else np.asarray(p) / np.sum(p)))


def on_box(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k - 1 boxes stacked (each smaller than the one below) with a scanned item on top."""
    out = []
    hx, hy = float(rng.uniform(0.06, 0.08)), float(rng.uniform(0.05, 0.07))
    yaw = float(rng.uniform(-0.4, 0.4))
    for _ in range(k - 1):
        hz = float(rng.uniform(0.025, 0.045))
        out.append(prop_body(ids, rng, "box", box_geom(hx, hy, hz), (x, y, z + hz + GAP),
                             axis_angle_quat((0, 0, 1), yaw)))
        z += 2 * hz + GAP
        hx, hy = hx * float(rng.uniform(0.85, 0.95)), hy * float(rng.uniform(0.85, 0.95))
    kind = _pick(rng, ("can", "bread", "milk", "bottle", "lemon"), (0.35, 0.25, 0.15, 0.1, 0.15))
    dx, dy = rng.uniform(-0.01, 0.01, 2)
    out.append(scanned_body(ids, rng, kind, x + dx, y + dy, z, float(rng.uniform(-np.pi, np.pi)),
                            max_radius=min(hx, hy) + 0.005))
    return out


def on_cereal(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int = 2) -> list[Body]:
    """A cereal box lying flat with a can (standing) or a bread roll on it."""
    yaw = float(rng.uniform(-0.3, 0.3)) + (np.pi / 2 if rng.random() < 0.5 else 0.0)
    box = scanned_body(ids, rng, "cereal", x, y, z, yaw, lying=True, size=float(rng.uniform(0.20, 0.24)))
    top = float(footprint(box)[1][2])
    kind = _pick(rng, ("can", "bread"), (0.6, 0.4))
    item = scanned_body(ids, rng, kind, x + float(rng.uniform(-0.02, 0.02)), y + float(rng.uniform(-0.02, 0.02)), top,
                        float(rng.uniform(-np.pi, np.pi)), max_radius=0.05)
    return [box, item]


def row(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k upright cans, bottles and milk bottles side by side, 5-15 mm apart."""
    yaw = float(rng.uniform(-0.4, 0.4))
    axis = np.array([np.cos(yaw), np.sin(yaw)])
    kinds = [_pick(rng, ("can", "bottle", "milk"), (0.45, 0.3, 0.25)) for _ in range(k)]
    sizes = [float(rng.uniform(*KINDS[n].size)) for n in kinds]
    widths = [2 * load_mesh(n).half[0] * s / (2 * load_mesh(n).half[KINDS[n].axis]) for n, s in zip(kinds, sizes)]
    gaps = rng.uniform(0.005, 0.015, k - 1)
    total = sum(widths) + float(gaps.sum())
    out, at = [], -total / 2
    for n, s, w, g in zip(kinds, sizes, widths, [*gaps, 0.0]):
        c = at + w / 2
        turn = yaw + float(rng.uniform(-np.pi, np.pi))
        out.append(scanned_body(ids, rng, n, x + c * axis[0], y + c * axis[1], z, turn, size=s))
        at += w + g
    return out


def basket(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """An open basket holding k - 1 (1-2) lemons, bread rolls or cans (containment)."""
    # walls 5-7 cm high (the base baskets' 8-10 cm hide a 4 cm lemon from most views)
    hx, hy, hz = float(rng.uniform(0.1, 0.115)), float(rng.uniform(0.08, 0.09)), float(rng.uniform(0.025, 0.035))
    geoms, inner = basket_geoms(hx, hy, hz)
    out = [prop_body(ids, rng, "basket", geoms, (x, y, z + 0.01 + GAP), inner=inner, density=250.0)]
    wall = 0.008
    spots = [0.0] if k == 2 else [-0.5, 0.5]
    room_x = (hx - 2 * wall - 0.004) if k == 2 else (0.5 * hx - 2 * wall - 0.004)
    room_y = hy - 2 * wall - 0.004
    for sx in spots:
        kind = _pick(rng, ("lemon", "bread", "can"), (0.45, 0.3, 0.25))
        if kind == "lemon":  # lying along the basket's y, where there is more room
            turn = np.pi / 2 + float(rng.uniform(-0.3, 0.3))
            out.append(scanned_body(ids, rng, "lemon", x + sx * hx, y, z + 0.02, turn, max_radius=min(room_x, room_y)))
        else:
            out.append(scanned_body(ids, rng, kind, x + sx * hx, y, z + 0.02, float(rng.uniform(-np.pi, np.pi)),
                                    max_radius=min(room_x, room_y)))
    return out


def leaning(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int = 2) -> list[Body]:
    """A book tilted against an upright cereal box's broad face, its lower edge on the table (side support)."""
    theta = float(rng.uniform(0.25, 0.4))
    t, w, h = 0.012, float(rng.uniform(0.05, 0.06)), float(rng.uniform(0.07, 0.09))
    cereal = scanned_body(ids, rng, "cereal", x + 0.04, y, z, np.pi / 2, size=float(rng.uniform(0.22, 0.3)))
    face = float(footprint(cereal)[0][0])
    cx = face - t * np.cos(theta) - h * np.sin(theta) - GAP
    cz = z + t * np.sin(theta) + h * np.cos(theta) + GAP
    book = prop_body(ids, rng, "book", box_geom(t, w, h), (cx, y, cz), axis_angle_quat((0, 1, 0), theta))
    return [cereal, book]


def occlusion(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int = 2) -> list[Body]:
    """An upright cereal box standing just in front (-y) of a can or a bottle (partial occlusion)."""
    cereal = scanned_body(ids, rng, "cereal", x, y - 0.05, z, float(rng.uniform(-0.15, 0.15)))
    back = float(footprint(cereal)[1][1])
    kind = _pick(rng, ("can", "bottle"), (0.6, 0.4))
    item = scanned_body(ids, rng, kind, x + float(rng.uniform(-0.02, 0.02)), 0.0, z, float(rng.uniform(-np.pi, np.pi)))
    shift = back + 0.01 - float(footprint(item)[0][1])  # 1 cm behind the box
    return [cereal, replace(item, pos=(item.pos[0], item.pos[1] + shift, item.pos[2]))]


def single(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int = 1) -> list[Body]:
    """One upright bottle, milk bottle, cereal box or can alone."""
    kind = _pick(rng, ("bottle", "milk", "cereal", "can"), (0.3, 0.25, 0.2, 0.25))
    return [scanned_body(ids, rng, kind, x, y, z, float(rng.uniform(-np.pi, np.pi)))]


SCANNED_ARRANGEMENTS = {  # name: (place, sizes, weight)
    "scanned_on_box": (on_box, [2, 3], 0.2), "scanned_on_cereal": (on_cereal, [2], 0.1),
    "scanned_row": (row, [2, 3], 0.14), "scanned_basket": (basket, [2, 3], 0.14),
    "scanned_leaning": (leaning, [2], 0.1), "scanned_occlusion": (occlusion, [2], 0.08),
    "scanned_single": (single, [1], 0.06),
}
OTHER_SHARE = 0.25  # weight of the thesis' (or the geometry domain's) arrangements mixed in


def _catalogue(geometry: bool) -> tuple[list[str], list[list[int]], np.ndarray]:
    names, sizes, weights = [], [], []
    for name, (_, ks, w) in SCANNED_ARRANGEMENTS.items():
        names.append(name)
        sizes.append(ks)
        weights.append(w)
    if geometry:
        other = list(zip(*geometry_catalogue()))
    else:
        other = [(n, arrangement_sizes(n), w) for n, w in zip(ARRANGEMENTS, ARRANGEMENT_WEIGHTS) if n != "shelf"]
    total = sum(w for _, _, w in other)
    for n, ks, w in other:
        names.append(n)
        sizes.append(list(ks))
        weights.append(OTHER_SHARE * float(w) / total)
    return names, sizes, np.asarray(weights) / np.sum(weights)


def scanned_layout(rng: np.random.Generator, n_props: int | tuple[int, int] | None = None,
                   geometry: bool = False) -> SceneLayout:
    """A room and 4-14 props (or ``n_props``, at least 2): scanned arrangements first, the others mixed in."""
    assets_root()  # a clear error before anything is drawn

    def place(name: str, ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
        if name in SCANNED_ARRANGEMENTS:
            return SCANNED_ARRANGEMENTS[name][0](ids, rng, x, y, z, k)
        if geometry and name not in ARRANGEMENTS:
            return place_geometry(name, ids, rng, x, y, z, k)
        return arrange(name, ids, rng, x, y, z, k)

    return slot_layout(rng, n_props, "scanned_on_box", _catalogue(geometry), place)
