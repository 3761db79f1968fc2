"""The full pipeline (DESIGN.md, thesis Fig. 4.2) as named stages on one Runner (supportmap/stages.py):

    registration -> per view -> region table T_R (built and unmerged) -> fuse -> order (projected)

``run_pipeline`` reads as that list: each step is one call of a stage on plain data, with settings built
from the config by a factory in supportmap/stages.py that names every keyword. The Runner owns the
cache (registration and the per-view stage, for ``--resume``), the timings, the progress ticks, the
per-view executor and ``until`` (stop after a stage). ``supportmap register`` runs the registration
stage of this module on the same Runner.

Speed on two cores: ``supportmap run`` imports the stages on a background thread while the views
load; the per-view stage runs its views on ``pipeline.workers`` threads (it needs the registered
poses: gravity for segmentation and the frame of every region, so it cannot start before registration
ends); the fused map is built on a background thread beside region mapping, fusion and the orders.
Results are collected in view order, so they do not depend on any of this.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from supportmap.config import Config
from supportmap.datasets.errors import ConfigError, DataFormatError, RegistrationError
from supportmap.datasets.labels import display_names, local_labels
from supportmap.datasets.types import Sequence, StructureClass, SupportRelation, SupportType, View
from supportmap.incremental import registration_key, resume_registration, settings_digest, view_digests
from supportmap.results import Results
from supportmap.stages import (STAGES, UNTIL, Progress, RegistrationSettings, Runner, Saved, Stage, ViewSettings,
                               detection_keywords, fusion_settings, map_settings, mapping_settings,
                               registration_settings, verify_keywords, view_settings)
from supportmap.startup import await_prewarm

log = logging.getLogger(__name__)

__all__ = ["run_pipeline", "register", "n_steps", "PixelTarget", "TemplateTarget", "Target", "Registered",
           "RegisteredViews", "PerView", "per_view", "compute_view", "view_support", "cross_view_stage",
           "register_views", "registration_stage", "view_stage", "map_stage", "screen_views", "select_views",
           "content_hash", "view_key", "local_labels", "read_templates", "STAGES", "UNTIL"]

FIXED_STEPS = 5  # registration, mapping, fusion, order, outputs (plus one step per view)


def n_steps(n_views: int) -> int:
    """How many times ``run_pipeline`` calls ``progress`` for ``n_views`` views."""
    return n_views + FIXED_STEPS


_IMAGE_HASHES: dict[tuple[int, int], tuple] = {}  # (id colour, id depth) -> (weakrefs, sha256 state after them)
_IMAGE_HASHES_LOCK = threading.Lock()


def _update(h, arr) -> None:
    """Feed one array (dtype, shape, bytes) to the hash ``h``."""
    a = np.ascontiguousarray(arr)
    h.update(f"{a.dtype}{a.shape}".encode())
    h.update(a.tobytes())


def _image_hash(color: np.ndarray | None, depth: np.ndarray | None):
    """sha256 state after a view's colour and depth, kept while both arrays live: a run hashes each view's
    images up to three times (screening, registration's digests, the per-view key), the bytes are read once."""
    if color is None or depth is None:
        h = hashlib.sha256()
        for arr in (color, depth):
            if arr is not None:
                _update(h, arr)
        return h
    key = (id(color), id(depth))
    with _IMAGE_HASHES_LOCK:
        got = _IMAGE_HASHES.get(key)
    if got is not None and got[0]() is color and got[1]() is depth:
        return got[2].copy()
    h = hashlib.sha256()
    _update(h, color)
    _update(h, depth)
    with _IMAGE_HASHES_LOCK:
        for k in [k for k, v in _IMAGE_HASHES.items() if v[0]() is None or v[1]() is None]:
            del _IMAGE_HASHES[k]   # the arrays of finished runs
        _IMAGE_HASHES[key] = (weakref.ref(color), weakref.ref(depth), h.copy())
    return h


def content_hash(view: View, index: int, extra: dict) -> str:
    """sha256 over a view's input content (colour, depth, labels) and the settings that shape its outputs."""
    h = _image_hash(view.color, view.depth)
    for arr in (view.labels, view.pose):
        if arr is not None:
            _update(h, arr)
    h.update(json.dumps({"index": int(index), **extra}, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


def _relations_json(rels: list[SupportRelation]) -> list[dict]:
    return [{"supported": int(r.supported), "supporter": int(r.supporter), "type": SupportType(r.type).label}
            for r in rels]


def _relations_from_json(items: list[dict]) -> list[SupportRelation]:
    return [SupportRelation(int(d["supported"]), int(d["supporter"]), SupportType.parse(d["type"])) for d in items]


# ---------------------------------------------------------------- targets

@dataclasses.dataclass(frozen=True)
class PixelTarget:
    """The global region under pixel (x, y) of input view ``view``."""

    view: int
    x: int
    y: int


@dataclasses.dataclass(frozen=True)
class TemplateTarget:
    """The region detected from template images in ``folder`` (most confident view wins)."""

    folder: Path


Target = int | PixelTarget | TemplateTarget


# ---------------------------------------------------------------- stage 1: registration

@dataclasses.dataclass
class Registered:
    """Registration's output: a camera-to-world pose per view (+z up; None = not registered), the per-pair
    quality named by view (the result's ``registration``), warnings, and registration.json's report.

    ``view_keys`` (each view's content digest), ``settings_key`` (the settings') and ``since_full`` (views
    added incrementally since the last full registration) let a grown sequence keep these poses
    (supportmap/incremental.py)."""

    poses: list[np.ndarray | None]
    pairs: list[dict]
    warnings: list[str]
    report: dict
    view_keys: list[str] = dataclasses.field(default_factory=list)
    settings_key: str = ""
    since_full: int = 0


def register_views(views: list[View], circular: bool, settings: RegistrationSettings) -> Registered:
    """Poses of ``views`` by ``register_sequence`` (labels and given poses never reach it), or the given poses."""
    if settings.use_given_poses:
        if not all(v.pose is not None for v in views):
            raise ConfigError("pipeline.use_given_poses is set but the sequence has no poses.txt for every view")
        report = {"backend": "given poses", "failed_views": [], "warnings": [], "seconds": {"total": 0.0},
                  "failed_pairs": [], "pairs": []}
        return Registered([v.pose for v in views], [], [], report)
    from supportmap.registration.sequence import register_sequence

    stage_views = [dataclasses.replace(v, labels=None, pose=None) for v in views]
    reg = register_sequence(stage_views, circular, settings.backend, **settings.keywords)
    pairs = []
    for p in reg.pairs:
        d = p.as_json()
        d.pop("transform", None)
        d["i"], d["j"] = views[p.i].name or p.i, views[p.j].name or p.j
        pairs.append(d)
    return Registered(list(reg.poses), pairs, list(reg.warnings), reg.as_json(), view_digests(views),
                      settings_digest(settings))


def _registration_key(views: list[View], circular: bool, settings: RegistrationSettings) -> str:
    """The cache key of a registration: the views' colour and depth, ``circular`` and the settings that shape
    the poses (not the thread count); a camera-pose file by its content, not its name."""
    return registration_key(view_digests(views), circular, settings)


def _registration_save(out: Registered) -> tuple[dict, dict]:
    stack = np.stack([np.full((4, 4), np.nan) if p is None else p for p in out.poses])
    return {"poses": stack}, {"pairs": out.pairs, "warnings": out.warnings, "report": out.report,
                              "view_keys": out.view_keys, "settings_key": out.settings_key,
                              "since_full": out.since_full}


def _registration_load(arrays: dict, info: dict) -> Registered:
    poses = [None if np.isnan(p).any() else p for p in arrays["poses"]]
    return Registered(poses, info["pairs"], info["warnings"], info["report"], list(info.get("view_keys", [])),
                      str(info.get("settings_key", "")), int(info.get("since_full", 0)))


def registration_stage(config: Config) -> Stage[Registered]:
    """Registration as a stage: ``run(views, circular, settings)``; cached unless the given poses are used."""
    settings = registration_settings(config)
    saved = None if settings.use_given_poses else Saved(
        _registration_key, _registration_save, _registration_load, arrays=("poses",),
        keys=("pairs", "warnings", "report"))
    return Stage("registration", register_views, settings, saved)


@dataclasses.dataclass
class RegisteredViews:
    """The views of a run after screening and registration."""

    ids: list[int]                 # input view index of each registered view
    views: list[View]              # the registered views, pose set
    screened_ids: list[int]        # input view index of each view registration was given
    screened_views: list[View]     # those views (screened: non-finite depth read as no reading)
    registered: Registered         # registration's output over the screened views
    warnings: list[str]            # screening's and registration's
    circular: bool


def register(seq: Sequence, config: Config, runner: Runner, views: list[int] | None = None,
             targets: list | None = None) -> RegisteredViews:
    """Screen and register the selected views of ``seq`` (``supportmap run`` and ``supportmap register``).

    Bad view indices and target specs fail before any work; views whose depth is all non-finite values are
    kept with no readings, exact repeats are left out (a repeated frame would count twice), and views that
    cannot be registered are reported and left out.
    """
    ids = select_views(seq, views, targets, config)
    circular = seq.circular and len(ids) == len(seq)
    await_prewarm()
    # 0. screening: non-finite depth becomes "no reading"; a repeated frame is left out (it would vote twice)
    requested = ids
    ids, selected, warnings = screen_views([seq.views[i] for i in requested], requested)
    for i in sorted(set(requested) - set(ids)):
        runner.tick(f"view {seq.views[i].name or i} left out")
    # 1. registration: camera-to-world poses, +z up; views that fail are reported and left out
    with runner.timer("registration"):
        stage = registration_stage(config)
        # a grown sequence: the cached poses kept, only the new views registered (supportmap/incremental.py)
        reg = resume_registration(runner.cache, stage, selected, circular, config.pipeline.full_optimise_every)
        if reg is None:
            reg = runner.run(stage, selected, circular)
        keep = [k for k, p in enumerate(reg.poses) if p is not None]
        if not keep:
            raise RegistrationError(f"{seq.root or 'sequence'}: no view could be registered")
        for k in range(len(ids)):
            if reg.poses[k] is None:     # registration's warnings already name it
                log.info("view %s left out: it could not be registered", selected[k].name or ids[k])
                runner.tick(f"view {selected[k].name or ids[k]} left out")
    runner.tick("registration")
    return RegisteredViews([ids[k] for k in keep], [dataclasses.replace(selected[k], pose=reg.poses[k]) for k in keep],
                           ids, selected, reg, warnings + list(reg.warnings), circular)


# ---------------------------------------------------------------- stage 2: per view

def compute_view(view: View, index: int, settings: ViewSettings) -> tuple[np.ndarray, dict, list]:
    """Local regions, their structure classes and the view's support relations (local ids) of one view."""
    up = None if view.pose is None else view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    if settings.regions == "labels":
        if view.labels is None:
            raise DataFormatError(view.name or f"view {index}", "--regions labels needs labels/ for every view")
        labels = local_labels(view.labels, settings.seed, index, settings.min_region_pixels)
    else:
        from supportmap.inference.segmentation import segment_view

        model = None if settings.merge else {}  # {} = no merging
        if settings.merge and settings.merge_model:
            from supportmap.inference.merge import load_merge_model

            model = load_merge_model(settings.merge_model)
        labels = np.asarray(segment_view(dataclasses.replace(view, labels=None), up=up, model=model,
                                         **settings.segment), dtype=np.int32)
    classes, relations = view_support(view, labels, settings)
    return labels, classes, relations


def view_support(view: View, labels: np.ndarray, settings: ViewSettings) -> tuple[dict, list]:
    """Structure classes and support relations (local ids) of one view's regions ``labels``."""
    from supportmap.inference.support import infer_view_support, load_models

    up = None if view.pose is None else view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    model, structure_model = load_models(settings.models)
    vs = infer_view_support(dataclasses.replace(view, labels=None), labels, method=settings.method, up=up,
                            model=model, structure_model=structure_model, max_points=settings.max_points,
                            rule_thresholds=dict(settings.rule_thresholds), **settings.geometry)
    classes = {int(k): StructureClass(c).value for k, c in vs.classes.items()}
    return classes, sorted(set(vs.relations))


def cross_view_stage(views: list[View], labels: list[np.ndarray], classes: list[dict], relations: list[list],
                     config: Config) -> tuple[list[np.ndarray], list[dict], list[list]]:
    """Segmentation across views (``segmentation.cross_view``, multiview/cross_view.py): regions merged where
    other views see one smooth surface (and cut where one sees them apart, with ``cross_view_cut``); the views
    whose regions changed get their support inferred again. Depends on all views, so it is not cached."""
    from supportmap.multiview.cross_view import consistent_segments

    settings = view_settings(config)
    new = consistent_segments(views, labels, {"cut": config.segmentation.cross_view_cut})
    out_classes, out_relations = list(classes), list(relations)
    for k, (old, lab) in enumerate(zip(labels, new)):
        if not np.array_equal(old, lab):
            out_classes[k], out_relations[k] = view_support(views[k], lab, settings)
    return new, out_classes, out_relations


def view_key(view: View, index: int, settings: ViewSettings) -> str:
    """The cache key of a view's per-view outputs (input content and the settings that shape them)."""
    return "view-" + content_hash(view, index, settings.key)


def _view_save(out: tuple[np.ndarray, dict, list]) -> tuple[dict, dict]:
    labels, classes, relations = out
    return ({"labels": labels.astype(np.uint16 if labels.max(initial=0) < 65536 else np.int32)},
            {"classes": {str(k): c for k, c in classes.items()}, "relations": _relations_json(relations)})


def _view_load(arrays: dict, info: dict) -> tuple[np.ndarray, dict, list]:
    return (arrays["labels"].astype(np.int32), {int(k): v for k, v in info["classes"].items()},
            _relations_from_json(info["relations"]))


def view_stage(config: Config) -> Stage[tuple[np.ndarray, dict, list]]:
    """The per-view stage: ``run(view, index, settings)`` -> (local labels, classes, relations); cached per view."""
    return Stage("per_view", compute_view, view_settings(config),
                 Saved(view_key, _view_save, _view_load, arrays=("labels",), keys=("classes", "relations")))


def _warm_view_stage(settings: ViewSettings):
    """Import the per-view stage's modules once, before worker threads call them."""
    def warm() -> None:
        if settings.regions == "segment":
            import supportmap.inference.merge  # noqa: F401
            import supportmap.inference.segmentation  # noqa: F401
        import supportmap.inference.support  # noqa: F401
    return warm


# ---------------------------------------------------------------- stages 3-5: region table, fusion, orders

def _table_arrays(rt) -> tuple[np.ndarray, list[int]]:
    """T_R as a (n_views, n_regions) local-id array and the global id of each column."""
    table = np.asarray(rt.table, dtype=np.int64)
    region_ids = [int(g) for g in rt.global_ids]
    return table.reshape(-1, len(region_ids)), region_ids


@dataclasses.dataclass
class Fused:
    """Fusion's output: per-view relations in global ids, the fused support graph, each region's class."""

    per_view: list[list[SupportRelation]]
    support: object                # multiview.fusion.FusedSupport
    classes: dict[int, str]


def fuse(local_rels: list[list], rt, table: np.ndarray, region_ids: list[int], classes: list[dict],
         settings: dict) -> Fused:
    """The global support matrix with frequency-based conflict resolution (thesis 4.4.2) and the class vote."""
    from supportmap.multiview.fusion import fuse_support
    from supportmap.multiview.global_regions import global_classes, to_global

    per_view = [to_global(rels, rt.lookup(v)) for v, rels in enumerate(local_rels)]
    shown = [{g for c, g in enumerate(region_ids) if table[v, c] > 0} for v in range(len(local_rels))]
    fused = fuse_support(per_view, known_ids=set(region_ids), visible=shown, **settings)
    return Fused(per_view, fused, global_classes(table, region_ids, classes))


def _orders(fused, rt, wanted: list[int], props: set[int], ids: list[int]) -> list[dict]:
    """order.json entries: the global order of each target and its projection onto every view (thesis 4.5)."""
    from supportmap.inference.order import support_order
    from supportmap.multiview.projection import project_order

    out = []
    for tgt in wanted:
        # only props are ever removed; furniture, structure and floor stay where they are
        so = support_order(fused.support, tgt, removable=props | {tgt}, weights=fused.weights)
        out.append({"target": int(tgt), "order": [int(x) for x in so.order],
                    "per_view": _per_view_steps(project_order(so, rt), ids)})
    return out


BACKGROUND_MAP_VIEWS = 50  # measured at 200 views: the map beside mapping peaked at 2118 MiB, after it at 1829 MiB


def _map_job(stage_views: list[View], settings: dict):
    """The fused map (registration/tsdf.py FusedMap: TSDF mesh and point cloud), its wall and thread-CPU seconds.

    Thread CPU leaves out Open3D's own integration threads (process time would count the stages running
    beside the map too); tools/bench_map.py measures the map's whole CPU.
    """
    from supportmap.registration.tsdf import build_map

    t, c = time.perf_counter(), time.thread_time()
    fused = build_map(stage_views, [v.pose for v in stage_views], **settings)
    return fused, time.perf_counter() - t, time.thread_time() - c


def map_stage(config: Config) -> Stage:
    """The fused map as a stage: ``run(views, settings)`` -> (FusedMap, wall s, CPU s)."""
    return Stage("map", _map_job, map_settings(config))


def read_templates(targets: list | None) -> dict[Path, list[np.ndarray]]:
    """The template images of every template target, read before any work."""
    from supportmap.datasets.native import read_color

    out = {}
    for spec in targets or []:
        if isinstance(spec, TemplateTarget):
            files = sorted(Path(spec.folder).glob("*.png")) if Path(spec.folder).is_dir() else []
            if not files:
                raise DataFormatError(spec.folder, "no template images (*.png) in the template folder")
            out[Path(spec.folder)] = [read_color(f) for f in files]
    return out


# ---------------------------------------------------------------- the run

def run_pipeline(seq: Sequence, config: Config, targets: list[Target] | None = None,
                 views: list[int] | None = None, progress: Progress | None = None,
                 cache_dir: str | Path | None = None, resume: bool = True, until: str | None = None) -> Results:
    """Run every stage on ``seq`` (optionally only ``views``) and return the result-folder data.

    With ``cache_dir``, registration and per-view outputs are stored there as they finish; with
    ``resume`` too, entries already there (same input content, same config) are reused. ``until``
    (one of ``supportmap.stages.UNTIL``) stops after that stage: the result holds what exists by then
    (after registration the poses only, after mapping the regions and T_R without relations).
    """
    t_start = time.perf_counter()
    runner = Runner.for_config(config, cache_dir, resume, progress, until)
    templates = read_templates(targets) if targets else {}
    # 1. registration (with screening): views that fail are reported and left out
    run = register(seq, config, runner, views, targets)
    ids, vws, warnings = run.ids, run.views, list(run.warnings)
    pairs = run.registered.pairs
    if runner.stops_after("registration"):
        return _finish(runner, _partial(seq, config, ids, vws, pairs, warnings), t_start)

    # 2. per view: regions and support relations in local ids (cached for --resume)
    pv = per_view(vws, ids, config, runner)
    # 2b. segmentation across views (segmentation.cross_view): a boundary seen in any view is a boundary
    if config.segmentation.cross_view and config.segmentation.regions == "segment" and len(vws) > 1:
        with runner.timer("cross_view"):
            pv.labels, pv.classes, pv.relations = cross_view_stage(vws, pv.labels, pv.classes, pv.relations, config)

    # 3-6. T_R, fused support, orders and outputs; the map (poses only) on a background thread beside them
    background = ThreadPoolExecutor(1, thread_name_prefix="map")
    try:
        # beyond BACKGROUND_MAP_VIEWS the map waits for mapping: their peaks together passed 2 GiB at 200 views
        beside = config.output.map and len(vws) <= BACKGROUND_MAP_VIEWS and not runner.stops_after("fusion")
        mapper = map_stage(config)
        if beside:
            import supportmap.registration.tsdf  # noqa: F401 - imported here, called on the thread
        map_future = background.submit(mapper.run, pv.stage_views, mapper.settings) if beside else None
        res = _after_per_view(seq, config, runner, run, pv, targets, templates, map_future)
    finally:
        background.shutdown(wait=True, cancel_futures=True)
    res = _finish(runner, res, t_start)
    if config.output.report and not runner.stops_after("fusion"):
        from supportmap.report import build_report

        with runner.timer("report"):
            res.report_html = build_report(res, title=f"supportmap: {seq.root.name if seq.root else 'sequence'}",
                                           workers=config.pipeline.workers)
        res.timings = {**runner.timer.seconds, "total": time.perf_counter() - t_start}
    runner.tick("outputs")
    return res


def _finish(runner: Runner, res: Results, t_start: float) -> Results:
    """The runner's cache counts, cache warnings and timings put into ``res``."""
    res.cache = {"hits": runner.cache.hits, "misses": runner.cache.misses}
    res.warnings.extend(runner.cache.warnings)
    res.cpu_timings = runner.timer.cpu
    res.timings = {**runner.timer.seconds, "total": time.perf_counter() - t_start}
    return res


def _partial(seq: Sequence, config: Config, ids: list[int], vws: list[View], pairs: list[dict],
             warnings: list[str], regions: list[np.ndarray] | None = None, table: np.ndarray | None = None,
             region_ids: list[int] | None = None, support: dict | None = None) -> Results:
    """The result of a run stopped early (``until``): what exists, the rest empty."""
    return Results(
        view_names=[v.name or f"{i:06d}" for i, v in zip(ids, vws)], view_ids=ids, poses=[v.pose for v in vws],
        regions=regions or [], region_ids=region_ids or [],
        table=np.zeros((len(vws), 0), np.int64) if table is None else table,
        support=support or {"regions": [], "global": [], "views": [], "resolution": []}, orders=[],
        config=config.model_dump(mode="json"), registration=pairs, warnings=warnings,
        timestamps=[v.timestamp for v in vws])


@dataclasses.dataclass
class PerView:
    """Step 2's outputs for the registered views, in view order: local regions, classes, support relations."""

    ids: list[int]              # input view indices
    views: list[View]           # the registered views (pose set)
    labels: list[np.ndarray]    # local region ids per pixel (0 = none)
    classes: list[dict]         # local id -> structure class
    relations: list[list]       # SupportRelation in local ids

    @property
    def stage_views(self) -> list[View]:
        """The views as the later stages see them: ground-truth labels never reach the mapper."""
        return [dataclasses.replace(v, labels=None) for v in self.views]


def per_view(vws: list[View], ids: list[int], config: Config, runner: Runner) -> PerView:
    """Step 2 on every registered view: cache hits first, the rest on the runner's per-view executor."""
    stage = view_stage(config)
    with runner.timer("per_view"):
        outs = runner.each(stage, [(v, i) for i, v in zip(ids, vws)], [f"view {v.name or i}" for i, v in zip(ids, vws)],
                           warm=_warm_view_stage(stage.settings))
    return PerView(ids, vws, [o[0] for o in outs], [o[1] for o in outs], [o[2] for o in outs])


MEMO_KEY = "tr-memo"  # the cache entry of the latest T_R's pair matches and co-visible votes (region_table.memo_entry)


def _memo_from_cache(cache) -> None:
    """A process whose T_R memo is empty (``run --resume``) starts from the newest memo entry of the run's cache."""
    from supportmap.multiview.region_table import MEMO, memo_load

    if cache.root is None or not cache.read or MEMO.items("match") or MEMO.items("covisible"):
        return
    for _, arrays, info in cache.entries(MEMO_KEY, arrays=("counts", "shapes"), keys=("match", "covisible")):
        memo_load(MEMO, arrays, info)
        return


def _memo_to_cache(cache) -> None:
    """The pair matches and co-visible votes among the views of the T_R just built, stored in the run's cache
    (one entry, replaced by each run: it holds every pair a grown sequence needs again)."""
    from supportmap.multiview.region_table import MEMO, memo_entry

    if cache.root is None or not MEMO.last_keys:
        return
    arrays, info = memo_entry(MEMO, MEMO.last_keys)
    cache.store(MEMO_KEY, arrays, info)


def _after_per_view(seq: Sequence, config: Config, runner: Runner, run: RegisteredViews, pv: PerView,
                    targets: list[Target] | None, templates: dict[Path, list[np.ndarray]], map_future) -> Results:
    """Steps 3-6 of ``run_pipeline``: T_R, fused support, orders, and the result data with map and overlays."""
    from supportmap.multiview.region_table import MEMO, region_table

    timer, tick = runner.timer, runner.tick
    ids, vws, stage_views = pv.ids, pv.views, pv.stage_views
    labels, classes, local_rels = pv.labels, pv.classes, pv.relations
    circular, pairs, warnings = run.circular, run.registered.pairs, list(run.warnings)
    # 3. region-mapping table T_R (thesis 4.3), built and unmerged; ground-truth labels never reach the mapper
    with timer("mapping"):
        m = mapping_settings(config)
        _memo_from_cache(runner.cache)
        rt = region_table(stage_views, labels, classes, local_rels, poses=[v.pose for v in vws],
                          circular=circular, split_mixed_min_views=m.split_mixed_min_views,
                          split_stacked_min_views=m.split_stacked_min_views, memo=MEMO, **m.keywords)
        _memo_to_cache(runner.cache)
        table, region_ids = _table_arrays(rt)
        # global-id images (split regions included); 16 bits as in regions/*.png, half the memory of int32
        regions = [rt.relabel(v, lab).astype(np.uint16) for v, lab in enumerate(labels)]
    tick("mapping")
    if runner.stops_after("mapping"):
        from supportmap.multiview.global_regions import global_classes

        gclass = global_classes(table, region_ids, classes)
        support = {"regions": [{"id": int(g), "class": gclass[g],
                                "views": [ids[v] for v in np.nonzero(table[:, c] > 0)[0]]}
                               for c, g in enumerate(region_ids)], "global": [], "views": [], "resolution": []}
        return _partial(seq, config, ids, vws, pairs, warnings, regions, table, region_ids, support)

    # 4. global support matrix with frequency-based conflict resolution (thesis 4.4.2)
    with timer("fusion"):
        fz = fuse(local_rels, rt, table, region_ids, classes, fusion_settings(config))
        per_view, fused, gclass = fz.per_view, fz.support, fz.classes
    tick("fusion")

    # 5. support order per target on the global graph, projected back to each view (thesis 4.5)
    with timer("order"):
        props = {g for g in region_ids if gclass[g] == StructureClass.PROP.value}
        wanted = sorted(props) if not targets else _resolve_targets(
            targets, regions, ids, stage_views, labels, set(region_ids), templates, detection_keywords(config))
        orders = [] if runner.stops_after("fusion") else _orders(fused, rt, wanted, props, ids)
    tick("order")

    # 6. outputs: objects in the world frame, fused map, overlays, report (the folder: results.write_results)
    with timer("objects"):
        from supportmap.multiview.objects import object_geometry

        objects = object_geometry(vws, regions, region_ids)
    names = display_names(seq.annotations if config.segmentation.regions == "labels" else None, table, region_ids,
                          [seq.views[i].labels for i in ids], labels)
    res = Results(
        view_names=[v.name or f"{i:06d}" for i, v in zip(ids, vws)], view_ids=ids, poses=[v.pose for v in vws],
        regions=regions, region_ids=region_ids, table=table,
        support=_support_json(table, region_ids, gclass, ids, per_view, fused, objects, names), orders=orders,
        config=config.model_dump(mode="json"), registration=pairs, warnings=warnings, names=names,
        timestamps=[v.timestamp for v in vws])
    if runner.stops_after("fusion"):
        return res
    # 5b. physics check (--verify physics, multiview/physics.py): the reconstruction simulated; relations confirmed,
    #     rejected or added; orders recomputed from the verified graph, replayed and repaired
    if config.verify.physics:
        from supportmap.multiview.physics import check_support

        with timer("physics"):
            check = check_support(vws, regions, res.support["regions"], fused, orders,
                                  lambda graph: _orders(graph, rt, wanted, props, ids), **verify_keywords(config))
        orders = res.orders = check.orders
        res.support["global"], res.support["physics"] = check.relations, check.summary()
        res.warnings.extend(check.warnings)
        res.physics_xml = check.xml   # physics.xml, written into the result folder with the rest
    if config.output.map and map_future is None:  # many views: built here, before the overlays exist
        mapper = map_stage(config)
        fused_map, wall, cpu = mapper.run(stage_views, mapper.settings)
        timer.add("map", wall, cpu)
        _attach_map(res, fused_map, stage_views, regions, timer)
    if config.output.overlays:
        from supportmap.overlays import result_overlays

        with timer("overlays"):
            drawn = [r for r in res.support["global"] if r.get("physics") != "rejected"]   # the graph's relations
            res.overlays = result_overlays([v.color for v in vws], regions, drawn, orders, ids,
                                           names, first_is_main=bool(targets), props=props,
                                           workers=config.pipeline.workers)
    if map_future is not None:
        with timer("map_wait"):
            fused_map, wall, cpu = map_future.result()
        timer.add("map", wall, cpu)
        _attach_map(res, fused_map, stage_views, regions, timer)
    return res


def _attach_map(res: Results, fused_map, views: list[View], regions: list[np.ndarray], timer) -> None:
    """The map into the result: each mesh vertex labelled with the global region the views see there."""
    from supportmap.registration.tsdf import label_map

    with timer("map_labels"):
        label_map(fused_map, views, regions)
    res.map, res.map_points, res.map_colors = fused_map, fused_map.points, fused_map.point_colors


# ---------------------------------------------------------------- inputs: views and targets

def select_views(seq: Sequence, views: list[int] | None, targets: list | None,
                 config: Config | None = None) -> list[int]:
    """The input view indices to process; bad indices and bad target specs fail before any work."""
    ids = list(range(len(seq))) if views is None else list(dict.fromkeys(int(v) for v in views))
    bad = [v for v in ids if not 0 <= v < len(seq)]
    if not ids or bad:
        raise ConfigError(f"--views: {bad or 'none'} not among the sequence's views 0..{len(seq) - 1}")
    if config is not None and config.segmentation.regions == "labels":
        missing = [seq.views[i].name or f"{i:06d}" for i in ids if seq.views[i].labels is None]
        if missing:
            where = f"{seq.root}: " if seq.root is not None else ""
            raise ConfigError(f"{where}--regions labels needs a label image for every view; "
                              f"{len(missing)} of {len(ids)} have none ({', '.join(missing[:3])}"
                              f"{', ...' if len(missing) > 3 else ''}): use --regions segment")
    for spec in targets or []:
        _check_target(spec, ids, seq, config)
    return ids


def screen_views(selected: list[View], ids: list[int]) -> tuple[list[int], list[View], list[str]]:
    """The views fit to process, their indices and warnings: NaN/inf depth set to 0, exact repeats left out."""
    out_ids, out_views, warnings = [], [], []
    seen: dict[str, str] = {}
    for i, view in zip(ids, selected):
        name = view.name or f"{i:06d}"
        bad = ~np.isfinite(view.depth)
        if bad.any():
            warnings.append(f"view {name}: {bad.mean():.0%} of the depth values are NaN or infinite (non-finite); "
                            "read as no reading")
            view = dataclasses.replace(view, depth=np.where(bad, 0.0, view.depth).astype(np.float32))
        key = content_hash(dataclasses.replace(view, labels=None, pose=None), 0, {})
        if key in seen:
            msg = f"view {name} is identical to view {seen[key]}; left out (a repeated frame would count twice)"
            warnings.append(msg)
            log.warning(msg)
            continue
        seen[key] = name
        out_ids.append(i)
        out_views.append(view)
    return out_ids, out_views, warnings


def _check_target(spec: Target, ids: list[int], seq: Sequence, config: Config | None = None) -> None:
    """Fail before any work when a target names a view, pixel or template folder that is not there."""
    if isinstance(spec, TemplateTarget):
        if not (Path(spec.folder).is_dir() and any(Path(spec.folder).glob("*.png"))):
            raise DataFormatError(spec.folder, "no template images (*.png) in the template folder")
        return
    if not isinstance(spec, PixelTarget):
        if int(spec) < 1:
            raise ConfigError(f"--target: global region ids start at 1, got {spec}")
        if config is not None and config.segmentation.regions == "labels":
            # every global region holds at least one local region, so their count bounds the ids
            bound = sum(int(np.count_nonzero(np.unique(seq.views[i].labels))) for i in ids)
            if int(spec) > bound:
                raise ConfigError(f"--target: {spec} is not a global region id: the {len(ids)} view(s) hold "
                                  f"{bound} labelled regions in all, so ids run from 1 to at most {bound}")
        return
    if spec.view not in ids:
        raise ConfigError(f"--target-pixel: view {spec.view} is not among the processed views {ids}")
    h, w = seq.views[spec.view].shape
    if not (0 <= spec.y < h and 0 <= spec.x < w):
        raise ConfigError(f"--target-pixel: ({spec.x}, {spec.y}) is outside the {w}x{h} image of view {spec.view}")


def _resolve_targets(specs: list[Target], regions: list[np.ndarray], view_ids: list[int],
                     views: list[View], labels: list[np.ndarray], known: set[int],
                     templates: dict[Path, list[np.ndarray]], detection: dict) -> list[int]:
    """Global region ids for the requested targets (id, pixel or templates, read before the run)."""
    from supportmap.multiview.global_regions import detect_global_region

    out = []
    for spec in specs:
        if isinstance(spec, PixelTarget):
            if spec.view not in view_ids:
                raise ConfigError(f"--target-pixel: view {spec.view} was left out (not registered)")
            reg = regions[view_ids.index(spec.view)]
            gid = int(reg[spec.y, spec.x])
            if gid == 0:
                raise ConfigError(f"--target-pixel: no region under pixel ({spec.x}, {spec.y}) of view {spec.view}")
            out.append(gid)
        elif isinstance(spec, TemplateTarget):
            gid = detect_global_region(templates[Path(spec.folder)], views, labels, regions, **detection)
            if gid is None:
                raise DataFormatError(spec.folder, "the template object was not found in any view")
            out.append(gid)
        else:
            if int(spec) not in known:
                raise ConfigError(f"--target: {spec} is not a global region id (known: {sorted(known)})")
            out.append(int(spec))
    return list(dict.fromkeys(out))


# ---------------------------------------------------------------- result data

def _support_json(table: np.ndarray, region_ids: list[int], gclass: dict[int, str], ids: list[int],
                  per_view: list[list[SupportRelation]], fused, objects: dict | None = None,
                  names: dict[int, str] | None = None) -> dict:
    """support.json: regions (with where each is in the world), fused relations with f_o, per-view relations
    (global ids), resolution log."""
    objects, names = objects or {}, names or {}

    def region(c: int, g: int) -> dict:
        out = {"id": int(g), "class": gclass[g], "views": [ids[v] for v in np.nonzero(table[:, c] > 0)[0]]}
        if g in objects:
            out.update(objects[g].as_dict())
        if g in names:
            out["name"] = names[g]
        return out

    return {
        "regions": [region(c, g) for c, g in enumerate(region_ids)],
        "global": [{k: d[k] for k in ("supported", "supporter", "type", "frequency")}
                   for d in (r.as_dict() for r in fused.relations)],
        "views": [{"view": i, "relations": _relations_json(r)} for i, r in zip(ids, per_view)],
        "resolution": fused.log,
    }


def _per_view_steps(projected: list[dict], ids: list[int]) -> list[dict]:
    """The projection's per-view steps with view positions turned into input view indices."""
    return [{"view": ids[int(pv["view"])],
             "steps": [{"region": int(s["region"]), "visible": bool(s["visible"])} for s in pv["steps"]]}
            for pv in projected]
