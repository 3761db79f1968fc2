"""The pipeline's stages and the one runner that runs them (docs/stages.md, "Stages and the runner").

A :class:`Stage` is a name, the settings it was built with (a frozen dataclass made from the config by
a factory below that names every keyword), a ``run`` function over plain data, and, when its output is
worth keeping for ``--resume``, how to key, save and load that output. The :class:`Runner` owns what
every stage shares: the cache (``Cache``: npz + json, checksummed, never pickle), the timings
(``Timer``), the progress ticks, the per-view executor (serial, threads or processes) and where to stop
(``until``). ``supportmap run``, ``supportmap register``, ``supportmap eval``, the benches and
``--resume`` all go through ``supportmap.pipeline``'s stages on one Runner.

Settings factories: ``registration_settings``, ``view_settings``, ``mapping_settings``,
``fusion_settings``, ``detection_keywords``, ``map_settings``, ``verify_keywords``. Each names every
keyword of the stage function it feeds, so a renamed parameter fails loudly (TypeError, or
tests/test_stages.py for functions that take ``**params``) instead of silently dropping a setting.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Generic, Iterator, TypeVar

import numpy as np

from supportmap.config import Config
from supportmap.datasets.errors import ConfigError

log = logging.getLogger(__name__)

Progress = Callable[[str], None]
Out = TypeVar("Out")

# the stages of run_pipeline in order (thesis Fig. 4.2)
STAGES = ("registration", "per_view", "mapping", "fusion", "order")
# where ``--until`` may stop: after these a result holds something whole (poses; regions and T_R; relations)
UNTIL = ("registration", "mapping", "fusion", "order")


# ---------------------------------------------------------------- timing and caching

class Timer:
    """Seconds per stage, accumulated: wall time and process CPU (all threads) while the stage ran."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t, time.process_time() - c)

    def add(self, stage: str, seconds: float, cpu: float) -> None:
        """Record a stage timed elsewhere (on a background thread)."""
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds
        self.cpu[stage] = self.cpu.get(stage, 0.0) + cpu


_PACKAGES = ("supportmap", "supportmap.registration", "supportmap.inference", "supportmap.multiview",
             "supportmap.datasets")
_CODE: list[str] = []


def code_digest() -> str:
    """A digest of supportmap's own code and shipped models (every .py, .npz and .json file of its packages),
    computed once per process: a cache entry written by other code is a miss, so an upgraded or edited
    supportmap never reuses outputs the old code computed (a key holds inputs and settings, not the code)."""
    if not _CODE:
        import importlib.util

        h = hashlib.sha256()
        for name in _PACKAGES:
            spec = importlib.util.find_spec(name)
            for root in (spec.submodule_search_locations or []) if spec else []:
                root = Path(root)
                files = [f for ext in ("py", "npz", "json") for f in root.rglob(f"*.{ext}")
                         if "__pycache__" not in f.parts]
                for f in sorted(files):
                    h.update(f"{name}/{f.relative_to(root).as_posix()}\0".encode())
                    h.update(f.read_bytes())
        _CODE.append(h.hexdigest()[:16])
    return _CODE[0]


