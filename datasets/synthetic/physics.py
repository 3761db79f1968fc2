"""MuJoCo physics of a synthetic scene: model from the layout, settling, removal of bodies, contacts.

Primitives are MuJoCo boxes, cylinders and spheres; a scanned mesh (scanned.py) is a mesh geom of its
convex hull, written into the MJCF itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from supportmap.datasets.synthetic.bodies import SceneLayout
from supportmap.datasets.synthetic.scanned import ROLLING, hull_vertices, mesh_kind

TIMESTEP = 0.002  # seconds; small enough for 1 cm plates and 8 mm basket walls
FRICTION = "1.0 0.01 0.001"  # slide, torsion, rolling: high sliding friction keeps leaning books up
BALL_FRICTION = "1.0 0.02 0.01"  # extra rolling friction so balls come to rest


def _f(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def scene_xml(layout: SceneLayout, timestep: float = TIMESTEP) -> str:
    """The MJCF text of a layout: fixed room and furniture, props on free joints."""
    lines = ['<mujoco model="supportmap-scene">',
             f'  <option timestep="{timestep!r}" gravity="0 0 -9.81" cone="elliptic" impratio="10"/>',
             f'  <default><geom friction="{FRICTION}" condim="4" solref="0.005 1"/></default>']
    lines += _mesh_assets(layout)
    lines.append("  <worldbody>")
    for b in layout.bodies:
        lines.append(f'    <body name="b{b.id}" pos="{_f(b.pos)}" quat="{_f(b.quat)}">')
        if b.free:
            lines.append(f'      <freejoint name="j{b.id}"/>')
        for k, g in enumerate(b.geoms):
            dens = f' density="{b.density!r}"' if b.free else ""
            scanned = mesh_kind(g)
            if scanned is not None:  # MuJoCo collides the convex hull written under <asset>
                extra = f' friction="{BALL_FRICTION}" condim="6"' if scanned in ROLLING else ""
                lines.append(f'      <geom name="b{b.id}g{k}" type="mesh" mesh="m{b.id}g{k}" pos="{_f(g.pos)}" '
                             f'quat="{_f(g.quat)}"{dens}{extra}/>')
                continue
            gtype = {"box": "box", "cylinder": "cylinder", "sphere": "sphere"}[g.kind]
            extra = f' friction="{BALL_FRICTION}" condim="6"' if g.kind == "sphere" else ""
            lines.append(f'      <geom name="b{b.id}g{k}" type="{gtype}" size="{_f(g.size)}" pos="{_f(g.pos)}" '
                         f'quat="{_f(g.quat)}"{dens}{extra}/>')
        lines.append("    </body>")
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines) + "\n"


def _mesh_assets(layout: SceneLayout) -> list[str]:
    """The <asset> block of a layout's scanned meshes: each mesh geom's convex hull vertices, in micrometres
    (the MJCF stays self-contained, so replay needs no asset files); nothing for a layout of primitives."""
    out = []
    for b in layout.bodies:
        for k, g in enumerate(b.geoms):
            if mesh_kind(g) is not None:
                hull = np.round(hull_vertices(g), 6).ravel()
                out.append(f'    <mesh name="m{b.id}g{k}" vertex="{" ".join(f"{v:.6f}" for v in hull)}"/>')
    return ["  <asset>", *out, "  </asset>"] if out else []


@dataclass
class Sim:
    """A MuJoCo model and data with the map from global object ids to MuJoCo indices."""

    model: mujoco.MjModel
    data: mujoco.MjData
    body_of: dict[int, int]  # global id -> MuJoCo body index
    id_of_body: dict[int, int]  # MuJoCo body index -> global id
    qadr: dict[int, int]  # global id of a free body -> its qpos address
    contype: np.ndarray = field(default_factory=lambda: np.zeros(0))
    conaffinity: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def free_ids(self) -> list[int]:
        """Global ids of the props (bodies on free joints), in id order."""
        return sorted(self.qadr)


def build_sim(xml: str) -> Sim:
    """Compile MJCF text into a Sim (bodies named b<id>)."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    body_of, qadr = {}, {}
    for bi in range(1, model.nbody):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, bi)
        gid = int(name[1:])
        body_of[gid] = bi
        if model.body_jntnum[bi] > 0:
            qadr[gid] = int(model.jnt_qposadr[model.body_jntadr[bi]])
    mujoco.mj_forward(model, data)
    return Sim(model, data, body_of, {v: k for k, v in body_of.items()}, qadr,
               model.geom_contype.copy(), model.geom_conaffinity.copy())


