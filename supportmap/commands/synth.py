"""`supportmap synth` and `supportmap replay`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def synth() -> None:
        """Generate physics-settled synthetic clutter scenes."""
        not_built("synth", "Physics-based synthetic clutter scenes")

    @app.command()
    def replay() -> None:
        """Replay a support order in the physics simulator and report damage."""
        not_built("replay", "Physics-based synthetic clutter scenes")
