"""Strand file readers and writers: Cem Yuksel ``.hair``, USC-HairSalon ``.data``, ``.npz``/``.npy``, strand ``.ply``.

Every reader returns :class:`~physhead_mi.hair.strands.Strands` in the project's frame (metres,
y up): ``up`` and ``units`` describe the *file* (``up="z"`` for the published `.hair`
models) and the points are converted on load; the writers take the same two arguments and convert
back, so ``write_strands(p, read_strands(p, up="z"), up="z")`` round-trips.

Readers check every size against the file's length and every value for NaN/inf; a truncated or
malformed file raises :class:`StrandFileError` naming the file and what is wrong. Non-finite points
are refused unless ``nonfinite="keep"`` (then :func:`physhead_mi.hair.clean.clean_strands` repairs
them and says so in its report). Nothing here unpickles.

Formats
-------
``.hair`` (Cem Yuksel, little-endian): 128-byte header — ``"HAIR"``, uint32 strand count, uint32
point count, uint32 flags (0x1 segments, 0x2 points, 0x4 thickness, 0x8 transparency, 0x10 colour;
bits 5–31 must be 0), uint32 default segments, float32 default thickness, float32 default
transparency, 3 float32 default colour, 88 bytes of ASCII info — then the arrays present, in that
order: uint16 segments per strand, float32 xyz per point, float32 thickness, float32 transparency,
3 float32 colour per point. Absent arrays take the defaults.

``.data`` (USC-HairSalon, little-endian): int32 strand count, then per strand int32 point count and
that many float32 xyz triples. Strands with 0 or 1 point occur (they are kept; clean them).

``.npz``: ``strands`` ``[m, n, 3]`` (dense) or ``points`` ``[P, 3]`` + ``counts`` ``[m]`` (ragged),
optional ``thickness [P]``, ``transparency [P]``, ``colors [P, 3]``, ``neighbours [m, k]``; or what
``np.savez(path, *list_of_strands)`` writes (``arr_0``, ``arr_1``, … each ``(n_i, 3)``).
``.npy``: one numeric ``[m, n, 3]`` array (ragged object arrays would need pickle: refused).

``.ply`` (strand point clouds as NeuralHaircut and GaussianHaircut write them): one ``vertex``
element with ``x y z`` (any other properties ignored, except ``red green blue`` as colours), the
strands as consecutive runs of a fixed number of points (100 in both projects). The run length is
the ``points_per_strand`` argument, else a ``comment strand_points N`` header line (written here),
else 100 when the vertex count is a multiple of 100.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..io.npz import NpzError, NpzReader, read_npy as read_npy_array
from ..io.ply import PlyError, read_ply_vertices, write_ply_vertices
from .strands import Strands

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UPS = ("y", "z")
FORMATS = (".hair", ".data", ".npz", ".npy", ".ply")
HAIR_MAGIC = b"HAIR"
HAIR_HEADER = 128
HAIR_SEGMENTS, HAIR_POINTS, HAIR_THICKNESS, HAIR_TRANSPARENCY, HAIR_COLORS = 0x1, 0x2, 0x4, 0x8, 0x10
DEFAULT_PLY_RUN = 100  # NeuralHaircut / GaussianHaircut strand length
DEFAULT_HAIR_THICKNESS = 1e-4  # metres: the .hair header default our writer puts


class StrandFileError(PhysheadError, ValueError):
    """A strand file that cannot be read as what it claims to be; the message names the file."""


# ---------------------------------------------------------------------------------------------
# public entry points

def read_strands(path, *, up: str = "y", units: str = "m", points_per_strand: int | None = None,
                 nonfinite: str = "error") -> Strands:
    """Read a strand file (format by extension) → :class:`Strands` in metres, y up.

    ``up``: the file's up axis (``"y"`` or ``"z"``; z-up files are rotated by −90° about x:
    ``(x, y, z) → (x, z, −y)``). ``units``: the file's length unit (``m``, ``cm``, ``mm``).
    ``points_per_strand``: run length for ``.ply``. ``nonfinite``: ``"error"`` or ``"keep"``.
    """
    path = Path(path)
    scale, up = _check_frame_args(up, units)
    if nonfinite not in ("error", "keep"):
        raise ValueError(f"read_strands: nonfinite={nonfinite!r}; choose 'error' or 'keep'")
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise StrandFileError(f"{path}: unknown strand format {ext!r}; supported: {', '.join(FORMATS)}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such strand file")
    if ext == ".hair":
        strands = read_hair(path)
    elif ext == ".data":
        strands = read_usc_data(path)
    elif ext == ".npz":
        strands = read_npz(path)
    elif ext == ".npy":
        strands = read_npy(path)
    else:
        strands = read_ply(path, points_per_strand=points_per_strand)
    _check_finite(path, strands, keep=nonfinite == "keep")
    strands.points = _to_y_up(strands.points, up) * np.float32(scale)
    if strands.thickness is not None:
        strands.thickness = strands.thickness * np.float32(scale)
    strands.source = str(path)
    return strands


def write_strands(path, strands: Strands, *, up: str = "y", units: str = "m") -> None:
    """Write ``strands`` (metres, y up) to ``path``, converting to the file's ``up`` and ``units``."""
    path = Path(path)
    scale, up = _check_frame_args(up, units)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise StrandFileError(f"{path}: unknown strand format {ext!r}; supported: {', '.join(FORMATS)}")
    if not isinstance(strands, Strands):
        strands = Strands.from_dense(strands) if isinstance(strands, np.ndarray) else Strands.from_list(strands)
    out = Strands(_from_y_up(strands.points, up) / np.float32(scale), strands.counts,
                  thickness=None if strands.thickness is None else strands.thickness / np.float32(scale),
                  transparency=strands.transparency, colors=strands.colors,
                  neighbours=strands.neighbours, source=str(path))
    if ext == ".hair":   # the header's default thickness (used when no array): 0.1 mm
        write_hair(path, out, default_thickness=DEFAULT_HAIR_THICKNESS / scale)
        return
    {".data": write_usc_data, ".npz": write_npz, ".npy": write_npy, ".ply": write_ply}[ext](path, out)


