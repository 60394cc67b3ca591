"""Exact per-hit Gaussian evaluation for ``gaussian_splat`` and ``render_gaussians`` (Dr.Jit,
differentiable).

:func:`build_pack` gathers Gaussian parameter arrays (one :class:`ShapeView` per layer: flat
``data``, ``opacities``, ``sh_coeffs`` as Mitsuba's ``ellipsoids`` store them) into one
structure-of-arrays :class:`SplatPack` (global index = layer offset + Gaussian index); with the
footprint filter, from the camera being rendered (:class:`Footprint`). :func:`peak_eval`
evaluates a Gaussian at its peak response along a ray in the Gaussian's local frame (3D Gaussian
Ray Tracing), from a per-Gaussian record (:func:`record_columns`):

    o_l = diag(1/σ′) Rᵀ (o − μ),  d_l = diag(1/σ′) Rᵀ d,
    t*  = −(o_l · d_l) / (d_l · d_l),   m² = |o_l + t* d_l|²,   G = exp(−m²/2)

(no world covariance is formed or inverted). The footprint filter widens σ to
σ′ = sqrt(σ² + s²) (s = ``footprint_scale`` pixels at the Gaussian's distance) and scales the
opacity by the ratio of the projected (2D) Gaussian areas seen along the ray,

    κ = sqrt(det Σ⊥ / det Σ′⊥) = (Π σ / Π σ′) · |diag(1/σ) Rᵀ d| / |d_l|,

using det Σ⊥ = det Σ · dᵀ Σ⁻¹ d; for a hair segment seen from the side this is σ/σ′ of the
thin axis (the rule of the issue), for a disc seen face-on it is 1. α = min(opacity · κ · G, 0.99).

Nothing here knows a Mitsuba scene or sensor: the plugins (``plugins/integrators``) read those
and hand arrays over.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import PhysheadError
from .proxy import face_normals_local
from .sh import eval_sh

ALPHA_MAX = 0.99


class SplatSceneError(PhysheadError, ValueError):
    """A scene the integrator cannot render (no Gaussian shapes, mixed colour spaces, …)."""


@dataclass
class ShapeView:
    """One layer of Gaussians as the renderer needs it, whichever shape (if any) holds it."""

    shape: object        # the Mitsuba shape (BVH hits name it), or None outside a scene
    count: int
    data: object         # mi.Float [N·10] (centre, scale, quaternion xyzw)
    opacities: object    # mi.Float [N]
    sh_coeffs: object    # mi.Float [N·K·3]
    sh_degree: int
    extent: float
    srgb: bool
    footprint_filter: bool
    footprint_scale: float
    faces_per_gaussian: int = 1   # hull triangles per Gaussian (1 for analytic ``ellipsoids``)
    two_sided: bool = False       # exits are hit too (our hull) and must be skipped
    hull_footprint: object = None  # mi.Float [N]: the footprint the hulls cover (two-sided only)


@dataclass(frozen=True)
class Footprint:
    """What the footprint filter needs of the camera being rendered."""

    origin: tuple        # camera centre (metres)
    pixel_angle: float   # radians one pixel subtends at the centre


@dataclass
class SplatPack:
    """All Gaussians of a render, structure of arrays (each ``mi.Float [N_total]``)."""

    mu: list            # 3 arrays, metres
    q: list             # 4 arrays, unit quaternion x, y, z, w
    inv_sf: list        # 3 arrays, 1/σ′ (filtered; = 1/σ without the filter)
    inv_s: list         # 3 arrays, 1/σ (only used when `filtered`)
    opacity: object     # opacity · Π σ/σ′
    sh: list            # K_max · 3 arrays, coefficient-major, zero-padded
    inv_h: list         # 3 arrays, 1 / hull half-axes (entry test; detached)
    offsets: list = field(default_factory=list)   # first global index of each shape
    counts: list = field(default_factory=list)
    extents: list = field(default_factory=list)
    sh_degree: int = 0
    filtered: bool = False

    def leaves(self) -> list:
        """The differentiable arrays (the order :meth:`with_leaves` expects)."""
        return [*self.mu, *self.q, *self.inv_sf, *self.inv_s, self.opacity, *self.sh]

    def with_leaves(self, arrays: list) -> "SplatPack":
        it = iter(arrays)
        take = lambda n: [next(it) for _ in range(n)]  # noqa: E731
        return SplatPack(mu=take(3), q=take(4), inv_sf=take(3), inv_s=take(3),
                         opacity=next(it), sh=take(len(self.sh)), inv_h=self.inv_h,
                         offsets=self.offsets, counts=self.counts, extents=self.extents,
                         sh_degree=self.sh_degree, filtered=self.filtered)

    def detached(self) -> "SplatPack":
        return self.with_leaves([dr.detach(a) for a in self.leaves()])


def _column(arr, stride: int, j: int, n: int):
    return dr.gather(mi.Float, arr, dr.arange(mi.UInt32, n) * stride + j)


def footprint_sizes(v: ShapeView, fp: Footprint):
    """Footprint standard deviation ``s [N]`` (metres, detached) of each Gaussian of ``v``."""
    o = fp.origin
    mu = [_column(v.data, 10, j, v.count) for j in range(3)]
    dist = dr.detach(dr.sqrt(sum(dr.square(mu[j] - o[j]) for j in range(3))))
    return v.footprint_scale * fp.pixel_angle * dist


def _shape_arrays(v: ShapeView, fp: Footprint | None, k_max: int):
    n = v.count
    col = lambda arr, stride, j: _column(arr, stride, j, n)  # noqa: E731
    mu = [col(v.data, 10, j) for j in range(3)]
    s = [col(v.data, 10, 3 + j) for j in range(3)]
    q = [col(v.data, 10, 6 + j) for j in range(4)]
    qn = dr.rsqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    q = [c * qn for c in q]
    opacity = mi.Float(v.opacities)
    if v.footprint_filter:
        if fp is None:
            raise SplatSceneError("footprint_filter needs a perspective camera (its pixel angle)")
        s_px = footprint_sizes(v, fp)
        sf = [dr.sqrt(dr.square(c) + dr.square(s_px)) for c in s]
        opacity = opacity * (s[0] / sf[0]) * (s[1] / sf[1]) * (s[2] / sf[2])
    else:
        sf = s
    k = (v.sh_degree + 1) ** 2
    sh = [col(v.sh_coeffs, 3 * k, j) for j in range(3 * k)]
    sh += [dr.zeros(mi.Float, n) for _ in range(3 * (k_max - k))]
    if v.two_sided:
        sd = [dr.detach(c) for c in s]
        if v.hull_footprint is not None:
            sd = [dr.sqrt(dr.square(c) + dr.square(v.hull_footprint)) for c in sd]
        inv_h = [dr.rcp(c * v.extent) for c in sd]
    else:
        inv_h = [dr.zeros(mi.Float, n) for _ in range(3)]  # culled proxies need no entry test
    return dict(mu=mu, q=q, inv_sf=[dr.rcp(c) for c in sf], inv_s=[dr.rcp(c) for c in s],
                opacity=opacity, sh=sh, inv_h=inv_h)


def build_pack(views: list, footprint: Footprint | None = None) -> SplatPack:
    """One :class:`SplatPack` for the layers ``views`` (differentiable where gradients are
    enabled on their arrays and not suspended); ``footprint``: the camera, for layers with the
    footprint filter."""
    if not views:
        raise SplatSceneError("gaussian_splat: the scene holds no Gaussian shape ('gaussians', "
                              "'ellipsoidsmesh' or 'ellipsoids')")
    k_max = max((v.sh_degree + 1) ** 2 for v in views)
    per = [_shape_arrays(v, footprint, k_max) for v in views]
    cat = (lambda xs: xs[0]) if len(per) == 1 else dr.concat

    def join(key):
        first = per[0][key]
        if isinstance(first, list):
            return [cat([p[key][j] for p in per]) for j in range(len(first))]
        return cat([p[key] for p in per])

    offsets = [int(x) for x in np.cumsum([0] + [v.count for v in views])[:-1]]  # Python ints
    return SplatPack(mu=join("mu"), q=join("q"), inv_sf=join("inv_sf"), inv_s=join("inv_s"),
                     opacity=join("opacity"), sh=join("sh"), inv_h=join("inv_h"),
                     offsets=offsets, counts=[v.count for v in views],
                     extents=[v.extent for v in views], sh_degree=int(np.sqrt(k_max)) - 1,
                     filtered=any(v.footprint_filter for v in views))


def _gather3(arrs, g, active):
    return mi.Vector3f(*[dr.gather(mi.Float, a, g, active) for a in arrs])


def is_entry(pack: SplatPack, g, face, d, active):
    """True where the hull face ``face`` (0..19) of Gaussian ``g`` is entered along ``d``
    (n · d < 0 in the hull's unit-template frame)."""
    q = mi.Quaternion4f(*[dr.gather(mi.Float, a, g, active) for a in pack.q])
    rt_d = dr.quat_to_matrix(mi.Matrix3f, q).T @ d
    normals = face_normals_local()
    nf = mi.Vector3f(*[dr.gather(mi.Float, mi.Float(normals[:, j]), face, active)
                       for j in range(3)])
    return dr.dot(nf, rt_d * _gather3(pack.inv_h, g, active)) < 0


def sh_colour(pack: SplatPack, g, d, active):
    """3DGS colour of Gaussians ``g`` seen along unit ``d`` (``mi.Color3f``)."""
    k = (pack.sh_degree + 1) ** 2
    coeffs = [mi.Color3f(*[dr.gather(mi.Float, pack.sh[3 * i + c], g, active) for c in range(3)])
              for i in range(k)]
    return eval_sh(d, coeffs, pack.sh_degree)


def shape_index(pack: SplatPack, g):
    """Index (into the pack's layers) of the layer holding global Gaussian ``g``."""
    out = mi.UInt32(0)
    for k, off in enumerate(pack.offsets[1:], start=1):
        out = dr.select(g >= off, mi.UInt32(k), out)
    return out


# ------------------------------------------------------------ per-Gaussian evaluation records
RECORD_FLOATS = 16  # one 4×4 block (64 bytes) per Gaussian, two with the footprint filter


def record_columns(pack: SplatPack):
    """The per-Gaussian records of :func:`eval_records` as columns (``mi.Float [N]`` each, None
    for padding), differentiable in the pack. Block 0 rows: ``(M row i, μ_i)`` for i = 0..2
    with ``M = diag(1/σ′) Rᵀ``, then ``(opacity·Πσ/σ′, extent², 0, 0)``; with the footprint
    filter block 1 holds the rows of ``diag(1/σ) Rᵀ`` (for κ). Returns ``(columns, blocks)``."""
    n = dr.width(pack.opacity)
    idx = dr.arange(mi.UInt32, n)
    rt = dr.quat_to_matrix(mi.Matrix3f, mi.Quaternion4f(*pack.q)).T
    e2 = mi.Float(pack.extents[0] ** 2)
    for off, extent in zip(pack.offsets[1:], pack.extents[1:]):
        e2 = dr.select(idx >= off, extent * extent, e2)
    blocks = 2 if pack.filtered else 1
    cols = [None] * (RECORD_FLOATS * blocks)
    for i in range(3):
        for j in range(3):
            cols[4 * i + j] = rt[i][j] * pack.inv_sf[i]
            if pack.filtered:
                cols[RECORD_FLOATS + 4 * i + j] = rt[i][j] * pack.inv_s[i]
        cols[4 * i + 3] = pack.mu[i]
    cols[12], cols[13] = pack.opacity, e2
    return cols, blocks


def sh_columns(pack: SplatPack):
    """The SH coefficients as record columns: ``3K`` (coefficient-major, as in the pack) padded
    with None to a multiple of 4. Returns ``(columns, stride)``."""
    k3 = 3 * (pack.sh_degree + 1) ** 2
    stride = 4 * ((k3 + 3) // 4)
    return list(pack.sh[:k3]) + [None] * (stride - k3), stride


def flatten_columns(cols):
    """Detached columns → one flat record array ``[N·len(cols)]`` (None → 0), evaluated."""
    n = dr.width(next(c for c in cols if c is not None))
    stride = len(cols)
    base = dr.arange(mi.UInt32, n) * stride
    rec = dr.zeros(mi.Float, n * stride)
    for k, c in enumerate(cols):
        if c is not None:
            dr.scatter(rec, dr.detach(c), base + k)
    dr.eval(rec)
    return rec


def column_of(records, stride: int, k: int, n: int):
    """Column ``k`` (``[n]``) of a flat record array of ``stride`` floats per Gaussian."""
    return _column(records, stride, k, n)


def eval_records(pack: SplatPack):
    """Per-Gaussian records for fast evaluation along many rays: one gather of a 64-byte block
    instead of eleven scattered ones and no quaternion algebra (layout: :func:`record_columns`;
    detached). Returns ``(mi.Float [N·16·blocks], blocks)``."""
    cols, blocks = record_columns(pack)
    return flatten_columns(cols), blocks


def sh_colour_record(records, stride: int, degree: int, g, d, active, mode=None):
    """:func:`sh_colour` from a flat SH record array (:func:`sh_columns` flattened by
    :func:`flatten_columns`): gathers of 4 consecutive floats; ``mode``: the reduction mode of
    their adjoint scatter-adds."""
    mode = dr.ReduceMode.Auto if mode is None else mode
    flat = []
    for j in range(stride // 4):
        v = dr.gather(mi.Vector4f, records, g * (stride // 4) + j, active, mode=mode)
        flat += [v.x, v.y, v.z, v.w]
    k = (degree + 1) ** 2
    coeffs = [mi.Color3f(flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]) for i in range(k)]
    return eval_sh(d, coeffs, degree)


def _rows_dot(m, v):
    """The first three rows of the 4×4 block ``m`` (their 3×3 part) times the vector ``v``."""
    return mi.Vector3f(*[m[i][0] * v.x + m[i][1] * v.y + m[i][2] * v.z for i in range(3)])


def peak_eval(records, blocks: int, g, o, d, active, mode=None):
    """Evaluate Gaussians ``g`` along rays ``o + t d`` (``d`` unit) at their peak, from the
    records of :func:`eval_records` (or their differentiable copy in a replay), evaluated from
    the point of the ray nearest the centre (float32 accuracy for thin Gaussians far away).

    Returns ``(t_peak, m2, alpha, extent²)``: ``t_peak`` relative to ``o`` (metres), the squared
    Mahalanobis distance of the peak, ``α = min(opacity·κ·G, 0.99)``.
    """
    mode = dr.ReduceMode.Auto if mode is None else mode  # of the adjoint scatter-adds
    m = dr.gather(mi.Matrix4f, records, g * blocks, active, mode=mode)
    mu = mi.Point3f(m[0][3], m[1][3], m[2][3])
    tc = dr.dot(mu - o, d)
    rel = o + d * tc - mu
    ol, dl = _rows_dot(m, rel), _rows_dot(m, d)
    dd = dr.dot(dl, dl)
    t = -dr.dot(ol, dl) / dd
    pl = dr.fma(dl, t, ol)
    m2 = dr.dot(pl, pl)
    opacity = m[3][0]
    if blocks == 2:
        du = _rows_dot(dr.gather(mi.Matrix4f, records, g * blocks + 1, active, mode=mode), d)
        opacity = opacity * dr.sqrt(dr.dot(du, du) / dd)
    alpha = dr.minimum(opacity * dr.exp(-0.5 * m2), ALPHA_MAX)
    return tc + t, m2, alpha, m[3][1]
