"""`supportmap register`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def register() -> None:
        """Register every view into one gravity-aligned frame."""
        not_built("register", "Registration")
