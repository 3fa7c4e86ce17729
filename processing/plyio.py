"""PLY point clouds with an optional per-point ``stock_id``: ascii, binary little- and big-endian.

Only the ``vertex`` element is read (other elements are skipped); its scalar properties come back as
arrays. Coordinates are written as ``double``: a float32 keeps only ~0.5 m at UTM northings (5e6 m).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import PlyError

logger = logging.getLogger(__name__)

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NAMES = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class PointCloud:
    points: np.ndarray  # (N, 3) float64
    stock_id: np.ndarray | None = None  # (N,) int64, or None when the file has no such property
    properties: dict[str, np.ndarray] = field(default_factory=dict)  # every other vertex property


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type) for scalars
    lists: list[tuple[str, str, str]]  # (name, count type, item type)


def read_ply(path: str | Path) -> PointCloud:
    """Read the vertices of a PLY file; raises ``PlyError`` on anything malformed or unsupported."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise PlyError(f"{path}: cannot read ({err.strerror})") from err
    fmt, elements, body = _parse_header(data, path)
    for el in elements:
        if el.name == "vertex":
            table = _read_vertices(el, fmt, body, elements, path)
            break
    else:
        raise PlyError(f"{path}: no vertex element")
    names = [p for p, _ in next(e for e in elements if e.name == "vertex").props]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise PlyError(f"{path}: vertex element lacks {', '.join(missing)}")
    points = np.column_stack([table[c].astype(np.float64) for c in "xyz"])
    if not np.all(np.isfinite(points)):
        raise PlyError(f"{path}: non-finite coordinates")
    stock_id = table["stock_id"].astype(np.int64) if "stock_id" in names else None
    props = {n: table[n] for n in names if n not in ("x", "y", "z", "stock_id")}
    logger.debug("read %s: %d points (%s, stock_id %s)", path, len(points), fmt, stock_id is not None)
    return PointCloud(points, stock_id, props)


def write_ply(
    path: str | Path,
    points: np.ndarray,
    stock_id: np.ndarray | None = None,
    *,
    properties: Mapping[str, np.ndarray] | None = None,
    binary: bool = True,
) -> Path:
    """Write points (double x, y, z), an optional int ``stock_id`` and other per-point scalars.

    The file appears complete or not at all (written beside, then renamed).
    """
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    cols: list[tuple[str, np.ndarray]] = [("x", pts[:, 0]), ("y", pts[:, 1]), ("z", pts[:, 2])]
    if stock_id is not None:
        cols.append(("stock_id", np.asarray(stock_id).astype(np.int32)))
    for name, values in (properties or {}).items():
        cols.append((name, np.asarray(values)))
    for name, values in cols:
        if values.shape != (len(pts),):
            raise ValueError(f"property {name} has shape {values.shape}, expected ({len(pts)},)")
        if values.dtype.str[1:] not in _NAMES:
            raise ValueError(f"property {name}: unsupported dtype {values.dtype}")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment vinemap"]
    header += [f"element vertex {len(pts)}"]
    header += [f"property {_NAMES[v.dtype.str[1:]]} {n}" for n, v in cols]
    header += ["end_header", ""]
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        if binary:
            table = np.empty(len(pts), dtype=[(n, "<" + v.dtype.str[1:]) for n, v in cols])
            for n, v in cols:
                table[n] = v
            f.write(table.tobytes())
        else:
            fmts = ["%.17g" if v.dtype.kind == "f" else "%d" for _, v in cols]
            rec = np.rec.fromarrays([v for _, v in cols])
            np.savetxt(f, rec, fmt=" ".join(fmts))
    tmp.replace(path)
    return path


def _parse_header(data: bytes, path: Path) -> tuple[str, list[_Element], bytes]:
    if not data.startswith(b"ply"):
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise PlyError(f"{path}: header has no end_header")
    nl = data.find(b"\n", end)
    body = data[nl + 1 :] if nl >= 0 else b""
    fmt = ""
    elements: list[_Element] = []
    for no, raw in enumerate(data[:end].decode("ascii", errors="replace").splitlines()[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                if words[1] not in _FORMATS:
                    raise PlyError(f"{path}: line {no}: unknown format {words[1]!r}")
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_Element(words[1], int(words[2]), [], []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1].lists.append((words[4], _TYPES[words[2]], _TYPES[words[3]]))
            elif words[0] == "property":
                elements[-1].props.append((words[2], _TYPES[words[1]]))
            else:
                raise PlyError(f"{path}: line {no}: unexpected {raw!r}")
        except (IndexError, KeyError, ValueError) as err:
            raise PlyError(f"{path}: line {no}: malformed header line {raw!r}") from err
    if not fmt:
        raise PlyError(f"{path}: header has no format line")
    return fmt, elements, body


def _read_vertices(el: _Element, fmt: str, body: bytes, elements: list[_Element], path: Path) -> np.ndarray:
    if el.lists:
        raise PlyError(f"{path}: list properties in the vertex element are not supported")
    before = elements[: elements.index(el)]
    if any(e.lists for e in before):
        raise PlyError(f"{path}: list elements before the vertices are not supported")
    if fmt == "ascii":
        lines = [line for line in body.split(b"\n") if line.strip()]
        skip = sum(e.count for e in before)
        rows = lines[skip : skip + el.count]
        if len(rows) < el.count:
            raise PlyError(f"{path}: {el.count} vertices announced, {len(rows)} lines found")
        try:
            values = np.loadtxt(rows, dtype=np.float64, ndmin=2) if el.count else np.zeros((0, len(el.props)))
        except ValueError as err:
            raise PlyError(f"{path}: bad vertex line ({err})") from err
        if values.shape[1] != len(el.props):
            raise PlyError(f"{path}: vertex lines have {values.shape[1]} values, header says {len(el.props)}")
        table = np.empty(el.count, dtype=[(n, t) for n, t in el.props])
        for k, (n, _) in enumerate(el.props):
            table[n] = values[:, k]
        return table
    dtype = np.dtype([(n, _FORMATS[fmt] + t) for n, t in el.props])
    offset = sum(e.count * np.dtype([(n, t) for n, t in e.props]).itemsize for e in before)
    need = offset + el.count * dtype.itemsize
    if len(body) < need:
        raise PlyError(
            f"{path}: truncated: {el.count} vertices need {need} bytes after the header, got {len(body)}"
        )
    return np.frombuffer(body, dtype=dtype, count=el.count, offset=offset)
