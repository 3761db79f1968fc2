"""Hand-built scenes with known support (each one a case of thesis sections 3.2.1 and 4.4).

Ids: floor 1, wall 2, table 4, props from 10 in the order listed below.

- ``stack3``: boxes 10 (bottom), 11, 12 stacked on the table.
- ``plate_on_two_boxes``: boxes 10 and 11 on the table, plate 12 resting on both.
- ``leaning_book``: box 10 on the table, book 11 tilted against its side (side support).
- ``basket_two_bottles``: basket 10 on the table holding bottles 11 and 12 (containment).
- ``isolated``: box 10 alone on the table.
- ``two_level``: tall box 10 and low box 11 on the table, box 12 on 11, plank 13 on 10 and 12
  (support at two levels of the hierarchy, Fig. 3.4(b)).
"""

from __future__ import annotations

import numpy as np

from supportmap.datasets.synthetic.bodies import Geom, SceneLayout
from supportmap.datasets.synthetic.layout import GAP, box_geom, PropIds, prop_body, basket_geoms, leaning, room

TABLE_H = 0.72
HAND_BUILT = ("stack3", "plate_on_two_boxes", "leaning_book", "basket_two_bottles", "isolated", "two_level")


def hand_built_layout(name: str, seed: int = 0) -> SceneLayout:
    """The layout of hand-built scene ``name`` (one of HAND_BUILT); ``seed`` only changes textures."""
    rng = np.random.default_rng(seed)
    bodies = room(rng, TABLE_H, walls=1, furniture=False)
    ids = PropIds(rng, dark_share=0.0)
    z = TABLE_H
    if name == "stack3":
        for hx, hy, hz in ((0.08, 0.07, 0.04), (0.065, 0.055, 0.035), (0.05, 0.045, 0.03)):
            bodies.append(prop_body(ids, rng, "box", box_geom(hx, hy, hz), (0.0, 0.0, z + hz + GAP)))
            z += 2 * hz + GAP
    elif name == "plate_on_two_boxes":
        hz = 0.04
        for x in (-0.075, 0.075):
            bodies.append(prop_body(ids, rng, "box", box_geom(0.03, 0.045, hz), (x, 0.0, z + hz + GAP)))
        bodies.append(prop_body(ids, rng, "plate", [Geom("cylinder", (0.115, 0.008))], (0.0, 0.0, z + 2 * hz + 0.008 + 2 * GAP)))
    elif name == "leaning_book":
        fixed = np.random.default_rng(12345)  # geometry fixed, independent of the texture seed
        made = leaning(ids, fixed, 0.0, 0.0, z)
        bodies += made
    elif name == "basket_two_bottles":
        geoms, inner = basket_geoms(0.1, 0.08, 0.05)
        bodies.append(prop_body(ids, rng, "basket", geoms, (0.0, 0.0, z + 0.01 + GAP), inner=inner, density=250.0))
        for x in (-0.045, 0.045):
            bodies.append(prop_body(ids, rng, "bottle", [Geom("cylinder", (0.03, 0.065))], (x, 0.0, z + 0.02 + 0.065 + 2 * GAP)))
    elif name == "isolated":
        bodies.append(prop_body(ids, rng, "box", box_geom(0.06, 0.05, 0.045), (0.0, 0.0, z + 0.045 + GAP)))
    elif name == "two_level":
        h1, h2 = 0.035, 0.03
        bodies.append(prop_body(ids, rng, "box", box_geom(0.03, 0.04, h1 + h2 + GAP / 2), (-0.08, 0.0, z + h1 + h2 + 1.5 * GAP)))
        bodies.append(prop_body(ids, rng, "box", box_geom(0.032, 0.042, h1), (0.08, 0.0, z + h1 + GAP)))
        bodies.append(prop_body(ids, rng, "box", box_geom(0.03, 0.04, h2), (0.08, 0.0, z + 2 * h1 + h2 + 2 * GAP)))
        bodies.append(prop_body(ids, rng, "book", box_geom(0.125, 0.055, 0.01), (0.0, 0.0, z + 2 * (h1 + h2) + 3 * GAP + 0.01)))
    else:
        raise KeyError(name)
    return SceneLayout(bodies, [name], (0.0, 0.0, TABLE_H + 0.08), TABLE_H)