# ---------------------------------------------------------------------------------------------
# frame and checks

def _check_frame_args(up: str, units: str) -> tuple[float, str]:
    if up not in UPS:
        raise ValueError(f"up={up!r}: choose one of {', '.join(UPS)}")
    if units not in UNITS:
        raise ValueError(f"units={units!r}: choose one of {', '.join(UNITS)}")
    return UNITS[units], up


def _to_y_up(p: np.ndarray, up: str) -> np.ndarray:
    if up == "y":
        return p.copy()
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)   # z-up → y-up, right-handed


def _from_y_up(p: np.ndarray, up: str) -> np.ndarray:
    if up == "y":
        return p.copy()
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)


def _check_finite(path, strands: Strands, keep: bool) -> None:
    bad = ~np.isfinite(strands.points).all(axis=1)
    if bad.any() and not keep:
        strand_of = np.repeat(np.arange(len(strands)), strands.counts)
        which = np.unique(strand_of[bad])
        raise StrandFileError(f"{path}: {int(bad.sum())} point(s) with NaN/inf in strand(s) "
                              f"{which[:10].tolist()}{' …' if len(which) > 10 else ''}; "
                              "read with nonfinite='keep' and clean_strands() to repair")
    for name, lo, hi in (("thickness", 0.0, np.inf), ("transparency", 0.0, 1.0), ("colors", 0.0, np.inf)):
        a = getattr(strands, name)
        if a is None:
            continue
        if not np.isfinite(a).all():
            raise StrandFileError(f"{path}: {name} has NaN/inf values")
        if (a < lo).any() or (a > hi).any():
            raise StrandFileError(f"{path}: {name} outside [{lo}, {hi}] "
                                  f"(min {a.min():.4g}, max {a.max():.4g})")


def _need(path, data: bytes, offset: int, nbytes: int, what: str) -> None:
    if offset + nbytes > len(data):
        raise StrandFileError(f"{path}: truncated: {what} needs {nbytes} bytes at offset {offset}, "
                              f"the file has {len(data)} bytes")


