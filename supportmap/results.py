"""The result folder of FORMAT.md: written atomically (temporary folder beside OUT, then rename), read back.

Layout written by :func:`write_results`::

    poses.txt  trajectory_tum.txt  [trajectory.log]  map.ply  map_points.ply  regions/NNNNNN.png  region_table.csv
    support.json  order.json  report.html  overlays/NNNNNN.png  config.yaml  timings.json

An interrupted or failed write leaves an earlier OUT untouched and removes its
temporary folder; :func:`interrupt_guard` turns SIGTERM into KeyboardInterrupt
so that the same clean-up runs for ``kill`` as for Ctrl-C.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import yaml

from supportmap.datasets.atomic import RESULT, RESULT_FILES, atomic_folder, check_output
from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.loaders.redwood import write_log
from supportmap.datasets.native import matrix_to_quat, read_png, read_poses, write_poses

if TYPE_CHECKING:
    from supportmap.registration.tsdf import FusedMap

PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # level 1: ~5x faster than the default 3, files ~20% larger
# One fixed PNG filter and run-length zlib instead of trying every filter per row (tools/bench_pipeline.py,
# 12 views 640x480): region images 0.08 -> 0.03 CPU s and 0.23 -> 0.16 MB; overlays 0.37 -> 0.23 s, 6.2 -> 5.5 MB.
PNG_REGIONS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
               cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
PNG_PICTURES = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
                cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
WRITE_THREADS = 2  # PNG encoding in parallel: the target machine has 2 cores
_SURROGATE = re.compile("[\ud800-\udfff]")  # what UTF-8 cannot encode: undecodable file-name bytes, lone surrogates


def printable(value: object) -> str:
    """``value`` as text every writer can encode: a file-name byte that was not UTF-8 shows as ``\\xff``.

    Names come from file names (``os.fsdecode`` keeps undecodable bytes as surrogates U+DC80..U+DCFF) and
    from JSON (which may hold lone surrogates); both are shown escaped, never fatal.
    """
    text = str(value)
    if text.isascii():
        return text
    return _SURROGATE.sub(_escape_surrogate, text)


def _escape_surrogate(m: re.Match) -> str:
    code = ord(m.group())
    return f"\\x{code - 0xDC00:02x}" if 0xDC80 <= code <= 0xDCFF else f"\\u{code:04x}"


def printable_data(obj: object) -> object:
    """``obj`` (JSON-like data) with every string, keys included, made :func:`printable`."""
    if isinstance(obj, str):
        return printable(obj)
    if isinstance(obj, dict):
        return {printable(k) if isinstance(k, str) else k: printable_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [printable_data(v) for v in obj]
    return obj


@dataclass
class Results:
    """Everything a run produces, in the shapes of the result folder (ids are global region ids)."""

    view_names: list[str]
    poses: list[np.ndarray | None]
    regions: list[np.ndarray]                       # per view HxW global region ids, 0 = none
    region_ids: list[int]                           # global id of each column of ``table``
    table: np.ndarray                               # T_R: (n_views, n_regions) local ids, 0 = not seen
    support: dict                                   # support.json content
    orders: list[dict]                              # order.json "orders"
    map_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    map_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    map: FusedMap | None = None                     # the TSDF mesh (map.ply); its points are map_points
    overlays: list[np.ndarray] | None = None        # per view RGB pictures
    report_html: str | None = None
    config: dict = field(default_factory=dict)      # the resolved config (Config.model_dump)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    cpu_timings: dict[str, float] = field(default_factory=dict)  # process CPU seconds per stage (all threads)
    cache: dict[str, int] = field(default_factory=lambda: {"hits": 0, "misses": 0})
    registration: list[dict] = field(default_factory=list)   # per-pair registration quality
    warnings: list[str] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)      # global id -> display name (may be empty)
    view_ids: list[int] | None = None                        # input view index of each view (default 0..n-1)
    timestamps: list[float | None] | None = None             # source capture time of each view (TUM), else None
    physics_xml: str | None = None                           # physics.xml (MJCF) when the physics check ran

    def __post_init__(self) -> None:
        if self.view_ids is None:
            self.view_ids = list(range(len(self.view_names)))
        if self.map is not None and len(self.map_points) == 0:   # the mesh's point cloud is the map's points
            self.map_points, self.map_colors = self.map.points, self.map.point_colors

    @property
    def n_views(self) -> int:
        """Number of views in the result."""
        return len(self.view_names)

    def save(self, out: str | Path) -> Path:
        """Write the FORMAT.md result folder ``out`` atomically (see :func:`write_results`)."""
        return write_results(out, self)


# ---------------------------------------------------------------- writing

def write_results(out: str | Path, res: Results) -> Path:
    """Write ``res`` as the FORMAT.md result folder ``out``, atomically; returns ``out``."""
    check_output(out, RESULT)   # an existing folder is replaced only when it is an earlier result
    out = Path(out)
    with atomic_folder(out) as tmp:
        _write_into(tmp, res)
    return out


def _write_into(root: Path, res: Results) -> None:
    ids = [int(i) for i in res.view_ids]
    if res.physics_xml:   # --verify physics: the MJCF model of the reconstruction
        (root / "physics.xml").write_text(res.physics_xml)
    write_poses(root / "poses.txt", dict(zip(ids, res.poses)))
    write_trajectories(root, res.poses, ids, res.timestamps,
                       redwood_log=bool(res.config.get("output", {}).get("redwood_log", False)))
    write_map(root, res)
    images: list[tuple[Path, np.ndarray, bool]] = []  # (file, image, is RGB); converted while writing
    (root / "regions").mkdir()
    for i, reg in enumerate(res.regions):
        if reg.max(initial=0) > 65535 or reg.min(initial=0) < 0:
            raise DataFormatError(root / "regions", f"view {i}: global ids must fit in 16 bits")
        images.append((root / "regions" / f"{ids[i]:06d}.png", reg.astype(np.uint16, copy=False), False))
    if res.overlays is not None:
        (root / "overlays").mkdir()
        images += [(root / "overlays" / f"{ids[i]:06d}.png", img, True) for i, img in enumerate(res.overlays)]
    with ThreadPoolExecutor(WRITE_THREADS) as pool:   # cv2 releases the GIL while encoding
        list(pool.map(lambda item: _imwrite(item[0], cv2.cvtColor(item[1], cv2.COLOR_RGB2BGR) if item[2]
                                            else item[1], PNG_PICTURES if item[2] else PNG_REGIONS), images))
    (root / "region_table.csv").write_text(format_region_table(res.region_ids, res.table, ids))
    # names (views, regions) come from input files: written escaped where UTF-8 cannot encode them
    (root / "support.json").write_text(json.dumps(printable_data(res.support), indent=1) + "\n")
    (root / "order.json").write_text(json.dumps(printable_data({"orders": res.orders}), indent=1) + "\n")
    if res.report_html is not None:
        (root / "report.html").write_text(printable(res.report_html), encoding="utf-8")
    (root / "config.yaml").write_text(yaml.safe_dump(res.config, sort_keys=False))
    meta = {"views": list(res.view_names), "timings": res.timings, "cache": res.cache,
            "registration": res.registration, "warnings": res.warnings,
            "names": {str(k): v for k, v in sorted(res.names.items())}}
    (root / "timings.json").write_text(json.dumps(printable_data(meta), indent=1) + "\n")


def write_map(root: Path, res: Results) -> None:
    """map.ply (the TSDF mesh: colour and global region id per vertex) and map_points.ply (the fused points).

    Without a mesh (``res.map`` None) map.ply holds the points as map_points.ply does. The points are the
    mesh's own (``res.map.points``) where it has them, else ``res.map_points``.
    """
    if res.map is None:
        write_ply(root / "map_points.ply", res.map_points, res.map_colors)
        write_ply(root / "map.ply", res.map_points, res.map_colors)
    elif len(res.map.points) == 0 and len(res.map_points):
        write_ply(root / "map_points.ply", res.map_points, res.map_colors)
        write_ply(root / "map.ply", res.map.vertices, res.map.colors, res.map.regions, res.map.triangles)
    else:
        write_fused_map(root, res.map)


def write_fused_map(root: Path, fused: FusedMap) -> None:
    """map.ply (mesh with colour and region per vertex) and map_points.ply (its point cloud) into ``root``."""
    write_ply(root / "map.ply", fused.vertices, fused.colors, fused.regions, fused.triangles)
    write_ply(root / "map_points.ply", fused.points, fused.point_colors)


def format_tum_trajectory(poses: list[np.ndarray | None], ids: list[int],
                          timestamps: list[float | None] | None = None) -> str:
    """The text of trajectory_tum.txt: ``timestamp tx ty tz qx qy qz qw`` per posed view (TUM RGB-D, evo).

    The timestamp is the source's capture time where every view has one, else the view index.
    """
    stamps = list(timestamps) if timestamps is not None else [None] * len(ids)
    if len(stamps) != len(ids) or any(t is None for t in stamps):
        stamps = [float(i) for i in ids]
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, pose in sorted(zip(stamps, poses), key=lambda tp: tp[0]):
        if pose is None:
            continue
        q = matrix_to_quat(pose[:3, :3])
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *q)))
    return "\n".join(lines) + "\n"


def write_trajectories(root: Path, poses: list[np.ndarray | None], ids: list[int],
                       timestamps: list[float | None] | None = None, redwood_log: bool = False) -> None:
    """trajectory_tum.txt beside poses.txt, and with ``redwood_log`` trajectory.log (posed views only)."""
    Path(root, "trajectory_tum.txt").write_text(format_tum_trajectory(poses, ids, timestamps))
    if redwood_log:
        posed = [(i, p) for i, p in zip(ids, poses) if p is not None]
        write_log(Path(root, "trajectory.log"), [p for _, p in posed], [i for i, _ in posed])


def _imwrite(path: Path, img: np.ndarray, params: list[int] = PNG_FAST) -> None:
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise DataFormatError(path, "cannot encode PNG")
    path.write_bytes(buf.tobytes())


def format_region_table(region_ids: list[int], table: np.ndarray, view_ids: list[int] | None = None) -> str:
    """T_R as CSV: header ``view,<global id>...``, then per view its index and local ids (0 = not seen)."""
    table = np.asarray(table, dtype=np.int64).reshape(-1, len(region_ids))
    view_ids = list(range(len(table))) if view_ids is None else view_ids
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["view", *[int(g) for g in region_ids]])
    for v, row in zip(view_ids, table):
        w.writerow([int(v), *[int(x) for x in row]])
    return buf.getvalue()


def parse_region_table(path: Path) -> tuple[list[int], np.ndarray, list[int]]:
    """Read region_table.csv into (global ids, (n_views, n_regions) local ids, view indices)."""
    rows = list(csv.reader(Path(path).read_text().splitlines()))
    if not rows or not rows[0] or rows[0][0] != "view":
        raise DataFormatError(path, "region table must start with a 'view,<global id>...' header")
    try:
        ids = [int(x) for x in rows[0][1:]]
        body = np.array([[int(x) for x in r[1:]] for r in rows[1:]], dtype=np.int64)
        views = [int(r[0]) for r in rows[1:]]
    except ValueError:
        raise DataFormatError(path, "region table cells must be integers") from None
    if any(len(r) != len(ids) + 1 for r in rows[1:]):
        raise DataFormatError(path, "every row must have one cell per global region")
    return ids, body.reshape(len(rows) - 1, len(ids)), views


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray, regions: np.ndarray | None = None,
              triangles: np.ndarray | None = None) -> None:
    """Write a coloured point cloud or mesh as binary little-endian PLY, through a temporary file and a rename.

    Vertex properties x y z (float32), red green blue (uint8), with ``regions`` also region (int32, global
    region id, 0 = none); with ``triangles`` a face element of vertex_indices (uchar count, int32 indices).
    """
    path = Path(path)
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    colors = np.asarray(colors)   # uint8, or 0..255 values of another type (rounded)
    col = (colors if colors.dtype == np.uint8 else np.clip(np.rint(colors), 0, 255).astype(np.uint8)).reshape(-1, 3)
    if len(col) != len(pts):
        raise DataFormatError(path, f"{len(pts)} points but {len(col)} colours")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if regions is not None:
        reg = np.asarray(regions).reshape(-1)
        if len(reg) != len(pts):
            raise DataFormatError(path, f"{len(pts)} points but {len(reg)} region ids")
        fields.append(("region", "<i4"))
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    if regions is not None:
        rec["region"] = reg
    header = [f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"]
    header += [f"property {_PLY_TYPES[np.dtype(t).str]} {name}\n" for name, t in fields]
    faces = None
    if triangles is not None:
        tri = np.asarray(triangles).reshape(-1, 3)
        if len(tri) and (tri.min() < 0 or tri.max() >= len(pts)):
            raise DataFormatError(path, f"triangle indices outside the {len(pts)} vertices")
        faces = np.empty(len(tri), dtype=_FACE)
        faces["n"] = 3
        faces["i"] = tri
        header.append(f"element face {len(tri)}\nproperty list uchar int vertex_indices\n")
    header.append("end_header\n")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write("".join(header).encode("ascii"))
            f.write(rec.tobytes())
            if faces is not None:
                f.write(faces.tobytes())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


_PLY_TYPES = {"<f4": "float", "|u1": "uchar", "<i4": "int"}
_PLY_DTYPES = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1", "int": "<i4", "int32": "<i4",
               "double": "<f8", "float64": "<f8", "char": "i1", "short": "<i2", "ushort": "<u2", "uint": "<u4"}
_FACE = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
_COLOR_NAMES = (("red", "r"), ("green", "g"), ("blue", "b"))


@dataclass
class PlyData:
    """What :func:`read_ply` returns: vertices, colours, region ids (None when absent), triangles (None: a cloud)."""

    points: np.ndarray             # (N, 3) float32
    colors: np.ndarray             # (N, 3) uint8
    regions: np.ndarray | None     # (N,) int32
    triangles: np.ndarray | None   # (M, 3) int32

    def __iter__(self):            # points, colors = read_ply(path), as before meshes
        return iter((self.points, self.colors))


def read_ply(path: Path) -> PlyData:
    """Read a binary little-endian PLY as :func:`write_ply` writes it (any scalar vertex properties, triangles)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise DataFormatError(path, "not a PLY file")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise DataFormatError(path, "expected a binary little-endian PLY")
    elements: list[tuple[str, int, list]] = []
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("format", "comment", "obj_info"):
            continue
        if words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
        else:
            raise DataFormatError(path, f"unreadable PLY header line {line!r}")
    body = memoryview(data)[end + len(b"end_header\n"):]
    offset = 0
    verts = tris = None
    for name, count, props in elements:
        if name == "face":
            if props != [["list", "uchar", "int", "vertex_indices"]]:
                raise DataFormatError(path, "faces must be 'property list uchar int vertex_indices'")
            if len(body) - offset < count * _FACE.itemsize:
                raise DataFormatError(path, "PLY is truncated")
            faces = np.frombuffer(body, dtype=_FACE, count=count, offset=offset)
            offset += count * _FACE.itemsize
            if count and (faces["n"] != 3).any():
                raise DataFormatError(path, "only triangle faces are supported")
            tris = faces["i"].astype(np.int32)
            continue
        if any(p[0] == "list" or p[0] not in _PLY_DTYPES for p in props):
            raise DataFormatError(path, f"element {name}: only scalar properties of known types are supported")
        dt = np.dtype([(p[1], _PLY_DTYPES[p[0]]) for p in props])
        if len(body) - offset < count * dt.itemsize:
            raise DataFormatError(path, "PLY is truncated")
        rec = np.frombuffer(body, dtype=dt, count=count, offset=offset)
        offset += count * dt.itemsize
        if name == "vertex":
            verts = rec
    if verts is None or not {"x", "y", "z"} <= set(verts.dtype.names):
        raise DataFormatError(path, "expected a vertex element with x, y, z")
    pts = np.stack([verts["x"], verts["y"], verts["z"]], axis=1).astype(np.float32)
    names = set(verts.dtype.names)
    cols = [next((n for n in pair if n in names), None) for pair in _COLOR_NAMES]
    col = (np.stack([verts[c] for c in cols], axis=1).astype(np.uint8) if all(cols)
           else np.zeros((len(pts), 3), np.uint8))
    reg = verts["region"].astype(np.int32) if "region" in names else None
    if tris is not None and len(tris) and (tris.min() < 0 or tris.max() >= len(pts)):
        raise DataFormatError(path, f"face indices outside the {len(pts)} vertices")
    return PlyData(pts, col, reg, tris)


