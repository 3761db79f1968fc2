"""Scene layout: a room with a table, and props placed in the arrangements the thesis covers.

Arrangements (thesis section 3.2.1 and chapter 4): stacks 2-4 high (support in
hierarchy, Fig. 3.4(a)), one object on two supporters (simultaneous support),
an object supported at two different levels (Fig. 3.4(b)), a book leaning
against a box (side support), a basket holding small objects (containment), a
tall object hiding a small one (occlusion) and props on a shelf (a different
plane). Props are placed in their resting pose with a millimetre gap and then
settled by physics (physics.py).
"""

from __future__ import annotations

import colorsys
import string

import numpy as np

from supportmap.datasets.synthetic.bodies import (
    CHAIR_ID, CUPBOARD_ID, FLOOR_ID, PROP_ID0, SHELF_ID, TABLE_ID, WALL_IDS,
    Body, Geom, SceneLayout, axis_angle_quat,
)

GAP = 0.001  # metres left between resting props before settling
SLOT_X = (-0.3, 0.0, 0.3)  # table-top slots, one arrangement per slot
SLOT_Y = (-0.15, 0.15)
MAX_PER_SLOT = 4  # the largest arrangements (stack4, containment3, two_level) hold 4 props
# a larger table for scenes with more props than the 6 slots hold (the objects sweep goes to 40):
# 4 x 3 slots at the same 0.3 m spacing, the top grown so that every slot keeps the small table's margin
BIG_TABLE_HALF = (0.65, 0.45)
BIG_SLOT_X = (-0.45, -0.15, 0.15, 0.45)
BIG_SLOT_Y = (-0.3, 0.0, 0.3)
TABLE_HALF = (0.5, 0.35)
ARRANGEMENTS = ("stack", "two_supporters", "two_level", "leaning", "containment", "occlusion", "shelf", "single")
ARRANGEMENT_WEIGHTS = (0.22, 0.13, 0.1, 0.13, 0.13, 0.1, 0.07, 0.12)
COLOUR_NAMES = ("red", "orange", "yellow", "lime", "green", "teal", "cyan", "blue", "indigo", "purple",
                "magenta", "pink")


class PropIds:
    """Hands out prop ids from PROP_ID0 and a colour per prop."""

    def __init__(self, rng: np.random.Generator, dark_share: float = 0.1) -> None:
        self.next = PROP_ID0
        self.rng = rng
        self.hue0 = float(rng.random())
        self.dark_share = dark_share  # share of dark props (few depth readings on them, like a real Kinect)

    def take(self) -> tuple[int, tuple[float, float, float], str, int]:
        i = self.next
        self.next += 1
        hue = (self.hue0 + 0.618034 * (i - PROP_ID0)) % 1.0  # golden-ratio hues: distinct but not trivially so
        val = float(self.rng.uniform(0.55, 0.92)) if self.rng.random() >= self.dark_share else 0.22
        rgb = colorsys.hsv_to_rgb(hue, float(self.rng.uniform(0.4, 0.85)), val)
        name = COLOUR_NAMES[int(hue * len(COLOUR_NAMES)) % len(COLOUR_NAMES)]
        return i, rgb, name, int(self.rng.integers(0, 2**31 - 1))


def _label(rng: np.random.Generator) -> str:
    letters = string.ascii_uppercase + string.digits
    return "".join(rng.choice(list(letters), size=int(rng.integers(3, 7))))


def prop_body(ids: PropIds, rng: np.random.Generator, kind: str, geoms: list[Geom], pos, quat=(1.0, 0.0, 0.0, 0.0),
          **kw) -> Body:
    i, rgb, cname, seed = ids.take()
    kw.setdefault("specular", kind in ("bottle", "plate"))
    return Body(i, f"{cname} {kind}", "prop", kind, geoms, tuple(float(v) for v in pos), tuple(quat), True,
                tuple(float(c) for c in rgb), _label(rng), seed=seed, **kw)