# ---------------------------------------------------------------------------------------------
# Cem Yuksel .hair

def read_hair(path) -> Strands:
    """Read a ``.hair`` file as stored (file units and axes; see :func:`read_strands`)."""
    data = Path(path).read_bytes()
    if len(data) < HAIR_HEADER:
        raise StrandFileError(f"{path}: truncated .hair header ({len(data)} of {HAIR_HEADER} bytes)")
    if data[:4] != HAIR_MAGIC:
        raise StrandFileError(f"{path}: not a .hair file (signature {data[:4]!r}, expected b'HAIR')")
    n_strands, n_points, flags, d_segments = struct.unpack_from("<4I", data, 4)
    d_thickness, d_transparency = struct.unpack_from("<2f", data, 20)
    d_color = struct.unpack_from("<3f", data, 28)
    info = data[40:128].split(b"\0")[0].decode("ascii", "replace")
    if flags & ~0x1F:
        raise StrandFileError(f"{path}: reserved flag bits set (flags = {flags:#x}; only 0x1–0x10 exist)")
    if not flags & HAIR_POINTS:
        raise StrandFileError(f"{path}: flags = {flags:#x} has no points array (bit 0x2)")
    offset = HAIR_HEADER
    if flags & HAIR_SEGMENTS:
        _need(path, data, offset, 2 * n_strands, f"segments array of {n_strands} strands")
        counts = np.frombuffer(data, "<u2", n_strands, offset).astype(np.int64) + 1
        offset += 2 * n_strands
    else:   # np.full below is sized by the header: check it against the file first
        if n_strands * (d_segments + 1) != n_points or 12 * n_points > len(data) - offset:
            raise StrandFileError(f"{path}: header declares {n_strands} strands of {d_segments + 1} "
                                  f"points (no segments array) and {n_points} points in all: "
                                  f"impossible in a file of {len(data)} bytes (12 bytes per point)")
        counts = np.full(n_strands, d_segments + 1, dtype=np.int64)
    if int(counts.sum()) != n_points:
        raise StrandFileError(f"{path}: header says {n_points} points but the segments add up to "
                              f"{int(counts.sum())} ({n_strands} strands)")
    arrays = {}
    for name, bit, width in (("points", HAIR_POINTS, 3), ("thickness", HAIR_THICKNESS, 1),
                             ("transparency", HAIR_TRANSPARENCY, 1), ("colors", HAIR_COLORS, 3)):
        if not flags & bit:
            continue
        nbytes = 4 * width * n_points
        _need(path, data, offset, nbytes, f"{name} array of {n_points} points")
        raw = np.frombuffer(data, "<f4", width * n_points, offset)
        arrays[name] = raw.reshape(n_points, width).copy()     # writeable, not a view of `data`
        offset += nbytes
    if offset != len(data):
        raise StrandFileError(f"{path}: {len(data) - offset} unexpected bytes after the arrays "
                              f"(header: {n_strands} strands, {n_points} points, flags {flags:#x})")
    defaults = {"thickness": np.full((n_points, 1), d_thickness, np.float32),
                "transparency": np.full((n_points, 1), d_transparency, np.float32),
                "colors": np.tile(np.asarray(d_color, np.float32), (n_points, 1))}
    get = lambda k: arrays.get(k, defaults[k])  # noqa: E731
    return Strands(arrays["points"], counts, thickness=get("thickness"),
                   transparency=get("transparency"), colors=get("colors"), source=str(path),
                   extras={"info": info, "flags": flags})


