"""The ``gaussians`` shape: a set of 3D Gaussians (from a 3DGS ``.ply`` or from tensors).

.. _shape-gaussians:

Gaussians (:monosp:`gaussians`)
-------------------------------

.. pluginparameters::

 * - filename
   - |string|
   - A standard 3DGS ``.ply`` (full SH, 62 properties, or degree 0, 14 properties; logit
     opacity, log scale, unnormalised w-first quaternions). Either this or ``data``.
 * - data
   - |tensor|
   - ``[N, 10]`` or ``[N·10]``: centre (m), scale (standard deviations, m), quaternion
     **x, y, z, w** (Mitsuba's ``ellipsoids`` layout). Quaternions are normalised when read.
 * - opacities
   - |tensor|
   - ``[N]`` or ``[N, 1]`` in [0, 1]. (Default: 1)
 * - sh_coeffs
   - |tensor|
   - ``[N, K·3]`` (coefficient-major, K = (degree+1)², degree ≤ 3). (Default: grey DC)
 * - extent
   - |float|
   - Truncation radius in standard deviations; the Gaussian is zero outside. (Default: 3.0)
 * - footprint_filter
   - |bool|
   - Widen the Gaussians to the pixel footprint of the sensor being rendered, keeping their
     projected coverage (see docs/rendering.md). (Default: false)
 * - footprint_scale
   - |float|
   - Footprint standard deviation in pixels (of the rendering sensor). (Default: 0.5)
 * - srgb
   - |bool|
   - The SH colours are sRGB (composited in sRGB, converted to linear). (Default: false)
 * - strand_points
   - |int|
   - Points per strand when the Gaussians are strand segments (strand-major order), 0 otherwise.
     (Default: 0)
 * - camera_cull
   - |bool|
   - ``hull`` proxy only: while ``gaussian_splat`` renders through a pinhole ``perspective``
     sensor, drop the hull faces its centre cannot see (rays from it only leave through them),
     halving the loop iterations; the hulls are rebuilt when the camera centre changes.
     (Default: true)
 * - proxy
   - |string|
   - Hit proxy for rays that the tile lists of ``gaussian_splat`` do not serve (arbitrary rays,
     non-pinhole sensors, scenes with other shapes): ``hull`` (ours, 20 two-sided triangles per
     Gaussian, widened for the footprint filter, **built only when such a ray first needs it**),
     ``ellipsoidsmesh`` (Mitsuba's, 20 entry-only triangles per Gaussian, built at load; the shape
     then *is* an ``ellipsoidsmesh``), ``auto`` (= ``hull``). (Default: auto)

``mi.traverse`` names the parameters ``<id>.data``, ``<id>.opacities`` and ``<id>.sh_coeffs``
like Mitsuba's ``ellipsoids``, whichever the proxy. Both proxies are triangle meshes of one
circumscribing icosahedron per Gaussian that the ``gaussian_splat`` integrator uses to find hits
(triangles are hit robustly at any thinness); the Gaussians themselves are evaluated exactly by
the integrator. Changing ``<id>.data`` rebuilds the hulls.
"""

from __future__ import annotations

import mitsuba as mi
import drjit as dr
import numpy as np

from physhead_mi.gaussians import proxy
from physhead_mi.gaussians.gaussian_set import (ELLIPSOID_STRUCT_SIZE, GaussianSet, GaussianSetError,
                                        from_ellipsoid_data, sh_degree_from_count,
                                        to_ellipsoid_data)
from physhead_mi.plugins.integrators._splat_scene import set_shape_flags
from physhead_mi.props import Param, PluginParameterError, read_props

PLUGIN_NAME = "gaussians"

PARAMS = (
    Param("filename", None, "3DGS .ply file"),
    Param("data", None, "[N, 10] centre, scale, quaternion xyzw"),
    Param("opacities", None, "[N] in [0, 1]"),
    Param("sh_coeffs", None, "[N, K*3]"),
    Param("extent", 3.0, "truncation radius (standard deviations)", low=1.0, high=10.0,
          convert=float),
    Param("footprint_filter", False, "pixel-footprint filter", convert=bool),
    Param("footprint_scale", 0.5, "footprint std (pixels)", low=0.0, high=8.0, convert=float),
    Param("srgb", False, "SH colours are sRGB", convert=bool),
    Param("strand_points", 0, "points per strand (0: not strands)", low=0, convert=int),
    Param("camera_cull", True, "hull: cull faces the camera centre cannot see", convert=bool),
    Param("proxy", "auto", "hit proxy", choices=("auto", "ellipsoidsmesh", "hull"), convert=str),
)

FOOTPRINT_GROWTH = 1.05  # the proxy covers 5 % more footprint than asked: slightly nearer views fit


