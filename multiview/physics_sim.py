"""Simulation side of the physics check (multiview/physics.py): a compiled model of the reconstruction at rest,
removal tests, order replays, settling within the measurement noise."""

from __future__ import annotations

import numpy as np

from supportmap.datasets.synthetic.bodies import rotation_angle
from supportmap.datasets.synthetic.physics import (
    Sim, build_sim, free_poses, max_speed, remove_bodies, restore_bodies, run, run_until_rest, set_state,
)
from supportmap.datasets.synthetic.replay import inside
from supportmap.datasets.synthetic.truth import displaced, touching
from supportmap.multiview.physics_model import ReconstructionModel

PENETRATION = 0.0005   # metres: deeper contacts are lifted apart before settling
SETTLE_DAMPING = 0.5   # N s/m (N m s/rad) on every degree of freedom while settling: props of 0.1-1 kg stop in 0.2-2 s


class SimModel:
    """A compiled model and its rest state."""

    def __init__(self, model: ReconstructionModel, move_tol: float, turn_tol_deg: float, test_seconds: float):
        self.shapes = model.bodies
        self.sim: Sim = build_sim(model.xml)
        self.rest = self.sim.data.qpos.copy()
        self.move_tol, self.turn_tol, self.test_seconds = move_tol, np.radians(turn_tol_deg), test_seconds
        self.simulated = 0.0
        self._moved: dict[int, dict[int, float]] = {}

    def run(self, seconds: float) -> None:
        self.simulated += run_until_rest(self.sim, seconds)

    def displaced(self, before: dict, ignore: set[int]) -> dict[int, float]:
        """Props (not in ``ignore``) that moved or turned beyond the tolerances since ``before``."""
        return displaced(before, free_poses(self.sim), ignore, self.move_tol, self.turn_tol)

    def moved_by(self, gid: int, watch: set[int] | None = None, with_: tuple[int, ...] = ()) -> dict[int, float]:
        """Props that move when ``gid`` alone is taken away from the rest state (cached).

        The run stops early once everything is at rest or once every prop of ``watch`` (those touching
        ``gid``) has moved: what falls further only follows them.
        """
        if gid not in self._moved:
            restore_bodies(self.sim)
            set_state(self.sim, self.rest)
            before = free_poses(self.sim)
            remove_bodies(self.sim, [gid, *with_])
            done, chunk = 0.0, 0.05
            while done < self.test_seconds - 1e-9:
                run(self.sim, chunk)
                done += chunk
                moved = self.displaced(before, {gid})
                if watch and watch <= set(moved):
                    break
                if done >= 0.15 and max(max_speed(self.sim)) < 0.004:
                    break
            self.simulated += done
            self._moved[gid] = self.displaced(before, {gid})
            restore_bodies(self.sim)
        return self._moved[gid]

    def touching(self) -> dict[tuple[int, int], tuple[float, float]]:
        """``truth.touching`` of the rest state: {(a, b) a < b: (mean |n_z|, signed n_z: + when b is above a)}."""
        restore_bodies(self.sim)
        return touching(self.sim, self.rest)

    def replay(self, order: list[int], target: int, contents: dict[int, list[int]],
               resting: set[int] = frozenset()) -> dict[int, int]:
        """{disturbed prop: the object whose removal moved it} when ``order`` then ``target`` leave.

        The replay stops at the first step that disturbs something (the repair puts that right and
        replays again); taking away a prop of ``resting`` (it only rests on what it touches) moves nothing
        and is not simulated.
        """
        restore_bodies(self.sim)
        set_state(self.sim, self.rest)
        before = free_poses(self.sim)
        removed: set[int] = set()
        out: dict[int, int] = {}
        for x in [*order, target]:
            batch = [x] + [c for c in inside(x, contents) if c not in removed and c in self.sim.body_of]
            remove_bodies(self.sim, batch)
            removed.update(batch)
            if x in resting and not inside(x, contents):
                continue
            self.run(self.test_seconds)
            out = {d: x for d in self.displaced(before, removed)}
            if out:
                break
        restore_bodies(self.sim)
        return out


