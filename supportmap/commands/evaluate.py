"""`supportmap eval`."""

from __future__ import annotations

import typer

from supportmap.commands.common import not_built


def add_commands(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_() -> None:
        """Evaluate the pipeline over annotated sequences."""
        not_built("eval", "Evaluation and benchmarks")