def _gaussians_from_props(cfg: dict, where: str) -> GaussianSet:
    if cfg["filename"] is not None:
        if cfg["data"] is not None:
            raise PluginParameterError(f"{where}: give either 'filename' or 'data', not both")
        from physhead_mi.gaussians.ply import read_gaussians_ply

        return read_gaussians_ply(str(cfg["filename"]))
    if cfg["data"] is None:
        raise PluginParameterError(f"{where}: needs 'filename' (a 3DGS .ply) or 'data' "
                                   f"([N, 10] tensor)")
    data = np.asarray(cfg["data"].numpy() if hasattr(cfg["data"], "numpy") else cfg["data"],
                      np.float32).reshape(-1)
    if data.size % ELLIPSOID_STRUCT_SIZE:
        raise PluginParameterError(f"{where}: 'data' has {data.size} values, not a multiple of 10")
    n = data.size // ELLIPSOID_STRUCT_SIZE
    opac = np.ones(n, np.float32) if cfg["opacities"] is None else \
        np.asarray(cfg["opacities"].numpy(), np.float32).reshape(-1)
    sh = np.zeros((n, 1, 3), np.float32) if cfg["sh_coeffs"] is None else \
        np.asarray(cfg["sh_coeffs"].numpy(), np.float32).reshape(n, -1)
    if opac.size != n:
        raise PluginParameterError(f"{where}: 'opacities' has {opac.size} values for {n} Gaussians")
    if sh.size % (3 * n):
        raise PluginParameterError(f"{where}: 'sh_coeffs' has {sh.size} values, not N*K*3 "
                                   f"for N={n}")
    d = data.reshape(n, 10)
    qn = np.linalg.norm(d[:, 6:10], axis=1, keepdims=True)
    if n and (~np.isfinite(qn) | (qn == 0)).any():
        raise PluginParameterError(f"{where}: 'data' holds a zero or non-finite quaternion")
    d = d.copy()
    d[:, 6:10] /= np.where(qn == 0, 1, qn)
    return from_ellipsoid_data(d, opac, sh.reshape(n, -1, 3))


