"""Exact per-hit Gaussian evaluation for the ``gaussian_splat`` integrator (Dr.Jit, differentiable).

:func:`build_pack` gathers every Gaussian shape of a scene into one structure-of-arrays
:class:`SplatPack` (global index = shape offset + Gaussian index), computed from the shapes' own
parameter arrays (``data``, ``opacities``, ``sh_coeffs``) and, for shapes with the footprint
filter, from the sensor being rendered. :func:`peak_eval` evaluates a Gaussian at its peak
response along a ray in the Gaussian's local frame (3D Gaussian Ray Tracing):

    o_l = diag(1/σ′) Rᵀ (o − μ),  d_l = diag(1/σ′) Rᵀ d,
    t*  = −(o_l · d_l) / (d_l · d_l),   m² = |o_l + t* d_l|²,   G = exp(−m²/2)

(no world covariance is formed or inverted). The footprint filter widens σ to
σ′ = sqrt(σ² + s²) (s = ``footprint_scale`` pixels at the Gaussian's distance) and scales the
opacity by the ratio of the projected (2D) Gaussian areas seen along the ray,

    κ = sqrt(det Σ⊥ / det Σ′⊥) = (Π σ / Π σ′) · |diag(1/σ) Rᵀ d| / |d_l|,

using det Σ⊥ = det Σ · dᵀ Σ⁻¹ d; for a hair segment seen from the side this is σ/σ′ of the
thin axis (the rule of the issue), for a disc seen face-on it is 1. α = min(opacity · κ · G, 0.99).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .proxy import FACES_PER_GAUSSIAN, face_normals_local

ALPHA_MAX = 0.99


class SplatSceneError(ValueError):
    """A scene the integrator cannot render (no Gaussian shapes, mixed colour spaces, …)."""


_SHAPE_FLAGS: dict = {}  # flags of built-in (C++) proxy shapes, which hold no Python attributes


def _shape_key(shape) -> int:
    import drjit as dr
    import mitsuba as mi

    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])  # registry id


def set_shape_flags(shape, **flags) -> None:
    """Remember ``srgb`` / ``strand_points`` of a built-in ``ellipsoidsmesh`` Gaussian shape."""
    _SHAPE_FLAGS[_shape_key(shape)] = dict(flags)


def shape_flags(shape) -> dict:
    return _SHAPE_FLAGS.get(_shape_key(shape), {})


def gaussian_shapes(scene) -> list:
    """The scene's Gaussian shapes, in scene order: ``gaussians`` shapes (either proxy) and
    Mitsuba's own ``ellipsoidsmesh`` / ``ellipsoids``."""
    return [s for s in scene.shapes()
            if getattr(s, "is_gaussian_shape", False) or s.is_ellipsoids()]


def pixel_angle(sensor) -> float:
    """Angle (radians) one pixel subtends at the centre of a perspective sensor."""
    import mitsuba as mi

    params = mi.traverse(sensor)
    if "x_fov" not in params:
        raise SplatSceneError(f"footprint_filter needs a perspective sensor (with x_fov); "
                              f"got {type(sensor).__name__}")
    fov = float(np.asarray(params["x_fov"]).reshape(-1)[0])
    width = sensor.film().crop_size()[0]
    return float(2.0 * np.tan(np.radians(fov) / 2.0) / width)  # a Python float keeps mi.Float


def sensor_origin(sensor):
    import mitsuba as mi

    m = np.asarray(sensor.world_transform().matrix.numpy()).reshape(-1, 4, 4)[0]
    return mi.ScalarPoint3f(*[float(v) for v in m[:3, 3]])


@dataclass
class SplatPack:
    """All Gaussians of a scene, structure of arrays (each ``mi.Float [N_total]``)."""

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


@dataclass
class ShapeView:
    """What the integrator needs of one Gaussian shape, whichever its proxy."""

    shape: object
    count: int
    data: object         # mi.Float [N·10] (centre, scale, quaternion xyzw)
    opacities: object    # mi.Float [N]
    sh_coeffs: object    # mi.Float [N·K·3]
    sh_degree: int
    extent: float
    srgb: bool
    footprint_filter: bool
    footprint_scale: float
    faces_per_gaussian: int  # hull triangles per Gaussian (1 for analytic ``ellipsoids``)
    two_sided: bool          # exits are hit too (our hull) and must be skipped


def shape_view(shape) -> ShapeView:
    """A :class:`ShapeView` of a ``gaussians`` hull shape or a built-in ellipsoid shape."""
    import drjit as dr
    import mitsuba as mi

    if getattr(shape, "is_gaussian_shape", False):
        return ShapeView(shape, shape.count, shape.data, shape.opacities, shape.sh_coeffs,
                         shape.sh_degree, shape.extent, shape.srgb, shape.footprint_filter,
                         shape.footprint_scale, FACES_PER_GAUSSIAN, True)
    params = mi.traverse(shape)
    data, sh = params["data"], params["sh_coeffs"]
    n = dr.width(data) // 10
    k = dr.width(sh) // (3 * n)
    flags = shape_flags(shape)
    mesh = shape.shape_type() == int(mi.ShapeType.EllipsoidsMesh)
    return ShapeView(shape, n, data, params["opacities"], sh, int(round(np.sqrt(k))) - 1,
                     float(params["extent"]), bool(flags.get("srgb", False)), False, 0.0,
                     FACES_PER_GAUSSIAN if mesh else 1, False)


