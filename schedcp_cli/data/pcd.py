"""Point Cloud Data (``.pcd``) files, as the OpenCOOD datasets store their LiDAR sweeps: ASCII and binary encodings.

Only what a LiDAR sweep needs: the ``x y z`` fields and ``intensity`` (0 when the file has none), every field of one
number (``COUNT 1``), unorganised (``HEIGHT 1``) or organised clouds alike. Any other field is read past and dropped.
The header is checked against the data: a file whose ``POINTS`` disagrees with ``WIDTH x HEIGHT``, or whose binary
body is not ``POINTS`` records long, or whose ASCII body holds another number of values, is refused naming the file.
``binary_compressed`` (LZF) is refused with a hint: convert it once with ``pcl_convert_pcd_ascii_binary``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError

HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
MAX_HEADER_BYTES = 4096  # a PCD header is a dozen short lines
_NUMPY_TYPE = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
               ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
MAX_POINTS = 50_000_000  # a sweep of more points is a corrupt header, refused before anything is allocated
MAX_PCD_BYTES = 2 ** 31  # checked before the file is read


def _header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The header's keys and the byte offset where the data starts."""
    fields: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in fields:
        end = raw.find(b"\n", pos)
        if end < 0 or end > MAX_HEADER_BYTES:
            raise DataError(f"{path}: not a PCD file (no DATA line in the first {MAX_HEADER_BYTES} bytes)")
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataError(f"{path}: not a PCD file (the header is not ASCII text)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in HEADER_KEYS:
            raise DataError(f"{path}: not a PCD file (unknown header line '{line[:40]}')")
        fields[key] = values
    missing = [k for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS") if k not in fields]
    if missing:
        raise DataError(f"{path}: the PCD header has no {', '.join(missing)} line")
    return fields, pos


def _layout(path: Path, h: dict[str, list[str]]) -> tuple[list[str], np.dtype, int]:
    """Field names, the numpy record type, and the number of points (checked against WIDTH x HEIGHT)."""
    names = h["FIELDS"]
    count = h.get("COUNT", ["1"] * len(names))
    if not (len(h["SIZE"]) == len(h["TYPE"]) == len(count) == len(names)):
        raise DataError(f"{path}: the PCD header's FIELDS, SIZE, TYPE and COUNT lines differ in length")
    if any(c != "1" for c in count):
        raise DataError(f"{path}: PCD fields of COUNT > 1 are not read (COUNT {' '.join(count)})")
    if not {"x", "y", "z"} <= set(names):
        raise DataError(f"{path}: the PCD has no x, y, z fields (FIELDS {' '.join(names)})")
    try:
        kinds = [_NUMPY_TYPE[(t, int(s))] for t, s in zip(h["TYPE"], h["SIZE"], strict=True)]
        width, height, points = int(h["WIDTH"][0]), int(h["HEIGHT"][0]), int(h["POINTS"][0])
    except (KeyError, ValueError, IndexError):
        raise DataError(f"{path}: malformed PCD header (TYPE {' '.join(h['TYPE'])}, SIZE {' '.join(h['SIZE'])})") \
            from None
    if points != width * height or not 0 <= points <= MAX_POINTS:
        raise DataError(f"{path}: the PCD header says POINTS {points} but WIDTH x HEIGHT = {width} x {height}"
                        if points != width * height else f"{path}: POINTS {points} is beyond {MAX_POINTS:,}")
    unique = [n if names.count(n) == 1 else f"{n}_{i}" for i, n in enumerate(names)]  # '_' padding fields repeat
    return unique, np.dtype(list(zip(unique, kinds, strict=True))), points


def read_pcd(path: str | Path) -> np.ndarray:
    """A ``.pcd`` sweep as (P, 4) float32: x, y, z, intensity (0 when the file has no intensity field)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: point cloud file not found")
    size = path.stat().st_size
    if size > MAX_PCD_BYTES:
        raise DataError(f"{path}: {size:,} bytes, more than the {MAX_PCD_BYTES:,} a LiDAR sweep's PCD may hold")
    raw = path.read_bytes()
    h, start = _header(path, raw)
    names, dtype, n = _layout(path, h)
    encoding = (h["DATA"] or ["?"])[0].lower()
    body = memoryview(raw)[start:]
    if encoding == "binary":
        if len(body) != n * dtype.itemsize:
            raise DataError(f"{path}: the PCD header says {n} points of {dtype.itemsize} bytes, the binary data "
                            f"holds {len(body)} bytes")
        if names[:4] == ["x", "y", "z", "intensity"] and dtype == np.dtype([(k, "<f4") for k in names]):
            return np.frombuffer(body, dtype="<f4", count=n * len(names)).reshape(n, len(names))[:, :4].copy()
        rec = np.frombuffer(body, dtype=dtype, count=n)
        cols = [rec[k].astype(np.float32) for k in ("x", "y", "z")]
        cols.append(rec["intensity"].astype(np.float32) if "intensity" in names else np.zeros(n, np.float32))
        return np.stack(cols, axis=1) if n else np.zeros((0, 4), np.float32)
    if encoding == "ascii":
        try:
            values = np.array(bytes(body).split(), dtype=np.float64)
        except ValueError:
            raise DataError(f"{path}: the PCD's ASCII data holds a value that is not a number") from None
        if values.size != n * len(names):
            raise DataError(f"{path}: the PCD header says {n} points of {len(names)} fields, the ASCII data holds "
                            f"{values.size} values")
        table = values.reshape(n, len(names))
        idx = [names.index(k) for k in ("x", "y", "z")]
        out = np.zeros((n, 4), np.float32)
        out[:, :3] = table[:, idx]
        if "intensity" in names:
            out[:, 3] = table[:, names.index("intensity")]
        return out
    if encoding == "binary_compressed":
        raise DataError(f"{path}: binary_compressed PCD is not read",
                        hint="convert it once to binary, e.g. with pcl_convert_pcd_ascii_binary")
    raise DataError(f"{path}: unknown PCD data encoding '{encoding}' (expected ascii or binary)")


def write_pcd(path: str | Path, points: np.ndarray, encoding: str = "binary") -> None:
    """Write (P, 4) x, y, z, intensity as a PCD v0.7 file, float32 fields, ``ascii`` or ``binary``."""
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 4)
    n = len(pts)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
              f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
              f"DATA {encoding}\n").encode("ascii")
    if encoding == "binary":
        body = pts.astype("<f4").tobytes()
    elif encoding == "ascii":  # repr of a float32 round trips: 9 significant digits
        body = "".join(f"{x:.9g} {y:.9g} {z:.9g} {i:.9g}\n" for x, y, z, i in pts.tolist()).encode("ascii")
    else:
        raise ValueError(f"unknown PCD encoding {encoding!r}")
    Path(path).write_bytes(header + body)


__all__ = ["read_pcd", "write_pcd"]
