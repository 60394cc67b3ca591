"""3D Gaussian Splatting ``.ply`` files: read into / write from a :class:`GaussianSet`.

The format of the 3DGS reference code (and of common splat viewers): one ``vertex`` element,
binary little-endian float32 properties ``x y z [nx ny nz] f_dc_0..2 [f_rest_0..] opacity
scale_0..2 rot_0..3``. Full SH (degree 3) has 45 ``f_rest`` (62 properties with normals); SH
degree 0 files have none (14 properties without normals). Stored activations: opacity as a
logit, scale as log, rotation as an unnormalised quaternion **w first** (``rot_0`` = w);
``f_rest`` is channel-major (all red coefficients 1..K−1, then green, then blue).

A truncated file, a missing property or a non-finite value raises :class:`GaussianPlyError`
naming the file and the property.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .core import GaussianSet, sh_degree_from_count

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
MAX_HEADER_BYTES = 1 << 16


class GaussianPlyError(ValueError):
    """A .ply that is not a readable 3DGS file; the message names file and property."""


def _parse_header(path: Path, raw: bytes):
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0 or end > MAX_HEADER_BYTES:
        raise GaussianPlyError(f"{path}: not a PLY file (no 'ply' magic / 'end_header' line)")
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []
    for ln in lines[1:]:
        tok = ln.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            if not elements:
                raise GaussianPlyError(f"{path}: property before any element")
            if tok[1] == "list":
                raise GaussianPlyError(f"{path}: list property {tok[-1]!r} in element "
                                       f"{elements[-1][0]!r} is not supported in a 3DGS file")
            if tok[1] not in _PLY_TYPES:
                raise GaussianPlyError(f"{path}: property {tok[2]!r} has unknown type {tok[1]!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise GaussianPlyError(f"{path}: format {fmt!r} not supported (3DGS files are "
                               f"binary_little_endian)")
    return fmt, elements, end + len(b"end_header\n")


def read_gaussians_ply(path) -> GaussianSet:
    """Read a 3DGS ``.ply`` (any SH degree 0..3, with or without normals) → NumPy GaussianSet."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise GaussianPlyError(f"{path}: cannot read ({e.strerror})") from None
    fmt, elements, offset = _parse_header(path, raw)
    if not elements or elements[0][0] != "vertex":
        raise GaussianPlyError(f"{path}: the first element must be 'vertex'")
    _, count, props = elements[0]
    names = [p[0] for p in props]
    missing = [r for r in REQUIRED if r not in names]
    if missing:
        raise GaussianPlyError(f"{path}: missing 3DGS propert{'y' if len(missing) == 1 else 'ies'} "
                               f"{', '.join(missing)} (has: {' '.join(names)})")
    endian = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(n, endian + t) for n, t in props])
    need = count * dtype.itemsize
    if len(raw) - offset < need:
        raise GaussianPlyError(f"{path}: truncated: header declares {count} Gaussians "
                               f"({need} bytes), the file holds {len(raw) - offset} bytes of data")
    v = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
    for n in names:
        col = v[n]
        if col.dtype.kind == "f" and not np.isfinite(col).all():
            i = int(np.argmax(~np.isfinite(col)))
            raise GaussianPlyError(f"{path}: property {n!r} has a non-finite value ({col[i]}) "
                                   f"at vertex {i}")
    n_rest = len([n for n in names if n.startswith("f_rest_")])
    k = 1 + n_rest // 3
    if n_rest % 3:
        raise GaussianPlyError(f"{path}: {n_rest} f_rest properties is not a multiple of 3")
    try:
        sh_degree_from_count(k)
    except ValueError:
        raise GaussianPlyError(f"{path}: {n_rest} f_rest properties is not an SH degree 0..3 "
                               f"(allowed: 0, 9, 24, 45)") from None
    missing = [f"f_rest_{i}" for i in range(n_rest) if f"f_rest_{i}" not in names]
    if missing:
        raise GaussianPlyError(f"{path}: missing property {missing[0]}")
    f64 = lambda keys: np.stack([v[c].astype(np.float64) for c in keys], axis=1)  # noqa: E731
    means = f64(["x", "y", "z"])
    scales = np.exp(f64(["scale_0", "scale_1", "scale_2"]))
    quats = f64(["rot_0", "rot_1", "rot_2", "rot_3"])
    qn = np.linalg.norm(quats, axis=1, keepdims=True)
    if (qn == 0).any():
        raise GaussianPlyError(f"{path}: rot_0..3 is a zero quaternion at vertex "
                               f"{int(np.argmax(qn[:, 0] == 0))}")
    opacities = 1.0 / (1.0 + np.exp(-v["opacity"].astype(np.float64)))
    sh = np.zeros((count, k, 3))
    sh[:, 0] = f64(["f_dc_0", "f_dc_1", "f_dc_2"])
    if k > 1:
        rest = f64([f"f_rest_{i}" for i in range(n_rest)]).reshape(count, 3, k - 1)
        sh[:, 1:] = rest.transpose(0, 2, 1)  # channel-major on disk
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    return GaussianSet(means=f32(means), scales=f32(scales), quats=f32(quats / qn),
                       opacities=f32(opacities), sh=f32(sh))


def write_gaussians_ply(path, gaussians: GaussianSet, *, normals: bool = True) -> None:
    """Write ``gaussians`` as a binary 3DGS ``.ply`` (float32; zero normals unless
    ``normals=False``), readable by :func:`read_gaussians_ply` and splat viewers."""
    g = gaussians.to_numpy().validate(f"write_gaussians_ply({path})")
    n, k = g.count, g.sh.shape[1]
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else []) + \
        ["f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(3 * (k - 1))] + \
        ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    o = np.clip(g.opacities.astype(np.float64), 1e-7, 1 - 1e-7)
    cols = [g.means] + ([np.zeros((n, 3))] if normals else []) + [g.sh[:, 0]] + \
        [g.sh[:, 1:].transpose(0, 2, 1).reshape(n, -1)] + \
        [np.log(o / (1 - o))[:, None], np.log(g.scales.astype(np.float64)), g.quats]
    table = np.ascontiguousarray(np.concatenate([np.asarray(c, np.float64).reshape(n, -1)
                                                 for c in cols], axis=1), dtype="<f4")
    assert table.shape[1] == len(names)
    header = "ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % n + \
        "".join(f"property float {p}\n" for p in names) + "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(table.tobytes())