def _yaw(rng: np.random.Generator, spread: float = np.pi) -> tuple[float, float, float, float]:
    return axis_angle_quat((0, 0, 1), float(rng.uniform(-spread, spread)))


# ---------------------------------------------------------------- room

def room(rng: np.random.Generator, table_height: float = 0.72, walls: int = 2, furniture: bool = True,
         table_half: tuple[float, float] = TABLE_HALF) -> list[Body]:
    """Floor, one or two walls, a table at the origin and optional background furniture (a chair, a cupboard)."""
    seed = lambda: int(rng.integers(0, 2**31 - 1))  # noqa: E731
    out = [Body(FLOOR_ID, "floor", "floor", "floor", [Geom("box", (3.0, 3.0, 0.05))], (0.0, 0.0, -0.05),
                color=(0.55, 0.42, 0.3), text="", texel=0.006, seed=seed())]
    wall_specs = [((0.0, 2.3, 1.3), (3.0, 0.05, 1.3)), ((-2.3, 0.0, 1.3), (0.05, 3.0, 1.3))]
    for wid, (pos, half) in zip(WALL_IDS, wall_specs[:walls]):
        out.append(Body(wid, f"wall {wid - 1}", "structure", "wall", [Geom("box", half)], pos,
                        color=(0.8, 0.78, 0.7), texel=0.006, seed=seed()))
    t = 0.02
    legs = [Geom("box", (0.025, 0.025, (table_height - 2 * t) / 2),
                 (sx * (table_half[0] - 0.05), sy * (table_half[1] - 0.05), -(table_height - 2 * t) / 2 - t))
            for sx in (-1, 1) for sy in (-1, 1)]
    out.append(Body(TABLE_ID, "table", "furniture", "table", [Geom("box", (*table_half, t))] + legs,
                    (0.0, 0.0, table_height - t), color=(0.62, 0.5, 0.36), texel=0.003, seed=seed()))
    if furniture:
        sh = 0.45
        chair = [Geom("box", (0.2, 0.2, 0.02), (0, 0, 0)), Geom("box", (0.2, 0.02, 0.25), (0, 0.18, 0.27))]
        chair += [Geom("box", (0.02, 0.02, sh / 2), (sx * 0.17, sy * 0.17, -sh / 2)) for sx in (-1, 1) for sy in (-1, 1)]
        out.append(Body(CHAIR_ID, "chair", "furniture", "chair", chair, (1.45, 1.25, sh + 0.02),
                        axis_angle_quat((0, 0, 1), float(rng.uniform(-0.5, 0.5))), color=(0.3, 0.35, 0.5),
                        texel=0.003, seed=seed()))
        out.append(Body(CUPBOARD_ID, "cupboard", "furniture", "cupboard", [Geom("box", (0.4, 0.22, 0.8))],
                        (-1.35, 1.75, 0.8), color=(0.7, 0.66, 0.55), text="", texel=0.003, seed=seed()))
    return out


# ---------------------------------------------------------------- props

def box_geom(hx: float, hy: float, hz: float) -> list[Geom]:
    """The one box geom of a box-shaped prop, half extents hx, hy, hz (metres)."""
    return [Geom("box", (hx, hy, hz))]




def basket_geoms(hx: float, hy: float, hz: float, wall: float = 0.008, bottom: float = 0.01) -> tuple[list[Geom], tuple]:
    """Bottom plate and four walls of an open container (body origin at the centre of the bottom plate)."""
    g = [Geom("box", (hx, hy, bottom))]
    g.append(Geom("box", (wall, hy, hz), (hx - wall, 0.0, bottom + hz)))
    g.append(Geom("box", (wall, hy, hz), (-hx + wall, 0.0, bottom + hz)))
    g.append(Geom("box", (hx - 2 * wall, wall, hz), (0.0, hy - wall, bottom + hz)))
    g.append(Geom("box", (hx - 2 * wall, wall, hz), (0.0, -hy + wall, bottom + hz)))
    inner = ((-hx + 2 * wall, -hy + 2 * wall, bottom), (hx - 2 * wall, hy - 2 * wall, bottom + 2 * hz + 0.03))
    return g, inner


