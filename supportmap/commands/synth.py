"""`supportmap synth` and `supportmap replay`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from supportmap.commands.common import progress_bar
from supportmap.datasets.errors import SupportMapError


def _parse_order(text: str) -> list[int]:
    """'9,4' -> [9, 4]; '' -> []."""
    try:
        return [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise SupportMapError(f"--order must be comma-separated object ids, got {text!r}") from None


def _parse_size(text: str) -> tuple[int, int]:
    """'320x240' -> (320, 240)."""
    try:
        w, h = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise SupportMapError(f"--size must be WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    if w < 16 or h < 16:
        raise SupportMapError(f"--size must be at least 16x16, got {text!r}")
    return w, h


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def synth(
        out: Path = typer.Option(..., "--out", help="Folder to write scene_000, scene_001, ... into."),
        scenes: int = typer.Option(1, "--scenes", min=1, help="Number of scenes."),
        views: int = typer.Option(10, "--views", min=1, help="Views per scene."),
        seed: int = typer.Option(0, "--seed", help="Dataset seed (scene i uses a seed derived from it and i)."),
        frontal: bool = typer.Option(False, "--frontal", help="Frontal capture (one view or a short arc)."),
        workers: int = typer.Option(2, "--workers", min=1, help="Parallel processes."),
        arrangement: list[str] = typer.Option(None, "--arrangement",
                                              help="Place exactly these (repeatable): stack2-4, two_supporters, "
                                                   "two_level, leaning, containment1-3, occlusion, shelf1-2, single."),
        domain: list[str] = typer.Option(None, "--domain",
                                         help="Domain(s) (repeatable or comma list; default base = today's scenes): "
                                              "printed, geometry, sparse, stereo, mixed, scanned (robosuite's scanned "
                                              "meshes: pip install --no-deps 'robosuite==1.5.2'). See docs/domains.md."),
        size: str = typer.Option(None, "--size", help="Image size WxH, e.g. 320x240 (field of view kept; default: "
                                                      "the camera's own, 640x480 Kinect, 848x480 stereo)."),
        templates: int = typer.Option(4, "--templates", min=0, help="Template views rendered per prop (0 = none)."),
    ) -> None:
        """Generate physics-settled synthetic clutter scenes."""
        from supportmap.datasets.atomic import DATASET, check_output
        from supportmap.datasets.synthetic import generate_dataset, parse_domains

        check_output(out, DATASET)
        names = list(parse_domains(domain))  # unknown names fail here, before any scene is drawn
        wh = _parse_size(size) if size else None

        with progress_bar(f"synthesising {scenes} scene(s)", scenes) as advance:
            paths = generate_dataset(out, scenes, views, seed, frontal=frontal, workers=workers,
                                     on_done=lambda _p: advance(), arrangements=list(arrangement or []) or None,
                                     domain=names, size=wh, templates=templates)
        typer.echo(f"wrote {len(paths)} scene(s) to {out}")

    @app.command()
    def replay(
        scene: Path = typer.Argument(..., help="A generated scene folder (with simulation.xml/.json)."),
        target: int = typer.Option(..., "--target", help="Id of the object to pick."),
        order: str = typer.Option("", "--order", help="Ids removed before the target, e.g. 9,4."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
        settle: float = typer.Option(1.5, "--settle", help="Seconds simulated after each removal."),
    ) -> None:
        """Replay a support order in the physics simulator and report damage."""
        from supportmap.datasets.synthetic import replay_order

        res = replay_order(scene, target, _parse_order(order), settle_seconds=settle)
        if as_json:
            typer.echo(json.dumps(res.as_json()))
            return
        typer.echo(f"target {res.target}, order {res.order or '[]'}")
        if res.damaged:
            moved = ", ".join(f"{i} ({res.displacement[i] * 100:.1f} cm)" for i in res.damaged)
            typer.echo(f"damaged: {moved}")
        else:
            typer.echo("no damage")
