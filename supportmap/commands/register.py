"""`supportmap register`: the registration stage alone, writing poses.txt, trajectory_tum.txt, map.ply and registration.json."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _load(path: Path, frames: dict | None = None):
    """The sequence at ``path`` in any supported format; ``frames`` (start, stride, max_views) picks frames."""
    from supportmap.datasets import load_sequence

    return load_sequence(path, **(frames or {}))


def gravity_overrides(gravity: str | None, camera_pose: Path | None) -> dict:
    """The registration overrides of ``--gravity GX,GY,GZ`` and ``--camera-pose FILE`` (empty when neither)."""
    from supportmap.datasets.errors import ConfigError

    out: dict = {}
    if gravity is not None:
        try:
            vec = [float(p) for p in gravity.split(",")]
        except ValueError:
            vec = []
        if len(vec) != 3:
            raise ConfigError(f"--gravity: expected the down vector as GX,GY,GZ (camera coordinates), got {gravity!r}")
        out["gravity_vector"] = vec
    if camera_pose is not None:
        if not Path(camera_pose).is_file():
            raise ConfigError(f"--camera-pose {camera_pose}: file does not exist")
        out["camera_pose"] = str(Path(camera_pose).resolve())
    return out


def start_early_features(views, config) -> None:
    """Begin the SIFT of ``views`` on a background thread (``features.start_features``) with the settings
    registration will use, when it will use them: it runs while registration's imports hold the main thread."""
    from supportmap.registration.settings import RegistrationSettings as Settings, sift_keywords
    from supportmap.stages import registration_settings

    settings = registration_settings(config)
    if settings.use_given_poses or settings.backend == "colmap" or not isinstance(views, list):
        return
    from supportmap.registration.features import start_features

    start_features(views, **sift_keywords(Settings.from_keywords(backend=settings.backend, **settings.keywords)))


def run_register(seq_path: Path, out: Path, backend: str | None = None, config: Path | None = None,
                 gravity: str | None = None, camera_pose: Path | None = None, frames: dict | None = None,
                 rerun: Path | None = None, resume: bool = False) -> dict:
    """Register a sequence and write poses.txt, map.ply and registration.json into ``out`` (atomically).

    The registration stage of ``supportmap run`` on the same Runner: the same screening, the same cache
    (``--resume`` reuses a registration of the same views and settings) and ``pipeline.use_given_poses``.
    """
    from supportmap.commands.pipeline_cmd import cache_dir_for
    from supportmap.config import load_config
    from supportmap.datasets.atomic import RESULT, check_output
    from supportmap.pipeline import register
    from supportmap.stages import Runner
    from supportmap.startup import skip_open3d_plotly

    skip_open3d_plotly()   # before registration imports open3d: its plotly drawing (dash) is ~0.4 s of start-up
    check_output(out, RESULT, inputs=[seq_path])
    if rerun is not None:
        from supportmap.datasets.atomic import check_output_file
        from supportmap.viz import require_rerun

        check_output_file(rerun, inputs=[seq_path], option="--rerun")
        require_rerun()   # a missing rerun-sdk is said before any work
    overrides = {"registration": {"backend": backend}} if backend else {}
    if gravity is not None or camera_pose is not None:
        overrides.setdefault("registration", {}).update(gravity_overrides(gravity, camera_pose))
    cfg = load_config(config, **overrides)
    seq = _load(seq_path, frames)
    if not resume:   # a resumed registration may need no features at all
        start_early_features(seq.views, cfg)
    try:
        runner = Runner.for_config(cfg, cache_dir_for(out), resume=resume, until="registration")
        run = register(seq, cfg, runner)
    finally:
        from supportmap.registration.features import drop_early_features

        drop_early_features()
    report, fused = write_registration(out, run, cfg)
    if rerun is not None:
        write_register_recording(rerun, run.screened_views, run.registered.poses, fused)
    return report


