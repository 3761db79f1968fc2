"""Plain data for a synthetic scene: rigid bodies made of primitive geoms, and small pose helpers."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

# Global ids of the room (FORMAT.md: ids are positive; props start at PROP_ID0).
FLOOR_ID = 1
WALL_IDS = (2, 3)
TABLE_ID = 4
CHAIR_ID = 5
CUPBOARD_ID = 6
SHELF_ID = 7
PROP_ID0 = 10


@dataclass
class Geom:
    """A primitive in its body's frame: box (half extents), cylinder (radius, half height) or sphere (radius)."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z (MuJoCo order)


@dataclass
class Body:
    """One object of the scene: a global id, a structure class and its geoms at a world pose."""

    id: int
    name: str
    cls: str  # floor / structure / furniture / prop
    kind: str  # box, book, bottle, cup, plate, ball, basket, table, ...
    geoms: list[Geom]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    free: bool = False  # props move under physics; the room is fixed
    color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    text: str = ""
    texel: float = 0.0015  # metres per texture pixel
    specular: bool = False
    inner: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None  # container volume
    density: float = 400.0
    seed: int = 0


@dataclass
class SceneLayout:
    """A scene before physics: its bodies, the arrangements placed on purpose and the pile centre."""

    bodies: list[Body]
    arrangements: list[str] = field(default_factory=list)
    centre: tuple[float, float, float] = (0.0, 0.0, 0.75)
    table_top: float = 0.72

    def body(self, body_id: int) -> Body:
        """The body with global id ``body_id``."""
        for b in self.bodies:
            if b.id == body_id:
                return b
        raise KeyError(body_id)

    @property
    def props(self) -> list[Body]:
        """The movable bodies (class prop)."""
        return [b for b in self.bodies if b.free]


def layout_to_dict(layout: SceneLayout) -> dict:
    """A SceneLayout as JSON-ready plain data."""
    return asdict(layout)


def layout_from_dict(data: dict) -> SceneLayout:
    """Inverse of layout_to_dict."""
    bodies = []
    for b in data["bodies"]:
        b = dict(b)
        b["geoms"] = [Geom(g["kind"], tuple(g["size"]), tuple(g["pos"]), tuple(g["quat"])) for g in b["geoms"]]
        b["pos"] = tuple(b["pos"])
        b["quat"] = tuple(b["quat"])
        b["color"] = tuple(b["color"])
        if b.get("inner") is not None:
            b["inner"] = (tuple(b["inner"][0]), tuple(b["inner"][1]))
        bodies.append(Body(**b))
    return SceneLayout(bodies, list(data.get("arrangements", [])), tuple(data["centre"]), float(data["table_top"]))


def quat_to_rot(q: np.ndarray | tuple) -> np.ndarray:
    """Unit quaternion (w, x, y, z) to a 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def axis_angle_quat(axis: tuple[float, float, float], angle: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``angle`` radians about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    s = np.sin(angle / 2.0)
    return (float(np.cos(angle / 2.0)), float(a[0] * s), float(a[1] * s), float(a[2] * s))


def quat_mul(p: tuple, q: tuple) -> tuple[float, float, float, float]:
    """Hamilton product p * q of (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def rotation_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle in radians of the rotation between two (w, x, y, z) quaternions."""
    d = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return 2.0 * float(np.arccos(min(1.0, d)))
