"""PCD v0.7 point-cloud files (PCL): header parsing, ascii / binary / binary_compressed (LZF) data, writer."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import DataFormatError

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
          ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
MAX_POINTS = 8192 * 8192  # refuse absurd headers before allocating
HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def lzf_decompress(src: bytes, out_size: int) -> bytes:
    """Decompress an LZF stream (liblzf format, as PCL's binary_compressed) to exactly ``out_size`` bytes."""
    try:
        out = _lzf_decompress_h5py(bytes(src), out_size)
    except Exception:  # no h5py, or its filter refused the stream: the pure-python decoder says why
        out = None
    if out is not None and len(out) == out_size:
        return out
    return lzf_decompress_python(src, out_size)


def _lzf_decompress_h5py(src: bytes, out_size: int) -> bytes | None:
    """liblzf through h5py's bundled LZF filter (one raw chunk in an in-memory HDF5 file): ~20x the Python speed."""
    import h5py

    if out_size <= 0:
        return None
    with h5py.File(io.BytesIO(), "w") as f:
        d = f.create_dataset("d", shape=(out_size,), dtype="u1", chunks=(out_size,), compression="lzf")
        d.id.write_direct_chunk((0,), src, filter_mask=0)
        return d[...].tobytes()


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


def lzf_compress_literal(data: bytes) -> bytes:
    """A valid (uncompressing) LZF stream of ``data``: literal runs only; used to write binary_compressed files."""
    data = bytes(data)
    parts = []
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        parts.append(bytes([len(chunk) - 1]) + chunk)
    return b"".join(parts)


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


def read_pcd(path: str | Path) -> tuple[dict[str, np.ndarray], int, int]:
    """Read a PCD file into ({field: array of POINTS values}, width, height); ascii, binary or binary_compressed."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "file does not exist")
    raw = path.read_bytes()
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
    kind = header["DATA"][0].lower()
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
        if len(body) < rec.itemsize * npts:
            raise DataFormatError(path, f"PCD binary data is truncated ({len(body)} of {rec.itemsize * npts} bytes)")
        arr = np.frombuffer(body, dtype=rec, count=npts)
        for i, (f, c) in enumerate(zip(fields, counts)):
            v = arr[f"{f}_{i}"]
            out[f] = np.ascontiguousarray(v if c > 1 else v[:, 0])
        return out, width, height
    if kind == "binary_compressed":
        if len(body) < 8:
            raise DataFormatError(path, "PCD binary_compressed data is truncated (no size words)")
        csize, usize = (int(x) for x in np.frombuffer(body[:8], dtype="<u4"))
        expected = sum(dt.itemsize * c for dt, c in zip(dtypes, counts)) * npts
        if usize != expected:
            raise DataFormatError(path, f"PCD uncompressed size {usize} does not match the header ({expected} bytes)")
        if len(body) < 8 + csize:
            raise DataFormatError(path, f"PCD compressed data is truncated ({len(body) - 8} of {csize} bytes)")
        try:
            data = lzf_decompress(body[8:8 + csize], usize)
        except ValueError as exc:
            raise DataFormatError(path, f"PCD compressed data is corrupt ({exc})") from None
        off = 0
        for f, dt, c in zip(fields, dtypes, counts):  # binary_compressed stores each field contiguously
            n = dt.itemsize * c * npts
            v = np.frombuffer(data, dtype=dt, count=c * npts, offset=off)
            out[f] = v.reshape(npts, c) if c > 1 else v.copy()
            off += n
        return out, width, height
    raise DataFormatError(path, f"PCD DATA {kind!r} is not supported (ascii, binary, binary_compressed)")


def write_pcd(path: str | Path, fields: dict[str, np.ndarray], width: int, height: int,
              data: str = "binary_compressed") -> None:
    """Write single-count fields (each ``width*height`` values) as a PCD v0.7 file."""
    names = list(fields)
    arrays = [np.ascontiguousarray(np.asarray(fields[f]).reshape(-1)) for f in names]
    for a in arrays:
        if a.size != width * height:
            raise ValueError(f"every field needs {width * height} values")
    codes = {"f": "F", "u": "U", "i": "I"}
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(names),
            "SIZE " + " ".join(str(a.dtype.itemsize) for a in arrays),
            "TYPE " + " ".join(codes[a.dtype.kind] for a in arrays), "COUNT " + " ".join("1" for _ in arrays),
            f"WIDTH {width}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {width * height}",
            f"DATA {data}"]
    blob = ("\n".join(head) + "\n").encode("ascii")
    if data == "ascii":
        cols = np.stack([a.astype(np.float64) for a in arrays], axis=1)
        body = "\n".join(" ".join(repr(float(x)) if a.dtype.kind == "f" else str(int(x))
                                  for x, a in zip(row, arrays)) for row in cols).encode("ascii") + b"\n"
    elif data == "binary":
        rec = np.empty(width * height, dtype=[(f"f{i}", a.dtype.newbyteorder("<")) for i, a in enumerate(arrays)])
        for i, a in enumerate(arrays):
            rec[f"f{i}"] = a
        body = rec.tobytes()
    elif data == "binary_compressed":
        plain = b"".join(a.astype(a.dtype.newbyteorder("<")).tobytes() for a in arrays)
        comp = lzf_compress_literal(plain)
        body = np.array([len(comp), len(plain)], dtype="<u4").tobytes() + comp
    else:
        raise ValueError(f"unknown PCD data kind {data!r}")
    Path(path).write_bytes(blob + body)
