"""Ground truth from physics: settling, support (B supports A when removing B moves A), must_remove, precedence."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from supportmap.datasets.errors import SupportMapError
from supportmap.datasets.synthetic.bodies import FLOOR_ID, SHELF_ID, TABLE_ID, SceneLayout, quat_to_rot, rotation_angle
from supportmap.datasets.synthetic.physics import (
    Sim, contacts, free_poses, max_speed, remove_bodies, restore_bodies, run_until_rest, set_state,
)
from supportmap.datasets.types import SupportRelation, SupportType

log = logging.getLogger(__name__)

MOVE_TOL = 0.01  # metres: "removing B moves A more than 1 cm" (issue: ground truth from physics)
TURN_TOL_DEG = 5.0  # degrees: "... or turns it more than 5 degrees"
VERTICAL_COS = np.cos(np.radians(45.0))  # contact normal within 45 deg of vertical = support from below


class UnstableSceneError(SupportMapError):
    """The props of a layout did not come to rest (or left their arrangement) while settling."""


@dataclass
class Truth:
    """Physics ground truth of a settled scene."""

    support: list[SupportRelation]
    moved: dict[int, list[int]]  # prop id -> props that move when it alone is removed
    contained: dict[int, list[int]]  # container id -> props inside it
    must_remove: dict[int, list[int]]
    precedence: list[tuple[int, int]]
    touching: dict[tuple[int, int], float] = field(default_factory=dict)  # (a, b) a < b -> mean |n_z|


def settle(sim: Sim, seconds: float = 1.0, max_lin: float = 0.01, max_ang: float = 0.1,
           max_shift: float = 0.03, rolling: frozenset[int] = frozenset()) -> np.ndarray:
    """Let the props come to rest from their placed pose; return the settled qpos or raise UnstableSceneError.

    ``rolling`` props (balls) may turn freely and roll twice as far while settling.
    """
    start = free_poses(sim)
    run_until_rest(sim, seconds, min_seconds=min(0.4, seconds), rest_lin=0.5 * max_lin, rest_ang=0.5 * max_ang)
    lin, ang = max_speed(sim)
    if lin > max_lin or ang > max_ang:
        raise UnstableSceneError(f"props still moving after {seconds} s (speed {lin:.3f} m/s, {ang:.3f} rad/s)")
    end = free_poses(sim)
    for gid, (p, q) in end.items():
        shift = float(np.linalg.norm(p - start[gid][0]))
        if gid in rolling:
            turned = False
            shift /= 2.0
        else:
            turned = rotation_angle(q, start[gid][1]) > np.radians(15.0)
        if shift > max_shift or turned:
            raise UnstableSceneError(f"prop {gid} left its arrangement while settling (moved {shift:.3f} m)")
    return sim.data.qpos.copy()


def moved_props(sim: Sim, qpos: np.ndarray, removed: list[int], seconds: float = 1.5,
                move_tol: float = MOVE_TOL, turn_tol_deg: float = TURN_TOL_DEG) -> dict[int, float]:
    """Remove ``removed`` from the settled state, simulate, and return {prop: displacement m} of those that moved."""
    restore_bodies(sim)
    set_state(sim, qpos)
    before = free_poses(sim)
    remove_bodies(sim, removed)
    run_until_rest(sim, seconds)
    after = free_poses(sim)
    restore_bodies(sim)
    return displaced(before, after, set(removed), move_tol, np.radians(turn_tol_deg))


def displaced(before: dict, after: dict, ignore: set[int], move_tol: float, turn_tol: float) -> dict[int, float]:
    """{prop: metres moved} of the props of ``after`` (not in ``ignore``) that moved more than ``move_tol``
    or turned more than ``turn_tol`` radians since ``before`` (both as ``free_poses`` gives them)."""
    out = {}
    for gid, (p, q) in after.items():
        if gid in ignore:
            continue
        d = float(np.linalg.norm(p - before[gid][0]))
        if d > move_tol or rotation_angle(q, before[gid][1]) > turn_tol:
            out[gid] = d
    return out


def touching(sim: Sim, qpos: np.ndarray) -> dict[tuple[int, int], tuple[float, float]]:
    """{(a, b) a < b: (force-weighted mean |n_z|, force-weighted signed n_z: + when b sits above a)} of the
    bodies touching in state ``qpos``: how much of each contact is support from below, and which way up."""
    set_state(sim, qpos)
    acc: dict[tuple[int, int], list[float]] = {}
    for a, b, n, f, _ in contacts(sim):
        key = (min(a, b), max(a, b))
        w = max(f, 1e-9)
        s = acc.setdefault(key, [0.0, 0.0, 0.0])
        s[0] += w * abs(float(n[2]))
        s[1] += w
        # signed: + when the higher-id body sits above the lower-id one
        s[2] += w * float(n[2]) * (1.0 if a == key[0] else -1.0)
    return {k: (v[0] / v[1], v[2] / v[1]) for k, v in acc.items()}


def _inside(layout: SceneLayout, sim: Sim, qpos: np.ndarray, a: int, b: int) -> bool:
    """True when prop a's centre lies in container b's inner volume."""
    body = layout.body(b)
    if body.inner is None:
        return False
    pa = qpos[sim.qadr[a]:sim.qadr[a] + 3]
    pb, qb = qpos[sim.qadr[b]:sim.qadr[b] + 3], qpos[sim.qadr[b] + 3:sim.qadr[b] + 7]
    local = quat_to_rot(qb).T @ (pa - pb)
    lo, hi = np.asarray(body.inner[0]), np.asarray(body.inner[1])
    return bool(np.all(local >= lo) and np.all(local <= hi))


def physics_truth(sim: Sim, layout: SceneLayout, qpos: np.ndarray, seconds: float = 1.5,
                  move_tol: float = MOVE_TOL, turn_tol_deg: float = TURN_TOL_DEG,
                  vertical_cos: float = VERTICAL_COS) -> Truth:
    """Support triplets, must_remove and precedence of a settled scene, found by removing each prop in turn."""
    touch = touching(sim, qpos)
    props = sim.free_ids
    moved = {}
    for b in props:
        # a prop that touches nothing but what it rests on cannot move anything when removed
        if _rests_only(b, touch, set(props), vertical_cos):
            moved[b] = []
        else:
            moved[b] = sorted(moved_props(sim, qpos, [b], seconds, move_tol, turn_tol_deg))
    contained = {b: sorted(a for a in props if a != b and _inside(layout, sim, qpos, a, b)) for b in props}
    support: set[SupportRelation] = set()
    for b in props:
        for a in moved[b]:
            key = (min(a, b), max(a, b))
            if key not in touch:
                continue
            if a in contained[b]:
                t = SupportType.CONTAINMENT
            else:
                t = SupportType.BELOW if touch[key][0] >= vertical_cos else SupportType.SIDE
            support.add(SupportRelation(a, b, t))
    fixed = {x.id for x in layout.bodies if not x.free}
    for (lo, hi), (nz, signed) in touch.items():
        # a prop resting on the room or a piece of furniture (which cannot be removed)
        for prop, other, above in ((hi, lo, signed > 0), (lo, hi, signed < 0)):
            if prop in props and other in fixed and nz >= vertical_cos and above:
                support.add(SupportRelation(prop, other, SupportType.BELOW))
    for x in layout.bodies:
        if x.cls == "furniture":
            under = TABLE_ID if x.id == SHELF_ID else FLOOR_ID
            support.add(SupportRelation(x.id, under, SupportType.BELOW))
    support_list = sorted(support)
    graph = nx.DiGraph()
    graph.add_nodes_from(props)
    for r in support_list:
        if r.supported in props and r.supporter in props and r.type != SupportType.CONTAINMENT:
            graph.add_edge(r.supported, r.supporter)  # supported must leave before its supporter
    if not nx.is_directed_acyclic_graph(graph):
        raise UnstableSceneError("support relation has a cycle (objects hold each other up)")
    must_remove = {}
    for t in props:
        leave = _leaves_with(t, contained, support_list)
        need = [m for m in moved[t] if m not in leave]
        sub = graph.subgraph(need)
        must_remove[t] = list(nx.lexicographical_topological_sort(sub))
    precedence = sorted(graph.edges())
    return Truth(support_list, moved, contained, must_remove, precedence,
                 {k: v[0] for k, v in touch.items()})


def _rests_only(b: int, touch: dict[tuple[int, int], tuple[float, float]], props: set[int],
                vertical_cos: float) -> bool:
    """True when every prop that ``b`` touches lies below it (b only rests on them)."""
    for (lo, hi), (nz, signed) in touch.items():
        if b not in (lo, hi):
            continue
        other = hi if b == lo else lo
        if other not in props:
            continue
        b_above = signed > 0 if b == hi else signed < 0
        if nz < vertical_cos or not b_above:
            return False
    return True


def _leaves_with(target: int, contained: dict[int, list[int]], support: list[SupportRelation]) -> set[int]:
    """Props that are lifted together with ``target``: its contents and what rests only on them."""
    leave = set(contained.get(target, []))
    changed = True
    while changed:
        changed = False
        for obj in {r.supported for r in support} - leave - {target}:
            sups = {r.supporter for r in support if r.supported == obj}
            if sups and sups <= leave | {target} and any(s in leave for s in sups):
                leave.add(obj)
                changed = True
    return leave
