"""`supportmap watch SEQ --out OUT`: process a native capture folder view by view as its files appear.

A view counts once its colour and depth files (color/NAME.png, depth/NAME.png) both exist and their sizes
did not change between two polls. Each new view runs the incremental path (supportmap/incremental.py:
the cached poses kept, the new view registered against its neighbours; the per-view stage's old views
are cache hits) and rewrites OUT atomically, with one line printed per view.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from supportmap.datasets.errors import ConfigError, DataFormatError, SupportMapError

__all__ = ["add_commands", "stable_views", "watch_folder"]


def _sizes(root: Path) -> dict[str, tuple[int, int]]:
    """NAME -> (colour bytes, depth bytes) of every view whose colour and depth files both exist."""
    def listing(sub: str) -> dict[str, int]:
        out = {}
        for f in (root / sub).glob("*.png") if (root / sub).is_dir() else []:
            try:
                out[f.stem] = f.stat().st_size
            except OSError:   # removed or renamed between the listing and the stat
                continue
        return out

    color, depth = listing("color"), listing("depth")
    return {s: (color[s], depth[s]) for s in color.keys() & depth.keys()}


def stable_views(before: dict[str, tuple[int, int]], now: dict[str, tuple[int, int]]) -> list[str]:
    """The names, sorted, whose colour and depth files exist in both polls with unchanged, non-zero sizes."""
    return sorted(s for s, size in now.items() if before.get(s) == size and min(size) > 0)


class _Folder:
    """The views of a native folder read once each (colour, depth and, when there, labels), by name."""

    def __init__(self, root: Path) -> None:
        from supportmap.datasets.native import read_camera, read_scene

        self.root = root
        self.intr, self.circular = read_camera(root / "camera.json")
        self.annotations = read_scene(root / "scene.json") if (root / "scene.json").is_file() else None
        self.views: dict[str, object] = {}

    def view(self, name: str):
        """The view NAME, decoded and checked against camera.json on first use."""
        if name not in self.views:
            from supportmap.datasets.native import depth_to_metres, read_color, read_depth_u16, read_png
            from supportmap.datasets.types import View

            cf, df, lf = (self.root / sub / f"{name}.png" for sub in ("color", "depth", "labels"))
            color, raw = read_color(cf), read_depth_u16(df)
            if color.shape[:2] != (self.intr.height, self.intr.width):
                raise DataFormatError(cf, f"size {color.shape[1]}x{color.shape[0]} differs from camera.json "
                                          f"{self.intr.width}x{self.intr.height}")
            if raw.shape != color.shape[:2]:
                raise DataFormatError(df, f"size {raw.shape[1]}x{raw.shape[0]} differs from its colour image")
            labels = read_png(lf).astype("int32") if lf.is_file() else None
            if labels is not None and labels.shape != raw.shape:
                raise DataFormatError(lf, f"size {labels.shape[1]}x{labels.shape[0]} differs from the view")
            self.views[name] = View(color, depth_to_metres(raw, self.intr.depth_scale), self.intr, None, labels, name)
        return self.views[name]

    def sequence(self, names: list[str]):
        """The views ``names`` as a Sequence (circular as camera.json says: the capture so far)."""
        from supportmap.datasets.types import Sequence

        return Sequence([self.view(n) for n in names], self.intr, self.circular, self.annotations, {}, self.root)


def watch_folder(seq: Path, out: Path, config, interval: float = 0.5, once: bool = False,
                 echo=typer.echo) -> int:
    """Poll ``seq`` every ``interval`` seconds; after each new view, run and rewrite ``out``. Returns the number
    of runs. ``once``: process the views there now (two polls ``interval`` apart) and return."""
    from supportmap.datasets.atomic import RESULT, check_output, interrupt_guard

    seq, out = Path(seq), Path(out)
    if not seq.is_dir():
        raise DataFormatError(seq, "sequence folder does not exist")
    if not (seq / "camera.json").is_file():
        raise DataFormatError(seq / "camera.json", "missing: watch needs a native folder (camera.json, color/, "
                                                   "depth/)")
    out = check_output(out, RESULT, inputs=[seq])
    folder = _Folder(seq)
    done: list[str] = []
    failed: dict[str, tuple[int, int]] = {}   # views a run failed on, by their sizes then: retried once rewritten
    runs = 0
    before = _sizes(seq)
    try:
        with interrupt_guard():
            while True:
                time.sleep(interval)
                now = _sizes(seq)
                ready = [s for s in stable_views(before, now) if s not in done and failed.get(s) != now[s]]
                before = now
                # one run for the views that became ready since the last poll: one view at a time while
                # the runs keep up with the capture, all that arrived meanwhile when they fall behind
                if ready:
                    if _run(folder, ready, done, out, config, once, echo):
                        done = sorted(done + ready)
                        runs += 1
                    else:
                        failed.update({s: now[s] for s in ready})
                if once:
                    return runs
    except KeyboardInterrupt:
        echo(f"stopped: {len(done)} views processed; {out} holds the last result")
    return runs


def _run(folder: _Folder, batch: list[str], done: list[str], out: Path, config, once: bool, echo) -> bool:
    """One run over ``done`` and the new views ``batch``, OUT rewritten and one line printed; False when it
    failed (the error printed; raised with ``once``)."""
    from supportmap.commands.pipeline_cmd import cache_dir_for
    from supportmap.datasets.types import StructureClass
    from supportmap.pipeline import run_pipeline
    from supportmap.results import printable, write_results

    names = sorted(done + batch)
    label = ",".join(batch) if len(batch) <= 3 else f"{batch[0]}..{batch[-1]} ({len(batch)} views)"
    t = time.perf_counter()
    try:
        res = run_pipeline(folder.sequence(names), config, cache_dir=cache_dir_for(out), resume=True)
        write_results(out, res)
    except SupportMapError as exc:
        if once:
            raise
        echo(f"{label}: error: {printable(str(exc))}")
        for name in batch:   # read again next time (they may have been rewritten)
            folder.views.pop(name, None)
        return False
    props = sum(r["class"] == StructureClass.PROP.value for r in res.support["regions"])
    echo(f"{label}: {time.perf_counter() - t:.2f} s, {len(res.view_ids)}/{len(names)} views kept, "
         f"{props} props, {len(res.warnings)} warnings")
    for w in res.warnings:
        echo(f"  warning: {printable(w)}")
    return True


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def watch(
        seq: Path = typer.Argument(..., help="Native sequence folder being captured (camera.json, color/, depth/)."),
        out: Path = typer.Option(..., "--out", "-o", help="Result folder (rewritten atomically after each view)."),
        interval: float = typer.Option(0.5, "--interval", help="Seconds between polls of the folder."),
        once: bool = typer.Option(False, "--once", help="Process the views there now and exit."),
        regions: Optional[str] = typer.Option(None, "--regions", help="segment | labels (labels/ of each view)."),
        config: Optional[Path] = typer.Option(None, "--config", help="YAML config file."),
    ) -> None:
        """Process views as their files appear: each new view registered incrementally, OUT rewritten."""
        from supportmap.config import load_config

        if interval <= 0:
            raise ConfigError(f"--interval must be positive, got {interval}")
        if regions is not None and regions not in ("segment", "labels"):
            raise ConfigError(f"--regions must be 'segment' or 'labels', got {regions!r}")
        cfg = load_config(config, **({"segmentation": {"regions": regions}} if regions else {}))
        watch_folder(seq, out, cfg, interval, once)