def write_registration(out: Path, run, config) -> tuple[dict, object]:
    """The folder of a registration (``supportmap register``, ``supportmap run --until registration``), replaced
    atomically: poses.txt, trajectory_tum.txt, map.ply (TSDF mesh), map_points.ply, registration.json and
    config.yaml. Returns the report written as registration.json and the map (registration/tsdf.py FusedMap).

    ``run`` is :func:`supportmap.pipeline.register`'s RegisteredViews.
    """
    from supportmap.config import dump_config
    from supportmap.datasets.atomic import atomic_folder
    from supportmap.datasets.native import write_poses
    from supportmap.registration.tsdf import FusedMap, build_map
    from supportmap.results import printable_data, write_fused_map, write_trajectories
    from supportmap.stages import map_settings

    poses = run.registered.poses
    with atomic_folder(out) as tmp:
        write_poses(tmp / "poses.txt", dict(zip(run.screened_ids, poses)))
        write_trajectories(tmp, poses, run.screened_ids, [v.timestamp for v in run.screened_views],
                           redwood_log=config.output.redwood_log)
        # the map as the pipeline builds it (empty when output.map is off); no regions yet, so region 0
        fused = (build_map(run.views, [v.pose for v in run.views], **map_settings(config)) if config.output.map
                 else FusedMap.empty())
        write_fused_map(tmp, fused)
        report = dict(run.registered.report)
        report["views"] = [v.name for v in run.screened_views]
        (tmp / "registration.json").write_text(json.dumps(printable_data(report), indent=1) + "\n")
        dump_config(config, tmp / "config.yaml")
    return report, fused


def write_register_recording(path: Path, views: list, poses: list, fused) -> Path:
    """A rerun recording of a registration: the map's points and every registered camera with its images."""
    import numpy as np

    from supportmap.results import Results
    from supportmap.viz import write_recording

    res = Results(view_names=[v.name or f"{i:06d}" for i, v in enumerate(views)], poses=list(poses), regions=[],
                  region_ids=[], table=np.zeros((len(views), 0), np.int64), support={}, orders=[],
                  map_points=fused.points, map_colors=fused.point_colors)
    return write_recording(path, res, list(views))


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def register(
        seq: Path = typer.Argument(..., help="Sequence folder (native, 7-Scenes, TUM, ...)."),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder for poses.txt, map.ply, registration.json."),
        backend: str = typer.Option(None, "--backend", help="sift-icp (default), kiss-icp or colmap."),
        config: Path = typer.Option(None, "--config", help="YAML config file (registration section)."),
        gravity: str = typer.Option(None, "--gravity", help="GX,GY,GZ: the gravity (down) vector in camera "
                                    "coordinates of view 0, for views whose support plane cannot be found."),
        camera_pose: Path = typer.Option(None, "--camera-pose", help="Text file with a 4x4 camera-to-world pose "
                                         "of view 0 in a +z-up frame (instead of --gravity)."),
        start: int = typer.Option(0, "--start", help="First frame of the input to use (long captures)."),
        stride: int = typer.Option(1, "--stride", help="Every N-th frame from --start on."),
        max_views: int = typer.Option(None, "--max-views", help="At most N frames (after --stride)."),
        rerun: Path = typer.Option(None, "--rerun", help="Also write a rerun recording (.rrd) of the map and the "
                                   "cameras with their images (needs supportmap[viz])."),
        resume: bool = typer.Option(False, "--resume", help="Reuse a finished registration of the same views and "
                                    "settings from the cache of OUT (the one `supportmap run` keeps)."),
    ) -> None:
        """Register every view into one gravity-aligned frame."""
        report = run_register(seq, out, backend, config, gravity, camera_pose,
                              {"start": start, "stride": stride, "max_views": max_views}, rerun, resume)
        n_pairs = len(report["pairs"])
        typer.echo(f"registered {len(report['views']) - len(report['failed_views'])}/{len(report['views'])} views "
                   f"({n_pairs - len(report['failed_pairs'])}/{n_pairs} pairs) in {report['seconds']['total']:.2f} s "
                   f"-> {out}")
        for w in report["warnings"]:
            typer.secho(f"warning: {w}", err=True, fg="yellow")