class GaussianShape(mi.Mesh):
    __doc__ = __doc__
    is_gaussian_shape = True  # what gaussian_splat looks for (class identity changes per variant)

    def __init__(self, props, cfg: dict, g: GaussianSet):
        n = g.count
        # a placeholder mesh (one degenerate triangle) until a BVH traversal needs the hulls:
        # renders through tile lists never do, and load / parameter updates then cost no BVH
        super().__init__(props.id() or PLUGIN_NAME, 3, 1, props)
        self.count = n
        self.sh_degree = sh_degree_from_count(g.sh.shape[1])
        self.extent = cfg["extent"]
        self.footprint_filter = cfg["footprint_filter"]
        self.footprint_scale = cfg["footprint_scale"]
        self.srgb = cfg["srgb"]
        self.strand_points = cfg["strand_points"]
        self.data = mi.Float(to_ellipsoid_data(g))
        self.opacities = mi.Float(g.opacities.reshape(-1))
        self.sh_coeffs = mi.Float(g.sh.reshape(-1))
        self.proxy_footprint = dr.zeros(mi.Float, n) if self.footprint_filter else None
        self.camera_cull = cfg["camera_cull"]
        self.cull_origin = None  # tuple (metres) the current hulls are culled for, or None
        self.hulls_built = False
        self._placeholder()

    def _placeholder(self):
        centre = [float(v) for v in np.asarray(self.data.numpy()[:3], np.float64)]
        params = mi.traverse(self)
        params["vertex_positions"] = mi.Float(centre * 3)
        params["faces"] = mi.UInt32([0, 1, 2])
        params.update()

    # ---------------------------------------------------------------- proxy
    def ensure_hulls(self) -> bool:
        """Build the hull mesh if it is still the placeholder. Returns True when it was built
        (the caller must then rebuild the scene's BVH)."""
        if self.hulls_built:
            return False
        self.hulls_built = True
        self._rebuild_hulls()
        return True

    def _rebuild_hulls(self):
        if not self.hulls_built:
            return  # nothing traverses the hulls yet: they are built when first needed
        vertices, faces = proxy.hull_buffers(self.data, self.extent, self.proxy_footprint,
                                             self.cull_origin)
        params = mi.traverse(self)
        params["vertex_positions"] = vertices
        params["faces"] = faces
        params.update()

    def ensure_footprint(self, needed) -> bool:
        """Grow the hulls to cover footprint ``needed`` (``mi.Float [N]``, metres).

        Returns True when the hulls were rebuilt (the caller must then rebuild the scene's BVH).
        """
        needed = dr.detach(needed)
        if self.proxy_footprint is not None and not bool(dr.any(needed > self.proxy_footprint)):
            return False
        if not self.hulls_built:  # remembered for when the hulls are built
            current = self.proxy_footprint if self.proxy_footprint is not None else \
                dr.zeros(mi.Float, self.count)
            self.proxy_footprint = dr.maximum(current, needed * FOOTPRINT_GROWTH)
            dr.eval(self.proxy_footprint)
            return False
        current = dr.zeros(mi.Float, self.count) if self.proxy_footprint is None else \
            self.proxy_footprint
        self.proxy_footprint = dr.maximum(current, needed * FOOTPRINT_GROWTH)
        dr.eval(self.proxy_footprint)
        self._rebuild_hulls()
        return True

    def ensure_cull_origin(self, origin) -> bool:
        """Cull the hulls for rays through ``origin`` (3 floats, metres; None: no culling).

        Ignored (None) unless ``camera_cull``. Returns True when the hulls were rebuilt (the
        caller must then rebuild the scene's BVH).
        """
        origin = tuple(float(v) for v in origin) if origin is not None and self.camera_cull \
            else None
        if origin == self.cull_origin:
            return False
        self.cull_origin = origin
        self._rebuild_hulls()
        return self.hulls_built

    def gaussian_set(self) -> GaussianSet:
        """The current parameters as a NumPy :class:`GaussianSet` (w-first quaternions)."""
        return from_ellipsoid_data(self.data, self.opacities, self.sh_coeffs)

    # -------------------------------------------------------------- Mitsuba
    def traverse(self, cb):
        super().traverse(cb)
        cb.put("data", self.data, mi.ParamFlags.Differentiable)
        cb.put("opacities", self.opacities, mi.ParamFlags.Differentiable)
        cb.put("sh_coeffs", self.sh_coeffs, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        if "data" in keys or not keys:
            if dr.width(self.data) != self.count * ELLIPSOID_STRUCT_SIZE:
                raise PluginParameterError(f"{PLUGIN_NAME} {self.id()!r}: 'data' must keep "
                                           f"{self.count}x10 values (got {dr.width(self.data)})")
            self._rebuild_hulls()
        if "sh_coeffs" in keys and dr.width(self.sh_coeffs) != \
                self.count * 3 * (self.sh_degree + 1) ** 2:
            raise PluginParameterError(f"{PLUGIN_NAME} {self.id()!r}: 'sh_coeffs' must keep "
                                       f"{self.count}x{3 * (self.sh_degree + 1) ** 2} values")
        if "opacities" in keys and dr.width(self.opacities) != self.count:
            raise PluginParameterError(f"{PLUGIN_NAME} {self.id()!r}: 'opacities' must keep "
                                       f"{self.count} values")
        super().parameters_changed(keys)

    def to_string(self):
        return (f"GaussianShape[id={self.id()!r}, count={self.count}, sh_degree={self.sh_degree}, "
                f"extent={self.extent}, footprint_filter={self.footprint_filter}, "
                f"srgb={self.srgb}, camera_cull={self.camera_cull}]")


def resolve_proxy(cfg: dict) -> str:
    """``auto``: our ``hull`` mesh, built only when a BVH traversal needs it (renders through
    pinhole sensors use tile lists: no proxy at all), widened for the footprint filter."""
    if cfg["proxy"] == "auto":
        return "hull"
    if cfg["proxy"] == "ellipsoidsmesh" and cfg["footprint_filter"]:
        raise PluginParameterError(f"{PLUGIN_NAME}: proxy='ellipsoidsmesh' cannot widen its hulls "
                                   f"for footprint_filter=true; use proxy='hull' or 'auto'")
    return cfg["proxy"]


def create(props):
    """The plugin constructor: a GaussianShape (hull proxy) or a built-in ``ellipsoidsmesh``."""
    where = f"{PLUGIN_NAME} shape {props.id()!r}" if props.id() else f"{PLUGIN_NAME} shape"
    cfg = read_props(props, PLUGIN_NAME, PARAMS)
    try:
        g = _gaussians_from_props(cfg, where).validate(where)
    except GaussianSetError as e:
        raise PluginParameterError(str(e)) from None
    n = g.count
    if n == 0:
        raise PluginParameterError(f"{where}: holds no Gaussians")
    if cfg["strand_points"] and n % max(cfg["strand_points"] - 1, 1):
        raise PluginParameterError(f"{where}: {n} Gaussians is not a whole number of strands "
                                   f"of {cfg['strand_points'] - 1} segments")
    if resolve_proxy(cfg) == "hull":
        return GaussianShape(props, cfg, g)
    shape = mi.load_dict({
        "type": "ellipsoidsmesh", "id": props.id(), "extent": cfg["extent"],
        "data": mi.TensorXf(to_ellipsoid_data(g).reshape(n, ELLIPSOID_STRUCT_SIZE)),
        "opacities": mi.TensorXf(g.opacities.reshape(n, 1)),
        "sh_coeffs": mi.TensorXf(g.sh.reshape(n, -1))})
    set_shape_flags(shape, srgb=cfg["srgb"], strand_points=cfg["strand_points"])
    return shape


mi.register_shape(PLUGIN_NAME, create)
