"""3D Gaussian Splatting ``.ply`` files: read into / write from a :class:`GaussianSet`.

The format of the 3DGS reference code (and of common splat viewers): one ``vertex`` element,
binary little-endian float32 properties ``x y z [nx ny nz] f_dc_0..2 [f_rest_0..] opacity
scale_0..2 rot_0..3``. Full SH (degree 3) has 45 ``f_rest`` (62 properties with normals); SH
degree 0 files have none (14 properties without normals). Stored activations: opacity as a
logit, scale as log, rotation as an unnormalised quaternion **w first** (``rot_0`` = w);
``f_rest`` is channel-major (all red coefficients 1..K−1, then green, then blue).

Limits and errors: the header and every size go through :mod:`physhead_mi.io.ply` (sizes checked
against the file before allocating, unique property names, byte order sanity); a truncated file,
a missing property, a non-finite value, a log-scale outside :data:`LOG_SCALE_RANGE` or a zero
quaternion raises :class:`GaussianFileError` naming the file, the property and the vertex.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..io.ply import PlyError, read_ply_element, read_ply_header, write_ply_vertices
from .gaussian_set import GaussianSet, sh_degree_from_count

REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
LOG_SCALE_RANGE = (-30.0, 15.0)   # stored log standard deviations: 9e-14 m … 3.3e6 m


class GaussianFileError(PhysheadError, ValueError):
    """A .ply that is not a readable 3DGS file; the message names file and property."""


GaussianPlyError = GaussianFileError  # the name this error had first


def read_gaussians_ply(path) -> GaussianSet:
    """Read a 3DGS ``.ply`` (any SH degree 0..3, with or without normals) → NumPy GaussianSet."""
    path = Path(path)
    try:
        header = read_ply_header(path)
        if header.format not in ("binary_little_endian", "binary_big_endian"):
            raise GaussianFileError(f"{path}: format {header.format!r} not supported (3DGS files "
                                    "are binary_little_endian)")
        if not header.elements or header.elements[0].name != "vertex":
            raise GaussianFileError(f"{path}: the first element must be 'vertex'")
        names = [p[0] for p in header.elements[0].props]
        missing = [r for r in REQUIRED if r not in names]
        if missing:
            raise GaussianFileError(f"{path}: missing 3DGS propert{'y' if len(missing) == 1 else 'ies'} "
                                    f"{', '.join(missing)} (has: {' '.join(names)})")
        v = read_ply_element(path, header, "vertex", noun="Gaussians")
    except PlyError as e:
        raise GaussianFileError(str(e)) from None
    count = header.elements[0].count
    for n in names:
        col = v[n]
        if col.dtype.kind == "f" and not np.isfinite(col).all():
            i = int(np.argmax(~np.isfinite(col)))
            raise GaussianFileError(f"{path}: property {n!r} has a non-finite value ({col[i]}) "
                                     f"at vertex {i}")
    n_rest = len([n for n in names if n.startswith("f_rest_")])
    k = 1 + n_rest // 3
    if n_rest % 3:
        raise GaussianFileError(f"{path}: {n_rest} f_rest properties is not a multiple of 3")
    try:
        sh_degree_from_count(k)
    except ValueError:
        raise GaussianFileError(f"{path}: {n_rest} f_rest properties is not an SH degree 0..3 "
                                 f"(allowed: 0, 9, 24, 45)") from None
    missing = [f"f_rest_{i}" for i in range(n_rest) if f"f_rest_{i}" not in names]
    if missing:
        raise GaussianFileError(f"{path}: missing property {missing[0]}")
    f64 = lambda keys: np.stack([v[c].astype(np.float64) for c in keys], axis=1)  # noqa: E731
    means = f64(["x", "y", "z"])
    log_scales = f64(["scale_0", "scale_1", "scale_2"])
    lo, hi = LOG_SCALE_RANGE
    bad = (log_scales < lo) | (log_scales > hi)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise GaussianFileError(f"{path}: property 'scale_{j}' is {log_scales[i, j]:.4g} at vertex {i}: "
                                f"a log standard deviation outside [{lo:g}, {hi:g}] (the scale would be "
                                f"{np.exp(min(log_scales[i, j], 700.0)):.3g} m)")
    scales = np.exp(log_scales)
    quats = f64(["rot_0", "rot_1", "rot_2", "rot_3"])
    qn = np.linalg.norm(quats, axis=1, keepdims=True)
    if (qn == 0).any():
        raise GaussianFileError(f"{path}: rot_0..3 is a zero quaternion at vertex "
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
    write_ply_vertices(path, {name: table[:, i] for i, name in enumerate(names)})
