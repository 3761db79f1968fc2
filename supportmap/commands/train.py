"""`supportmap train`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def train() -> None:
        """Train the structure-class and support classifiers on generated scenes."""
        not_built("train", "One view")
