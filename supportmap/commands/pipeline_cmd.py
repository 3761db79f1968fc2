"""`supportmap run` and `supportmap demo`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def run() -> None:
        """Run the full pipeline on a sequence."""
        not_built("run", "Many views")

    @app.command()
    def demo() -> None:
        """Generate a small scene and run the pipeline on it."""
        not_built("demo", "Many views")
