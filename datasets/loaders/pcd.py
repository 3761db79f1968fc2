"""PCD v0.7 point-cloud files (PCL): header checks, ascii / binary / binary_compressed (LZF) data, writer.

Data are decoded and encoded by pypcd4 (LZF in C through python-neo-lzf): an OSD cloud (640x480, LZF) reads
in about 10 ms instead of 362 ms with the pure-Python LZF decoder, and the writer compresses (the former writer
emitted LZF literal runs only, larger than the raw data). The header is checked here first, so a broken or
absurd file is refused with its problem named before anything is allocated. ``read_pcd_python`` is the former
numpy / pure-Python reader, kept as the reference the pypcd4 path is tested against.
"""

from __future__ import annotations

import io
from pathlib import Path

import lzf
import numpy as np

from supportmap.datasets.errors import DataFormatError

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
          ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
MAX_POINTS = 8192 * 8192  # refuse absurd headers before allocating
HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def lzf_decompress(src: bytes, out_size: int) -> bytes:
    """Decompress an LZF stream (liblzf format, as PCL's binary_compressed) to exactly ``out_size`` bytes."""
    out = lzf.decompress(bytes(src), out_size) if out_size > 0 else None
    if out is not None and len(out) == out_size:
        return out
    return lzf_decompress_python(src, out_size)   # refused or short: the pure-python decoder says why


