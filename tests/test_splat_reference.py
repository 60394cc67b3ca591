"""NumPy float64 reference for the gaussian_splat tests (obvious, slow, independent code).

Per ray: every Gaussian whose ``extent``-σ ellipsoid the ray crosses is evaluated at its peak
response along the ray, α = min(opacity·G, 0.99); hits are sorted by peak t and composited front
to back while the transmittance is ≥ ``min_transmittance``.
"""

from __future__ import annotations

import numpy as np

from physhead_mi.gaussians.sh import eval_sh_numpy


def quat_to_matrix_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] from unit quaternions [N, 4], w first."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def peak_hits(g, o, d, extent=3.0, footprint=None):
    """For one ray: (t_peak [M], alpha [M], index [M]) of the Gaussians it crosses.

    ``footprint``: per-Gaussian footprint s [N] (metres) of the pixel-footprint filter, or None:
    σ′ = sqrt(σ² + s²) and opacity × sqrt(det Σ⊥ / det Σ′⊥) (the projected areas along d).
    """
    mu = np.asarray(g.means, np.float64)
    s = np.asarray(g.scales, np.float64)
    rot = quat_to_matrix_wxyz(g.quats)
    opacity = np.asarray(g.opacities, np.float64)
    rd = np.einsum("nji,j->ni", rot, np.asarray(d, np.float64))
    if footprint is not None:
        sf = np.sqrt(s ** 2 + np.asarray(footprint, np.float64)[:, None] ** 2)
        # det Σ⊥ = det Σ · dᵀΣ⁻¹d, so the ratio is Πσ/Πσ′ · |Rᵀd/σ| / |Rᵀd/σ′|
        opacity = opacity * np.prod(s / sf, axis=1) * np.linalg.norm(rd / s, axis=1) / \
            np.linalg.norm(rd / sf, axis=1)
        s = sf
    ol = np.einsum("nji,nj->ni", rot, np.asarray(o, np.float64)[None] - mu) / s
    dl = rd / s
    t = -np.einsum("ni,ni->n", ol, dl) / np.einsum("ni,ni->n", dl, dl)
    p = ol + t[:, None] * dl
    m2 = np.einsum("ni,ni->n", p, p)
    alpha = np.minimum(opacity * np.exp(-0.5 * m2), 0.99)
    keep = np.nonzero(m2 <= extent * extent)[0]
    return t[keep], alpha[keep], keep


def composite_ray(g, o, d, *, extent=3.0, min_transmittance=1e-3, background=(0, 0, 0),
                  footprint=None):
    """(rgb [3], alpha, depth, order) of one ray, float64 (``footprint``: see :func:`peak_hits`)."""
    t, alpha, idx = peak_hits(g, o, d, extent, footprint)
    order = np.argsort(t, kind="stable")
    colours = eval_sh_numpy(np.repeat(np.asarray(d, np.float64)[None], len(idx), 0),
                            np.asarray(g.sh, np.float64)[idx])
    rgb, T, depth, used = np.zeros(3), 1.0, 0.0, []
    for j in order:
        if T < min_transmittance:
            break
        w = T * alpha[j]
        rgb += w * colours[j]
        depth += w * t[j]
        T *= 1.0 - alpha[j]
        used.append(int(idx[j]))
    rgb += T * np.asarray(background, np.float64)
    a = 1.0 - T
    return rgb, a, (depth / a if a > 0 else 0.0), used


# ------------------------------------------------------------------ checks of the reference itself
def test01_quat_matrix_is_rotation_and_w_first():
    rng = np.random.default_rng(0)
    r = quat_to_matrix_wxyz(rng.normal(size=(5, 4)))
    assert np.allclose(np.einsum("nij,nkj->nik", r, r), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    c = np.cos(np.pi / 4)  # 90° about z, w first: x axis -> y axis
    assert np.allclose(quat_to_matrix_wxyz(np.array([[c, 0, 0, c]]))[0] @ [1, 0, 0], [0, 1, 0])


def test02_single_gaussian_peak_is_analytic():
    from physhead_mi.gaussians.gaussian_set import GaussianSet

    g = GaussianSet(means=np.array([[0.0, 0.0, 1.0]]), scales=np.array([[0.1, 0.2, 0.05]]),
                    quats=np.array([[1.0, 0, 0, 0]]), opacities=np.array([0.8]),
                    sh=np.zeros((1, 1, 3)))
    # ray along z offset by x0 in x: peak at z = 1, m² = (x0 / 0.1)²
    t, a, idx = peak_hits(g, [0.05, 0, 0], [0, 0, 1])
    assert np.allclose(t, 1.0) and np.allclose(a, 0.8 * np.exp(-0.5 * 0.25))
    assert len(peak_hits(g, [0.31, 0, 0], [0, 0, 1])[2]) == 0  # beyond 3σ
