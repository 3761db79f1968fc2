"""Writing folders atomically: a temporary folder beside the target, renamed into place at the end.

An earlier folder survives any failure or interruption (SIGINT, or SIGTERM, which
:func:`interrupt_guard` turns into KeyboardInterrupt so clean-up handlers run). A temporary
folder left by a process that was killed outright (SIGKILL) is removed by the next write to
the same target; a kill between the two final renames is repaired by putting the earlier
folder back.

:func:`check_output` refuses, before any work, an output that would destroy something that
is not ours: the input itself, a folder holding the input or inside it, or an existing folder
that is not a supportmap output of the expected kind.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from supportmap.datasets.errors import DataFormatError

STALE_UNNAMED_SECONDS = 3600  # a temporary folder without a pid in its name (older releases) is stale after this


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


def umask() -> int:
    """The process umask, read without changing it where the system says it (Linux), else by setting it back."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # someone else's live process
        return True
    return True


_TMP = re.compile(r"\.(tmp|old)-(\d+)(?:-|$)")


def _stale(path: Path, name: str) -> bool:
    """Whether ``path`` (``.NAME.tmp-PID-*`` or ``.NAME.old-PID``) was left by a process that no longer runs."""
    m = _TMP.match(path.name[len(name):])
    if m is None:   # written by an older release, without its pid: stale once old enough
        try:
            return time.time() - path.lstat().st_mtime > STALE_UNNAMED_SECONDS
        except OSError:
            return False
    return int(m.group(2)) != os.getpid() and not _pid_alive(int(m.group(2)))


def remove_leftovers(out: str | Path) -> list[Path]:
    """Remove the temporary folders of earlier writes to ``out`` whose process is gone; returns what went.

    When ``out`` itself is missing and such a write had already moved it aside, it is put back first.
    """
    out = Path(out)
    if not out.parent.is_dir():
        return []
    removed = []
    leftovers = sorted(p for p in out.parent.iterdir()
                       if p.name.startswith(f".{out.name}.tmp-") or p.name.startswith(f".{out.name}.old-"))
    for p in leftovers:
        if not _stale(p, f".{out.name}"):
            continue
        if p.name.startswith(f".{out.name}.old-") and not out.exists() and p.is_dir():
            p.rename(out)   # killed between the two renames of atomic_folder: the earlier OUT comes back
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


