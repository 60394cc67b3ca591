"""Strand-bound Gaussians: one thin Gaussian per strand segment, rebuilt from moved strands in one call.

For strands ``[m, n, 3]`` (metres) segment ``j`` of strand ``i`` becomes Gaussian ``i·(n−1) + j``
(strand-major, the order the integrator's curve proxy relies on):

- mean  = the segment midpoint
- local x axis (the long axis) = the segment direction; local y, z = the frame's N, B
  (``frame="rmf"`` rotation-minimizing, or ``"tnb"`` Frenet; see :mod:`physhead_mi.hair.frames`)
- scales = ``(max(c·L, thickness), thickness, thickness)``: L the segment length, c =
  ``long_axis_factor`` (default ½), thin axes ``thickness`` (default 1e-4 m); a zero-length
  segment becomes a sphere of radius ``thickness`` instead of a degenerate Gaussian
- opacity 1; colour (+ SH) per strand or per segment (the optimized parameters)

Why c = ½ (the "half segment length"): along a straight strand the Gaussians' summed density is
``f(x) = Σ_k exp(−(x − kL)² / 2s²)``; by Poisson summation
``f(x) = (s√(2π)/L) · [1 + 2 Σ_{q≥1} exp(−2π² q² s²/L²) cos(2π q x/L)]``.
Its relative ripple ±2·exp(−2π² c²) is ±58 % (gaps) at c = ¼, ±8.6 % at c = 0.4, ±1.4 % at
c = ½ and ±5·10⁻⁹ at c = 1; its mean level s√(2π)/L is 1.25 peaks at c = ½ and 2.5 (density
doubled against c = ½) at c = 1 (the full segment length). c = ½ is the smallest round factor
that is flat to within ±1.5 %; ``tests/test_strand_gaussians.py`` checks these numbers on the
Gaussians this module builds.

:func:`strand_geometry` is one Dr.Jit kernel (one thread per strand, a symbolic loop over its
segments), wrapped in ``dr.freeze`` so an animation frame costs no Python tracing.
:func:`strand_geometry_numpy` is the float64 NumPy reference (and the benchmark's peer).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .gaussian_set import GaussianSet
from .quaternion import matrix_to_quat_numpy, quat_from_columns_drjit



def dr_syntax(f):
    """``dr.syntax`` applied at import (Dr.Jit itself is variant-free; Mitsuba is not touched)."""
    return dr.syntax(f)


SH_C0 = 0.28209479177387814            # Y_0^0: colour = 0.5 + SH_C0 · dc (3DGS convention)
DEFAULT_THICKNESS = 1e-4               # metres (the paper's k)
DEFAULT_LONG_AXIS_FACTOR = 0.5         # s = ½ · segment length (see the module docstring)
DEFAULT_HAIR_COLOR = (0.08, 0.05, 0.03)  # linear RGB, dark brown
EPS_LEN = 1e-12                        # metres: shorter segments have no direction
EPS_TURN = 1e-6                        # |turn binormal| below this: Frenet frame undefined
EPS_ORTHO = 1e-6                       # a transported normal this close to T is replaced
FRAMES = ("rmf", "tnb")


@dataclass
class StrandGaussianConfig:
    """Options of :func:`strand_gaussians` (scene keys of the ``strand_hair`` shape)."""

    thickness: float = DEFAULT_THICKNESS
    frame: str = "rmf"
    long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR
    sh_degree: int = 0

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"frame={self.frame!r}: choose one of {', '.join(FRAMES)}")
        if not self.thickness > 0:
            raise ValueError(f"thickness={self.thickness!r} must be > 0 (metres)")
        if not self.long_axis_factor > 0:
            raise ValueError(f"long_axis_factor={self.long_axis_factor!r} must be > 0")
        if self.sh_degree not in (0, 1, 2, 3):
            raise ValueError(f"sh_degree={self.sh_degree!r}: choose 0, 1, 2 or 3")


# ---------------------------------------------------------------------------------------------
# public API

def strand_gaussians(strands, thickness: float = DEFAULT_THICKNESS, frame: str = "rmf",
                     colors=None, *, sh_degree: int = 0,
                     long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR) -> GaussianSet:
    """Gaussians ``[m·(n−1)]`` (Dr.Jit tensors) of strands ``[m, n, 3]`` metres.

    ``colors``: linear RGB in [0, 1] — ``[3]`` (all), ``[m, 3]`` (per strand) or ``[m, n−1, 3]``
    (per segment); default dark brown. SH coefficients beyond the DC term start at 0.
    """
    cfg = StrandGaussianConfig(thickness, frame, long_axis_factor, sh_degree)
    flat, m, n = _flat_points(strands)
    means, scales, quats = strand_geometry(flat, m, n, cfg.frame, cfg.long_axis_factor, cfg.thickness)
    count = m * (n - 1)
    sh = sh_from_colors(segment_colors(colors, m, n - 1), cfg.sh_degree)
    return GaussianSet(means=means, scales=scales, quats=quats,
                       opacities=mi.TensorXf(np.ones(count, np.float32)), sh=mi.TensorXf(sh))


def strand_geometry(points, m: int, n: int, frame: str = "rmf",
                    long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR,
                    thickness: float = DEFAULT_THICKNESS):
    """(means ``[N, 3]``, scales ``[N, 3]``, quats ``[N, 4]`` w first) as ``mi.TensorXf``, N = m·(n−1).

    ``points``: ``mi.Float`` (or NumPy) of ``m·n·3`` values, strand-major. One frozen Dr.Jit call;
    a new (m, n, frame, factor, thickness) combination traces once. A ``mi.Float`` made directly
    from NumPy may be mapped memory: pass it through :func:`owned_float` (NumPy input here is) or
    expect one more trace the first time its alignment differs (Dr.Jit's documented behaviour).
    """
    points = _check_points(points, m, n, frame)
    means, scales, quats = _frozen_geometry()(points, m, n, frame, float(long_axis_factor),
                                              float(thickness))
    count = m * (n - 1)
    return (mi.TensorXf(means, (count, 3)), mi.TensorXf(scales, (count, 3)),
            mi.TensorXf(quats, (count, 4)))


def strand_ellipsoid_data(points, m: int, n: int, frame: str = "rmf",
                          long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR,
                          thickness: float = DEFAULT_THICKNESS):
    """The same Gaussians as :func:`strand_geometry`, packed as a shape's ``data``: ``mi.Float
    [N·10]`` (centre, scale, quaternion **x y z w**), one frozen kernel (for animation frames)."""
    points = _check_points(points, m, n, frame)
    return _frozen_geometry()(points, m, n, frame, float(long_axis_factor), float(thickness), True)


def update_strand_shape(params, shape_id: str, points, m: int, n: int, *, frame: str = "rmf",
                        long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR,
                        thickness: float = DEFAULT_THICKNESS) -> None:
    """Move a strand shape in ``params = mi.traverse(scene)`` to new strand ``points`` and update.

    Writes ``<shape_id>.data`` from :func:`strand_ellipsoid_data` and calls ``params.update()``
    (the shape rebuilds its hit proxies). Colours and opacities are left as they are.
    """
    key = f"{shape_id}.data"
    if key not in params:
        raise KeyError(f"update_strand_shape: no parameter {key!r} in the scene "
                       f"(shape ids with data: {sorted(k[:-5] for k in params.keys() if k.endswith('.data'))})")

    data = strand_ellipsoid_data(points, m, n, frame, long_axis_factor, thickness)
    if dr.width(params[key]) != dr.width(data):
        raise ValueError(f"update_strand_shape: {shape_id!r} holds {dr.width(params[key]) // 10} "
                         f"Gaussians, the strands give {m * (n - 1)}")
    params[key] = type(params[key])(data) if not isinstance(params[key], type(data)) else data
    params.update()


def segment_colors(colors, m: int, s: int) -> np.ndarray:
    """Colours ``[m·s, 3]`` from ``None``, ``[3]``, ``[m, 3]`` or ``[m, s, 3]``."""
    c = np.asarray(DEFAULT_HAIR_COLOR if colors is None else colors, np.float32)
    if c.shape == (3,):
        c = np.broadcast_to(c, (m, s, 3))
    elif c.shape == (m, 3):
        c = np.broadcast_to(c[:, None], (m, s, 3))
    elif c.shape != (m, s, 3):
        raise ValueError(f"colors has shape {c.shape}; expected (3,), ({m}, 3) per strand or "
                         f"({m}, {s}, 3) per segment")
    if not np.isfinite(c).all():
        raise ValueError("colors contain NaN/inf")
    return np.ascontiguousarray(c.reshape(m * s, 3))


def sh_from_colors(colors: np.ndarray, sh_degree: int = 0) -> np.ndarray:
    """``[N, 3]`` linear RGB → SH ``[N, K, 3]``, DC = (c − 0.5)/SH_C0, higher bands 0."""
    k = (sh_degree + 1) ** 2
    sh = np.zeros((len(colors), k, 3), np.float32)
    sh[:, 0] = (np.asarray(colors, np.float32) - 0.5) / SH_C0
    return sh


def expand_per_strand(values, m: int, s: int, width: int):
    """Per-strand values ``mi.Float [m·width]`` → per-segment ``mi.Float [m·s·width]`` (a gather).

    Differentiable: optimizing one colour / SH vector per strand means optimizing ``values`` and
    writing ``expand_per_strand(values, m, s, K·3)`` into ``<id>.sh_coeffs``; the gradient of
    each strand value is the sum over its s segments.
    """
    if dr.width(values) != m * width:
        raise ValueError(f"expand_per_strand: {dr.width(values)} values for m={m}, width={width}")
    k = dr.arange(mi.UInt32, m * s * width)
    strand = k // (s * width)
    return dr.gather(mi.Float, values, strand * width + k % width)


def neighbour_colour_loss(values, edges: np.ndarray, width: int = 3):
    """Colour consistency ``Σ_(i,j)∈edges ‖v_i − v_j‖²`` (``mi.Float`` scalar), differentiable.

    ``values``: ``mi.Float [m·width]`` per-strand colours (or DC terms); ``edges [E, 2]`` from
    :func:`physhead_mi.hair.neighbours.knn_edges` (``"union"`` counts each pair once,
    ``"directed"`` as the paper's Σ_i Σ_{j∈N(i)} writes it).
    """
    e = np.asarray(edges, np.int64)
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"neighbour_colour_loss: edges must be [E, 2], got {e.shape}")
    m = dr.width(values) // width
    if len(e) and (e.min() < 0 or e.max() >= m):
        raise ValueError(f"neighbour_colour_loss: edges index strands outside [0, {m})")
    i = mi.UInt32(np.repeat(e[:, 0] * width, width) + np.tile(np.arange(width), len(e)))
    j = mi.UInt32(np.repeat(e[:, 1] * width, width) + np.tile(np.arange(width), len(e)))
    d = dr.gather(mi.Float, values, i) - dr.gather(mi.Float, values, j)
    return dr.sum(d * d)


def _check_points(points, m: int, n: int, frame: str):
    if frame not in FRAMES:
        raise ValueError(f"frame={frame!r}: choose one of {', '.join(FRAMES)}")
    if n < 2 or m < 1:
        raise ValueError(f"strand_geometry: need m >= 1 strands of n >= 2 points (m={m}, n={n})")
    if isinstance(points, mi.TensorXf):
        points = points.array
    if not isinstance(points, mi.Float):
        points = owned_float(np.ascontiguousarray(points, np.float32).reshape(-1))
    if dr.width(points) != m * n * 3:
        raise ValueError(f"strand_geometry: {dr.width(points)} values for m={m}, n={n} (need m·n·3)")
    return points


def _flat_points(strands):
    if isinstance(strands, mi.TensorXf):
        shape = tuple(strands.shape)
        if len(shape) != 3 or shape[2] != 3:
            raise ValueError(f"strands tensor has shape {shape}, expected [m, n, 3]")
        return strands.array, shape[0], shape[1]
    a = np.asarray(strands if not hasattr(strands, "dense") else strands.dense(), np.float32)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[1] < 2:
        raise ValueError(f"strands has shape {a.shape}, expected [m, n >= 2, 3]")
    if not np.isfinite(a).all():
        raise ValueError("strands contain NaN/inf (clean them first: physhead_mi.hair.clean)")
    return owned_float(a.reshape(-1)), a.shape[0], a.shape[1]


def owned_float(a: np.ndarray):
    """``mi.Float`` holding a copy of ``a`` in Dr.Jit-owned memory (evaluated).

    ``mi.Float(numpy_array)`` maps suitably aligned NumPy memory without copying; a frozen
    function records mapped-aligned and unaligned inputs separately, so the per-frame rebuild
    would trace a second time whenever NumPy's allocator happens to return a 64-byte aligned
    buffer (measured). Adding an opaque zero forces one copy kernel into Dr.Jit's own memory.
    """
    out = mi.Float(a) + dr.opaque(mi.Float, 0.0)
    dr.eval(out)
    return out


# ---------------------------------------------------------------------------------------------
# the Dr.Jit kernel (one thread per strand, a symbolic loop over its segments)

_FROZEN = {}


def _frozen_geometry():
    """The frozen kernel for the current variant (frozen functions are per backend)."""
    key = mi.variant()
    if key not in _FROZEN:
        _FROZEN[key] = dr.freeze(_geometry_kernel, warn_after=20)
    return _FROZEN[key]


@dr_syntax
def _geometry_kernel(points, m: int, n: int, frame: str, factor: float, thickness: float,
                     packed: bool = False):
    """One thread per strand, a symbolic loop over its segments (one kernel, whatever n is).

    Loop state: the previous segment's filled tangent, midpoint and normal (for the double
    reflection) and the current segment's end points. Every output value is scattered inside
    the loop: a scatter recorded once in a symbolic loop costs no extra kernel (unrolled
    scatters into one buffer each launched their own kernel, measured: 4 scatters, 4 kernels).

    ``packed``: write one buffer in Mitsuba's ellipsoid layout instead (10 floats per Gaussian:
    centre, scale, quaternion x y z w), ready for a shape's ``<id>.data``.
    """
    s = n - 1
    strand = dr.arange(mi.UInt32, m)
    base = strand * (3 * n)
    tnb = frame == "tnb"

    # the first segment with a length gives the direction of any zero-length ones before it
    t_first = mi.Vector3f(0.0, 1.0, 0.0)
    found = mi.Bool(False)
    j = mi.UInt32(0)
    while (j < s) & ~found:
        d = _point(points, base, j + 1) - _point(points, base, j)
        length = dr.norm(d)
        ok = length > EPS_LEN
        t_first = dr.select(ok, d / dr.maximum(length, EPS_LEN), t_first)
        found |= ok
        j += 1

    # packed: one buffer in the ellipsoid layout; else three. (Three names aliasing one buffer
    # as scatter targets inside the symbolic loop wrote garbage: measured.)
    bufs = [dr.empty(mi.Float, m * s * 10)] if packed else \
        [dr.empty(mi.Float, m * s * 3), dr.empty(mi.Float, m * s * 3), dr.empty(mi.Float, m * s * 4)]
    t_prev = mi.Vector3f(t_first)
    x_prev = mi.Vector3f(0.0)
    r = mi.Vector3f(0.0)
    pa = _point(points, base, mi.UInt32(0))
    pb = _point(points, base, mi.UInt32(1))
    j = mi.UInt32(0)
    while j < s:
        d = pb - pa
        length = dr.norm(d)
        t = _fill(d, length, t_prev)                     # zero-length: the previous direction
        x = 0.5 * (pa + pb)
        r = dr.select(j == 0, _initial_normal_dr(t), _rmf_step_dr(x_prev, x, t_prev, t, r))
        if tnb:
            pc = _point(points, base, dr.minimum(j + 2, s))
            d_next = pc - pb
            t_next = _fill(d_next, dr.norm(d_next), t)
            b = dr.select(j > 0, dr.cross(t_prev, t), 0.0) + \
                dr.select(j + 1 < s, dr.cross(t, t_next), 0.0)
            nb = dr.norm(b)
            frenet = _orthonormal_dr(t, dr.cross(b / dr.maximum(nb, EPS_TURN), t))
            r = dr.select(nb > EPS_TURN, frenet, r)
        q = quat_from_columns_drjit(t, r, dr.cross(t, r))      # (w, x, y, z)
        g = strand * s + j
        _emit(bufs, g, x, dr.maximum(factor * length, thickness), thickness, q, packed)
        t_prev = t
        x_prev = x
        pa = pb
        pb = _point(points, base, dr.minimum(j + 2, s))
        j += 1
    dr.eval(*bufs)
    return bufs[0] if packed else tuple(bufs)


def _emit(bufs, g, x, long, thickness, q, packed: bool):
    """Scatter Gaussian ``g``: centre, scale (long, thin, thin), quaternion ``q`` = (w, x, y, z)."""
    thin = mi.Float(thickness)
    if packed:                     # 10 floats: centre, scale, quaternion x y z w (Mitsuba order)
        values = (x.x, x.y, x.z, long, thin, thin, q[1], q[2], q[3], q[0])
        for c, v in enumerate(values):
            dr.scatter(bufs[0], v, 10 * g + c)
        return
    for c, v in enumerate((x.x, x.y, x.z)):
        dr.scatter(bufs[0], v, 3 * g + c)
    for c, v in enumerate((long, thin, thin)):
        dr.scatter(bufs[1], v, 3 * g + c)
    for c in range(4):
        dr.scatter(bufs[2], q[c], 4 * g + c)


def _point(points, base, j):
    i = base + 3 * j
    return mi.Vector3f(dr.gather(mi.Float, points, i), dr.gather(mi.Float, points, i + 1),
                       dr.gather(mi.Float, points, i + 2))


def _fill(d, length, fallback):
    return dr.select(length > EPS_LEN, d / dr.maximum(length, EPS_LEN), fallback)


def _rmf_step_dr(x0, x1, t0, t1, r0):
    """Double reflection (Wang et al. 2008): normal r0 at (x0, t0) → normal at (x1, t1)."""
    v1 = x1 - x0
    c1 = dr.dot(v1, v1)
    r_l = _reflect_dr(r0, v1, c1)
    t_l = _reflect_dr(t0, v1, c1)
    v2 = t1 - t_l
    c2 = dr.dot(v2, v2)
    return _orthonormal_dr(t1, _reflect_dr(r_l, v2, c2))


def _initial_normal_dr(t):
    a = dr.abs(t)
    use_x = (a.x <= a.y) & (a.x <= a.z)
    use_y = ~use_x & (a.y <= a.z)
    axis = mi.Vector3f(dr.select(use_x, 1.0, 0.0), dr.select(use_y, 1.0, 0.0),
                       dr.select(~use_x & ~use_y, 1.0, 0.0))
    return dr.normalize(axis - dr.dot(axis, t) * t)


def _orthonormal_dr(t, r):
    r = r - dr.dot(r, t) * t
    norm = dr.norm(r)
    return dr.select(norm < EPS_ORTHO, _initial_normal_dr(t), r / dr.maximum(norm, EPS_ORTHO))


def _reflect_dr(v, a, c):
    return v - dr.select(c > 0, 2.0 * dr.dot(a, v) / dr.select(c > 0, c, 1.0), 0.0) * a


# ---------------------------------------------------------------------------------------------
# NumPy reference (float64) — the tests' reference and the benchmark's peer

def strand_geometry_numpy(strands: np.ndarray, frame: str = "rmf",
                          long_axis_factor: float = DEFAULT_LONG_AXIS_FACTOR,
                          thickness: float = DEFAULT_THICKNESS):
    """(means, scales, quats) ``[N, 3] [N, 3] [N, 4]`` float64, same conventions as :func:`strand_geometry`."""
    from ..hair.frames import segment_frames

    strands = np.asarray(strands, np.float64)
    m, n, _ = strands.shape
    f = segment_frames(strands, frame).reshape(-1, 3, 3)
    means = (0.5 * (strands[:, 1:] + strands[:, :-1])).reshape(-1, 3)
    length = np.linalg.norm(np.diff(strands, axis=1), axis=2).reshape(-1)
    scales = np.empty((len(length), 3))
    scales[:, 0] = np.maximum(long_axis_factor * length, thickness)
    scales[:, 1:] = thickness
    return means, scales, matrix_to_quat_numpy(f)
