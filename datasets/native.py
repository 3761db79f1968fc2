"""The native sequence folder of FORMAT.md: reader (with full validation) and writer (round-trip exact)."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from supportmap.datasets.atomic import atomic_folder
from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.types import (
    CameraIntrinsics,
    ObjectInfo,
    SceneAnnotations,
    Sequence,
    StructureClass,
    SupportRelation,
    SupportType,
    View,
)

log = logging.getLogger(__name__)

CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
MAX_SIDE = 8192  # refuse absurd image sizes before allocating anything
ORTHONORMAL_TOL = 1e-3
READ_THREADS = 4  # views decoded at once by read_sequence


# ---------------------------------------------------------------- images

def read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Read a PNG (or JPEG) file, raising DataFormatError when it is missing, unreadable or truncated."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "file does not exist")
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise DataFormatError(path, "file is empty")
    if path.suffix.lower() == ".png":
        if data[:8].tobytes() != PNG_SIGNATURE:
            raise DataFormatError(path, "not a PNG file (bad signature)")
        if not _png_complete(data):
            raise DataFormatError(path, "PNG is truncated (no IEND chunk)")
        w, h = _png_size(data)
        if w > MAX_SIDE or h > MAX_SIDE or w == 0 or h == 0:
            raise DataFormatError(path, f"PNG size {w}x{h} is absurd (limit {MAX_SIDE} per side)")
    img = cv2.imdecode(data, flags)
    if img is None:
        raise DataFormatError(path, "cannot decode image (corrupt or not an image)")
    return img


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_complete(data: np.ndarray) -> bool:
    """True when the bytes start with the PNG signature and end with an IEND chunk."""
    return data[:8].tobytes() == PNG_SIGNATURE and data.size >= 45 and data[-12:].tobytes()[4:8] == b"IEND"


def _png_size(data: np.ndarray) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, read before decoding anything."""
    w, h = np.frombuffer(data[16:24].tobytes(), dtype=">u4")
    return int(w), int(h)