class Cache:
    """Stage outputs as ``<key>.npz`` (arrays) + ``<key>.json`` (plain data); never pickle.

    The json holds the entry's plain data beside a sha256 of the npz bytes and of its own data, so a
    truncated, altered or half-written entry fails its checksum and is a miss (recomputed and replaced),
    with a warning naming the file; ``warnings`` collects those for the run's Results. It also holds
    ``code_digest()``: an entry written by other code (another version of supportmap, or an edited one)
    is a quiet miss, recomputed and replaced.
    """

    FORMAT = 2  # entries written before checksums (format 1) are misses

    class StaleEntry(Exception):
        """A cache entry written by other code (a miss, without a warning)."""

    class EntryError(Exception):
        """A cache entry that cannot be used (it becomes a miss)."""

        def __init__(self, path: Path, problem: str) -> None:
            super().__init__(f"{path}: {problem}")
            self.path, self.problem = path, problem

    def __init__(self, root: str | Path | None, read: bool = True) -> None:
        self.root = None if root is None else Path(root)
        self.read = read
        self.hits = 0
        self.misses = 0
        self.stale = 0   # misses whose entry was written by other code
        self.warnings: list[str] = []   # the folder is made by the first store: a run refused early leaves none

    def load(self, key: str, arrays: tuple[str, ...] = (), keys: tuple[str, ...] = ()
             ) -> tuple[dict[str, np.ndarray], dict] | None:
        """The cached (arrays, info) for ``key``, or None (counted as a miss).

        An entry that is missing, corrupt, fails its checksum or lacks one of the required ``arrays``
        or info ``keys`` is a miss; all but a missing one are also warned about, naming the file.
        """
        if self.root is not None and self.read:
            npz, js = self.root / f"{key}.npz", self.root / f"{key}.json"
            if npz.is_file() != js.is_file():   # a store interrupted between its two files
                self._warn(js if npz.is_file() else npz, "missing: incomplete entry")
            elif npz.is_file():
                try:
                    entry = Cache._read_entry(npz, js, arrays, keys)
                except Cache.StaleEntry:
                    self.stale += 1
                except Cache.EntryError as exc:
                    self._warn(exc.path, exc.problem)
                except Exception as exc:  # noqa: BLE001 - whatever a damaged file raises, the entry is a miss
                    self._warn(npz, f"unreadable ({type(exc).__name__}: {exc})")
                else:
                    self.hits += 1
                    return entry
        self.misses += 1
        return None

    def entries(self, prefix: str, arrays: tuple[str, ...] = (), keys: tuple[str, ...] = ()
                ) -> Iterator[tuple[str, dict[str, np.ndarray], dict]]:
        """(key, arrays, info) of every readable, checked entry whose key starts with ``prefix`` (newest first);
        not counted as hits or misses, damaged entries skipped without a warning (a lookup for a subset of a
        run's inputs, supportmap/incremental.py)."""
        if self.root is None or not self.read or not self.root.is_dir():
            return
        found = sorted(self.root.glob(f"{prefix}*.json"), key=lambda p: p.stat().st_mtime, reverse=True)
        for js in found:
            npz = js.with_suffix(".npz")
            if not npz.is_file():
                continue
            try:
                got, info = Cache._read_entry(npz, js, arrays, keys)
            except Exception:  # noqa: BLE001 - a damaged entry is no candidate; load() warns when it is asked for
                continue
            yield js.stem, got, info

    @staticmethod
    def _read_entry(npz: Path, js: Path, arrays: tuple[str, ...], keys: tuple[str, ...]
                    ) -> tuple[dict[str, np.ndarray], dict]:
        """An entry's (arrays, info), checked; raises EntryError naming the file at fault."""
        try:
            meta = json.loads(js.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            raise Cache.EntryError(js, f"not valid JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != Cache.FORMAT or not isinstance(meta.get("info"), dict):
            raise Cache.EntryError(js, "not a cache entry of this version")
        if meta.get("code") != code_digest():
            raise Cache.StaleEntry(js)
        info = meta["info"]
        if meta.get("info_sha256") != Cache._info_digest(info):
            raise Cache.EntryError(js, "checksum mismatch (the entry was altered)")
        data = npz.read_bytes()
        if meta.get("npz_sha256") != hashlib.sha256(data).hexdigest():
            raise Cache.EntryError(npz, "checksum mismatch (truncated or altered)")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as f:
                out = {k: f[k] for k in f.files}
        except Exception as exc:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, ...
            raise Cache.EntryError(npz, f"unreadable ({type(exc).__name__}: {exc})") from None
        missing = [f"array {a!r}" for a in arrays if a not in out] + [f"key {k!r}" for k in keys if k not in info]
        if missing:
            raise Cache.EntryError(js, f"incomplete entry (no {', '.join(missing)})")
        return out, info

    @staticmethod
    def _info_digest(info: dict) -> str:
        """sha256 of an entry's plain data in canonical JSON (sorted keys, as read back)."""
        return hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()

    def _warn(self, path: Path, problem: str) -> None:
        message = f"cache entry {path}: {problem}; recomputed"
        log.warning("%s", message)
        self.warnings.append(message)

    def store(self, key: str, arrays: dict[str, np.ndarray], info: dict) -> None:
        """Write an entry atomically (json last, so a crash never leaves a readable half entry)."""
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **arrays)   # uncompressed: 8x cheaper than savez_compressed, entries stay small
        data = buf.getvalue()
        info = json.loads(json.dumps(info))  # as it will read back (int keys become strings), for the checksum
        meta = {"format": Cache.FORMAT, "npz_sha256": hashlib.sha256(data).hexdigest(),
                "info_sha256": Cache._info_digest(info), "code": code_digest(), "info": info}
        tmp = self.root / f".{key}.{os.getpid()}.{threading.get_ident()}.npz"
        tmp.write_bytes(data)
        os.replace(tmp, self.root / f"{key}.npz")
        tmpj = self.root / f".{key}.{os.getpid()}.{threading.get_ident()}.json"
        tmpj.write_text(json.dumps(meta), encoding="utf-8")
        os.replace(tmpj, self.root / f"{key}.json")


# ---------------------------------------------------------------- the stage interface

@dataclasses.dataclass(frozen=True)
class Saved(Generic[Out]):
    """Where a stage's output is kept: its cache key from the stage's inputs, and how it is written and read.

    ``save(out) -> (arrays, info)``, ``load(arrays, info) -> out``; ``arrays`` and ``keys`` name what an
    entry must hold to be used (else it is a miss).
    """

    key: Callable[..., str]
    save: Callable[[Out], tuple[dict[str, np.ndarray], dict]]
    load: Callable[[dict[str, np.ndarray], dict], Out]
    arrays: tuple[str, ...] = ()
    keys: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Stage(Generic[Out]):
    """One step of the pipeline: ``run(*inputs, settings)`` over plain data, optionally cached (``saved``).

    ``run`` is a module-level function so that the process executor can send it to its workers.
    """

    name: str
    run: Callable[..., Out]
    settings: Any
    saved: Saved[Out] | None = None


class Runner:
    """Runs stages: caching, timing, progress ticks, the per-item executor and where to stop.

    ``workers`` and ``mode`` (serial | threads | processes) are ``pipeline.workers`` and
    ``pipeline.per_view_workers``; ``until`` is the last stage to run (None = all of them).
    """

    def __init__(self, cache_dir: str | Path | None = None, resume: bool = True, progress: Progress | None = None,
                 workers: int = 2, mode: str = "threads", until: str | None = None) -> None:
        if until is not None and until not in UNTIL:
            raise ConfigError(f"--until: expected one of {', '.join(UNTIL)}, got {until!r}")
        self.cache = Cache(cache_dir, read=resume)
        self.timer = Timer()
        self.tick: Progress = progress or (lambda label: None)
        self.workers, self.mode, self.until = int(workers), mode, until

    @classmethod
    def for_config(cls, config: Config, cache_dir: str | Path | None = None, resume: bool = True,
                   progress: Progress | None = None, until: str | None = None) -> "Runner":
        """The runner of a run with ``config``'s executor settings."""
        return cls(cache_dir, resume, progress, config.pipeline.workers, config.pipeline.per_view_workers, until)

    def stops_after(self, name: str) -> bool:
        """Whether ``until`` ends the run after stage ``name`` (``until="order"`` is the whole run)."""
        return self.until is not None and self.until != "order" and STAGES.index(self.until) <= STAGES.index(name)

    def __call__(self, stage: Stage[Out], *inputs: Any, timing: str | None = None) -> Out:
        """``stage.run(*inputs, stage.settings)``, timed under ``timing`` (default its name), from the cache when
        kept there."""
        with self.timer(timing or stage.name):
            return self.run(stage, *inputs)

    def run(self, stage: Stage[Out], *inputs: Any) -> Out:
        """``stage.run(*inputs, stage.settings)`` untimed, from the cache when kept there (stored when computed)."""
        saved = stage.saved
        if saved is None:
            return stage.run(*inputs, stage.settings)
        key = saved.key(*inputs, stage.settings)
        hit = self.cache.load(key, saved.arrays, saved.keys)
        if hit is not None:
            return saved.load(*hit)
        out = stage.run(*inputs, stage.settings)
        self.cache.store(key, *saved.save(out))
        return out

    def each(self, stage: Stage[Out], items: list[tuple], labels: list[str], warm: Callable[[], None] | None = None
             ) -> list[Out]:
        """``stage`` on every item (a tuple of inputs): cache hits first, the rest on the executor.

        Items are independent and results are collected in item order, so the outcome does not depend on
        the mode. Finished items are cached as they finish (an interrupt keeps them, for ``--resume``);
        one progress tick per item, labelled by ``labels``. ``warm`` imports what the items need once, before
        worker threads start calling it.
        """
        saved = stage.saved
        keys = [saved.key(*it, stage.settings) for it in items] if saved else [None] * len(items)
        outs: list = [None] * len(items)
        if saved is not None:
            for k, key in enumerate(keys):
                hit = self.cache.load(key, saved.arrays, saved.keys)
                outs[k] = None if hit is None else saved.load(*hit)
        todo = [k for k in range(len(items)) if outs[k] is None]
        workers = min(self.workers, len(todo))
        threaded = self.mode == "threads" and workers > 1

        def keep(k: int, out) -> None:
            if saved is not None:
                self.cache.store(keys[k], *saved.save(out))

        pool = None
        if self.mode == "serial" or workers <= 1:
            results: Iterator = (stage.run(*items[k], stage.settings) for k in todo)
        elif threaded:
            if warm is not None:
                warm()

            def job(k: int):
                out = stage.run(*items[k], stage.settings)
                keep(k, out)    # as soon as it is done: an interrupt keeps it
                return out

            pool = ThreadPoolExecutor(workers, thread_name_prefix=stage.name)
            results = pool.map(job, todo)
        else:
            from concurrent.futures import ProcessPoolExecutor
            from multiprocessing import get_context

            # spawn, not fork: forking a process whose OpenMP/Open3D threads are running is unsafe
            pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
            results = pool.map(stage.run, *zip(*[items[k] for k in todo]), [stage.settings] * len(todo))
        try:
            for k in range(len(items)):
                if outs[k] is None:
                    outs[k] = next(results)
                    if not threaded:
                        keep(k, outs[k])
                self.tick(labels[k])
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        return outs


# ---------------------------------------------------------------- settings, from the config

@dataclasses.dataclass(frozen=True)
class RegistrationSettings:
    """``register_sequence(views, circular, backend, **keywords)``; or the sequence's own poses."""

    backend: str
    keywords: dict
    use_given_poses: bool = False


def registration_settings(config: Config) -> RegistrationSettings:
    """Registration's settings: every keyword of register_sequence named (pipeline.workers and the run's seed too)."""
    r = config.registration
    keywords = dict(
        voxel_size=r.voxel_size, sift_features=r.sift_features, sift_scale=r.sift_scale, ratio_test=r.ratio_test,
        relaxed_ratio_test=r.relaxed_ratio_test, ransac_iterations=r.ransac_iterations,
        ransac_threshold=r.ransac_threshold, min_inliers=r.min_inliers, min_fitness=r.min_fitness,
        max_violation=r.max_violation, colored_icp=r.colored_icp, cloud_stride=r.cloud_stride,
        icp_points=r.icp_points, max_depth=r.max_depth, icp_stages=tuple(r.icp_stages), extra_edges=r.extra_edges,
        overlap_edges=r.overlap_edges, min_overlap=r.min_overlap, global_fallback=r.global_fallback,
        colmap_fallback=r.colmap_fallback, gravity=r.gravity, gravity_voxel_size=r.gravity_voxel_size,
        overlap_bridges=r.overlap_bridges, colour_factor=r.colour_factor, check_intrinsics=r.check_intrinsics,
        workers=config.pipeline.workers, ransac_models=r.ransac_models, photometric=r.photometric,
        photometric_solver=r.photometric_solver, wide_angle_deg=r.wide_angle_deg, min_view_points=r.min_view_points,
        min_confirming_matches=r.min_confirming_matches, icp_iterations=r.icp_iterations,
        overlap_iterations=r.overlap_iterations, icp_solver=r.icp_solver, icp_tolerance=tuple(r.icp_tolerance),
        gravity_vector=None if r.gravity_vector is None else tuple(r.gravity_vector), camera_pose=r.camera_pose,
        levelled_views=r.levelled_views, wide_refine_deg=r.wide_refine_deg, seed=config.seed)
    return RegistrationSettings(r.backend, keywords, config.pipeline.use_given_poses)


@dataclasses.dataclass(frozen=True)
class ViewSettings:
    """The per-view stage: local regions (ground-truth labels or segment_view) and infer_view_support."""

    regions: str                  # "segment" | "labels"
    seed: int
    min_region_pixels: int
    merge: bool
    merge_model: str | None
    segment: dict                 # segment_view's keywords (without view, up, model)
    method: str
    models: str | None
    max_points: int
    rule_thresholds: dict         # rules_support's keywords (inference.rules)
    geometry: dict                # the region geometry's keywords of infer_view_support (compute_regions)
    key: dict                     # what the cache key of a view's outputs hashes besides its content


def view_settings(config: Config) -> ViewSettings:
    """The per-view stage's settings: segmentation's keywords, inference's, Procedure 2's thresholds."""
    seg, inf = config.segmentation, config.inference
    return ViewSettings(
        regions=seg.regions, seed=config.seed, min_region_pixels=seg.min_region_pixels, merge=seg.merge,
        merge_model=seg.merge_model, segment={**seg.segment_kwargs(), "seed": config.seed}, method=inf.method,
        models=inf.models, max_points=inf.max_points, rule_thresholds=inf.rules.model_dump(),
        geometry=dict(boundary_px=inf.boundary_px, band_px=inf.band_px, baseline_tol=inf.baseline_tol,
                      region_min_pixels=inf.region_min_pixels),
        key={"segmentation": seg.model_dump(exclude={"cross_view", "cross_view_cut"}), "seed": config.seed, "inference": inf.model_dump()})


@dataclasses.dataclass(frozen=True)
class MappingSettings:
    """The region table: build_region_table's keywords and the unmerge steps' view counts (0 = off)."""

    keywords: dict
    split_mixed_min_views: int
    split_stacked_min_views: int


def mapping_settings(config: Config) -> MappingSettings:
    """Region mapping's settings: every keyword of build_region_table named (pipeline.workers, the run's seed)."""
    m = config.mapping
    keywords = dict(
        evidence=m.evidence, nonadjacent=m.nonadjacent, min_overlap=m.min_overlap, max_gap=m.max_gap,
        voxel_size=m.voxel_size, min_matches=m.min_matches, min_points=m.min_points, min_share=m.min_share,
        depth_tolerance=m.depth_tolerance, split_share=m.split_share, search=m.search, ratio=m.ratio,
        inlier_threshold=m.inlier_threshold, behind=m.behind, seed=config.seed,
        orphan_gap=m.orphan_gap, covisible=m.covisible, covisible_points=m.covisible_points,
        workers=config.pipeline.workers)
    return MappingSettings(keywords, config.fusion.split_mixed_min_views, config.fusion.split_stacked_min_views)


def fusion_settings(config: Config) -> dict:
    """fuse_support's keywords (besides the relations, known ids and visibility)."""
    f = config.fusion
    return dict(margin=f.partial_support_margin, min_share=f.min_covisible_share, keep_share=f.rival_keep_share,
                side_factor=f.side_share_factor, min_views=f.min_covisible_views)


def detection_keywords(config: Config) -> dict:
    """detect_target's keywords (template targets)."""
    d = config.detection
    return dict(th_contri=d.th_contri, th_inliers=d.th_inliers, th_distance=d.th_distance, ratio=d.ratio,
                geometry=d.geometry, ransac_px=d.ransac_px, contrast=d.contrast, upscale=d.upscale,
                min_cover=d.min_cover, colour=d.colour, th_colour=d.th_colour, seed=config.seed)


def map_settings(config: Config) -> dict:
    """build_map's keywords (registration/tsdf.py: the map.ply mesh and the map_points.ply cloud)."""
    o = config.output
    return dict(voxel_size=o.mesh_voxel_size, trunc_voxels=o.mesh_trunc_voxels, depth_max=o.mesh_max_depth,
                weight_threshold=o.mesh_weight_threshold, points_from=o.map_points_from,
                points_voxel_size=config.registration.map_voxel_size, points_stride=o.map_stride, points_max_depth=o.map_max_depth, points_max_points=o.map_max_points)


def verify_keywords(config: Config) -> dict:
    """check_support's keywords (--verify physics)."""
    v = config.verify
    return dict(density=v.density, friction=v.friction, settle_seconds=v.settle_seconds,
                test_seconds=v.test_seconds, move_tol=v.move_tol, turn_tol_deg=v.turn_tol_deg,
                max_adjust=v.max_adjust, rest_turn_deg=v.rest_turn_deg, keep_frequency=v.keep_frequency,
                timestep=v.timestep, robust=v.robust, resettle=v.resettle, resettle_turn_deg=v.resettle_turn_deg,
                join_fragments=v.join_fragments)
