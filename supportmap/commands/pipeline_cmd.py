"""`supportmap run` and `supportmap demo`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from supportmap.commands.common import progress_bar, state
from supportmap.datasets.errors import ConfigError

if TYPE_CHECKING:
    from supportmap.config import Config


def cache_dir_for(out: Path) -> Path:
    """The per-view cache of a result folder: a hidden sibling, so replacing OUT never loses it."""
    out = Path(out)
    return out.parent / f".{out.name}.cache"


def parse_views(text: str | None) -> list[int] | None:
    """'0,3,5' -> [0, 3, 5]; ranges like '0-4' are allowed."""
    if not text:
        return None
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                out += list(range(int(a), int(b) + 1))
            elif part:
                out.append(int(part))
    except ValueError:
        raise ConfigError(f"--views: expected view indices like 0,3,5 or 0-4, got {text!r}") from None
    return out


def parse_targets(target: int | None, pixel: str | None, template: Path | None) -> list | None:
    """The one target option given, as pipeline target specs."""
    from supportmap.pipeline import PixelTarget, TemplateTarget

    given = [x for x in (target, pixel, template) if x is not None]
    if len(given) > 1:
        raise ConfigError("give at most one of --target, --target-pixel and --target-template")
    if target is not None:
        return [int(target)]
    if pixel is not None:
        try:
            v, x, y = (int(p) for p in pixel.split(","))
        except ValueError:
            raise ConfigError(f"--target-pixel: expected VIEW,X,Y, got {pixel!r}") from None
        return [PixelTarget(v, x, y)]
    if template is not None:
        return [TemplateTarget(Path(template))]
    return None


def run_and_write(seq_path: Path, out: Path, config: "Config", targets: list | None = None,
                  views: list[int] | None = None, resume: bool = False, fmt: str | None = None,
                  as_json: bool = False, frames: dict | None = None, rerun: Path | None = None,
                  until: str | None = None) -> Path:
    """Load, run, write atomically; an interrupt leaves an earlier OUT untouched. Returns OUT.

    ``frames`` (start, stride, max_views) picks the input's frames; only ``views`` of them are decoded.
    ``until`` stops after that stage (supportmap.stages.UNTIL): after registration OUT is what
    ``supportmap register`` writes, after mapping or fusion a result folder without orders.
    """
    import time

    from supportmap.datasets.registry import load_sequence
    from supportmap.pipeline import n_steps, run_pipeline
    from supportmap.startup import prewarm
    from supportmap.datasets.atomic import interrupt_guard
    from supportmap.results import write_results

    from supportmap.datasets.atomic import RESULT, check_output

    check_output(out, RESULT, inputs=[seq_path])
    if until is not None:
        from supportmap.stages import UNTIL

        if until not in UNTIL:
            raise ConfigError(f"--until: expected one of {', '.join(UNTIL)}, got {until!r}")
        if rerun is not None and until != "order":
            raise ConfigError("--rerun records a whole run: leave out --until")
    if rerun is not None:
        from supportmap.datasets.atomic import check_output_file
        from supportmap.viz import require_rerun

        check_output_file(rerun, inputs=[seq_path], option="--rerun")
        require_rerun()   # a missing rerun-sdk is said before any work
    existed = Path(out).exists()
    try:
        with interrupt_guard():
            prewarm(config)   # the stages import while the images decode
            seq = load_sequence(seq_path, fmt, views=views, **(frames or {}))
            n = len(seq) if views is None else len(views)
            cache = cache_dir_for(out)
            if until == "registration":   # the folder `supportmap register` writes, by the same stage
                from supportmap.commands.register import write_registration
                from supportmap.pipeline import register
                from supportmap.stages import Runner

                with progress_bar(f"supportmap run {seq_path} --until registration", n + 1) as advance:
                    run = register(seq, config, Runner.for_config(config, cache, resume, lambda label: advance(),
                                                                  until), views, targets)
                report, _ = write_registration(out, run, config)
                typer.echo(f"registered {len(run.ids)}/{len(run.screened_ids)} views -> {out}")
                for w in run.warnings:
                    typer.secho(f"warning: {w}", err=True, fg="yellow")
                return Path(out)
            with progress_bar(f"supportmap run {seq_path}", n_steps(n)) as advance:
                res = run_pipeline(seq, config, targets=targets, views=views, progress=lambda label: advance(),
                                   cache_dir=cache, resume=resume, until=until)
            res.timestamps = [seq.views[i].timestamp for i in res.view_ids]   # trajectory_tum.txt
            t = time.perf_counter()
            write_results(out, res)
            if rerun is not None:
                from supportmap.viz import write_recording

                write_recording(rerun, res, [seq.views[i] for i in res.view_ids],
                                target=res.orders[0]["target"] if targets and res.orders else None)
    except KeyboardInterrupt:
        where = f"the earlier {out} is untouched" if existed else f"nothing was written to {out}"
        typer.secho(f"interrupted: {where}; finished views are cached in {cache_dir_for(out)} "
                    f"(rerun with --resume)", err=True, fg="red")
        raise SystemExit(130) from None  # typer.Exit would be swallowed by cli.main's non-standalone mode
    if until not in (None, "order"):   # no orders to answer with
        typer.echo(f"stopped after {until}: {len(res.view_ids)} views, {len(res.region_ids)} regions, "
                   f"{len(res.support['global'])} support relations -> {out}")
        for w in res.warnings:
            typer.secho(f"warning: {w}", err=True, fg="yellow")
        return Path(out)
    show_answer(res, out, targets is not None, as_json, time.perf_counter() - t)
    return Path(out)


def show_answer(res, out: Path, asked: bool, as_json: bool = False, write_seconds: float = 0.0) -> None:
    """Print what the run found: warnings first (stderr), then the answer per target, then where the result is.

    With ``as_json`` stdout holds one JSON document and nothing else: ``{"result", "warnings", "targets"}``.
    """
    import json

    from supportmap.answer import answer, format_answer
    from supportmap.results import printable

    items = answer(res)
    for w in res.warnings:
        typer.secho(f"warning: {printable(w)}", fg="yellow", err=True)
    for it in items if asked else []:
        if "warning" in it:
            typer.secho(f"warning: {it['warning']}", fg="yellow", err=True)
    if as_json:
        typer.echo(json.dumps({"result": printable(out), "warnings": [printable(w) for w in res.warnings],
                               "targets": items}, indent=1))
        return
    if not state.quiet:
        typer.echo(f"{len(res.view_ids)} views, {len(res.region_ids)} regions, "
                   f"{len(res.support['global'])} support relations, {len(res.orders)} orders; "
                   f"cache {res.cache['hits']} hits / {res.cache['misses']} misses; "
                   f"{res.timings.get('total', 0.0):.2f} s + {write_seconds:.2f} s writing")
    if asked:
        typer.echo(format_answer(items))
    else:
        blocked = [it for it in items if it["remove"]]
        typer.echo(f"{len(items)} props, {len(blocked)} with something to remove first"
                   + (":" if blocked else "; pick one with --target ID (ids in support.json)"))
        for it in blocked[:20]:
            t = it["target"]
            name = f' "{t["name"]}"' if t.get("name") else ""
            typer.echo(f"  {t['id']}{name}: remove {', '.join(str(o['id']) for o in it['remove'])}")
        if len(blocked) > 20:
            typer.echo(f"  ... {len(blocked) - 20} more in order.json")
    typer.echo(f"report: {Path(out) / 'report.html'}" if (Path(out) / "report.html").is_file()
               else f"results: {out}")


def run_each_and_write(seq_path: Path, out: Path, config: "Config", views: list[int] | None = None,
                       fmt: str | None = None, frames: dict | None = None) -> Path:
    """Each view of ``seq_path`` as its own single-view run, written as ``out/<view name>/`` (one result folder
    per view, all replaced together atomically): for a folder of unrelated single-view captures."""
    from supportmap.datasets.atomic import RESULTS, atomic_folder, check_output, interrupt_guard
    from supportmap.datasets.registry import load_sequence
    from supportmap.pipeline import n_steps, run_pipeline
    from supportmap.results import write_results
    from supportmap.startup import prewarm

    check_output(out, RESULTS, inputs=[seq_path])
    existed = Path(out).exists()
    try:
        with interrupt_guard():
            prewarm(config)
            seq = load_sequence(seq_path, fmt, views=views, **(frames or {}))
            ids = list(range(len(seq))) if views is None else views
            bad = [v for v in ids if not 0 <= v < len(seq)]
            if bad:
                raise ConfigError(f"--views: {bad} not among the sequence's views 0..{len(seq) - 1}")
            names = _folder_names([seq.views[i].name or f"{i:06d}" for i in ids])
            done = []
            with atomic_folder(out) as tmp, progress_bar(f"supportmap run --each {seq_path}",
                                                         len(ids) * n_steps(1)) as advance:
                for i, name in zip(ids, names):
                    res = run_pipeline(seq, config, views=[i], progress=lambda label: advance(),
                                       cache_dir=cache_dir_for(out) / name)
                    write_results(tmp / name, res)
                    done.append((name, res))
    except KeyboardInterrupt:
        where = f"the earlier {out} is untouched" if existed else f"nothing was written to {out}"
        typer.secho(f"interrupted: {where}", err=True, fg="red")
        raise SystemExit(130) from None
    if not state.quiet:
        for name, res in done:
            typer.echo(f"{name}: {len(res.region_ids)} regions, {len(res.support['global'])} support relations")
            for w in res.warnings:
                typer.secho(f"warning: {name}: {w}", fg="yellow", err=True)
    typer.echo(f"results: {out} ({len(done)} single-view results, one folder per view)")
    return Path(out)


def _folder_names(names: list[str]) -> list[str]:
    """A distinct, safe folder name for each view name (its stem; path separators and dots at the start go)."""
    out: list[str] = []
    for n in names:
        stem = Path(n).stem or n
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem).lstrip("._") or "view"
        candidate, k = safe, 1
        while candidate in out:
            k += 1
            candidate = f"{safe}-{k}"
        out.append(candidate)
    return out


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def run(
        seq: Path = typer.Argument(..., help="Sequence folder (native, TUM, Redwood, ...)."),
        out: Path = typer.Option(..., "--out", "-o", help="Result folder (replaced atomically)."),
        regions: Optional[str] = typer.Option(None, "--regions", help="segment | labels (labels/ of each view)."),
        method: Optional[str] = typer.Option(None, "--method", help="rules | hierarchical | map."),
        target: Optional[int] = typer.Option(None, "--target", help="Global region id of the target."),
        target_pixel: Optional[str] = typer.Option(None, "--target-pixel", help="VIEW,X,Y: the region there."),
        target_template: Optional[Path] = typer.Option(None, "--target-template",
                                                       help="Folder of template images of the target."),
        views: Optional[str] = typer.Option(None, "--views", help="Only these views, e.g. 0,3,5 (one = single view)."),
        config: Optional[Path] = typer.Option(None, "--config", help="YAML config file."),
        resume: bool = typer.Option(False, "--resume", help="Reuse finished stages from the cache of OUT."),
        fmt: Optional[str] = typer.Option(None, "--format", help="Input format (detected when omitted)."),
        each: bool = typer.Option(False, "--each", help="Process every view alone (a folder of unrelated "
                                  "single-view captures): OUT gets one result folder per view."),
        gravity: Optional[str] = typer.Option(None, "--gravity", help="GX,GY,GZ: the gravity (down) vector in "
                                              "camera coordinates of view 0, for views whose support plane "
                                              "cannot be found."),
        camera_pose: Optional[Path] = typer.Option(None, "--camera-pose", help="Text file with a 4x4 "
                                                   "camera-to-world pose of view 0 in a +z-up frame."),
        as_json: bool = typer.Option(False, "--json", help="Print the answer (each target, what to remove in "
                                     "order, where each object is, where it is hidden) as JSON on stdout."),
        start: int = typer.Option(0, "--start", help="First frame of the input to use (long captures)."),
        stride: int = typer.Option(1, "--stride", help="Every N-th frame from --start on."),
        max_views: Optional[int] = typer.Option(None, "--max-views", help="At most N frames (after --stride); "
                                                "--views then indexes these."),
        rerun: Optional[Path] = typer.Option(None, "--rerun", help="Also write a rerun recording (.rrd) of the "
                                             "map, cameras, objects, support and order (needs supportmap[viz])."),
        verify: Optional[str] = typer.Option(None, "--verify", help="physics: simulate the reconstruction in "
                                             "MuJoCo, confirm/reject/add support relations and replay (and repair) "
                                             "every order; writes physics.xml (docs/physics.md)."),
        until: Optional[str] = typer.Option(None, "--until", help="Stop after this stage: registration (OUT as "
                                            "`supportmap register` writes it), mapping (regions and region "
                                            "table), fusion (support relations, no orders) or order (all)."),
    ) -> None:
        """Run the full pipeline on a sequence and write the result folder."""
        from supportmap.config import load_config

        if regions is not None and regions not in ("segment", "labels"):
            raise ConfigError(f"--regions must be 'segment' or 'labels', got {regions!r}")
        if method is not None and method not in ("rules", "hierarchical", "map"):
            raise ConfigError(f"--method must be 'rules', 'hierarchical' or 'map', got {method!r}")
        overrides: dict = {}
        if regions is not None:
            overrides["segmentation"] = {"regions": regions}
        if method is not None:
            overrides["inference"] = {"method": method}
        if gravity is not None or camera_pose is not None:
            from supportmap.commands.register import gravity_overrides

            overrides["registration"] = gravity_overrides(gravity, camera_pose)
        if verify is not None:
            if verify != "physics":
                raise ConfigError(f"--verify must be 'physics', got {verify!r}")
            overrides["verify"] = {"physics": True}
        cfg = load_config(config, **overrides)
        frames = {"start": start, "stride": stride, "max_views": max_views}
        if each:
            if target is not None or target_pixel is not None or target_template is not None:
                raise ConfigError("--each runs every view alone: give the target per view with --views and "
                                  "--target-pixel instead")
            if until is not None:
                raise ConfigError("--until stops one run: leave out --each")
            run_each_and_write(seq, out, cfg, parse_views(views), fmt, frames)
            return
        run_and_write(seq, out, cfg, parse_targets(target, target_pixel, target_template), parse_views(views),
                      resume, fmt, as_json, frames, rerun, until)

    @app.command()
    def view(
        result: Path = typer.Argument(..., help="A result folder written by supportmap run."),
        seq: Optional[Path] = typer.Option(None, "--seq", help="The input sequence, for the colour and depth "
                                           "images of the cameras (without: regions, map and objects only)."),
        rrd: Optional[Path] = typer.Option(None, "--rrd", help="Recording to write (default RESULT/result.rrd)."),
        target: Optional[int] = typer.Option(None, "--target", help="Whose order to highlight (default: the "
                                             "first order of the result)."),
        spawn: bool = typer.Option(False, "--spawn", help="Open the rerun viewer instead of writing a file."),
    ) -> None:
        """Show a result in 3D with rerun: map, cameras, objects, support arrows, the order, the support graph."""
        from supportmap.datasets.registry import load_sequence
        from supportmap.results import read_results
        from supportmap.viz import require_rerun, spawn_viewer, write_recording

        require_rerun()
        res = read_results(result)
        if target is not None and target not in [int(o["target"]) for o in res.orders]:
            raise ConfigError(f"--target: the result has no order for {target} (orders for "
                              f"{[int(o['target']) for o in res.orders]}); rerun supportmap run with --target")
        views = None
        if seq is not None:
            loaded = load_sequence(seq)
            bad = [i for i in res.view_ids if not 0 <= i < len(loaded)]
            if bad:
                raise ConfigError(f"--seq {seq}: has {len(loaded)} views, the result uses views {res.view_ids}")
            views = [loaded.views[i] for i in res.view_ids]
        if spawn:
            spawn_viewer(res, views, target)
            return
        path = write_recording(rrd or Path(result) / "result.rrd", res, views, target)
        typer.echo(f"recording: {path} (open it with: rerun {path})")

    @app.command()
    def demo(
        out: Path = typer.Option(Path("results/demo"), "--out", "-o", help="Result folder."),
        n_views: int = typer.Option(8, "--views", help="Views around the generated pile (8 = 45 degrees apart)."),
        seed: int = typer.Option(0, "--seed", help="Scene seed."),
        regions: str = typer.Option("labels", "--regions", help="segment | labels."),
    ) -> None:
        """Generate a small circular scene and run the full pipeline on it."""
        if regions not in ("segment", "labels"):
            raise ConfigError(f"--regions must be 'segment' or 'labels', got {regions!r}")
        from supportmap.config import load_config
        from supportmap.datasets.atomic import RESULT, SEQUENCE, check_output
        from supportmap.datasets.synthetic import generate_sequence

        if n_views < 1:
            raise ConfigError("--views must be at least 1")
        out = check_output(out, RESULT)
        scene = check_output(Path(out).parent / f"{Path(out).name}-scene", SEQUENCE, inputs=[out])
        generate_sequence(scene, seed=seed, n_views=n_views)
        typer.echo(f"scene: {scene}")
        run_and_write(scene, out, load_config(segmentation={"regions": regions}))