def lzf_decompress_python(src: bytes, out_size: int) -> bytes:
    """Pure-python LZF decoder: literal runs (ctrl < 32) and back references (3-bit length, 13-bit offset)."""
    out = bytearray()
    ip, n = 0, len(src)
    try:
        while ip < n:
            ctrl = src[ip]
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                ip += 1
                if ip + ctrl + 1 > n:
                    raise ValueError("literal run past the end of the stream")
                out += src[ip:ip + ctrl + 1]
                ip += ctrl + 1
            else:  # back reference: length in the top 3 bits (7 = extended), offset in 13 bits
                ln = ctrl >> 5
                if ln == 7:
                    ln = 7 + src[ip + 1]
                    ip += 1
                dist = ((ctrl & 0x1F) << 8) + src[ip + 1] + 1
                ip += 2
                ln += 2
                if dist > len(out):
                    raise ValueError("back reference before the start of the output")
                if dist >= ln:
                    s = len(out) - dist
                    out += out[s:s + ln]
                else:  # overlapping copy repeats the last `dist` bytes
                    chunk = out[-dist:]
                    out += (chunk * (ln // dist + 1))[:ln]
    except IndexError:
        raise ValueError("compressed stream ends in the middle of a token") from None
    if len(out) != out_size:
        raise ValueError(f"decompressed {len(out)} bytes, header promised {out_size}")
    return bytes(out)


def _parse_header(path: Path, raw: bytes) -> tuple[dict, int]:
    """Header fields and the byte offset where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataFormatError(path, "PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA"):
        if key not in header:
            raise DataFormatError(path, f"PCD header misses {key}")
    return header, pos


def _layout(path: Path, raw: bytes) -> tuple[list[str], list[np.dtype], list[int], int, int, int, str, int]:
    """The checked header of a PCD file: fields, dtypes, counts, width, height, points, DATA kind, data offset."""
    header, pos = _parse_header(path, raw)
    fields = header["FIELDS"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    try:
        width, height = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
        npts = int(header.get("POINTS", [width * height])[0])
        dtypes = [np.dtype(_TYPES[(t.upper(), int(s))]) for t, s in zip(header["TYPE"], header["SIZE"])]
    except (KeyError, ValueError, IndexError):
        raise DataFormatError(path, "PCD header has invalid WIDTH/HEIGHT/POINTS/TYPE/SIZE") from None
    if not (len(fields) == len(dtypes) == len(counts)):
        raise DataFormatError(path, "PCD header: FIELDS, SIZE, TYPE and COUNT differ in length")
    if width <= 0 or height <= 0 or width * height != npts or npts > MAX_POINTS:
        raise DataFormatError(path, f"PCD size {width}x{height} with {npts} points is inconsistent or absurd")
    return fields, dtypes, counts, width, height, npts, header["DATA"][0].lower(), pos


def _check_body(path: Path, kind: str, body: bytes, dtypes: list[np.dtype], counts: list[int], npts: int) -> None:
    """DataFormatError when the data after the header cannot hold what the header promises."""
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise DataFormatError(path, f"PCD DATA {kind!r} is not supported (ascii, binary, binary_compressed)")
    expected = sum(dt.itemsize * c for dt, c in zip(dtypes, counts)) * npts
    if kind == "binary" and len(body) < expected:
        raise DataFormatError(path, f"PCD binary data is truncated ({len(body)} of {expected} bytes)")
    if kind == "binary_compressed":
        if len(body) < 8:
            raise DataFormatError(path, "PCD binary_compressed data is truncated (no size words)")
        csize, usize = (int(x) for x in np.frombuffer(body[:8], dtype="<u4"))
        if usize != expected:
            raise DataFormatError(path, f"PCD uncompressed size {usize} does not match the header ({expected} bytes)")
        if len(body) < 8 + csize:
            raise DataFormatError(path, f"PCD compressed data is truncated ({len(body) - 8} of {csize} bytes)")


def _checked_file(path: Path) -> tuple[bytes, tuple[list[str], list[np.dtype], list[int], int, int, int, str, int]]:
    """The bytes of a PCD file and its ``_layout``, once the data after the header can hold what it promises."""
    if not path.is_file():
        raise DataFormatError(path, "file does not exist")
    raw = path.read_bytes()
    layout = _layout(path, raw)
    fields, dtypes, counts, width, height, npts, kind, pos = layout
    _check_body(path, kind, raw[pos:], dtypes, counts, npts)
    return raw, layout


def read_pcd(path: str | Path) -> tuple[dict[str, np.ndarray], int, int]:
    """Read a PCD file into ({field: array of POINTS values}, width, height); ascii, binary or binary_compressed."""
    path = Path(path)
    raw, (fields, dtypes, counts, width, height, npts, kind, pos) = _checked_file(path)
    from pypcd4 import PointCloud   # here, not at import: pypcd4 is ~0.2 s of every command's start-up

    try:
        cloud = PointCloud.from_fileobj(io.BytesIO(raw))
    except Exception as exc:  # noqa: BLE001 - pypcd4 raises ValueError, RuntimeError, struct.error, ...
        what = {"ascii": "ascii data is not numbers", "binary_compressed": "compressed data is corrupt"}.get(kind, "data")
        raise DataFormatError(path, f"PCD {what} ({type(exc).__name__}: {exc})") from None
    data = cloud.pc_data
    if data.shape != (npts,):
        raise DataFormatError(path, f"PCD {kind} data holds {data.size} points, the header {npts}")
    names = list(data.dtype.names)   # a field of COUNT c is c columns (pypcd4 names them field__0000, ...)
    out: dict[str, np.ndarray] = {}
    col = 0
    for f, dt, c in zip(fields, dtypes, counts):
        cols = [np.ascontiguousarray(data[n]).astype(dt, copy=False) for n in names[col:col + c]]
        out[f] = cols[0] if c == 1 else np.stack(cols, axis=1)
        col += c
    return out, width, height


def read_pcd_python(path: str | Path) -> tuple[dict[str, np.ndarray], int, int]:
    """The former reader (numpy, pure-Python LZF): same answers as :func:`read_pcd`, 30x slower on LZF data."""
    path = Path(path)
    raw, (fields, dtypes, counts, width, height, npts, kind, pos) = _checked_file(path)
    body = raw[pos:]
    out: dict[str, np.ndarray] = {}
    if kind == "ascii":
        try:
            table = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise DataFormatError(path, f"PCD ascii data is not numbers ({exc})") from None
        if table.shape != (npts, sum(counts)):
            raise DataFormatError(path, f"PCD ascii data has shape {table.shape}, expected ({npts}, {sum(counts)})")
        col = 0
        for f, dt, c in zip(fields, dtypes, counts):
            vals = table[:, col:col + c]
            out[f] = (vals if c > 1 else vals[:, 0]).astype(dt)
            col += c
        return out, width, height
    if kind == "binary":
        rec = np.dtype([(f"{f}_{i}", dt, (c,)) for i, (f, dt, c) in enumerate(zip(fields, dtypes, counts))])
        arr = np.frombuffer(body, dtype=rec, count=npts)
        for i, (f, c) in enumerate(zip(fields, counts)):
            v = arr[f"{f}_{i}"]
            out[f] = np.ascontiguousarray(v if c > 1 else v[:, 0])
        return out, width, height
    csize, usize = (int(x) for x in np.frombuffer(body[:8], dtype="<u4"))   # binary_compressed
    try:
        data = lzf_decompress_python(body[8:8 + csize], usize)
    except ValueError as exc:
        raise DataFormatError(path, f"PCD compressed data is corrupt ({exc})") from None
    off = 0
    for f, dt, c in zip(fields, dtypes, counts):  # binary_compressed stores each field contiguously
        n = dt.itemsize * c * npts
        v = np.frombuffer(data, dtype=dt, count=c * npts, offset=off)
        out[f] = v.reshape(npts, c) if c > 1 else v.copy()
        off += n
    return out, width, height


def write_pcd(path: str | Path, fields: dict[str, np.ndarray], width: int, height: int,
              data: str = "binary_compressed") -> None:
    """Write single-count fields (each ``width*height`` values) as a PCD v0.7 file (binary data through pypcd4)."""
    names = list(fields)
    arrays = [np.ascontiguousarray(np.asarray(fields[f]).reshape(-1)) for f in names]
    for a in arrays:
        if a.size != width * height:
            raise ValueError(f"every field needs {width * height} values")
    if data == "ascii":   # repr keeps every float exact (pypcd4's ascii writer rounds to 10 decimals)
        codes = {"f": "F", "u": "U", "i": "I"}
        head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(names),
                "SIZE " + " ".join(str(a.dtype.itemsize) for a in arrays),
                "TYPE " + " ".join(codes[a.dtype.kind] for a in arrays), "COUNT " + " ".join("1" for _ in arrays),
                f"WIDTH {width}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {width * height}",
                "DATA ascii"]
        cols = np.stack([a.astype(np.float64) for a in arrays], axis=1)
        body = "\n".join(" ".join(repr(float(x)) if a.dtype.kind == "f" else str(int(x))
                                  for x, a in zip(row, arrays)) for row in cols)
        Path(path).write_bytes(("\n".join(head) + "\n" + body + "\n").encode("ascii"))
        return
    from pypcd4 import Encoding, PointCloud

    encoding = {"binary": Encoding.BINARY, "binary_compressed": Encoding.BINARY_COMPRESSED}.get(data)
    if encoding is None:
        raise ValueError(f"unknown PCD data kind {data!r}")
    little = [a.astype(a.dtype.newbyteorder("<"), copy=False) for a in arrays]
    cloud = PointCloud.from_points(little, names, [a.dtype for a in little])
    cloud = PointCloud(cloud.metadata.derive(width=int(width), height=int(height)), cloud.pc_data)
    buf = io.BytesIO()   # pypcd4 rewinds and writes binary when LZF cannot shrink the data: a buffer allows that
    cloud.save(buf, encoding=encoding)
    Path(path).write_bytes(buf.getvalue())