def set_state(sim: Sim, qpos: np.ndarray) -> None:
    """Reset time and velocities and put the props at ``qpos``."""
    mujoco.mj_resetData(sim.model, sim.data)
    sim.data.qpos[:] = qpos
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)


def run(sim: Sim, seconds: float) -> None:
    """Advance the simulation by ``seconds``."""
    mujoco.mj_step(sim.model, sim.data, nstep=max(1, int(round(seconds / sim.model.opt.timestep))))


def run_until_rest(sim: Sim, seconds: float, chunk: float = 0.15, min_seconds: float = 0.15,
                   rest_lin: float = 0.004, rest_ang: float = 0.04) -> float:
    """Advance up to ``seconds``, stopping early once every prop is at rest; return the time simulated."""
    done = 0.0
    while done < seconds - 1e-9:
        step = min(chunk, seconds - done)
        run(sim, step)
        done += step
        if done >= min_seconds:
            lin, ang = max_speed(sim)
            if lin < rest_lin and ang < rest_ang:
                break
    return done


def remove_bodies(sim: Sim, ids: list[int]) -> None:
    """Take bodies out of the scene: no more contacts, and parked far below the floor."""
    for gid in ids:
        bi = sim.body_of[gid]
        g0, n = sim.model.body_geomadr[bi], sim.model.body_geomnum[bi]
        sim.model.geom_contype[g0:g0 + n] = 0
        sim.model.geom_conaffinity[g0:g0 + n] = 0
        if gid in sim.qadr:
            a = sim.qadr[gid]
            sim.data.qpos[a:a + 3] = (0.0, 0.0, -50.0 - gid)
            dof = sim.model.jnt_dofadr[sim.model.body_jntadr[bi]]
            sim.data.qvel[dof:dof + 6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)


def restore_bodies(sim: Sim) -> None:
    """Give every body back its collisions (the positions are reset by set_state)."""
    sim.model.geom_contype[:] = sim.contype
    sim.model.geom_conaffinity[:] = sim.conaffinity


def free_poses(sim: Sim) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{prop id: (position, quaternion w x y z)} of the current state."""
    q = sim.data.qpos
    return {gid: (q[a:a + 3].copy(), q[a + 3:a + 7].copy()) for gid, a in sim.qadr.items()}


def max_speed(sim: Sim) -> tuple[float, float]:
    """Largest linear (m/s) and angular (rad/s) speed over the props."""
    lin, ang = 0.0, 0.0
    for gid in sim.qadr:
        bi = sim.body_of[gid]
        dof = sim.model.jnt_dofadr[sim.model.body_jntadr[bi]]
        v = sim.data.qvel[dof:dof + 6]
        lin = max(lin, float(np.linalg.norm(v[:3])))
        ang = max(ang, float(np.linalg.norm(v[3:])))
    return lin, ang


def contacts(sim: Sim) -> list[tuple[int, int, np.ndarray, float, np.ndarray]]:
    """Active contacts as (id a, id b, unit normal from a to b in the world, normal force N, point)."""
    out = []
    force = np.zeros(6)
    for i in range(sim.data.ncon):
        c = sim.data.contact[i]
        a = sim.id_of_body[int(sim.model.geom_bodyid[c.geom1])]
        b = sim.id_of_body[int(sim.model.geom_bodyid[c.geom2])]
        if a == b:
            continue
        mujoco.mj_contactForce(sim.model, sim.data, i, force)
        out.append((a, b, np.array(c.frame[:3]), float(force[0]), np.array(c.pos)))
    return out
