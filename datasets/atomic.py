"""Writing folders atomically: a temporary folder beside the target, renamed into place at the end.

An earlier folder survives any failure or interruption (SIGINT, or SIGTERM, which
:func:`interrupt_guard` turns into KeyboardInterrupt so clean-up handlers run).
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from supportmap.datasets.errors import DataFormatError


@contextmanager
def interrupt_guard() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt (like SIGINT) so clean-up handlers run."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, frame):  # noqa: ARG001 - signal handler signature
        raise KeyboardInterrupt(f"signal {signum}")

    old_term = signal.signal(signal.SIGTERM, _raise)
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is not signal.default_int_handler:
        signal.signal(signal.SIGINT, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


@contextmanager
def atomic_folder(out: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out``, on any failure it is removed."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and not out.is_dir():
        raise DataFormatError(out, "exists and is not a folder")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    try:
        with interrupt_guard():
            yield tmp
            if out.exists():
                if old.exists():
                    shutil.rmtree(old)
                out.rename(old)
                tmp.rename(out)
            else:
                tmp.rename(out)
    except BaseException:
        if old.exists() and not out.exists():   # stopped between the two renames: put the earlier OUT back
            old.rename(out)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
