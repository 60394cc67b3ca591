"""The one PLY reader/writer of the project (3DGS Gaussian files and strand point clouds use it).

Reads the header (``ascii``, ``binary_little_endian``, ``binary_big_endian``) and one element of
scalar properties (``vertex`` for both formats); elements before it must have scalar properties
only (their size is then known without reading them); list properties (faces) may follow it.

Limits and errors (all :class:`PlyError`, naming the file and the element / property):

- the header must end within :data:`MAX_HEADER_BYTES` (64 KiB); element counts must be
  non-negative integers; property names must be unique within an element; types are those of
  :data:`PLY_TYPES`;
- every size is computed from the header and checked against the file's size **before** anything
  is allocated (a header claiming 10¹² vertices is refused at once); a binary file's bytes after
  the last element must not exist;
- a finite float value beyond ±:data:`MAX_ABS_VALUE` (1e30) is refused: no length, colour or
  log-scale of these formats comes near it; and data whose floats are NaN/inf/huge/subnormal as
  the header's byte order says but all sane in the other (a big-endian header over
  little-endian data) is refused with a message that says so.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PhysheadError

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
MAX_HEADER_BYTES = 1 << 16
MAX_ABS_VALUE = 1e30


class PlyError(PhysheadError, ValueError):
    """A malformed or unsupported PLY file; the message names the file and the element."""


@dataclass
class PlyElement:
    name: str
    count: int
    props: list = field(default_factory=list)   # [(name, numpy type code)]
    has_list: bool = False

    def dtype(self, endian: str) -> np.dtype:
        return np.dtype([(n, endian + t) for n, t in self.props])


@dataclass
class PlyHeader:
    format: str                 # one of PLY_FORMATS
    elements: list              # [PlyElement]
    comments: list              # header comment lines (text after "comment ")
    body_offset: int            # byte offset of the first element's data
    file_size: int

    def element(self, path, name: str) -> tuple[int, PlyElement]:
        names = [e.name for e in self.elements]
        if name not in names:
            raise PlyError(f"{path}: no {name!r} element (elements: {', '.join(names) or 'none'})")
        return names.index(name), self.elements[names.index(name)]


def read_ply_header(path) -> PlyHeader:
    """Parse the header of ``path`` (reads at most :data:`MAX_HEADER_BYTES`)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            data = f.read(MAX_HEADER_BYTES + 16)
    except OSError as e:
        raise PlyError(f"{path}: cannot read ({e.strerror})") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        more = " within the first 64 KiB" if len(data) > MAX_HEADER_BYTES else ""
        raise PlyError(f"{path}: not a PLY file (no 'ply' … 'end_header' header{more})")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise PlyError(f"{path}: truncated after 'end_header'")
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements, comments = None, [], []
    for ln, line in enumerate(lines[1:], start=2):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in PLY_FORMATS:
                raise PlyError(f"{path}: header line {ln}: format {tok[1:]} not one of {list(PLY_FORMATS)}")
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(tok) > 1 else "")
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise PlyError(f"{path}: header line {ln}: bad element line {line!r} (an element "
                               "needs a name and a non-negative integer count)")
            if tok[1] in [e.name for e in elements]:
                raise PlyError(f"{path}: header line {ln}: element {tok[1]!r} declared twice")
            elements.append(PlyElement(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise PlyError(f"{path}: header line {ln}: property before any element")
            el = elements[-1]
            if len(tok) >= 2 and tok[1] == "list":
                el.has_list = True
                continue
            if len(tok) != 3 or tok[1] not in PLY_TYPES:
                raise PlyError(f"{path}: header line {ln}: bad property {line!r} "
                               f"(types: {', '.join(sorted(PLY_TYPES))})")
            if tok[2] in [p[0] for p in el.props]:
                raise PlyError(f"{path}: header line {ln}: property {tok[2]!r} appears twice in "
                               f"element {el.name!r}")
            el.props.append((tok[2], PLY_TYPES[tok[1]]))
        else:
            raise PlyError(f"{path}: header line {ln}: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise PlyError(f"{path}: header has no 'format' line")
    return PlyHeader(fmt, elements, comments, nl + 1, size)


def read_ply_element(path, header: PlyHeader | None = None, name: str = "vertex", *,
                     noun: str = "vertices") -> dict[str, np.ndarray]:
    """``{property: [count] array}`` (native byte order) of element ``name``.

    ``noun`` names the element's items in messages (``"Gaussians"`` for 3DGS files).
    """
    header = header or read_ply_header(path)
    vi, el = header.element(path, name)
    for e in header.elements[: vi + 1]:
        if e.has_list:
            raise PlyError(f"{path}: element {e.name!r} has list properties before/in {name!r} "
                           "(unsupported: its size is unknown before reading it)")
    if not el.props:
        raise PlyError(f"{path}: element {name!r} has no properties")
    remaining = header.file_size - header.body_offset
    if header.format == "ascii":
        return _read_ascii(path, header, vi, el, remaining, noun)
    endian = PLY_FORMATS[header.format]
    offset = header.body_offset + sum(e.count * e.dtype(endian).itemsize for e in header.elements[:vi])
    dtype = el.dtype(endian)
    need = el.count * dtype.itemsize
    if offset + need > header.file_size:          # checked before anything is allocated
        raise PlyError(f"{path}: truncated: {el.count} {noun} need {need} bytes at offset "
                       f"{offset}, the file has {header.file_size} bytes")
    if vi == len(header.elements) - 1 and offset + need != header.file_size:
        raise PlyError(f"{path}: {header.file_size - offset - need} unexpected bytes after the {noun}")
    with open(path, "rb") as f:
        f.seek(offset)
        table = np.frombuffer(f.read(need), dtype, el.count)
    out = {n: table[n].astype(table[n].dtype.newbyteorder("=")) for n, _ in el.props}
    _check_magnitudes(path, header, el, out, table, noun)
    return out


def read_ply_vertices(path) -> tuple[dict[str, np.ndarray], list[str]]:
    """→ (``{property: [N] array}`` of the ``vertex`` element, header comments)."""
    header = read_ply_header(path)
    return read_ply_element(path, header, "vertex"), header.comments


def _read_ascii(path, header, vi, el, remaining, noun):
    skip = sum(e.count for e in header.elements[:vi])
    if 2 * (skip + el.count) > remaining:         # every line holds at least one digit and '\n'
        raise PlyError(f"{path}: truncated: {el.count} {noun} declared, the file has "
                       f"{remaining} bytes of data (each line needs at least 2)")
    with open(path, "rb") as f:
        f.seek(header.body_offset)
        rows = f.read().decode("ascii", "replace").splitlines()
    rows = rows[skip: skip + el.count]
    if len(rows) < el.count:
        raise PlyError(f"{path}: truncated: {el.count} {noun} declared, {len(rows)} lines found")
    try:
        table = np.array([r.split() for r in rows], dtype=np.float64)
    except ValueError:
        raise PlyError(f"{path}: {el.name} lines do not all have {len(el.props)} numbers") from None
    if table.shape != (el.count, len(el.props)):
        raise PlyError(f"{path}: {el.name} lines do not all have {len(el.props)} numbers")
    out = {}
    for i, (n, t) in enumerate(el.props):
        col = table[:, i]
        if np.dtype(t).kind in "iu" and (col != np.round(col)).any():
            j = int(np.argmax(col != np.round(col)))
            raise PlyError(f"{path}: property {n!r} has an integer type but line {j} of element "
                           f"{el.name!r} holds {col[j]}")
        out[n] = col.astype(t)
    _check_magnitudes(path, header, el, out, None, noun)
    return out


def _implausible(col: np.ndarray) -> np.ndarray:
    """NaN/inf, beyond ±MAX_ABS_VALUE, or subnormal: what a float read in the wrong byte order
    looks like (no length, colour or logit of these formats is below 1e-38 and non-zero)."""
    a = np.abs(col.astype(np.float64))
    return ~np.isfinite(a) | (a > MAX_ABS_VALUE) | ((a > 0) & (a < np.finfo(col.dtype).tiny))


def _check_magnitudes(path, header, el, columns, table, noun):
    """Refuse values beyond ±MAX_ABS_VALUE, and data whose byte order contradicts the header."""
    floats = [n for n, col in columns.items() if col.dtype.kind == "f"]
    if table is not None and header.format != "ascii" and floats:
        bad = sum(int(_implausible(columns[n]).sum()) for n in floats)
        if bad:
            swapped = {n: table[n].byteswap() for n in floats}   # the other byte order's reading
            if not any(_implausible(swapped[n]).any() for n in floats):
                other = ("binary_big_endian" if header.format == "binary_little_endian"
                         else "binary_little_endian")
                raise PlyError(f"{path}: {bad} float values of element {el.name!r} are NaN, inf, "
                               f"beyond ±{MAX_ABS_VALUE:g} or subnormal as {header.format}; read as "
                               f"{other} every value would be sane: is the header's format line wrong?")
    for n in floats:
        col = columns[n]
        big = np.isfinite(col) & (np.abs(col) > MAX_ABS_VALUE)
        if big.any():
            i = int(np.argmax(big))
            raise PlyError(f"{path}: property {n!r} of element {el.name!r} is {col[i]:.3g} at "
                           f"index {i} (of the {noun}), beyond ±{MAX_ABS_VALUE:g}")


def write_ply_vertices(path, props: dict[str, np.ndarray], comments=()) -> None:
    """Binary little-endian PLY with one ``vertex`` element; ``props`` all ``[N]`` float32."""
    n = len(next(iter(props.values())))
    lines = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
             f"element vertex {n}", *[f"property float {k}" for k in props], "end_header"]
    table = np.empty(n, dtype=[(k, "<f4") for k in props])
    for k, v in props.items():
        table[k] = v
    Path(path).write_bytes(("\n".join(lines) + "\n").encode("ascii") + table.tobytes())
