"""The physics check: the reconstruction simulated, confirming the support graph and the orders (--verify physics).

1. model (physics_model.py): support surfaces static, each prop a rigid body from all views' points;
2. settle: the model must rest as reconstructed; interpenetrations are lifted and the model settled,
   each prop's movement reported; a prop that moves more than the measurement noise allows cannot
   rest there and is held fixed (its relations untested); when most cannot, the check is unavailable;
3. removal tests, as the generator's ground truth (datasets/synthetic/truth.py): B supports A when
   taking B away moves A (``move_tol`` / ``turn_tol_deg``) and the two touch; the type from the
   contact normals (within 45 degrees of vertical = below, else side; inside an open container =
   containment). Fused relations are confirmed or rejected, touching pairs no view inferred added;
4. order replay: each order (recomputed from the verified graph) is replayed on the model; an
   object it disturbs is put before the object whose removal moved it, and the orders recomputed.

The model is built in physics_model.py, simulated in physics_sim.py; docs/physics.md says what it assumes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from supportmap.datasets.synthetic.physics import free_poses
from supportmap.datasets.types import SupportType, View
from supportmap.multiview.fusion import FusedRelation, FusedSupport
from supportmap.multiview.physics_model import (
    FRAGMENT_LEVEL, FRAGMENT_THICK, build_model, cut_overlaps, model_xml,
)
from supportmap.multiview.physics_sim import SimModel, deep_overlaps, inside, settle, surface_groups

log = logging.getLogger(__name__)

VERTICAL_COS = float(np.cos(np.radians(45.0)))  # as the generator's truth.py: contact normal within 45 deg = below
MAX_REPAIR_ROUNDS = 3


@dataclass
class PhysicsCheck:
    """What the physics check found: verdicts, the verified graph, checked orders, the model."""

    available: bool
    relations: list[dict]                 # support.json "global" entries with "physics"
    fused: FusedSupport | None            # the verified graph (rejected out, added in), None = unchanged
    orders: list[dict]                    # order.json entries with "physics"
    xml: str = ""
    adjusted: dict[int, float] = field(default_factory=dict)   # prop -> metres moved while settling
    fixed: list[int] = field(default_factory=list)             # props that could not rest (held fixed)
    warnings: list[str] = field(default_factory=list)
    simulated_seconds: float = 0.0

    def summary(self) -> dict:
        """support.json "physics": whether the check ran, what settling moved (mm), props held fixed, counts."""
        verdicts = [r["physics"] for r in self.relations]
        return {"available": self.available,
                "settled_mm": {str(k): round(1000 * v, 1) for k, v in sorted(self.adjusted.items()) if v >= 5e-4},
                "held_fixed": [int(i) for i in self.fixed],
                "verdicts": {v: verdicts.count(v) for v in ("confirmed", "added", "rejected", "untested")},
                "orders_repaired": sum(bool(o.get("physics", {}).get("repaired")) for o in self.orders),
                "simulated_seconds": round(self.simulated_seconds, 2)}


def _support_type(a: int, b: int, touch: dict, shapes: dict, rest: dict) -> SupportType | None:
    """The type of "b supports a" from the contacts at rest (None when a lies under b)."""
    sb = shapes.get(b)
    if sb is not None and sb.inner is not None and a in rest:
        c, yaw, hx, hy, z0 = sb.inner
        pa = rest[a][0]
        pb = rest[b][0] if b in rest else None
        shift = (pb - sb.centre) if pb is not None else np.zeros(3)
        d = pa[:2] - (c + shift[:2])
        u, v = d[0] * np.cos(yaw) + d[1] * np.sin(yaw), -d[0] * np.sin(yaw) + d[1] * np.cos(yaw)
        if abs(u) <= hx + 0.005 and abs(v) <= hy + 0.005 and pa[2] > z0 + shift[2]:
            return SupportType.CONTAINMENT
    key = (min(a, b), max(a, b))
    nz, signed = touch[key]
    a_above = signed > 0 if a == key[1] else signed < 0
    if nz >= VERTICAL_COS:
        return SupportType.BELOW if a_above else None
    return SupportType.SIDE


def _with_fragments(groups: dict[int, tuple[int, ...]], merged: dict[int, int]) -> dict[int, tuple[int, ...]]:
    """Surface groups with each table fragment (physics_model.surface_fragment) joined to its surface's group:
    taken away together, so what stands on both leaves the table only with the fragment."""
    sets = {g: {g, *v} for g, v in groups.items()}
    for frag, surface in merged.items():
        joined = sets.get(frag, {frag}) | sets.get(surface, {surface})
        for g in list(joined):
            joined |= sets.get(g, set())
        for g in joined:
            sets[g] = joined
    return {g: tuple(sorted(v - {g})) for g, v in sets.items() if len(v) > 1}


def _coplanar_piece(a: int, b: int, shapes: dict) -> bool:
    """True when ``a`` is a thin piece lying in ``b``'s top (a fragment of it, not something resting on it)."""
    sa, sb = shapes.get(a), shapes.get(b)
    if sa is None or sb is None or sa.top_z - sa.bottom_z > FRAGMENT_THICK:
        return False
    tops = [float(c[2] + h[2]) for c, h, _ in sb.boxes] if not sb.free else [sb.top_z]
    return any(abs(t - sa.top_z) <= FRAGMENT_LEVEL for t in tops)