def lift_penetrations(m: SimModel, props: set[int], max_adjust: float) -> dict[int, float]:
    """Lift props out of what they sink into (deepest first, at most ``max_adjust`` each); metres lifted."""
    lifted: dict[int, float] = {}
    sim = m.sim
    for _ in range(4):
        set_state(sim, m.rest)
        worst: dict[int, float] = {}
        for i in range(sim.data.ncon):
            c = sim.data.contact[i]
            if c.dist >= -PENETRATION:
                continue
            a = sim.id_of_body[int(sim.model.geom_bodyid[c.geom1])]
            b = sim.id_of_body[int(sim.model.geom_bodyid[c.geom2])]
            za, zb = m.shapes[a].top_z, m.shapes[b].top_z
            up = b if (b in props and (zb >= za or a not in props)) else a
            if up not in props:
                continue
            worst[up] = max(worst.get(up, 0.0), -float(c.dist))
        moved = False
        for gid, depth in worst.items():
            room = max_adjust - lifted.get(gid, 0.0)
            if room <= 1e-4:
                continue
            dz = min(depth, room)
            m.rest[sim.qadr[gid] + 2] += dz
            lifted[gid] = lifted.get(gid, 0.0) + dz
            moved = True
        if not moved:
            break
    set_state(sim, m.rest)
    return lifted


def settle(m: SimModel, seconds: float, max_adjust: float, rest_turn_deg: float) -> tuple[dict[int, float], list[int]]:
    """Settle from the reconstructed pose: {prop: metres moved} and the props that cannot rest there."""
    props = set(m.sim.qadr)
    set_state(m.sim, m.rest)
    start = free_poses(m.sim)   # as reconstructed: lifting and settling are both measured from here
    lift_penetrations(m, props, max_adjust)
    # damped first (what was lifted comes down without bouncing, a rocking hull stops), then free: what
    # still moves without the damping cannot rest
    m.sim.model.dof_damping[:] = SETTLE_DAMPING
    m.run(seconds)
    m.sim.model.dof_damping[:] = 0.0
    m.sim.data.qvel[:] = 0.0
    m.run(min(0.3, seconds))
    lin, ang = max_speed(m.sim)
    end = free_poses(m.sim)
    moved, unstable = {}, []
    for gid, (p, q) in end.items():
        d = float(np.linalg.norm(p - start[gid][0]))
        turned = rotation_angle(q, start[gid][1])
        if d > 1e-4:
            moved[gid] = d
        if d > max_adjust + 0.002 or turned > np.radians(rest_turn_deg):
            unstable.append(gid)
    if lin > 0.02 and not unstable:   # still sliding although nothing went far yet: the fastest cannot rest
        unstable = [max(m.sim.qadr, key=lambda g: speed(m.sim, g))]
    m.rest = m.sim.data.qpos.copy()
    return moved, sorted(unstable)


def deep_overlaps(sim: Sim, depth: float) -> list[tuple[int, int]]:
    """Pairs of bodies (one of them free) whose shapes overlap deeper than ``depth`` as reconstructed."""
    set_state(sim, sim.data.qpos.copy())
    out = set()
    for i in range(sim.data.ncon):
        c = sim.data.contact[i]
        if c.dist < -depth:
            a = sim.id_of_body[int(sim.model.geom_bodyid[c.geom1])]
            b = sim.id_of_body[int(sim.model.geom_bodyid[c.geom2])]
            if a in sim.qadr or b in sim.qadr:
                out.add((min(a, b), max(a, b)))
    return sorted(out)


def surface_groups(shapes: dict) -> dict[int, tuple[int, ...]]:
    """{static body: the other static bodies at the same level over the same place} (a table or floor that the
    segmentation split in pieces): taken away together, as one surface."""
    levels = {}
    for g, b in shapes.items():
        if b.free:
            continue
        if b.plane_z is not None:
            levels[g] = [(b.plane_z, None)]
        elif b.boxes:
            levels[g] = [(float(c[2] + h[2]), (c, h, yaw)) for c, h, yaw in b.boxes]
    out: dict[int, list[int]] = {}
    ids = sorted(levels)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            if any(abs(za - zb) < 0.01 and overlap(ra, rb) for za, ra in levels[a] for zb, rb in levels[b]):
                out.setdefault(a, []).append(b)
                out.setdefault(b, []).append(a)
    return {k: tuple(v) for k, v in out.items()}


def overlap(ra, rb) -> bool:
    """Two slabs (centre, half size, yaw) overlap from above; planes (None) overlap everything."""
    if ra is None or rb is None:
        return ra is None and rb is None
    d = np.linalg.norm(ra[0][:2] - rb[0][:2])
    return bool(d < min(np.linalg.norm(ra[1][:2]), np.linalg.norm(rb[1][:2])))


def speed(sim: Sim, gid: int) -> float:
    """Linear speed (m/s) of prop ``gid``."""
    dof = sim.model.jnt_dofadr[sim.model.body_jntadr[sim.body_of[gid]]]
    return float(np.linalg.norm(sim.data.qvel[dof:dof + 3]))
