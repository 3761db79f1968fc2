"""Order replay: rebuild a saved scene, remove objects in a given order, then the target, and report damage."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.synthetic.physics import Sim, build_sim, free_poses, remove_bodies, run_until_rest, set_state
from supportmap.datasets.synthetic.bodies import rotation_angle
from supportmap.datasets.synthetic.truth import MOVE_TOL, TURN_TOL_DEG


@dataclass
class ReplayResult:
    """What a removal order disturbed: props that moved (removed ones and their contents excepted), with displacements."""

    target: int
    order: list[int]
    damaged: list[int] = field(default_factory=list)
    displacement: dict[int, float] = field(default_factory=dict)  # metres, for every prop not removed

    def as_json(self) -> dict:
        """The `supportmap replay --json` object."""
        return {"target": self.target, "order": list(self.order), "damaged": list(self.damaged),
                "displacement": {str(k): round(v, 6) for k, v in sorted(self.displacement.items())}}


def load_simulation(scene_dir: Path) -> tuple[Sim, np.ndarray]:
    """Rebuild the simulator of a generated scene folder and its settled state (simulation.xml + .json)."""
    scene_dir = Path(scene_dir)
    xml_path, json_path = scene_dir / "simulation.xml", scene_dir / "simulation.json"
    for p in (xml_path, json_path):
        if not p.is_file():
            raise DataFormatError(p, "missing: only generated scenes carry a simulation state")
    try:
        state = json.loads(json_path.read_text())
        qpos = np.asarray(state["qpos"], dtype=np.float64)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(json_path, f"invalid simulation state ({exc})") from None
    try:
        sim = build_sim(xml_path.read_text())
    except ValueError as exc:
        raise DataFormatError(xml_path, f"MuJoCo cannot load it ({exc})") from None
    if qpos.shape != (sim.model.nq,):
        raise DataFormatError(json_path, f"qpos has {qpos.size} values, the model needs {sim.model.nq}")
    return sim, qpos


def replay_order(scene_dir: Path, target: int, order: list[int], settle_seconds: float = 1.5,
                 move_tol: float | None = None, turn_tol_deg: float = TURN_TOL_DEG) -> ReplayResult:
    """Remove ``order`` one by one (simulating ``settle_seconds`` after each), then ``target``; report damage.

    ``move_tol`` (metres) defaults to the tolerance the scene's ground truth was made with (1 cm; the
    geometry domain's 5 mm, from simulation.json).
    """
    sim, qpos = load_simulation(scene_dir)
    if move_tol is None:
        move_tol = _scene_move_tol(Path(scene_dir))
    props = set(sim.free_ids)
    for i in [*order, target]:
        if i not in props:
            raise DataFormatError(Path(scene_dir) / "scene.json", f"id {i} is not a movable object of the scene")
    if len(set(order) | {target}) != len(order) + 1:
        raise DataFormatError(Path(scene_dir) / "scene.json", f"order {order} repeats an id or contains the target")
    contained = _contents(Path(scene_dir))
    set_state(sim, qpos)
    before = free_poses(sim)
    removed: set[int] = set()
    for i in [*order, target]:
        batch = [i] + [c for c in inside(i, contained) if c not in removed]  # contents leave with their container
        remove_bodies(sim, batch)
        removed.update(batch)
        run_until_rest(sim, settle_seconds)
    after = free_poses(sim)
    disp, damaged = {}, []
    for gid in sorted(props - removed):
        d = float(np.linalg.norm(after[gid][0] - before[gid][0]))
        disp[gid] = d
        if d > move_tol or rotation_angle(after[gid][1], before[gid][1]) > np.radians(turn_tol_deg):
            damaged.append(gid)
    return ReplayResult(int(target), [int(i) for i in order], damaged, disp)


def _scene_move_tol(scene_dir: Path) -> float:
    """The displacement that counted as moved when the scene's ground truth was made."""
    state = json.loads((scene_dir / "simulation.json").read_text())
    domain = state.get("domain")
    return float(domain.get("move_tol_m", MOVE_TOL)) if isinstance(domain, dict) else MOVE_TOL


def _contents(scene_dir: Path) -> dict[int, list[int]]:
    """{container id: ids inside it} from simulation.json."""
    state = json.loads((scene_dir / "simulation.json").read_text())
    return {int(k): [int(i) for i in v] for k, v in state.get("contained", {}).items()}


def inside(obj: int, contained: dict[int, list[int]]) -> list[int]:
    """Everything inside ``obj`` (nested containers included): it leaves with it. ``contained``: container -> ids."""
    out, todo = [], list(contained.get(obj, []))
    while todo:
        c = todo.pop(0)
        if c not in out:
            out.append(c)
            todo.extend(contained.get(c, []))
    return out