def read_color(path: Path) -> np.ndarray:
    """Read an 8-bit colour image as HxWx3 RGB uint8."""
    img = read_png(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise DataFormatError(path, f"colour must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(img)


def read_depth_u16(path: Path) -> np.ndarray:
    """Read a single-channel 16-bit depth PNG as uint16."""
    img = read_png(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DataFormatError(path, f"depth must be single-channel 16-bit, got {img.dtype} with shape {img.shape}")
    return img


def depth_to_metres(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """uint16 depth to float32 metres; 0, NaN and negative values become 0 (no reading)."""
    d = raw.astype(np.float32) / np.float32(depth_scale)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def metres_to_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """float32 metres to uint16 PNG values (rounded; no reading and overflow become 0)."""
    d = np.nan_to_num(depth.astype(np.float64), nan=0.0) * depth_scale
    d = np.rint(d)
    d[(d < 0) | (d > 65535)] = 0
    return d.astype(np.uint16)


def write_png(path: Path, img: np.ndarray) -> None:
    """Write an image (RGB uint8 HxWx3 or single-channel uint8/uint16) as PNG."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise DataFormatError(path, "cannot encode PNG")
    Path(path).write_bytes(buf.tobytes())


# ---------------------------------------------------------------- camera, poses, scene

def read_camera(path: Path) -> tuple[CameraIntrinsics, bool]:
    """Read camera.json: intrinsics and the circular flag."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "camera.json is missing")
    try:
        cam = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(path, f"not valid JSON ({exc})") from None
    if not isinstance(cam, dict):
        raise DataFormatError(path, "must hold a JSON object")
    for key in CAMERA_KEYS:
        if key not in cam:
            raise DataFormatError(path, f"missing key {key!r}")
        if not isinstance(cam[key], (int, float)) or isinstance(cam[key], bool) or not math.isfinite(cam[key]):
            raise DataFormatError(path, f"key {key!r} must be a finite number, got {cam[key]!r}")
    w, h = cam["width"], cam["height"]
    if int(w) != w or int(h) != h or w <= 0 or h <= 0:
        raise DataFormatError(path, f"width and height must be positive integers, got {w}x{h}")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise DataFormatError(path, f"image size {w}x{h} is absurd (limit {MAX_SIDE} per side)")
    if cam["fx"] <= 0 or cam["fy"] <= 0 or cam["depth_scale"] <= 0:
        raise DataFormatError(path, "fx, fy and depth_scale must be positive")
    registered = cam.get("depth_registered", True)
    if not isinstance(registered, bool):
        raise DataFormatError(path, f"key 'depth_registered' must be true or false, got {registered!r}")
    intr = CameraIntrinsics(int(w), int(h), float(cam["fx"]), float(cam["fy"]), float(cam["cx"]),
                            float(cam["cy"]), float(cam["depth_scale"]), registered).checked(path)
    return intr, bool(cam.get("circular", False))


def write_camera(path: Path, intr: CameraIntrinsics, circular: bool) -> None:
    """Write camera.json; ``"depth_registered": false`` only for colour and depth not registered (7-Scenes)."""
    cam = {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx,
           "cy": intr.cy, "depth_scale": intr.depth_scale, "circular": bool(circular)}
    if not intr.depth_registered:   # an optional key beyond FORMAT.md's; readers that do not know it ignore it
        cam["depth_registered"] = False
    Path(path).write_text(json.dumps(cam, indent=1) + "\n")


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw) to a 3x3 rotation."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation to a unit quaternion (qx, qy, qz, qw) with qw >= 0."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def check_rigid(pose: np.ndarray, where: Path, what: str) -> None:
    """Raise DataFormatError unless ``pose`` is a 4x4 rigid transform with an orthonormal rotation."""
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise DataFormatError(where, f"{what}: pose must be a finite 4x4 matrix")
    r = pose[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > ORTHONORMAL_TOL or np.linalg.det(r) < 0:
        raise DataFormatError(where, f"{what}: rotation is not orthonormal")


def read_poses(path: Path) -> dict[int, np.ndarray]:
    """Read poses.txt (``index tx ty tz qx qy qz qw`` per line) into {view index: 4x4}."""
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DataFormatError(path, f"line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None
    poses: dict[int, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise DataFormatError(path, f"line {lineno}: expected 8 values, got {len(parts)}")
        try:
            idx = int(parts[0])
            vals = np.array([float(p) for p in parts[1:]])
        except ValueError:
            raise DataFormatError(path, f"line {lineno}: not numbers") from None
        if idx in poses:
            raise DataFormatError(path, f"line {lineno}: view index {idx} appears twice")
        if not np.all(np.isfinite(vals[:3])):
            raise DataFormatError(path, f"line {lineno}: translation is not finite")
        q = vals[3:]
        n = np.linalg.norm(q)
        if not np.isfinite(n) or abs(n - 1.0) > ORTHONORMAL_TOL:
            raise DataFormatError(path, f"line {lineno}: rotation is not orthonormal (quaternion norm {n:.4f})")
        pose = np.eye(4)
        pose[:3, :3] = quat_to_matrix(q)
        pose[:3, 3] = vals[:3]
        poses[idx] = pose
    return poses


def format_poses(poses: dict[int, np.ndarray] | list[np.ndarray | None]) -> str:
    """The text of poses.txt for {index: 4x4} (or a list; None entries are skipped)."""
    items = poses.items() if isinstance(poses, dict) else enumerate(poses)
    lines = []
    for idx, pose in sorted(items, key=lambda kv: kv[0]):
        if pose is None:
            continue
        t = pose[:3, 3]
        q = matrix_to_quat(pose[:3, :3])
        lines.append(f"{idx} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    return "\n".join(lines) + ("\n" if lines else "")


def write_poses(path: Path, poses: dict[int, np.ndarray] | list[np.ndarray | None]) -> None:
    """Write poses.txt."""
    Path(path).write_text(format_poses(poses))


MAX_ID = 2**31 - 1  # ids live in int32 label images and int64 tables downstream


def _brief(value: object, limit: int = 40) -> str:
    """A value's repr cut to ``limit`` characters, for a one-line message."""
    try:
        text = repr(value)
    except RecursionError:   # nested deeper than repr goes
        text = f"a deeply nested {type(value).__name__}"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _object_id(path: Path, value: object, where: str) -> int:
    """An object id (a positive JSON integer, not a bool or float) or DataFormatError."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise DataFormatError(path, f"{where}: {_brief(value)} is not an object id (a positive integer)")
    if not 0 < value <= MAX_ID:
        raise DataFormatError(path, f"{where}: ids must be positive integers up to {MAX_ID}, got {value}")
    return value


def _list_of(path: Path, data: dict, key: str) -> list:
    """``data[key]`` when it is a list (an absent key is the empty list), else DataFormatError."""
    value = data.get(key, [])
    if not isinstance(value, list):
        raise DataFormatError(path, f"{key!r} must be a list, got {type(value).__name__}")
    return value


def parse_scene(path: Path, data: dict) -> SceneAnnotations:
    """Validate and convert a scene.json object; anything malformed is a DataFormatError naming ``path``."""
    if not isinstance(data, dict):
        raise DataFormatError(path, "must hold a JSON object")
    objects = []
    for i, o in enumerate(_list_of(path, data, "objects")):
        if not isinstance(o, dict):
            raise DataFormatError(path, f"objects[{i}] must be an object with an 'id', got {_brief(o)}")
        if "id" not in o:
            raise DataFormatError(path, f"objects[{i}] has no 'id'")
        oid = _object_id(path, o["id"], f"objects[{i}]")
        cls = o.get("class", "prop")
        if not isinstance(cls, str) or cls not in {c.value for c in StructureClass}:
            raise DataFormatError(path, f"objects[{i}]: class {_brief(cls)} is not one of "
                                        f"{', '.join(c.value for c in StructureClass)}")
        name = o.get("name", f"object {oid}")
        if not isinstance(name, str):
            raise DataFormatError(path, f"objects[{i}]: name must be a string, got {_brief(name)}")
        objects.append(ObjectInfo(oid, name, StructureClass(cls)))
    ids = {o.id for o in objects}
    if len(ids) != len(objects):
        raise DataFormatError(path, "object ids are not unique")

    def known(i: object, where: str) -> int:
        i = _object_id(path, i, where)
        if i not in ids:
            raise DataFormatError(path, f"{where} refers to id {i}, which is not among the objects")
        return i

    support = []
    for k, t in enumerate(_list_of(path, data, "support")):
        if not isinstance(t, list) or len(t) != 3:
            raise DataFormatError(path, f"support[{k}] must be [supported, supporter, type], got {_brief(t)}")
        supported, supporter = known(t[0], f"support[{k}]"), known(t[1], f"support[{k}]")
        kind = t[2]
        try:
            if isinstance(kind, bool) or not isinstance(kind, (int, str)):
                raise ValueError
            kind = SupportType.parse(kind)
        except (ValueError, KeyError):
            raise DataFormatError(path, f"support[{k}] has an unknown type {_brief(t[2])} "
                                        "(1/below, 2/side or 3/containment)") from None
        support.append(SupportRelation(supported, supporter, kind))
    must_remove = {}
    mr = data.get("must_remove", {})
    if not isinstance(mr, dict):
        raise DataFormatError(path, "must_remove must map a target id to a list of ids")
    for key, lst in mr.items():
        if not (key.strip().isascii() and key.strip().isdigit()):   # JSON object keys are strings: "7"
            raise DataFormatError(path, f"must_remove: key {_brief(key)} is not an object id")
        tgt = known(int(key), f"must_remove[{key}]")
        if not isinstance(lst, list):
            raise DataFormatError(path, f"must_remove[{key}] must be a list of ids, got {_brief(lst)}")
        must_remove[tgt] = [known(i, f"must_remove[{key}]") for i in lst]
    precedence = []
    for k, pair in enumerate(_list_of(path, data, "precedence")):
        if not isinstance(pair, list) or len(pair) != 2:
            raise DataFormatError(path, f"precedence[{k}] must be a pair [a, b], got {_brief(pair)}")
        precedence.append((known(pair[0], f"precedence[{k}]"), known(pair[1], f"precedence[{k}]")))
    extra = {k: v for k, v in data.items() if k not in ("objects", "support", "must_remove", "precedence")}
    return SceneAnnotations(objects, support, must_remove, precedence, extra)


def read_scene(path: Path) -> SceneAnnotations:
    """Read and validate scene.json."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(path, f"not valid JSON ({exc})") from None
    except RecursionError:
        raise DataFormatError(path, "not valid JSON (nested too deeply)") from None
    return parse_scene(path, data)


def scene_to_json(ann: SceneAnnotations) -> dict:
    """A SceneAnnotations as the scene.json object."""
    out = {
        "objects": [{"id": o.id, "name": o.name, "class": o.cls.value} for o in ann.objects],
        "support": [r.as_triplet() for r in ann.support],
        "must_remove": {str(k): [int(i) for i in v] for k, v in sorted(ann.must_remove.items())},
        "precedence": [[int(a), int(b)] for a, b in ann.precedence],
    }
    out.update(ann.extra)
    return out


# ---------------------------------------------------------------- sequence

def _read_view_images(cf: Path, df: Path, lf: Path | None,
                      intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """One view's colour, raw depth and (with ``lf``) labels, each checked against camera.json's size.

    Decoded images are memoised in the process by path and file content (``READ_MEMO`` views):
    a grown sequence read again (``run --resume`` in one process, a benchmark's add) decodes only its new
    views. Copies are returned, so a caller changing an array leaves the memo as read."""
    key = tuple(_stamp(f) for f in (cf, df, lf)) + ((intr.width, intr.height),)
    with _READ_LOCK:
        images = _READ.pop(key, None)
    images = images or _decode_view_images(cf, df, lf, intr)
    with _READ_LOCK:   # read_sequence decodes in threads
        if READ_MEMO > 0:
            _READ[key] = images   # most recently used last
        while len(_READ) > max(READ_MEMO, 0):
            _READ.pop(next(iter(_READ)))
    return tuple(None if a is None else a.copy() for a in images)


READ_MEMO = 32   # views whose decoded images stay in memory (~2.7 MB each at 640x480)
_READ: dict[tuple, tuple] = {}
_READ_LOCK = threading.Lock()


def _stamp(f: Path | None) -> tuple | None:
    """A file's path and a digest of its bytes (None when it is missing: decoding then says so). Reading the
    bytes costs a small part of decoding them; size and modification time alone would miss a file rewritten
    in place with the same size within the file system's clock tick."""
    if f is None:
        return None
    try:
        data = f.read_bytes()
    except OSError:
        return (str(f), None)
    return (str(f), hashlib.blake2b(data, digest_size=16).digest())


def _decode_view_images(cf: Path, df: Path, lf: Path | None,
                        intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``_read_view_images`` without the memo."""
    color = read_color(cf)
    raw = read_depth_u16(df)
    if color.shape[:2] != (intr.height, intr.width):
        raise DataFormatError(cf, f"size {color.shape[1]}x{color.shape[0]} differs from camera.json "
                                  f"{intr.width}x{intr.height}")
    if raw.shape != color.shape[:2]:
        raise DataFormatError(df, f"size {raw.shape[1]}x{raw.shape[0]} differs from its colour image "
                                  f"{color.shape[1]}x{color.shape[0]}")
    if lf is None:
        return color, raw, None
    lab = read_png(lf)
    if lab.ndim != 2 or lab.dtype not in (np.uint8, np.uint16):
        raise DataFormatError(lf, f"labels must be single-channel 8/16-bit, got {lab.dtype} {lab.shape}")
    if lab.shape != raw.shape:
        raise DataFormatError(lf, f"size {lab.shape[1]}x{lab.shape[0]} differs from the view "
                                  f"{raw.shape[1]}x{raw.shape[0]}")
    return color, raw, lab.astype(np.int32)


def read_sequence(root: str | Path, load_labels: bool = True, views: Iterable[int] | None = None,
                  start: int = 0, stride: int = 1, max_views: int | None = None) -> Sequence:
    """Read and validate a native sequence folder (FORMAT.md).

    ``start``/``stride``/``max_views`` pick frames by file name before any image is decoded (view indices are
    positions in the pick); with ``views`` only those views are decoded now, the others when first used.
    """
    from supportmap.datasets.loaders.common import pick_views, select

    root = Path(root)
    if not root.is_dir():
        raise DataFormatError(root, "sequence folder does not exist")
    intr, circular = read_camera(root / "camera.json")
    color_files = sorted((root / "color").glob("*.png")) if (root / "color").is_dir() else []
    depth_files = sorted((root / "depth").glob("*.png")) if (root / "depth").is_dir() else []
    if not color_files:
        raise DataFormatError(root / "color", "no colour images (color/*.png)")
    if len(color_files) != len(depth_files):
        counts = f"{len(color_files)} colour images but {len(depth_files)} depth images"
        c_stems, d_stems = {f.stem for f in color_files}, {f.stem for f in depth_files}
        if c_stems - d_stems:
            raise DataFormatError(root / "depth" / f"{min(c_stems - d_stems)}.png", f"missing ({counts})")
        raise DataFormatError(root / "depth" / f"{min(d_stems - c_stems)}.png", f"has no colour image ({counts})")
    for c, d in zip(color_files, depth_files):
        if c.stem != d.stem:
            raise DataFormatError(d, f"depth file names do not match colour names ({c.name} vs {d.name})")
    label_dir = root / "labels"
    has_labels = load_labels and label_dir.is_dir()
    poses = read_poses(root / "poses.txt") if (root / "poses.txt").is_file() else {}
    for idx, pose in poses.items():
        check_rigid(pose, root / "poses.txt", f"view {idx}")
    if poses and (max(poses) >= len(color_files) or min(poses) < 0):
        raise DataFormatError(root / "poses.txt", f"pose index out of range for {len(color_files)} views")
    ann = read_scene(root / "scene.json") if (root / "scene.json").is_file() else None
    picked = select(list(range(len(color_files))), stride, max_views, start)
    if not picked:
        raise DataFormatError(root, f"no views from view {start} on ({len(color_files)} views)")
    jobs = [(color_files[i], depth_files[i], label_dir / f"{color_files[i].stem}.png" if has_labels else None)
            for i in picked]

    def decode(k: int) -> View:
        color, raw, labels = _read_view_images(*jobs[k], intr)
        return View(color, depth_to_metres(raw, intr.depth_scale), intr, poses.get(picked[k]), labels,
                    jobs[k][0].stem)

    if views is None:
        # OpenCV decodes without the GIL: a few threads read the views side by side; map keeps view order,
        # so the first bad file in view order is the one reported
        with ThreadPoolExecutor(min(READ_THREADS, len(jobs))) as pool:
            seq_views = list(pool.map(decode, range(len(jobs))))
    else:
        seq_views = pick_views(len(jobs), decode, views, root)
    if ann is not None and ann.objects and has_labels and views is None:
        seen = np.unique(np.concatenate([np.flatnonzero(np.bincount(v.labels.ravel())) for v in seq_views]))
        unknown = sorted(set(seen.tolist()) - ann.ids - {0})
        if unknown:
            log.warning("%s: label ids %s are not among scene.json's objects", label_dir, unknown[:10])
    templates = read_templates(root)
    if ann is not None:
        for tid in templates:
            if tid not in ann.ids:
                raise DataFormatError(root / "templates" / str(tid), f"template for id {tid}, which is not in scene.json")
    return Sequence(seq_views, intr, circular and len(picked) == len(color_files), ann, templates, root)


def read_templates(root: Path) -> dict[int, list[Path]]:
    """templates/<id>/*.png as {id: [paths]}; every path stays inside the sequence folder."""
    tdir = root / "templates"
    out: dict[int, list[Path]] = {}
    if not tdir.is_dir():
        return out
    base = root.resolve()
    for sub in sorted(tdir.iterdir()):
        if not sub.is_dir():
            continue
        if not sub.name.isdigit():
            raise DataFormatError(sub, "template folders must be named by a positive object id")
        files = []
        for f in sorted(sub.glob("*.png")):
            if not f.resolve().is_relative_to(base):
                raise DataFormatError(f, "template path escapes the sequence folder")
            files.append(f)
        out[int(sub.name)] = files
    return out


def write_sequence(seq: Sequence, root: str | Path, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> Path:
    """Write ``seq`` as a native folder, atomically (temporary folder beside ``root``, then rename).

    ``progress(n)`` is called after each written view (for a progress bar).
    """
    root = Path(root)
    if root.exists() and not overwrite:
        raise DataFormatError(root, "already exists (pass overwrite=True to replace it)")
    check_writable(seq, root)
    with atomic_folder(root) as tmp:
        _write_into(seq, tmp, progress)
    return root


def check_writable(seq: Sequence, root: Path) -> None:
    """Raise DataFormatError (naming ``root`` and the view) unless every view fits the native format."""
    intr = seq.intrinsics
    if not seq.views:
        raise DataFormatError(root, "sequence has no views to write")
    for i, v in enumerate(seq.views):
        what = f"view {i} ({v.name!r})" if v.name else f"view {i}"
        if v.color.dtype != np.uint8 or v.color.shape != (intr.height, intr.width, 3):
            raise DataFormatError(root, f"{what}: colour must be {intr.height}x{intr.width}x3 uint8, got "
                                        f"{v.color.dtype} {v.color.shape}")
        if v.depth.shape != (intr.height, intr.width):
            raise DataFormatError(root, f"{what}: depth shape {v.depth.shape} differs from the camera "
                                        f"{intr.height}x{intr.width}")
        if v.labels is not None and v.labels.size and (v.labels.min() < 0 or v.labels.max() > 65535):
            raise DataFormatError(root, f"{what}: label ids must lie in 0..65535 for 16-bit PNG")
        if v.labels is not None and v.labels.shape != v.depth.shape:
            raise DataFormatError(root, f"{what}: labels shape {v.labels.shape} differs from depth {v.depth.shape}")


def _write_into(seq: Sequence, root: Path, progress: Callable[[int], None] | None = None) -> None:
    intr = seq.intrinsics
    write_camera(root / "camera.json", intr, seq.circular)
    for sub in ("color", "depth"):
        (root / sub).mkdir()
    if seq.has_labels:
        (root / "labels").mkdir()
    for i, v in enumerate(seq.views):
        stem = f"{i:06d}"
        write_png(root / "color" / f"{stem}.png", v.color)
        write_png(root / "depth" / f"{stem}.png", metres_to_depth(v.depth, intr.depth_scale))
        if seq.has_labels:
            write_png(root / "labels" / f"{stem}.png", v.labels.astype(np.uint16))
        if progress is not None:
            progress(1)
    if any(v.pose is not None for v in seq.views):
        write_poses(root / "poses.txt", [v.pose for v in seq.views])
    if seq.annotations is not None:
        (root / "scene.json").write_text(json.dumps(scene_to_json(seq.annotations), indent=1) + "\n")
    for tid, files in seq.templates.items():
        tdir = root / "templates" / str(tid)
        tdir.mkdir(parents=True)
        for f in files:
            shutil.copyfile(f, tdir / Path(f).name)
