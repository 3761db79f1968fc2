"""The geometry domain: flat items on the table and on each other, identical neighbours, tight piles.

Arrangements: ``flat_pile`` (2-4 books, magazines and plates lying on each other), ``flat_on_box`` (a
box with 1-2 flat items on it), ``flat_single`` (one flat item on the table), ``twins`` (2-3 boxes of
the same size and colour side by side, touching) and ``tight_stack`` (2-3 identical boxes stacked
edge to edge). Every geometry scene has a flat pile, so at least one flat item lies on another object.
Magazines are 7-9 mm thick, so the physics ground truth of these scenes counts a prop as moved from
5 mm (GEOMETRY_MOVE_TOL) instead of 1 cm.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from supportmap.datasets.synthetic.bodies import Body, Geom, SceneLayout, axis_angle_quat
from supportmap.datasets.synthetic.layout import (
    ARRANGEMENTS, ARRANGEMENT_WEIGHTS, GAP, PropIds, arrange, arrangement_sizes, box_geom, prop_body, slot_layout,
)

GEOMETRY_MOVE_TOL = 0.005  # metres: a 7 mm magazine pulled from under a book drops it 7 mm
TOUCH_GAP = 0.0005  # metres between touching neighbours before settling
FLAT_KINDS = ("book", "magazine", "plate")
GEOMETRY_ARRANGEMENTS = {  # name: (sizes, weight)
    "flat_pile": ([2, 3, 4], 0.22), "flat_on_box": ([2, 3], 0.18), "flat_single": ([1], 0.08),
    "twins": ([2, 3], 0.16), "tight_stack": ([2, 3], 0.12),
}
BASE_SHARE = 0.24  # weight of the thesis' arrangements (no shelf) mixed in


def flat_item(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, yaw: float,
              kind: str | None = None) -> tuple[Body, float]:
    """A book, magazine or plate lying flat with its underside at height z; returns it and its thickness."""
    kind = kind or str(rng.choice(FLAT_KINDS, p=(0.45, 0.3, 0.25)))
    quat = axis_angle_quat((0, 0, 1), yaw)
    if kind == "plate":
        hz = float(rng.uniform(0.006, 0.008))
        geoms = [Geom("cylinder", (float(rng.uniform(0.06, 0.085)), hz))]
    elif kind == "magazine":
        hz = float(rng.uniform(0.0035, 0.0045))
        geoms = box_geom(float(rng.uniform(0.09, 0.105)), float(rng.uniform(0.065, 0.075)), hz)
    else:
        hz = float(rng.uniform(0.008, 0.014))
        geoms = box_geom(float(rng.uniform(0.06, 0.085)), float(rng.uniform(0.045, 0.06)), hz)
    return prop_body(ids, rng, kind, geoms, (x, y, z + hz + GAP), quat), 2 * hz + GAP


def flat_pile(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k flat items lying on each other, each shifted a few millimetres and turned a little."""
    out = []
    yaw = float(rng.uniform(-0.3, 0.3))
    for _ in range(k):
        dx, dy = rng.uniform(-0.008, 0.008, 2)
        body, thick = flat_item(ids, rng, x + dx, y + dy, z, yaw + float(rng.uniform(-0.25, 0.25)))
        out.append(body)
        z += thick
    return out


def flat_on_box(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """A box with k - 1 flat items on its top."""
    hz = float(rng.uniform(0.03, 0.05))
    yaw = float(rng.uniform(-0.3, 0.3))
    box = prop_body(ids, rng, "box", box_geom(float(rng.uniform(0.06, 0.08)), float(rng.uniform(0.045, 0.06)), hz),
                (x, y, z + hz + GAP), axis_angle_quat((0, 0, 1), yaw))
    return [box] + flat_pile(ids, rng, x, y, z + 2 * hz + GAP, k - 1)


def flat_single(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int = 1) -> list[Body]:
    """One flat item on the table."""
    return [flat_item(ids, rng, x, y, z, float(rng.uniform(-0.3, 0.3)))[0]]


def _same_look(first: Body, others: list[Body]) -> list[Body]:
    """``others`` in ``first``'s colour (their own texture seeds: same colour, not the same pixels)."""
    cname = first.name.split(" ")[0]
    return [first] + [replace(b, color=first.color, name=f"{cname} {b.kind}") for b in others]


def twins(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k boxes of the same size and colour side by side, touching."""
    hx, hy, hz = float(rng.uniform(0.03, 0.042)), float(rng.uniform(0.04, 0.06)), float(rng.uniform(0.03, 0.06))
    yaw = float(rng.uniform(-0.25, 0.25))
    quat = axis_angle_quat((0, 0, 1), yaw)
    axis = np.array([np.cos(yaw), np.sin(yaw)])
    out = []
    for i in range(k):
        off = (i - (k - 1) / 2) * (2 * hx + TOUCH_GAP)
        out.append(prop_body(ids, rng, "box", box_geom(hx, hy, hz), (x + off * axis[0], y + off * axis[1], z + hz + GAP),
                         quat))
    return _same_look(out[0], out[1:])


def tight_stack(ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float, k: int) -> list[Body]:
    """k identical boxes stacked edge to edge (no smaller box on top to tell them apart)."""
    hx, hy, hz = float(rng.uniform(0.045, 0.07)), float(rng.uniform(0.04, 0.06)), float(rng.uniform(0.02, 0.04))
    quat = axis_angle_quat((0, 0, 1), float(rng.uniform(-0.4, 0.4)))
    out = []
    for i in range(k):
        out.append(prop_body(ids, rng, "box", box_geom(hx, hy, hz), (x, y, z + hz + GAP + i * (2 * hz + GAP)), quat))
    return _same_look(out[0], out[1:])


_PLACE = {"flat_pile": flat_pile, "flat_on_box": flat_on_box, "flat_single": flat_single, "twins": twins,
          "tight_stack": tight_stack}


def geometry_catalogue() -> tuple[list[str], list[list[int]], np.ndarray]:
    names, sizes, weights = [], [], []
    for name, (ks, w) in GEOMETRY_ARRANGEMENTS.items():
        names.append(name)
        sizes.append(ks)
        weights.append(w)
    base = [(n, w) for n, w in zip(ARRANGEMENTS, ARRANGEMENT_WEIGHTS) if n != "shelf"]
    total = sum(w for _, w in base)
    for n, w in base:
        names.append(n)
        sizes.append(arrangement_sizes(n))
        weights.append(BASE_SHARE * w / total)
    return names, sizes, np.asarray(weights)


def place_geometry(name: str, ids: PropIds, rng: np.random.Generator, x: float, y: float, z: float,
                   k: int) -> list[Body]:
    """One of the geometry domain's arrangements (flat piles, twins, ...) or a thesis arrangement, of k props."""
    return _PLACE[name](ids, rng, x, y, z, k) if name in _PLACE else arrange(name, ids, rng, x, y, z, k)


def geometry_layout(rng: np.random.Generator, n_props: int | tuple[int, int] | None = None) -> SceneLayout:
    """A room and 4-14 props (or ``n_props``, at least 2), a flat pile first, then geometry and thesis arrangements."""
    return slot_layout(rng, n_props, "flat_pile", geometry_catalogue(), place_geometry)