def pinhole_origin(sensor):
    """The centre every ray of ``sensor`` passes through (a ``perspective`` sensor), else None."""
    if sensor is None or sensor.class_name() != "PerspectiveCamera":
        return None  # thinlens, orthographic, ... : rays do not share a point
    return tuple(float(c) for c in sensor_origin(sensor))


def _shape_arrays(v: ShapeView, sensor, k_max: int, cull_origin=None, proxies=True):
    import drjit as dr
    import mitsuba as mi

    n = v.count
    idx = dr.arange(mi.UInt32, n)
    col = lambda arr, stride, j: dr.gather(mi.Float, arr, idx * stride + j)  # noqa: E731
    mu = [col(v.data, 10, j) for j in range(3)]
    s = [col(v.data, 10, 3 + j) for j in range(3)]
    q = [col(v.data, 10, 6 + j) for j in range(4)]
    qn = dr.rsqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    q = [c * qn for c in q]
    opacity = mi.Float(v.opacities)
    fp = None
    if v.footprint_filter:
        o = sensor_origin(sensor)
        dist = dr.detach(dr.sqrt(sum(dr.square(mu[j] - o[j]) for j in range(3))))
        s_px = v.footprint_scale * pixel_angle(sensor) * dist
        if proxies and v.shape.ensure_footprint(s_px):
            v.shape._hulls_changed = True
        sf = [dr.sqrt(dr.square(c) + dr.square(s_px)) for c in s]
        opacity = opacity * (s[0] / sf[0]) * (s[1] / sf[1]) * (s[2] / sf[2])
        fp = v.shape.proxy_footprint
    else:
        sf = s
    k = (v.sh_degree + 1) ** 2
    sh = [col(v.sh_coeffs, 3 * k, j) for j in range(3 * k)]
    sh += [dr.zeros(mi.Float, n) for _ in range(3 * (k_max - k))]
    if proxies and v.two_sided and v.shape.ensure_cull_origin(cull_origin):
        v.shape._hulls_changed = True
    if proxies and v.two_sided and v.shape.ensure_hulls():  # first BVH traversal: build them
        v.shape._hulls_changed = True
    if v.two_sided:
        sd = [dr.detach(c) for c in s]
        if fp is not None:
            sd = [dr.sqrt(dr.square(c) + dr.square(fp)) for c in sd]
        inv_h = [dr.rcp(c * v.extent) for c in sd]
    else:
        inv_h = [dr.zeros(mi.Float, n) for _ in range(3)]  # culled proxies need no entry test
    return dict(mu=mu, q=q, inv_sf=[dr.rcp(c) for c in sf], inv_s=[dr.rcp(c) for c in s],
                opacity=opacity, sh=sh, inv_h=inv_h)


def build_pack(scene, sensor, views=None, cull_origin=None, proxies=True) -> SplatPack:
    """One :class:`SplatPack` for every Gaussian shape of ``scene`` (differentiable where
    gradients are enabled on the shapes' parameters and not suspended).

    ``cull_origin``: a point every ray of the coming traversal passes through (the centre of a
    pinhole sensor, see :func:`pinhole_origin`) or None; ``hull`` shapes are culled for it (or
    un-culled for None), rebuilding the BVH when that changes their faces.
    ``proxies=False``: the traversal will not use the hit proxies (tile lists): leave them as
    they are (no footprint growth, no culling).
    """
    import drjit as dr

    views = views if views is not None else [shape_view(s) for s in gaussian_shapes(scene)]
    if not views:
        raise SplatSceneError("gaussian_splat: the scene holds no Gaussian shape ('gaussians', "
                              "'ellipsoidsmesh' or 'ellipsoids')")
    k_max = max((v.sh_degree + 1) ** 2 for v in views)
    per = [_shape_arrays(v, sensor, k_max, cull_origin, proxies) for v in views]
    grown = [v.shape for v in views if getattr(v.shape, "_hulls_changed", False)]
    if grown:
        scene.parameters_changed([])  # hulls grew for this sensor's footprint: rebuild the BVH
        for shape in grown:
            shape._hulls_changed = False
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
    import drjit as dr
    import mitsuba as mi

    return mi.Vector3f(*[dr.gather(mi.Float, a, g, active) for a in arrs])


def rotation_t(pack: SplatPack, g, active):
    """Rᵀ (world → local) of Gaussians ``g``."""
    import drjit as dr
    import mitsuba as mi

    q = mi.Quaternion4f(*[dr.gather(mi.Float, a, g, active) for a in pack.q])
    return dr.quat_to_matrix(mi.Matrix3f, q).T