# ---------------------------------------------------------------- reading

def read_results(out: str | Path) -> Results:
    """Read a result folder written by :func:`write_results` (raises DataFormatError when incomplete)."""
    out = Path(out)
    if not out.is_dir():
        raise DataFormatError(out, "result folder does not exist")
    for name in RESULT_FILES:
        if not (out / name).is_file():
            raise DataFormatError(out / name, "missing from the result folder")
    region_files = sorted((out / "regions").glob("*.png")) if (out / "regions").is_dir() else []
    regions = [read_png(f).astype(np.int32) for f in region_files]
    view_ids = [int(f.stem) for f in region_files]
    pose_map = read_poses(out / "poses.txt")
    poses = [pose_map.get(i) for i in view_ids]
    ids, table, rows = parse_region_table(out / "region_table.csv")
    if rows != view_ids:
        raise DataFormatError(out / "region_table.csv", f"rows for views {rows} but region images for {view_ids}")
    support = _read_json(out / "support.json")
    orders = _read_json(out / "order.json").get("orders", [])
    ply = read_ply(out / "map.ply")
    pts, col, fused = ply.points, ply.colors, None
    if ply.triangles is not None:   # a mesh map: its points are map_points.ply
        from supportmap.registration.tsdf import FusedMap

        cloud = read_ply(out / "map_points.ply") if (out / "map_points.ply").is_file() else ply
        pts, col = cloud.points, cloud.colors
        fused = FusedMap(ply.points, ply.triangles, ply.colors, ply.regions, pts, col)
    overlays = None
    if (out / "overlays").is_dir():
        overlays = [cv2.cvtColor(read_png(f), cv2.COLOR_BGR2RGB) for f in sorted((out / "overlays").glob("*.png"))]
    report = (out / "report.html").read_text(encoding="utf-8") if (out / "report.html").is_file() else None
    config = yaml.safe_load((out / "config.yaml").read_text()) or {}
    meta = _read_json(out / "timings.json") if (out / "timings.json").is_file() else {}
    names = [f.stem for f in region_files]
    return Results(view_names=meta.get("views", names), poses=poses, regions=regions, region_ids=ids, table=table,
                   support=support, orders=orders, map_points=pts, map_colors=col, map=fused, overlays=overlays,
                   report_html=report, config=config, timings=meta.get("timings", {}),
                   cache=meta.get("cache", {"hits": 0, "misses": 0}), registration=meta.get("registration", []),
                   warnings=meta.get("warnings", []),
                   names={int(k): v for k, v in meta.get("names", {}).items()}, view_ids=view_ids)


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(path, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DataFormatError(path, "must hold a JSON object")
    return data