def write_hair(path, strands: Strands, info: str = "physhead-mi",
               default_thickness: float = 1e-4) -> None:
    """Write ``.hair`` (arrays as given: no axis/unit change; see :func:`write_strands`)."""
    counts = strands.counts
    if len(counts) and counts.min() < 1:
        raise StrandFileError(f"{path}: .hair cannot store strands with 0 points (clean first)")
    if len(counts) and counts.max() > 65536:
        raise StrandFileError(f"{path}: .hair stores at most 65536 points per strand "
                              f"(uint16 segments); got {counts.max()}")
    uniform = len(counts) > 0 and np.all(counts == counts[0])
    flags = HAIR_POINTS | (0 if uniform else HAIR_SEGMENTS)
    body = []
    if not uniform:
        body.append((counts - 1).astype("<u2").tobytes())
    body.append(strands.points.astype("<f4").tobytes())
    for name, bit in (("thickness", HAIR_THICKNESS), ("transparency", HAIR_TRANSPARENCY),
                      ("colors", HAIR_COLORS)):
        a = getattr(strands, name)
        if a is not None:
            flags |= bit
            body.append(a.astype("<f4").tobytes())
    d_segments = int(counts[0] - 1) if uniform else 0
    info_b = info.encode("ascii", "replace")[:87].ljust(88, b"\0")
    header = HAIR_MAGIC + struct.pack("<4I", len(counts), int(counts.sum()), flags, d_segments) + \
        struct.pack("<2f", default_thickness, 0.0) + struct.pack("<3f", 1.0, 1.0, 1.0) + info_b
    assert len(header) == HAIR_HEADER
    Path(path).write_bytes(header + b"".join(body))


# ---------------------------------------------------------------------------------------------
# USC-HairSalon .data