def _group_graph(relations: list[FusedRelation], joined: dict[int, int]) -> list[FusedRelation]:
    """The relations the orders are computed from: each relation of a fragment joined into a body stands for the
    body, so it is given to every fragment of it (what rests on one fragment is removed before any of them is
    picked, and every fragment leaves before what holds the body up); a relation between two fragments is given
    to the fragment held up against each of the others."""
    if not joined:
        return list(relations)
    members: dict[int, list[int]] = {}
    for g, body in joined.items():
        members.setdefault(body, [body]).append(g)
    group = lambda x: members.get(joined.get(x, x), [x])   # noqa: E731 - a one-line lookup
    out, seen = [], set()
    for r in relations:
        one = joined.get(r.supported, r.supported) == joined.get(r.supporter, r.supporter)
        # between two fragments: the one held up goes before each of the others (a wrong join costs no step)
        for a in ([r.supported] if one else group(r.supported)):
            for b in group(r.supporter):
                key = (a, b, r.type)
                if a != b and key not in seen:
                    seen.add(key)
                    out.append(r if (a, b) == (r.supported, r.supporter) else FusedRelation(a, b, r.type, r.frequency))
    return out


def _entry(r: FusedRelation | tuple, verdict: str) -> dict:
    if isinstance(r, FusedRelation):
        return {"supported": int(r.supported), "supporter": int(r.supporter), "type": r.type.label,
                "frequency": int(r.frequency), "physics": verdict}
    a, b, t = r
    return {"supported": int(a), "supporter": int(b), "type": t.label, "frequency": 0, "physics": verdict}


def _unchecked(fused: FusedSupport, orders: list[dict], warning: str, xml: str = "") -> PhysicsCheck:
    for o in orders:
        o["physics"] = {"checked": False, "disturbed": [], "repaired": False}
    return PhysicsCheck(False, [_entry(r, "untested") for r in fused.relations], None, orders, xml,
                        warnings=[warning])


