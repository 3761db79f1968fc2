"""The explicit registry of sequence formats: a Protocol for a loader and one dict naming them all."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Protocol, runtime_checkable

from supportmap.datasets import native
from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.loaders import labelme, nyu, osd, realsense, redwood, sevenscenes, tum
from supportmap.datasets.loaders.common import select
from supportmap.datasets.types import Sequence


@runtime_checkable
class SequenceLoader(Protocol):
    """What a sequence format provides: a name, a cheap content check, and a reader."""

    name: str

    def detect(self, path: Path) -> bool:
        """True when ``path`` looks like this format (cheap: file names only, no image decoding)."""
        ...

    def load(self, path: Path, **kw) -> Sequence:
        """Read ``path`` into a Sequence (raises DataFormatError on bad input)."""
        ...


@dataclass(frozen=True)
class FormatLoader:
    """A SequenceLoader built from two functions."""

    name: str
    description: str
    detect_fn: Callable[[Path], bool]
    load_fn: Callable[..., Sequence]

    def detect(self, path: Path) -> bool:
        """True when ``path`` looks like this format."""
        return bool(self.detect_fn(Path(path)))

    def load(self, path: Path, **kw) -> Sequence:
        """Read ``path`` into a Sequence."""
        return self.load_fn(Path(path), **kw)


def _native_detect(path: Path) -> bool:
    """camera.json beside color/; an Open3D intrinsic file (``intrinsic_matrix``) means Redwood instead.

    A folder with color/ and native-only files (labels/, scene.json, poses.txt) but no camera.json is a native
    sequence that lost its camera file: the native reader says so, instead of Redwood's default intrinsics
    being taken silently.
    """
    cam = path / "camera.json"
    if path.is_dir() and not cam.exists() and (path / "color").is_dir() \
            and any((path / n).exists() for n in ("labels", "scene.json", "poses.txt")) \
            and not (path / "intrinsic.json").exists() and not any(path.glob("*.log")):
        return True
    if not (path.is_dir() and cam.is_file() and (path / "color").is_dir()):
        return False
    try:
        return "intrinsic_matrix" not in cam.read_text()[:100000]
    except (OSError, UnicodeDecodeError):
        return True  # let the native reader report the unreadable file


# Each format named once: its loader's name is its key.
LOADERS: dict[str, SequenceLoader] = {f.name: f for f in (
    FormatLoader("native", "supportmap folder: camera.json, color/, depth/, [poses.txt, labels/, scene.json]",
                 _native_detect, native.read_sequence),
    FormatLoader("7scenes", "Microsoft 7-Scenes: frame-XXXXXX.color/.depth/.pose + camera-intrinsics.txt",
                 sevenscenes.detect, sevenscenes.load_sevenscenes),
    FormatLoader("tum", "TUM RGB-D: rgb/ depth/ by timestamp + *groundtruth*.txt", tum.detect, tum.load_tum),
    FormatLoader("redwood", "Redwood / Open3D reconstruction: color/ depth/ + .log trajectory",
                 redwood.detect, redwood.load_redwood),
    FormatLoader("osd", "Object Segmentation Database: organized PCD files with a label field",
                 osd.detect, osd.load_osd),
    FormatLoader("labelme", "LabelMe JSON polygons beside colour (and depth) images",
                 labelme.detect, labelme.load_labelme),
    FormatLoader("nyu", "NYU Depth v2 labelled set: nyu_depth_v2_labeled.mat [+ support_labels.mat]",
                 nyu.detect, nyu.load_nyu),
    FormatLoader("realsense", "RealSense recording: a librealsense .bag file (or a folder holding one)",
                 realsense.detect, realsense.load_realsense),
)}


# Detection tries the most specific layouts first (a LabelMe folder may also hold color/ and depth/,
# a Redwood folder a .pcd map); formats not named here are tried afterwards in LOADERS order.
DETECT_ORDER = ("native", "7scenes", "tum", "labelme", "redwood", "osd")


def known_formats() -> list[str]:
    """The registered format names, in detection order."""
    return [f for f in DETECT_ORDER if f in LOADERS] + [f for f in LOADERS if f not in DETECT_ORDER]


def detect_format(path: str | Path) -> str:
    """The name of the format of ``path`` (first match in LOADERS order); DataFormatError when none matches."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(path, "does not exist")
    for fmt in known_formats():
        if LOADERS[fmt].detect(path):
            return fmt
    if path.is_dir() and (path / "camera.json").is_file():
        missing = [n for n in ("color", "depth") if not (path / n).is_dir()]
        if missing:
            raise DataFormatError(path / missing[0], "missing: a native sequence holds color/ and depth/ folders "
                                                     "beside camera.json (FORMAT.md)")
    raise DataFormatError(path, f"unknown sequence format; known formats: {', '.join(known_formats())}")


# Loaders that pick frames themselves before decoding any image (start/stride/max_views) and decode only the
# ``views`` asked for; the others are read whole and cut afterwards (nyu: picks by index, all of them decoded).
SELECTING = ("native", "7scenes", "tum", "redwood", "osd", "labelme", "realsense")


def load_sequence(path: str | Path, format: str | None = None, views: Iterable[int] | None = None,
                  start: int = 0, stride: int = 1, max_views: int | None = None, **kw) -> Sequence:
    """Read a sequence in any registered format (detected from the folder's contents unless ``format`` is given).

    ``start``, ``stride`` and ``max_views`` pick the frames ``start, start + stride, ...`` (at most
    ``max_views``); view indices are positions in that pick. With ``views``, only those views are decoded
    now and the others when first used (``seq.views`` is then a LazyViews), so ``run --views 0,1`` on a
    3000-frame capture reads two frames; ``views=[]`` decodes one view now (for the camera) and streams the
    rest. Indices keep their meaning either way.
    """
    path = Path(path)
    fmt = format or detect_format(path)
    if fmt not in LOADERS:
        raise DataFormatError(path, f"unknown format {fmt!r}; known formats: {', '.join(known_formats())}")
    picked = (start, stride, max_views) != (0, 1, None)
    if fmt in SELECTING:
        if picked:
            kw.update(start=start, stride=stride, max_views=max_views)
        return LOADERS[fmt].load(path, views=None if views is None else list(views), **kw)
    if fmt == "nyu" and picked:
        return LOADERS[fmt].load(path, start=start, stride=stride, max_views=max_views, **kw)
    seq = LOADERS[fmt].load(path, **kw)
    if picked:
        kept = select(seq.views, stride, max_views, start)
        if not kept:
            raise DataFormatError(path, f"no views from view {start} on ({len(seq)} views)")
        seq = dataclasses.replace(seq, views=kept, circular=seq.circular and len(kept) == len(seq.views))
    return seq
