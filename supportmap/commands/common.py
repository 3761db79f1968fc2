"""Shared CLI state and helpers (progress bars, not-built commands)."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from supportmap.datasets.errors import NotBuiltError


@dataclass
class CliState:
    debug: bool = False
    quiet: bool = False


state = CliState()


@contextmanager
def progress_bar(description: str, total: int) -> Iterator:
    """A rich progress bar; yields ``advance()``. Silent with --quiet."""
    if state.quiet:
        yield lambda n=1: None
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  transient=False) as prog:
        task = prog.add_task(description, total=total)
        yield lambda n=1: prog.advance(task, n)


def not_built(command: str, issue: str) -> None:
    """Raise a plain 'not built yet' error for a command that exists only in the interface."""
    raise NotBuiltError(f"`supportmap {command}` is not built yet (see the issue '{issue}')")
