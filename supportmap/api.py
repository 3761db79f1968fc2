"""The Python API to build on: a pipeline object and a typed result.

    import supportmap

    result = supportmap.Pipeline("config.yaml").run("data/scenes/scene_000", targets=[12])
    order = result.order_for(12)
    for obj in order.remove:                     # what to take away first, in this order
        print(obj.id, obj.name, obj.centroid, order.hidden.get(obj.id, []))
    result.save("out/scene_000")                 # the FORMAT.md result folder

``Pipeline.run`` calls :func:`supportmap.pipeline.run_pipeline`, the same function the CLI calls with
the same resolved configuration, so both give the same answer. ``RunResult.load(folder)`` reads a
result folder written by either.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from supportmap.config import Config, load_config
from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import Sequence, SupportType
from supportmap.multiview.fusion import FusedRelation
from supportmap.results import Results, read_results, write_results


@dataclass(frozen=True)
class Box:
    """A gravity-aligned box: ``extent`` along its own axes, turned by ``yaw`` (radians) about +z."""

    center: tuple[float, float, float]
    extent: tuple[float, float, float]
    yaw: float


@dataclass(frozen=True)
class SceneObject:
    """One global region: its structure class, display name, where it is (world frame, metres), its views."""

    id: int
    cls: str
    name: str | None = None
    centroid: tuple[float, float, float] | None = None
    bbox: Box | None = None
    top_z: float | None = None
    n_points: int = 0
    views: tuple[int, ...] = ()

    @property
    def is_prop(self) -> bool:
        """Whether the object can be lifted (floor, structure and furniture stay)."""
        return self.cls == "prop"


@dataclass(frozen=True)
class Order:
    """The support order of one target: the objects to remove first, in order, and where each is hidden."""

    target: SceneObject
    remove: tuple[SceneObject, ...]
    hidden: dict[int, tuple[int, ...]] = field(default_factory=dict)   # object id -> views that do not show it

    @property
    def ids(self) -> list[int]:
        """The ids to remove, in order."""
        return [o.id for o in self.remove]


def _object(entry: dict, names: dict[int, str]) -> SceneObject:
    box = entry.get("bbox")
    gid = int(entry["id"])
    return SceneObject(
        id=gid, cls=str(entry.get("class", "prop")), name=entry.get("name", names.get(gid)),
        centroid=tuple(entry["centroid"]) if "centroid" in entry else None,
        bbox=Box(tuple(box["center"]), tuple(box["extent"]), float(box["yaw"])) if box else None,
        top_z=entry.get("top_z"), n_points=int(entry.get("n_points", 0)),
        views=tuple(int(v) for v in entry.get("views", [])))


class RunResult:
    """A run's answer, typed: ``objects``, ``support`` (fused relations with frequencies), ``orders``.

    ``data`` is the result-folder data (:class:`supportmap.results.Results`) it was built from.
    """

    def __init__(self, data: Results) -> None:
        self.data = data
        names = {int(k): v for k, v in data.names.items()}
        self.objects: list[SceneObject] = [_object(r, names) for r in data.support.get("regions", [])]
        self._by_id = {o.id: o for o in self.objects}
        self.support: list[FusedRelation] = [
            FusedRelation(int(r["supported"]), int(r["supporter"]), SupportType.parse(r["type"]),
                          int(r.get("frequency", 0)), bool(r.get("partial", False)))
            for r in data.support.get("global", [])]
        self.orders: list[Order] = [self._order(o) for o in data.orders]

    def object(self, gid: int) -> SceneObject:
        """The object with global id ``gid`` (KeyError naming the known ids otherwise)."""
        try:
            return self._by_id[int(gid)]
        except KeyError:
            raise KeyError(f"no global region {gid}; known: {sorted(self._by_id)}") from None

    def _order(self, entry: dict) -> Order:
        hidden: dict[int, list[int]] = {}
        for pv in entry.get("per_view", []):
            for step in pv["steps"]:
                if not step["visible"]:
                    hidden.setdefault(int(step["region"]), []).append(int(pv["view"]))
        return Order(self.object(entry["target"]), tuple(self.object(g) for g in entry["order"]),
                     {k: tuple(v) for k, v in hidden.items()})

    def order_for(self, target: int) -> Order:
        """The order of ``target``; ConfigError when the run computed none for it (rerun with that target)."""
        for o in self.orders:
            if o.target.id == int(target):
                return o
        raise ConfigError(f"no order for region {target}: the run computed orders for "
                          f"{[o.target.id for o in self.orders]} (run with targets=[{target}])")

    def supporters_of(self, gid: int) -> list[FusedRelation]:
        """The fused relations in which ``gid`` is held up."""
        return [r for r in self.support if r.supported == int(gid)]

    def save(self, out: str | Path) -> Path:
        """Write the FORMAT.md result folder ``out`` (atomically; an earlier result there is replaced)."""
        return write_results(out, self.data)

    @classmethod
    def load(cls, folder: str | Path) -> "RunResult":
        """Read a result folder written by :meth:`save` or by ``supportmap run``."""
        return cls(read_results(folder))

    def __repr__(self) -> str:
        return (f"RunResult({self.data.n_views} views, {len(self.objects)} objects, {len(self.support)} relations, "
                f"{len(self.orders)} orders)")


class Pipeline:
    """The whole pipeline with one configuration: a :class:`Config`, a YAML path, or None for the defaults."""

    def __init__(self, config: Config | str | Path | None = None, **overrides: dict) -> None:
        if isinstance(config, Config):
            data = config.model_dump(mode="json")
            for section, values in overrides.items():   # the same per-section merge as load_config's overrides
                data[section] = {**data.get(section, {}), **values} if isinstance(values, dict) else values
            self.config = Config.model_validate(data)
        else:
            self.config = load_config(config, **overrides)

    def run(self, sequence: Sequence | str | Path, targets: list | None = None, views: list[int] | None = None,
            cache_dir: str | Path | None = None, progress: Callable[[str], None] | None = None,
            until: str | None = None) -> RunResult:
        """Run every stage on ``sequence`` (a Sequence or a folder in any supported format).

        ``targets``: global region ids, :class:`supportmap.pipeline.PixelTarget` or ``TemplateTarget``; without,
        every prop gets its order. ``views``: only these input views. ``cache_dir``: keep (and reuse) stage
        outputs there. ``until``: stop after that stage (``supportmap.stages.UNTIL``), as ``supportmap run --until``.
        """
        from supportmap.datasets.registry import load_sequence
        from supportmap.pipeline import run_pipeline

        seq = sequence if isinstance(sequence, Sequence) else load_sequence(sequence)
        return RunResult(run_pipeline(seq, self.config, targets=targets, views=views, progress=progress,
                                      cache_dir=cache_dir, resume=cache_dir is not None, until=until))