def peak_eval(pack: SplatPack, g, o, d, active):
    """Evaluate Gaussians ``g`` along rays ``o + t d`` (``d`` unit) at their peak.

    Returns ``(t_peak, m2, alpha, rt_d)``: ``t_peak`` relative to ``o`` (metres), the squared
    Mahalanobis distance of the peak, ``α = min(opacity·κ·G, 0.99)`` and ``Rᵀ d``. Put ``o`` near
    the Gaussian (the hit point, or the peak itself) for float32 accuracy.
    """
    import drjit as dr

    rt = rotation_t(pack, g, active)
    mu = _gather3(pack.mu, g, active)
    inv_sf = _gather3(pack.inv_sf, g, active)
    rt_d = rt @ d
    dl = rt_d * inv_sf
    ol = (rt @ (o - mu)) * inv_sf
    dd = dr.dot(dl, dl)
    t = -dr.dot(ol, dl) / dd
    pl = dr.fma(dl, t, ol)
    m2 = dr.dot(pl, pl)
    opacity = dr.gather(type(t), pack.opacity, g, active)
    if pack.filtered:
        du = rt_d * _gather3(pack.inv_s, g, active)
        opacity = opacity * dr.sqrt(dr.dot(du, du) / dd)
    alpha = dr.minimum(opacity * dr.exp(-0.5 * m2), ALPHA_MAX)
    return t, m2, alpha, rt_d


def is_entry(pack: SplatPack, g, face, rt_d, active):
    """True where the hull face ``face`` (0..19) of Gaussian ``g`` is entered (n · d < 0)."""
    import drjit as dr
    import mitsuba as mi

    normals = face_normals_local()
    nf = mi.Vector3f(*[dr.gather(mi.Float, mi.Float(normals[:, j]), face, active)
                       for j in range(3)])
    return dr.dot(nf, rt_d * _gather3(pack.inv_h, g, active)) < 0


def sh_colour(pack: SplatPack, g, d, active):
    """3DGS colour of Gaussians ``g`` seen along unit ``d`` (``mi.Color3f``)."""
    import drjit as dr
    import mitsuba as mi

    from .sh import eval_sh

    k = (pack.sh_degree + 1) ** 2
    coeffs = [mi.Color3f(*[dr.gather(mi.Float, pack.sh[3 * i + c], g, active) for c in range(3)])
              for i in range(k)]
    return eval_sh(d, coeffs, pack.sh_degree)


def shape_index(pack: SplatPack, g):
    """Index (into :func:`gaussian_shapes`) of the shape holding global Gaussian ``g``."""
    import drjit as dr
    import mitsuba as mi

    out = mi.UInt32(0)
    for k, off in enumerate(pack.offsets[1:], start=1):
        out = dr.select(g >= off, mi.UInt32(k), out)
    return out



# ------------------------------------------------------------ primal evaluation records
RECORD_FLOATS = 16  # one 4×4 block (64 bytes) per Gaussian, two with the footprint filter


def record_columns(pack: SplatPack):
    """The per-Gaussian records of :func:`eval_records` as columns (``mi.Float [N]`` each, None
    for padding), differentiable in the pack. Block 0 rows: ``(M row i, μ_i)`` for i = 0..2
    with ``M = diag(1/σ′) Rᵀ``, then ``(opacity·Πσ/σ′, extent², 0, 0)``; with the footprint
    filter block 1 holds the rows of ``diag(1/σ) Rᵀ`` (for κ). Returns ``(columns, blocks)``."""
    import drjit as dr
    import mitsuba as mi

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
    import drjit as dr
    import mitsuba as mi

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
    import drjit as dr
    import mitsuba as mi

    return dr.gather(mi.Float, records, dr.arange(mi.UInt32, n) * stride + k)


def eval_records(pack: SplatPack):
    """Per-Gaussian records for fast primal evaluation along many candidate rays (tile lists):
    one gather of a 64-byte block instead of eleven scattered ones and no quaternion algebra
    (layout: :func:`record_columns`; detached). Returns ``(mi.Float [N·16·blocks], blocks)``."""
    cols, blocks = record_columns(pack)
    return flatten_columns(cols), blocks


def sh_colour_record(records, stride: int, degree: int, g, d, active, mode=None):
    """:func:`sh_colour` from a flat SH record array (:func:`sh_columns` flattened by
    :func:`flatten_columns`): gathers of 4 consecutive floats; ``mode``: the reduction mode of
    their adjoint scatter-adds."""
    import drjit as dr
    import mitsuba as mi

    from .sh import eval_sh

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
    import mitsuba as mi

    return mi.Vector3f(*[m[i][0] * v.x + m[i][1] * v.y + m[i][2] * v.z for i in range(3)])


def peak_eval_record(records, blocks: int, g, o, d, active, mode=None):
    """:func:`peak_eval` from the records of :func:`eval_records` (or their differentiable
    copy in a replay), evaluated from the point of the ray nearest the centre (float32 accuracy
    for thin Gaussians far away).

    Returns ``(t_peak, m2, alpha, extent²)``, ``t_peak`` relative to ``o`` (metres).
    """
    import drjit as dr
    import mitsuba as mi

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
