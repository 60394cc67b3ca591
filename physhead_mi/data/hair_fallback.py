"""Stand-ins used only while the groom generator / simulator are not in this checkout.

:func:`simple_groom` grows strands from the scalp mask (area-uniform roots), first along the
surface normal, then bending down and back under a "gravity" blend, pushed out of an ellipsoid
fitted to the cranium so that they lie on the head. It is a documented fallback, not a groom
generator: no clumping, no parting, no settling. :func:`rigid_hair_motion` moves strands rigidly
with the head (what hair does without a simulator).
"""

from __future__ import annotations

import numpy as np


def _scalp_roots(v, faces, scalp, count, rng):
    tri = faces[np.asarray(scalp, bool)[faces].sum(1) == 3]
    if len(tri) == 0:
        raise ValueError("simple_groom: the scalp mask selects no triangle")
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    n = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n, axis=1)
    k = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    roots = (1 - s)[:, None] * a[k] + (s * (1 - r2))[:, None] * b[k] + (s * r2)[:, None] * c[k]
    normals = n[k] / (2 * area[k, None] + 1e-20)
    return roots, normals


def _cranium_ellipsoid(v, scalp):
    """Axis-aligned ellipsoid (centre, semi-axes) through the scalp's extent."""
    p = v[np.asarray(scalp, bool)]
    lo, hi = p.min(0), p.max(0)
    c = 0.5 * (lo + hi)
    c[1] = lo[1]                       # the scalp is the upper half: its lowest point ~ the centre
    axes = np.array([0.5 * (hi[0] - lo[0]), hi[1] - lo[1], 0.5 * (hi[2] - lo[2])])
    return c, axes


def simple_groom(v, faces, scalp, count: int = 1000, n_points: int = 16, length: float = 0.12,
                 seed: int = 0) -> np.ndarray:
    """Strands ``[count, n_points, 3]`` (m) rooted on the scalp of a rest-pose head."""
    rng = np.random.default_rng(seed)
    roots, normals = _scalp_roots(np.asarray(v), np.asarray(faces), scalp, count, rng)
    c, axes = _cranium_ellipsoid(np.asarray(v), scalp)
    lengths = length * rng.uniform(0.8, 1.2, count)
    h = (lengths / (n_points - 1))[:, None]
    down = np.array([0.0, -1.0, -0.35]) / np.linalg.norm([0.0, -1.0, -0.35])
    pts = np.empty((count, n_points, 3))
    pts[:, 0] = roots
    d = normals
    for k in range(1, n_points):
        w = min(1.0, 0.25 * k)
        d = (1 - w) * normals + w * down + 0.15 * rng.standard_normal((count, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        p = pts[:, k - 1] + h * d
        # push out of the cranium ellipsoid (inflated by 4 mm) along its radial direction
        q = (p - c) / (axes + 0.004)
        r = np.linalg.norm(q, axis=1, keepdims=True)
        p = np.where(r < 1.0, c + q / np.maximum(r, 1e-9) * (axes + 0.004), p)
        pts[:, k] = p
    return pts


def rigid_hair_motion(rest: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Strands ``[m, n, 3]`` moved with the head's rigid motion ``x -> R x + t``."""
    return np.asarray(rest) @ np.asarray(R).T + np.asarray(t)