@contextmanager
def atomic_folder(out: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out``, on any failure it is removed.

    The folder gets the permissions of the umask (not mkdtemp's private 0700), like any folder the user makes.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and not out.is_dir():
        raise DataFormatError(out, "exists and is not a folder")
    remove_leftovers(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    os.chmod(tmp, 0o777 & ~umask())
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


# ---------------------------------------------------------------- what an output may replace

@dataclass(frozen=True)
class OutputKind:
    """What a command writes: an existing folder is replaced only when it holds nothing else."""

    what: str                        # in messages: "a supportmap result folder"
    markers: tuple[str, ...]         # an existing folder of this kind holds at least one of these
    entries: tuple[str, ...] = ()    # names it may hold (fnmatch patterns); empty: anything beside a marker
    children: "OutputKind | None" = None   # a folder of such folders (every entry one of them)


# Every entry a result folder may hold (FORMAT.md), True where every `run` result has it (read_results needs it).
RESULT_ENTRIES = {
    "poses.txt": True, "map.ply": True, "map_points.ply": False, "regions": False, "region_table.csv": True,
    "support.json": True, "order.json": True, "report.html": False, "overlays": False, "config.yaml": True,
    "timings.json": False, "registration.json": False, "trajectory_tum.txt": False, "trajectory.log": False,
    "physics.xml": False, "*.rrd": False}
RESULT_FILES = tuple(name for name, always in RESULT_ENTRIES.items() if always)
RESULT = OutputKind("a supportmap result folder", ("support.json", "registration.json"), tuple(RESULT_ENTRIES))
RESULTS = OutputKind("a folder of supportmap result folders (supportmap run --each)", (), children=RESULT)
SEQUENCE = OutputKind(
    "a native sequence folder", ("camera.json",),
    ("camera.json", "color", "depth", "labels", "poses.txt", "scene.json", "templates", "simulation.xml",
     "simulation.json"))
DATASET = OutputKind("a folder of generated scenes (supportmap synth)", (), children=SEQUENCE)
MODELS = OutputKind("a supportmap models folder", ("training.json", "*.npz"), ("*.npz", "*.json"))
CACHE = OutputKind("a supportmap cache folder", ())


def _matches(name: str, patterns: Iterable[str]) -> bool:
    from fnmatch import fnmatchcase

    return any(fnmatchcase(name, p) for p in patterns)


def _is_kind(folder: Path, kind: OutputKind) -> bool:
    """Whether the existing folder ``folder`` is an output of ``kind`` (empty folders are of every kind)."""
    names = [p.name for p in folder.iterdir() if not p.name.startswith(".")]
    if kind.children is not None:
        return all((folder / n).is_dir() and _is_kind(folder / n, kind.children) for n in names)
    if not names or not kind.markers:
        return True
    if not any(_matches(n, kind.markers) for n in names):
        return False
    return not kind.entries or all(_matches(n, kind.entries) for n in names)


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def check_output(out: str | Path, kind: OutputKind, inputs: Iterable[str | Path] = (),
                 option: str = "--out") -> Path:
    """Refuse ``out`` before any work unless writing it can destroy nothing of the user's; returns it absolute.

    Refused: ``out`` that is one of ``inputs``, holds one or lies inside one; the current folder or a folder
    holding it; an existing file; an existing folder that is not of ``kind`` (say how to proceed); a name too
    long for the file system once the temporary and cache names are added; a parent that cannot be written.
    """
    given = Path(out)
    target = Path(os.path.abspath(given))
    real = target.resolve()
    cwd = Path.cwd().resolve()
    if real == cwd or real in cwd.parents:
        raise DataFormatError(given, f"{option} is the current folder or holds it; name a new folder instead "
                                     f"(e.g. {option} results)")
    if real.parent == real:
        raise DataFormatError(given, f"{option} is a file-system root; name a new folder instead")
    for inp in inputs:
        src = Path(inp).resolve()
        if real == src:
            raise DataFormatError(given, f"{option} is the input {inp}; writing there would replace it: "
                                         f"name a new folder")
        if real in src.parents:
            raise DataFormatError(given, f"{option} holds the input {inp}; writing there would delete it: "
                                         f"name a folder outside it")
        if src in real.parents:
            raise DataFormatError(given, f"{option} lies inside the input {inp}; write the result outside it")
    if target.is_symlink() and not target.exists():
        raise DataFormatError(given, "is a broken symbolic link")
    if target.exists():
        if not target.is_dir():
            raise DataFormatError(given, f"exists and is a file, not a folder; {option} names the folder to write")
        if not _is_kind(target, kind):
            shown = sorted(p.name for p in target.iterdir() if not p.name.startswith("."))
            listing = ", ".join(repr(n) for n in shown[:4]) + (", ..." if len(shown) > 4 else "")
            raise DataFormatError(given, f"exists and is not {kind.what} (it holds {listing}); supportmap "
                                         f"replaces only its own outputs: choose another {option}, or move "
                                         f"it away first")
    ancestor = target.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise DataFormatError(ancestor, f"is a file, so {option} {given} cannot be created below it")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise DataFormatError(ancestor, f"cannot be written (permission denied), so {option} {given} cannot be "
                                        f"created there")
    longest = len(f".{target.name}.tmp-{os.getpid()}-xxxxxxxx".encode(errors="surrogateescape"))
    longest = max(longest, len(f".{target.name}.cache".encode(errors="surrogateescape")))
    if longest > _name_max(ancestor):
        raise DataFormatError(given, f"the folder name is too long for the file system ({len(target.name)} "
                                     f"characters; at most {_name_max(ancestor) - (longest - len(target.name))})")
    return target


def check_output_file(path: str | Path, inputs: Iterable[str | Path] = (), option: str = "--json") -> Path:
    """Refuse a file output that is a folder, or lies inside (or is) one of ``inputs``; returns it absolute."""
    given = Path(path)
    target = Path(os.path.abspath(given))
    real = target.resolve()
    if target.is_dir():
        raise DataFormatError(given, f"is a folder; {option} names a file to write")
    for inp in inputs:
        src = Path(inp).resolve()
        if real == src or src in real.parents:
            raise DataFormatError(given, f"{option} lies inside the input {inp}; write it outside the input")
    if len(target.name.encode(errors="surrogateescape")) + 16 > _name_max(target.parent if target.parent.is_dir()
                                                                            else Path("/")):
        raise DataFormatError(given, "the file name is too long for the file system")
    return target


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename (never half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", errors="backslashreplace") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
