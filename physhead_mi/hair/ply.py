"""A small, strict PLY reader/writer for the ``vertex`` element (point clouds such as strand files).

Reads ``ascii``, ``binary_little_endian`` and ``binary_big_endian`` files whose elements before and
including ``vertex`` have scalar properties only (list properties, e.g. faces, may follow it).
Every size is checked against the file; errors name the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class PlyError(ValueError):
    """A malformed or unsupported PLY file; the message names the file."""


def _parse_header(path, data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' … 'end_header' header)")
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
                raise PlyError(f"{path}: header line {ln}: bad element line {line!r}")
            elements.append({"name": tok[1], "count": int(tok[2]), "props": [], "has_list": False})
        elif tok[0] == "property":
            if not elements:
                raise PlyError(f"{path}: header line {ln}: property before any element")
            if len(tok) >= 2 and tok[1] == "list":
                elements[-1]["has_list"] = True
                continue
            if len(tok) != 3 or tok[1] not in PLY_TYPES:
                raise PlyError(f"{path}: header line {ln}: bad property {line!r} "
                               f"(types: {', '.join(sorted(PLY_TYPES))})")
            elements[-1]["props"].append((tok[2], PLY_TYPES[tok[1]]))
        else:
            raise PlyError(f"{path}: header line {ln}: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise PlyError(f"{path}: header has no 'format' line")
    return fmt, elements, comments, nl + 1


def read_ply_vertices(path) -> tuple[dict[str, np.ndarray], list[str]]:
    """→ (``{property: [N] array}`` of the ``vertex`` element, header comments)."""
    data = Path(path).read_bytes()
    fmt, elements, comments, body = _parse_header(path, data)
    names = [e["name"] for e in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vi = names.index("vertex")
    for e in elements[: vi + 1]:
        if e["has_list"]:
            raise PlyError(f"{path}: element '{e['name']}' has list properties before/in 'vertex' "
                           "(unsupported for strand files)")
    vert = elements[vi]
    if fmt == "ascii":
        rows = data[body:].decode("ascii", "replace").splitlines()
        skip = sum(e["count"] for e in elements[:vi])
        rows = rows[skip: skip + vert["count"]]
        if len(rows) < vert["count"]:
            raise PlyError(f"{path}: truncated: {vert['count']} vertices declared, "
                           f"{len(rows)} lines found")
        try:
            table = np.array([r.split() for r in rows], dtype=np.float64)
        except ValueError:
            raise PlyError(f"{path}: vertex lines do not all have {len(vert['props'])} numbers") from None
        if table.shape != (vert["count"], len(vert["props"])):
            raise PlyError(f"{path}: vertex lines do not all have {len(vert['props'])} numbers")
        return {n: table[:, i].astype(t) for i, (n, t) in enumerate(vert["props"])}, comments
    endian = PLY_FORMATS[fmt]
    offset = body
    for e in elements[:vi]:
        offset += e["count"] * np.dtype([(n, endian + t) for n, t in e["props"]]).itemsize
    dtype = np.dtype([(n, endian + t) for n, t in vert["props"]])
    need = vert["count"] * dtype.itemsize
    if offset + need > len(data):
        raise PlyError(f"{path}: truncated: {vert['count']} vertices need {need} bytes at offset "
                       f"{offset}, the file has {len(data)} bytes")
    table = np.frombuffer(data, dtype, vert["count"], offset)
    if vi == len(elements) - 1 and offset + need != len(data):
        raise PlyError(f"{path}: {len(data) - offset - need} unexpected bytes after the vertices")
    return {n: table[n].astype(table[n].dtype.newbyteorder("=")) for n, _ in vert["props"]}, comments


def write_ply_vertices(path, props: dict[str, np.ndarray], comments=()) -> None:
    """Binary little-endian PLY with one ``vertex`` element; ``props`` all ``[N]`` float32."""
    n = len(next(iter(props.values())))
    lines = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
             f"element vertex {n}", *[f"property float {k}" for k in props], "end_header"]
    table = np.empty(n, dtype=[(k, "<f4") for k in props])
    for k, v in props.items():
        table[k] = v
    Path(path).write_bytes(("\n".join(lines) + "\n").encode("ascii") + table.tobytes())