def read_usc_data(path) -> Strands:
    """Read a USC-HairSalon ``.data`` file (0- and 1-point strands are kept)."""
    data = Path(path).read_bytes()
    _need(path, data, 0, 4, "the strand count")
    n_strands = struct.unpack_from("<i", data, 0)[0]
    if n_strands < 0 or 4 + 4 * n_strands > len(data):
        raise StrandFileError(f"{path}: strand count {n_strands} is impossible for a file of "
                              f"{len(data)} bytes")
    uniform = _usc_uniform(data, n_strands)
    if uniform is not None:
        return Strands(uniform[0], uniform[1], source=str(path))
    counts = np.empty(n_strands, np.int64)
    starts = np.empty(n_strands, np.int64)
    offset = 4
    size = len(data)
    unpack = struct.Struct("<i").unpack_from
    for i in range(n_strands):  # each count sits after the previous strand: sequential by nature
        if offset + 4 > size:
            _need(path, data, offset, 4, f"the point count of strand {i}")
        c = unpack(data, offset)[0]
        if c < 0:
            raise StrandFileError(f"{path}: strand {i} has a negative point count ({c}) at offset {offset}")
        if offset + 4 + 12 * c > size:
            _need(path, data, offset + 4, 12 * c, f"strand {i} ({c} points)")
        counts[i], starts[i] = c, offset + 4
        offset += 4 + 12 * c
    if offset != len(data):
        raise StrandFileError(f"{path}: {len(data) - offset} unexpected bytes after strand {n_strands - 1}")
    words = np.frombuffer(data, "<f4", (len(data) - 4) // 4, 4)
    first = (starts - 4) // 4                                   # word of strand i's first x
    j = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    word = np.repeat(first, counts) + 3 * j                     # word of every point's x
    points = words[word[:, None] + np.arange(3)]
    return Strands(points, counts, source=str(path))


def _usc_uniform(data: bytes, n_strands: int):
    """Fast path: every strand has the first strand's point count (the common USC layout).

    Returns (points, counts) or None when the file is not laid out that way (then the general,
    sequential reader checks it strand by strand).
    """
    if n_strands == 0 or len(data) < 8:
        return None
    c0 = struct.unpack_from("<i", data, 4)[0]
    if c0 <= 0 or len(data) != 4 + n_strands * (4 + 12 * c0):
        return None
    rec = np.frombuffer(data, np.dtype([("n", "<i4"), ("p", "<f4", (c0, 3))]), n_strands, 4)
    if not (rec["n"] == c0).all():
        return None
    return rec["p"].reshape(-1, 3).copy(), np.full(n_strands, c0, np.int64)


def write_usc_data(path, strands: Strands) -> None:
    """Write USC-HairSalon ``.data`` (one buffer, no per-strand Python loop)."""
    counts = strands.counts
    m, P = len(counts), len(strands.points)
    words = np.empty(1 + m + 3 * P, dtype="<u4")
    words[0] = m
    # strand i's count word sits after i earlier count words and 3·(points before i) floats
    before = np.cumsum(counts) - counts
    count_pos = 1 + np.arange(m) + 3 * before
    words[count_pos] = counts.astype("<i4").view("<u4")
    mask = np.ones(len(words), bool)
    mask[0] = False
    mask[count_pos] = False
    words[mask] = strands.points.astype("<f4").reshape(-1).view("<u4")
    Path(path).write_bytes(words.tobytes())


# ---------------------------------------------------------------------------------------------
# NumPy

NPZ_KEYS = ("strands", "points", "counts", "thickness", "transparency", "colors", "neighbours")


def read_npz(path) -> Strands:
    """``.npz`` strands; only the members named in the format are read (others never
    decompressed), each checked against its size first (:mod:`physhead_mi.io.npz`)."""
    try:
        with NpzReader(path) as z:
            arr = [k for k in z.files if k.startswith("arr_")]
            if "strands" in z or "points" in z:
                keys = [k for k in NPZ_KEYS if k in z]
            elif arr and len(arr) == len(z.files):
                keys = arr
            else:
                raise StrandFileError(f"{path}: keys {sorted(z.files)}; expected 'strands' [m, n, 3], "
                                      "or 'points' [P, 3] + 'counts' [m], or arr_0, arr_1, … (n_i, 3)")
            arrays = {k: z[k] for k in keys}
    except NpzError as e:
        raise StrandFileError(str(e)) from None
    extras = {k: arrays[k] for k in ("thickness", "transparency", "colors") if k in arrays}
    if "strands" in arrays:
        dense = _numeric(path, "strands", arrays["strands"])
        if dense.ndim != 3 or dense.shape[2] != 3:
            raise StrandFileError(f"{path}: 'strands' has shape {dense.shape}, expected [m, n, 3]")
        s = Strands.from_dense(dense, **_per_point(path, extras, dense.shape[0] * dense.shape[1]))
    elif "points" in arrays and "counts" in arrays:
        pts = _numeric(path, "points", arrays["points"])
        counts = _numeric(path, "counts", arrays["counts"])
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise StrandFileError(f"{path}: 'points' has shape {pts.shape}, expected [P, 3]")
        if counts.ndim != 1 or not np.issubdtype(counts.dtype, np.integer) or (counts < 0).any():
            raise StrandFileError(f"{path}: 'counts' must be a 1-D array of non-negative integers")
        if int(counts.sum()) != len(pts):
            raise StrandFileError(f"{path}: 'counts' add up to {int(counts.sum())} but 'points' "
                                  f"has {len(pts)} rows")
        s = Strands(pts, counts, **_per_point(path, extras, len(pts)))
    elif arrays and all(k == f"arr_{i}" for i, k in enumerate(sorted(arrays, key=_arr_key))):
        parts = [_numeric(path, k, arrays[k]) for k in sorted(arrays, key=_arr_key)]
        for k, a in zip(sorted(arrays, key=_arr_key), parts):
            if a.ndim != 2 or a.shape[1] != 3:
                raise StrandFileError(f"{path}: '{k}' has shape {a.shape}, expected (n_i, 3)")
        s = Strands.from_list(parts)
    else:
        raise StrandFileError(f"{path}: keys {sorted(arrays)}; expected 'strands' [m, n, 3], or "
                              "'points' [P, 3] + 'counts' [m], or arr_0, arr_1, … (n_i, 3)")
    if "neighbours" in arrays:
        nb = _numeric(path, "neighbours", arrays["neighbours"])
        if nb.dtype.kind == "f" and (~np.isfinite(nb) | (nb != np.round(nb))).any():
            i = tuple(int(j) for j in np.argwhere(~np.isfinite(nb) | (nb != np.round(nb)))[0])
            raise StrandFileError(f"{path}: 'neighbours' holds {nb[i]} at {i}: strand indices must "
                                  "be whole numbers (not truncated)")
        if nb.ndim != 2 or len(nb) != len(s) or (len(s) and ((nb < 0).any() or (nb >= len(s)).any())):
            raise StrandFileError(f"{path}: 'neighbours' must be [m, k] strand indices in [0, {len(s)})")
        s.neighbours = nb.astype(np.int64)
    return s


def _arr_key(k: str):
    return (0, int(k[4:])) if k.startswith("arr_") and k[4:].isdigit() else (1, k)


def _numeric(path, key, a: np.ndarray) -> np.ndarray:
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise StrandFileError(f"{path}: '{key}' has dtype {a.dtype}, expected numbers")
    return a


def _per_point(path, extras: dict, n_points: int) -> dict:
    out = {}
    for k, a in extras.items():
        a = _numeric(path, k, a)
        if a.shape[0] != n_points and a.size not in (n_points, 3 * n_points):
            raise StrandFileError(f"{path}: '{k}' has shape {a.shape} for {n_points} points")
        out[k] = a.reshape(n_points, -1) if a.ndim > 1 else a
    return out


def write_npz(path, strands: Strands) -> None:
    arrays = {}
    if strands.is_dense:
        arrays["strands"] = strands.dense()
    else:
        arrays["points"], arrays["counts"] = strands.points, strands.counts
    for k in ("thickness", "transparency", "colors", "neighbours"):
        if getattr(strands, k) is not None:
            arrays[k] = getattr(strands, k)
    np.savez(path, **arrays)


def read_npy(path) -> Strands:
    try:
        a = read_npy_array(path)
    except NpzError as e:
        raise StrandFileError(str(e)) from None
    a = _numeric(path, "array", a)
    if a.ndim != 3 or a.shape[2] != 3:
        raise StrandFileError(f"{path}: array has shape {a.shape}, expected [m, n, 3]")
    return Strands.from_dense(a)


def write_npy(path, strands: Strands) -> None:
    if not strands.is_dense:
        raise StrandFileError(f"{path}: .npy holds dense [m, n, 3] strands only; these have "
                              f"{strands.counts.min()}…{strands.counts.max()} points per strand "
                              "(write .npz, or resample)")
    np.save(path, strands.dense())


# ---------------------------------------------------------------------------------------------
# PLY (strands as runs of a fixed number of vertices)

def read_ply(path, points_per_strand: int | None = None) -> Strands:
    try:
        vertex, comments = read_ply_vertices(path)
    except PlyError as e:
        raise StrandFileError(str(e)) from None
    for name in ("x", "y", "z"):
        if name not in vertex:
            raise StrandFileError(f"{path}: vertex element has no '{name}' property "
                                  f"(has {', '.join(vertex)})")
    pts = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float32)
    run = points_per_strand
    if run is None:
        for c in comments:
            parts = c.split()
            if len(parts) == 2 and parts[0] == "strand_points" and parts[1].isdigit():
                run = int(parts[1])
    if run is None:
        if len(pts) % DEFAULT_PLY_RUN:
            raise StrandFileError(f"{path}: {len(pts)} vertices is not a multiple of "
                                  f"{DEFAULT_PLY_RUN}; pass points_per_strand=")
        run = DEFAULT_PLY_RUN
    if run < 1 or len(pts) % run:
        raise StrandFileError(f"{path}: {len(pts)} vertices do not split into strands of {run} points")
    colors = None
    if all(k in vertex for k in ("red", "green", "blue")):
        rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
        colors = rgb / 255.0 if np.issubdtype(rgb.dtype, np.integer) else rgb
    return Strands(pts, np.full(len(pts) // run, run), colors=colors, source=str(path))


def write_ply(path, strands: Strands) -> None:
    """Binary PLY, ``x y z nx ny nz`` float32 (GaussianHaircut's layout), ``comment strand_points N``."""
    if not strands.is_dense:
        raise StrandFileError(f"{path}: .ply stores strands as runs of one length; these have "
                              f"{strands.counts.min()}…{strands.counts.max()} points (resample first)")
    p = strands.points.astype(np.float32)
    props = {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}
    zero = np.zeros(len(p), np.float32)
    props.update(nx=zero, ny=zero, nz=zero)
    write_ply_vertices(path, props, comments=[f"strand_points {int(strands.counts[0])}",
                                              "physhead-mi strands"])
