"""Mitsuba adaptation for ``gaussian_splat``: which shapes of a scene are Gaussians, their
arrays as ``splat.ShapeView``, what the sensor says (pixel angle, centre), and the hull-proxy
requests a BVH traversal makes of the ``gaussians`` shape (grow for the footprint, cull for the
camera centre, build on first use). The renderer itself (``physhead_mi.gaussians.composite``)
sees only arrays and a hit source.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from physhead_mi.gaussians import splat
from physhead_mi.gaussians.proxy import FACES_PER_GAUSSIAN
from physhead_mi.gaussians.splat import Footprint, ShapeView, SplatSceneError

_SHAPE_FLAGS: dict = {}  # flags of built-in (C++) proxy shapes, which hold no Python attributes


def _shape_key(shape) -> int:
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


def shape_view(shape) -> ShapeView:
    """A ``splat.ShapeView`` of a ``gaussians`` hull shape or a built-in ellipsoid shape."""
    if getattr(shape, "is_gaussian_shape", False):
        return ShapeView(shape, shape.count, shape.data, shape.opacities, shape.sh_coeffs,
                         shape.sh_degree, shape.extent, shape.srgb, shape.footprint_filter,
                         shape.footprint_scale, FACES_PER_GAUSSIAN, True, shape.proxy_footprint)
    params = mi.traverse(shape)
    data, sh = params["data"], params["sh_coeffs"]
    n = dr.width(data) // 10
    k = dr.width(sh) // (3 * n)
    flags = shape_flags(shape)
    mesh = shape.shape_type() == int(mi.ShapeType.EllipsoidsMesh)
    return ShapeView(shape, n, data, params["opacities"], sh, int(round(np.sqrt(k))) - 1,
                     float(params["extent"]), bool(flags.get("srgb", False)), False, 0.0,
                     FACES_PER_GAUSSIAN if mesh else 1, False)


def pixel_angle(sensor) -> float:
    """Angle (radians) one pixel subtends at the centre of a perspective sensor."""
    params = mi.traverse(sensor)
    if "x_fov" not in params:
        raise SplatSceneError(f"footprint_filter needs a perspective sensor (with x_fov); "
                              f"got {type(sensor).__name__}")
    fov = float(np.asarray(params["x_fov"]).reshape(-1)[0])
    width = sensor.film().crop_size()[0]
    return float(2.0 * np.tan(np.radians(fov) / 2.0) / width)  # a Python float keeps mi.Float


def sensor_origin(sensor) -> tuple:
    m = np.asarray(sensor.world_transform().matrix.numpy()).reshape(-1, 4, 4)[0]
    return tuple(float(v) for v in m[:3, 3])


def pinhole_origin(sensor):
    """The centre every ray of ``sensor`` passes through (a ``perspective`` sensor), else None."""
    if sensor is None or sensor.class_name() != "PerspectiveCamera":
        return None  # thinlens, orthographic, ... : rays do not share a point
    return sensor_origin(sensor)


def footprint_of(sensor, views) -> Footprint | None:
    """The footprint filter's view of ``sensor`` (only read when a layer filters)."""
    if not any(v.footprint_filter for v in views):
        return None
    if sensor is None:
        raise SplatSceneError("footprint_filter needs a perspective sensor")
    return Footprint(sensor_origin(sensor), pixel_angle(sensor))


def prepare_hulls(scene, views, footprint, cull_origin) -> list:
    """Make the hull proxies of ``gaussians`` shapes fit the coming BVH traversal: built, grown
    to this sensor's footprint, culled for ``cull_origin`` (a point all rays pass through, or
    None); rebuild the scene's BVH if any changed. Returns the views with their hulls'
    footprints."""
    changed = False
    for v in views:
        if not v.two_sided:
            continue
        shape = v.shape
        if v.footprint_filter and shape.ensure_footprint(splat.footprint_sizes(v, footprint)):
            changed = True
        changed |= shape.ensure_cull_origin(cull_origin)
        changed |= shape.ensure_hulls()  # first BVH traversal: build them
    if changed:
        scene.parameters_changed([])  # the hulls changed: rebuild the BVH
    return [shape_view(v.shape) if v.two_sided else v for v in views]
