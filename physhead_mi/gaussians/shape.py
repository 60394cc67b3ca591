"""Turn a :class:`~physhead_mi.gaussians.gaussian_set.GaussianSet` into a Mitsuba shape for ``gaussian_splat``.

The shape is the project's ``gaussians`` plugin (``plugins/shapes/gaussians.py``): a triangle hull
per Gaussian that finds hits, plus the Gaussian parameters under the names Mitsuba's
``ellipsoids`` uses, so ``mi.traverse`` on a scene holding it gives ``<shape_id>.data``
(``[N·10]``: centre, scale, quaternion x y z w), ``<shape_id>.opacities`` (``[N]``) and
``<shape_id>.sh_coeffs`` (``[N·K·3]``). Requires a variant set and the plugins registered
(:func:`physhead_mi.set_variant` does both).
"""

from __future__ import annotations

import numpy as np

from .gaussian_set import GaussianSet, GaussianSetError, to_ellipsoid_data

PROXIES = ("auto", "ellipsoidsmesh", "hull")


def _shape_dict(shape_id: str, gaussians: GaussianSet, proxy: str, footprint_filter: bool,
                srgb: bool, **kw) -> dict:
    import mitsuba as mi

    if proxy not in PROXIES:
        raise ValueError(f"make_gaussian_shape: proxy={proxy!r}; choose one of {PROXIES}")
    if not isinstance(shape_id, str) or not shape_id:
        raise ValueError("make_gaussian_shape: shape_id must be a non-empty string")
    g = gaussians.to_numpy().validate(f"make_gaussian_shape({shape_id!r})")
    n = g.count
    return {
        "type": "gaussians",
        "id": shape_id,
        # rows of one: Mitsuba's dict parser tries a tensor whose first axis is 3 as a colour
        "data": mi.TensorXf(to_ellipsoid_data(g).reshape(1, -1)),
        "opacities": mi.TensorXf(g.opacities.reshape(1, n)),
        "sh_coeffs": mi.TensorXf(np.ascontiguousarray(g.sh.reshape(1, -1))),
        "footprint_filter": bool(footprint_filter),
        "srgb": bool(srgb),
        "proxy": proxy,
        **kw,
    }


def make_gaussian_shape(shape_id: str, gaussians: GaussianSet, *, proxy: str = "auto",
                        footprint_filter: bool = False, srgb: bool = False, **kw):
    """A ``gaussians`` shape (``mi.Shape``) named ``shape_id`` drawing ``gaussians``.

    ``proxy``: ``auto`` (Mitsuba's ``ellipsoidsmesh``, entry faces only, unless the footprint
    filter needs our widened ``hull``), ``ellipsoidsmesh`` or ``hull``. ``kw`` passes further
    shape properties: ``extent`` (σ, default 3), ``footprint_scale`` (pixels, default 0.5). Gradients: enable them on ``mi.traverse(scene)['<id>.data']`` etc.
    (NumPy or Dr.Jit fields are accepted; values are copied.)
    """
    import mitsuba as mi

    return mi.load_dict(_shape_dict(shape_id, gaussians, proxy, footprint_filter, srgb, **kw))


def make_strand_gaussian_shape(shape_id: str, strands, gaussians: GaussianSet, **kw):
    """The same for strand-bound Gaussians: ``strands [m, n, 3]`` polylines, ``gaussians`` with
    ``m·(n−1)`` entries in strand-major order (Gaussian ``i·(n−1) + j`` is segment j of strand i).

    Defaults to ``footprint_filter=True`` (hair is thinner than a pixel). The shape records
    ``strand_points = n`` so the integrator and users can map a Gaussian back to its segment.
    """
    pts = np.asarray(strands.numpy() if hasattr(strands, "numpy") else strands)
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[1] < 2:
        raise GaussianSetError(f"make_strand_gaussian_shape({shape_id!r}): strands must be "
                               f"[m, n, 3] with n >= 2, got shape {pts.shape}")
    m, n = pts.shape[:2]
    count = int(gaussians.means.shape[0])
    if count != m * (n - 1):
        raise GaussianSetError(f"make_strand_gaussian_shape({shape_id!r}): {count} Gaussians for "
                               f"{m} strands of {n - 1} segments (expected {m * (n - 1)})")
    kw.setdefault("footprint_filter", True)
    return make_gaussian_shape(shape_id, gaussians, strand_points=n, **kw)
