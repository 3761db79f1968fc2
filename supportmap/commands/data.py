"""`supportmap info` and `supportmap convert`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def info() -> None:
        """Describe a sequence."""
        not_built("info", "Foundation")

    @app.command()
    def convert() -> None:
        """Convert any supported format to a native folder."""
        not_built("convert", "Foundation")