def _small_item(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, room_xy: float) -> Body:
    """A cup, bottle or ball that fits in a footprint of half size ``room_xy`` resting at height z."""
    kind = str(rng.choice(["cup", "bottle", "ball"]))
    r = float(min(room_xy, rng.uniform(0.02, 0.035)))
    if kind == "ball":
        return prop_body(ids, rng, "ball", [Geom("sphere", (r,))], (x, y, z + r + GAP), density=300.0)
    hz = float(rng.uniform(0.03, 0.045)) if kind == "cup" else float(rng.uniform(0.05, 0.07))
    return prop_body(ids, rng, kind, [Geom("cylinder", (r, hz))], (x, y, z + hz + GAP))


def stack(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k boxes stacked, each smaller than the one below (support in hierarchy)."""
    out = []
    hx, hy = float(rng.uniform(0.06, 0.08)), float(rng.uniform(0.05, 0.075))
    yaw = _yaw(rng, 0.4)
    for _ in range(k):
        hz = float(rng.uniform(0.025, 0.05))
        dx, dy = rng.uniform(-0.006, 0.006, 2)
        out.append(prop_body(ids, rng, "box", box_geom(hx, hy, hz), (x + dx, y + dy, z + hz + GAP), yaw))
        z += 2 * hz + GAP
        hx, hy = hx * float(rng.uniform(0.75, 0.92)), hy * float(rng.uniform(0.75, 0.92))
    return out


def _flat_top(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, span: float) -> Body:
    """A plate or a flat book resting at height z, wide enough to bridge ``span`` (centre to centre)."""
    if rng.random() < 0.5:
        r = span / 2 + 0.04
        return prop_body(ids, rng, "plate", [Geom("cylinder", (r, 0.008))], (x, y, z + 0.008 + GAP))
    hz = 0.012
    return prop_body(ids, rng, "book", box_geom(span / 2 + 0.045, float(rng.uniform(0.05, 0.07)), hz),
                 (x, y, z + hz + GAP))


def two_supporters(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float) -> list[Body]:
    """Two boxes of equal height bridged by a plate or a book (simultaneous support by two objects)."""
    hz = float(rng.uniform(0.03, 0.05))
    half_sep = float(rng.uniform(0.065, 0.08))
    out = [prop_body(ids, rng, "box", box_geom(0.03, 0.045, hz), (x + s * half_sep, y, z + hz + GAP)) for s in (-1, 1)]
    out.append(_flat_top(ids, rng, x, y, z + 2 * hz + GAP, 2 * half_sep))
    return out


def two_level(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float) -> list[Body]:
    """A tall box and a two-box stack of the same height, bridged by a plank (support at two levels, Fig. 3.4(b))."""
    h1, h2 = float(rng.uniform(0.025, 0.04)), float(rng.uniform(0.025, 0.04))
    half_sep = float(rng.uniform(0.07, 0.085))
    tall = prop_body(ids, rng, "box", box_geom(0.03, 0.04, h1 + h2 + GAP / 2), (x - half_sep, y, z + h1 + h2 + GAP * 1.5))
    low = prop_body(ids, rng, "box", box_geom(0.032, 0.042, h1), (x + half_sep, y, z + h1 + GAP))
    top = prop_body(ids, rng, "box", box_geom(0.03, 0.04, h2), (x + half_sep, y, z + 2 * h1 + h2 + 2 * GAP))
    hz = 0.01
    plank = prop_body(ids, rng, "book", box_geom(half_sep + 0.045, 0.055, hz),
                  (x, y, z + 2 * (h1 + h2) + 2 * GAP + hz + GAP))
    return [tall, low, top, plank]


def leaning(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float) -> list[Body]:
    """A book tilted against a box's side, its lower edge on the surface (side support)."""
    theta = float(rng.uniform(0.25, 0.4))  # tilt from vertical, radians
    t, w, h = 0.012, float(rng.uniform(0.05, 0.07)), float(rng.uniform(0.07, 0.095))
    bx, by = 0.045, float(w + 0.02)
    bz = h * np.cos(theta) + 0.02  # the book's top edge meets the box face below its top
    xb = x + 0.04
    box = prop_body(ids, rng, "box", box_geom(bx, by, bz), (xb, y, z + bz + GAP))
    face = xb - bx
    cx = face - t * np.cos(theta) - h * np.sin(theta) - GAP
    cz = z + t * np.sin(theta) + h * np.cos(theta) + GAP
    book = prop_body(ids, rng, "book", box_geom(t, w, h), (cx, y, cz), axis_angle_quat((0, 1, 0), theta))
    return [box, book]


def containment(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """An open basket holding k (1-3) small objects (containment)."""
    hx, hy, hz = float(rng.uniform(0.085, 0.1)), float(rng.uniform(0.07, 0.085)), float(rng.uniform(0.04, 0.05))
    geoms, inner = basket_geoms(hx, hy, hz)
    basket = prop_body(ids, rng, "basket", geoms, (x, y, z + 0.01 + GAP), inner=inner, density=250.0)
    out = [basket]
    spots = [(-0.5, -0.4), (0.5, 0.4), (0.5, -0.4)][:k]
    cell = min(0.4 * hy - 0.002, 0.6 * hy - 0.018, 0.5 * hx - 0.018)  # clear of the walls and of each other
    for sx, sy in spots:
        out.append(_small_item(ids, rng, x + sx * hx, y + sy * hy, z + 0.02 + GAP, cell))
    return out


def occlusion(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float) -> list[Body]:
    """A tall box standing just in front of a small object (partial occlusion in frontal views)."""
    hz = float(rng.uniform(0.08, 0.11))
    tall = prop_body(ids, rng, "box", box_geom(0.05, 0.025, hz), (x, y - 0.06, z + hz + GAP))
    small = _small_item(ids, rng, x + float(rng.uniform(-0.02, 0.02)), y + 0.03, z, 0.03)
    return [tall, small]


def shelf(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """A small shelf on the table with k (1-2) props on its board (objects on a different plane)."""
    board_z = 0.2
    geoms = [Geom("box", (0.13, 0.09, 0.01), (0.0, 0.0, board_z)),
             Geom("box", (0.01, 0.09, board_z / 2), (0.12, 0.0, board_z / 2)),
             Geom("box", (0.01, 0.09, board_z / 2), (-0.12, 0.0, board_z / 2))]
    out = [Body(SHELF_ID, "shelf", "furniture", "shelf", geoms, (x, y, z), color=(0.5, 0.4, 0.32), texel=0.002,
                seed=int(rng.integers(0, 2**31 - 1)))]
    top = z + board_z + 0.01
    for sx in (-0.055, 0.055)[:k]:
        if rng.random() < 0.5:
            hz = float(rng.uniform(0.02, 0.04))
            out.append(prop_body(ids, rng, "box", box_geom(0.035, 0.04, hz), (x + sx, y, top + hz + GAP), _yaw(rng, 0.3)))
        else:
            out.append(_small_item(ids, rng, x + sx, y, top, 0.03))
    return out


def single(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float) -> list[Body]:
    """One object standing alone."""
    if rng.random() < 0.5:
        hx, hy, hz = rng.uniform(0.03, 0.07, 3)
        return [prop_body(ids, rng, "box", box_geom(float(hx), float(hy), float(hz)), (x, y, z + hz + GAP), _yaw(rng))]
    return [_small_item(ids, rng, x, y, z, 0.045)]


# ---------------------------------------------------------------- scenes

def arrangement_sizes(name: str) -> list[int]:
    return {"stack": [2, 3, 4], "containment": [2, 3, 4], "shelf": [1, 2], "two_supporters": [3], "two_level": [4],
            "leaning": [2], "occlusion": [2], "single": [1]}[name]


def parse_arrangement(text: str) -> tuple[str, int]:
    """'stack3' -> ('stack', 3 boxes); 'containment2' -> ('containment', 3 props: basket + 2 inside); 'leaning' -> 2."""
    name = text.rstrip("0123456789")
    if name not in ARRANGEMENTS:
        raise ValueError(f"unknown arrangement {text!r} (known: {', '.join(ARRANGEMENTS)})")
    digits = text[len(name):]
    if not digits:
        return name, max(arrangement_sizes(name))
    k = int(digits) + (1 if name == "containment" else 0)
    if k not in arrangement_sizes(name):
        raise ValueError(f"arrangement {text!r}: size out of range")
    return name, k


def random_layout(rng: np.random.Generator, n_props: int | tuple[int, int] | None = None,
                  furniture: bool | None = None, walls: int | None = None,
                  arrangements: list[str] | None = None) -> SceneLayout:
    """A room and 4-14 props (or ``n_props``) in arrangements chosen at random, one per table slot.

    More props than the 6 slots of the table hold (over 24) get the larger table with 12 slots (up to
    48 props); smaller counts draw exactly the scenes they always did. ``arrangements`` (at most 6,
    e.g. ["stack3", "leaning", "containment2"]) places exactly those instead.
    """
    if arrangements is not None:
        return _fixed_layout(rng, arrangements, furniture, walls)
    if n_props is None:
        n_props = (4, 14)
    target = int(rng.integers(n_props[0], n_props[1] + 1)) if isinstance(n_props, tuple) else int(n_props)
    table_h = float(rng.uniform(0.7, 0.76))
    walls = int(rng.integers(1, 3)) if walls is None else walls
    furniture = bool(rng.random() < 0.7) if furniture is None else furniture
    big = target > MAX_PER_SLOT * len(SLOT_X) * len(SLOT_Y)
    bodies = room(rng, table_h, walls, furniture, BIG_TABLE_HALF if big else TABLE_HALF)
    ids = PropIds(rng)
    slots = [(sx, sy) for sy in (BIG_SLOT_Y if big else SLOT_Y) for sx in (BIG_SLOT_X if big else SLOT_X)]
    order = rng.permutation(len(slots))
    remaining = target
    used: list[str] = []
    shelf_used = False
    for n, s in enumerate(order):
        if remaining <= 0:
            break
        slots_left = len(slots) - n
        names, weights = [], []
        for name, wgt in zip(ARRANGEMENTS, ARRANGEMENT_WEIGHTS):
            fits = [k for k in arrangement_sizes(name) if k <= remaining]
            if not fits or (name == "shelf" and shelf_used):
                continue
            if remaining - max(fits) > MAX_PER_SLOT * (slots_left - 1):  # leave room to reach the prop count
                if big:
                    continue  # the large table is filled to the exact count
                wgt *= 0.05
            names.append(name)
            weights.append(wgt)
        p = np.asarray(weights) / np.sum(weights)
        name = str(rng.choice(names, p=p))
        fits = [k for k in arrangement_sizes(name) if k <= remaining]
        if big:
            fits = [k for k in fits if remaining - k <= MAX_PER_SLOT * (slots_left - 1)]
        k = int(max(fits)) if remaining - max(fits) >= MAX_PER_SLOT * (slots_left - 1) else int(rng.choice(fits))
        x, y = slots[s]
        x += float(rng.uniform(-0.02, 0.02))
        y += float(rng.uniform(-0.015, 0.015))
        made = arrange(name, ids, rng, x, y, table_h, k)
        bodies += made
        remaining -= sum(1 for b in made if b.free)
        shelf_used |= name == "shelf"
        used.append(f"stack{k}" if name == "stack" else name)
    return SceneLayout(bodies, used, (0.0, 0.0, table_h + 0.08), table_h)


def _fixed_layout(rng: np.random.Generator, arrangements: list[str], furniture: bool | None,
                  walls: int | None) -> SceneLayout:
    """A room with the named arrangements in random slots."""
    parsed = [parse_arrangement(a) for a in arrangements]
    slots = [(sx, sy) for sy in SLOT_Y for sx in SLOT_X]
    if len(parsed) > len(slots) or sum(n == "shelf" for n, _ in parsed) > 1:
        raise ValueError(f"at most {len(slots)} arrangements and one shelf, got {arrangements}")
    table_h = float(rng.uniform(0.7, 0.76))
    walls = int(rng.integers(1, 3)) if walls is None else walls
    furniture = bool(rng.random() < 0.7) if furniture is None else furniture
    bodies = room(rng, table_h, walls, furniture)
    ids = PropIds(rng)
    order = rng.permutation(len(slots))
    for (name, k), s in zip(parsed, order):
        x, y = slots[s]
        bodies += arrange(name, ids, rng, x + float(rng.uniform(-0.02, 0.02)), y + float(rng.uniform(-0.015, 0.015)),
                           table_h, k)
    used = [f"stack{k}" if n == "stack" else n for n, k in parsed]
    return SceneLayout(bodies, used, (0.0, 0.0, table_h + 0.08), table_h)


def arrange(name: str, ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    if name == "stack":
        return stack(ids, rng, x, y, z, k)
    if name == "containment":
        return containment(ids, rng, x, y, z, k - 1)
    if name == "shelf":
        return shelf(ids, rng, x, y, z, k)
    return {"two_supporters": two_supporters, "two_level": two_level, "leaning": leaning, "occlusion": occlusion,
            "single": single}[name](ids, rng, x, y, z)


def slot_layout(rng: np.random.Generator, n_props: int | tuple[int, int] | None, first: str,
                catalogue: tuple[list[str], list[list[int]], np.ndarray], place) -> SceneLayout:
    """A room and 4-14 props (or ``n_props``, at least 2) filling the table's slots: ``first`` in the first slot,
    then arrangements drawn from ``catalogue`` (names, their sizes in props, weights) as far as the props left
    allow; ``place(name, ids, rng, x, y, table_height, k)`` builds an arrangement of k props at (x, y)."""
    if n_props is None:
        n_props = (4, 14)
    target = int(rng.integers(n_props[0], n_props[1] + 1)) if isinstance(n_props, tuple) else int(n_props)
    target = max(2, min(target, MAX_PER_SLOT * len(SLOT_X) * len(SLOT_Y)))
    table_h = float(rng.uniform(0.7, 0.76))
    bodies = room(rng, table_h, int(rng.integers(1, 3)), bool(rng.random() < 0.7))
    ids = PropIds(rng)
    slots = [(sx, sy) for sy in SLOT_Y for sx in SLOT_X]
    order = rng.permutation(len(slots))
    names, sizes, weights = catalogue
    remaining, used = target, []
    for n, s in enumerate(order):
        if remaining <= 0:
            break
        capacity_after = MAX_PER_SLOT * (len(slots) - n - 1)
        if n == 0:
            name = first
        else:
            ok = [i for i, ks in enumerate(sizes) if any(k <= remaining for k in ks)]
            p = weights[ok] / weights[ok].sum()
            name = names[ok[int(rng.choice(len(ok), p=p))]]
        ks = sizes[names.index(name)]
        fits = [k for k in ks if k <= remaining] or [min(ks)]
        k = max(fits) if remaining - max(fits) >= capacity_after else int(rng.choice(fits))
        x = slots[s][0] + float(rng.uniform(-0.02, 0.02))
        y = slots[s][1] + float(rng.uniform(-0.015, 0.015))
        made = place(name, ids, rng, x, y, table_h, k)
        bodies += made
        remaining -= sum(1 for b in made if b.free)
        used.append(f"stack{k}" if name == "stack" else name)
    return SceneLayout(bodies, used, (0.0, 0.0, table_h + 0.08), table_h)