def check_support(views: list[View], regions: list[np.ndarray], support_regions: list[dict], fused: FusedSupport,
                  orders: list[dict], make_orders: Callable[[FusedSupport], list[dict]], density: float = 400.0,
                  friction: float = 1.0, settle_seconds: float = 1.0, test_seconds: float = 0.6,
                  move_tol: float = 0.01, turn_tol_deg: float = 5.0, max_adjust: float = 0.005,
                  rest_turn_deg: float = 10.0, keep_frequency: float = 1.0, timestep: float = 0.004,
                  robust: bool = True, resettle: float = 0.02, resettle_turn_deg: float = 15.0,
                  join_fragments: bool = False) -> PhysicsCheck:
    """The physics check of one reconstruction (support.json ``regions`` give the classes).

    ``make_orders(graph)`` returns order.json entries for a support graph (the pipeline's own order
    step); ``keep_frequency``: a fused relation inferred by at least this share of the views is kept
    (confirmed or not) even when physics does not see it; 1.0 = physics decides alone. ``robust`` makes the
    model robust to the segmentation's errors (physics_model.build_model; overlapping hulls cut apart at the
    plane between their points instead of kept from colliding; no relation added for a thin piece lying in its
    supporter's top) and lets props that cannot rest within ``max_adjust`` / ``rest_turn_deg`` re-settle within
    ``resettle`` metres / ``resettle_turn_deg`` before they are held fixed; False = the first check.
    ``join_fragments`` (with ``robust``): props that look like fragments of one object become one body
    (physics_model.join_fragments); off by default, since it lost on untuned scenes (docs/physics.md).
    """
    classes = {int(r["id"]): str(r.get("class", "prop")) for r in support_regions}
    containment = {(r.supported, r.supporter) for r in fused.relations if r.type == SupportType.CONTAINMENT}
    inferred = [(r.supported, r.supporter, r.type.label, r.frequency) for r in fused.relations]
    model = build_model(views, regions, classes, containment, density, friction, timestep, robust=robust,
                        relations=inferred, join=join_fragments)
    body = lambda x: model.joined.get(x, x)   # noqa: E731 - a region's body: itself, or the body it was joined into
    try:
        m = SimModel(model, move_tol, turn_tol_deg, test_seconds)
    except ValueError as exc:   # MuJoCo refused the model
        return _unchecked(fused, orders, f"physics check unavailable: MuJoCo cannot load the model ({exc})")
    if not m.sim.qadr:
        return _unchecked(fused, orders, "physics check unavailable: no prop has enough points for a shape",
                          model.xml)
    # shapes that overlap by more than the noise (two pieces of one object, hulls bridging a gap) would fly off
    # pushed apart: cut apart where a plane separates their points, else kept from colliding (relation untested)
    deep = deep_overlaps(m.sim, 2 * max_adjust)
    if deep and robust:   # cut apart at the plane between their points where a plane separates them
        cut_overlaps(model, deep)
        model.xml = model_xml(model.bodies, density, friction, timestep)
        m = SimModel(model, move_tol, turn_tol_deg, test_seconds)
        deep = deep_overlaps(m.sim, 2 * max_adjust)
    model.exclude = deep
    if model.exclude:
        model.xml = model_xml(model.bodies, density, friction, timestep, model.exclude)
        m = SimModel(model, move_tol, turn_tol_deg, test_seconds)
    # 2. settle: at rest as reconstructed; props that cannot rest are held fixed and the rest settled again
    n_props = len(m.sim.qadr)
    moved, unstable, warnings, resettled = {}, [], [], set()
    for _ in range(3):
        start = m.rest.copy()
        now, bad = settle(m, settle_seconds, max_adjust, rest_turn_deg)
        log.debug("settle round: moved %s, cannot rest %s", now, bad)
        if bad and robust and resettle > max_adjust:
            # a small re-settle before holding them fixed: lifted out of or lowered onto what is under them by
            # up to ``resettle`` (a completed hull a little too long or short, a hull cut at a slant), they may
            # rest close to where they were seen; kept when fewer props then fail
            strict = m.rest.copy()
            m.rest = start
            again, worse = settle(m, settle_seconds, resettle, resettle_turn_deg)
            log.debug("re-settle: moved %s, cannot rest %s", again, worse)
            if len(worse) < len(bad):
                resettled.update(g for g in bad if g not in worse)
                now, bad = again, worse
            else:
                m.rest = strict
        moved.update(now)
        if not bad:
            break
        unstable += bad
        if len(unstable) * 2 > n_props:
            return _unchecked(fused, orders, f"physics check unavailable: the reconstruction cannot be made to "
                              f"rest ({len(unstable)} of {n_props} props move more than {1000 * max_adjust:.0f} mm "
                              f"or turn more than {rest_turn_deg:g} degrees: {sorted(unstable)})", model.xml)
        for gid in bad:
            model.bodies[gid].free = False
        model.xml = model_xml(model.bodies, density, friction, timestep, model.exclude)
        simulated = m.simulated
        m = SimModel(model, move_tol, turn_tol_deg, test_seconds)
        m.simulated += simulated
    else:
        return _unchecked(fused, orders, "physics check unavailable: the reconstruction cannot be made to rest "
                          f"(props {sorted(unstable)} and more)", model.xml)
    unstable = sorted(unstable)
    moved = {k: v for k, v in moved.items() if k not in unstable}
    if model.joined:
        bodies = {}
        for g, j in sorted(model.joined.items()):
            bodies.setdefault(j, [j]).append(g)
        warnings.append("physics check: fragments of one object joined into one body: " +
                        ", ".join(f"{sorted(v)} as {k}" for k, v in sorted(bodies.items())))
    if unstable:
        warnings.append(f"physics check: props {unstable} cannot rest as reconstructed (they move more than "
                        f"{1000 * max_adjust:.0f} mm or turn more than {rest_turn_deg:g} degrees); held fixed, "
                        "their relations untested")
    resettled = sorted(g for g in resettled if g not in unstable)
    if resettled:
        warnings.append(f"physics check: props {resettled} rest only {1000 * max_adjust:.0f}-{1000 * resettle:.0f} mm "
                        "from where they were seen (re-settled); tested from there")
    big = {k: v for k, v in moved.items() if v > 0.001}
    if big:
        log.info("physics check: settling moved %s", {k: round(1000 * v, 1) for k, v in sorted(big.items())})
    free = set(m.sim.qadr)
    known = set(m.sim.body_of)
    # 3. removal tests: every body that touches a prop is taken away once
    touch = m.touching()
    groups = _with_fragments(surface_groups(m.shapes), model.merged)
    for (lo, hi), stats in list(touch.items()):   # a prop on one piece of a split surface is on all of them
        for prop, s, flip in ((lo, hi, False), (hi, lo, True)):
            for other in groups.get(s, ()):
                key = (min(prop, other), max(prop, other))
                if key not in touch:
                    same = (key[0] == prop) == (not flip)
                    touch[key] = (stats[0], stats[1] if same else -stats[1])
    rest_pose = free_poses(m.sim)
    supporters = sorted({x for k in touch for x in k if (k[0] in free or k[1] in free)})
    tested, resting = set(), set()
    for b in supporters:
        if b in free and all(_support_type(o, b, touch, m.shapes, rest_pose) is None
                             for o in (k[0] if k[1] == b else k[1] for k in touch if b in k) if o in free):
            resting.add(b)
            continue  # b only rests on what it touches: taking it away moves nothing (truth.py's shortcut)
        m.moved_by(b, {o for k in touch if b in k for o in k if o != b and o in free}, tuple(groups.get(b, ())))
        tested.add(b)

    def physics_says(a: int, b: int) -> SupportType | None:
        key = (min(a, b), max(a, b))
        if a not in free or key not in touch or b not in tested or a not in m.moved_by(b):
            return None
        return _support_type(a, b, touch, m.shapes, rest_pose)

    n_views = max(fused.n_views, 1)
    relations, kept = [], []
    inferred_pairs = set()
    for r in fused.relations:
        a, b = body(r.supported), body(r.supporter)
        inferred_pairs |= {(a, b), (b, a)}
        if (a == b or a in unstable or b in unstable or a not in free or not {a, b} <= known
                or (min(a, b), max(a, b)) in set(model.exclude)):   # a == b: two fragments of one body
            relations.append(_entry(r, "untested"))
            kept.append(r)
        elif physics_says(a, b) is not None:
            relations.append(_entry(r, "confirmed"))
            kept.append(r)
        elif r.frequency >= keep_frequency * n_views:
            relations.append(_entry(r, "untested"))
            kept.append(r)
        else:
            relations.append(_entry(r, "rejected"))
    added = []
    for (lo, hi) in sorted(touch):
        for a, b in ((lo, hi), (hi, lo)):
            if (a, b) in inferred_pairs or a not in free:
                continue
            t = physics_says(a, b)
            if robust and _coplanar_piece(a, b, m.shapes):
                continue   # a piece of its supporter's top (a table fragment), not something resting on it
            if t is None or (b in free and physics_says(b, a) is not None):
                continue
            added.append((a, b, t))
    relations += [_entry(x, "added") for x in added]
    verified = FusedSupport(kept + [FusedRelation(a, b, t, 0) for a, b, t in added], list(fused.log), fused.n_views)
    changed = len(kept) != len(fused.relations) or bool(added)
    # 4. orders: recomputed from the verified graph (a joined body's relations given to each of its fragments),
    #    replayed on the bodies, repaired
    regroup = changed or bool(model.joined)

    def order_graph(rels: list[FusedRelation]) -> FusedSupport:
        return FusedSupport(_group_graph(rels, model.joined), list(fused.log), fused.n_views)

    base = make_orders(order_graph(verified.relations)) if regroup else orders
    contents = {}
    for r in verified.relations:
        if r.type == SupportType.CONTAINMENT and body(r.supported) != body(r.supporter):
            contents.setdefault(body(r.supporter), []).append(body(r.supported))
    memo: dict[tuple, dict[int, int]] = {}

    def replay(o: dict) -> dict[int, int]:
        target = body(int(o["target"]))
        steps = []
        for x in o["order"]:
            if body(int(x)) != target and body(int(x)) not in steps:
                steps.append(body(int(x)))
        key = (target, tuple(steps))
        if key not in memo:
            if not o["order"]:
                memo[key] = {d: key[0] for d in m.moved_by(key[0]) if d not in inside(key[0], contents)}
            else:
                memo[key] = m.replay(list(key[1]), key[0], contents, resting)
        return memo[key]

    # an order that takes away a prop held fixed cannot be replayed: what rested on or under it was never free
    replayable = known - set(unstable)
    checkable = [o for o in base
                 if body(int(o["target"])) in free and all(body(int(x)) in replayable for x in o["order"])]
    first = {int(o["target"]): replay(o) for o in checkable}
    final, extra = base, []
    for _ in range(MAX_REPAIR_ROUNDS):
        new = []
        for o in final:
            if body(int(o["target"])) in free and all(body(int(x)) in replayable for x in o["order"]):
                for d, x in replay(o).items():
                    rel = FusedRelation(int(d), int(x), SupportType.BELOW, 0)
                    if rel not in extra and rel not in new:
                        new.append(rel)
        if not new:
            break
        extra += new
        final = make_orders(order_graph(verified.relations + extra))
    start = {int(o["target"]): [int(x) for x in o["order"]] for o in base}
    for o in final:
        t = int(o["target"])
        checked = t in first and all(body(int(x)) in replayable for x in o["order"])
        still = sorted(replay(o)) if checked else []
        if still:
            warnings.append(f"physics check: the order for {t} still disturbs {still} after repair")
        o["physics"] = {"checked": checked, "disturbed": sorted(first.get(t, {})),
                        "repaired": checked and [int(x) for x in o["order"]] != start.get(t)}
    return PhysicsCheck(True, relations, verified if changed else None, final, model.xml,
                        {k: round(v, 4) for k, v in moved.items()}, unstable, warnings, m.simulated)
