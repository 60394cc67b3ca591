"""Strand count: choosing m strands evenly over the scalp, and densifying to m strands.

Reconstructions give strands whose roots are not evenly spread over the scalp (dense where the
method saw hair best), and usually fewer than the paper's 60 000. Both functions work in *root
space*: a strand is described by its root and its shape relative to its root.

- :func:`choose_strands` picks m of the input strands with probability ∝ 1 / (local root density),
  so that the chosen roots are uniform per unit scalp *area*, not per input strand.
- :func:`densify_strands` adds strands: a new root is a random point in the small triangle of an
  input root and its two nearest neighbours (triangles picked ∝ their area, so new roots are
  uniform over the covered area); its shape is the inverse-distance-weighted mean of the k nearest
  input strands' root-relative shapes.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def root_density(roots: np.ndarray, k: int = 8) -> np.ndarray:
    """Local root density per unit area ``[m]`` (k-NN estimate ``k / (π r_k²)``, 1/m²)."""
    roots = np.asarray(roots, np.float64)
    k = min(k, len(roots) - 1)
    if k < 1:
        return np.ones(len(roots))
    d, _ = cKDTree(roots).query(roots, k=k + 1)
    r = np.maximum(d[:, -1], 1e-12)
    return k / (np.pi * r * r)


def choose_strands(roots: np.ndarray, m: int, *, seed: int = 0, k: int = 8) -> np.ndarray:
    """Indices of ``m`` strands (sorted) whose roots are spread uniformly over the root area.

    ``roots [N, 3]`` metres. Sampling without replacement, weight ∝ 1 / root_density.
    """
    roots = np.asarray(roots, np.float64)
    n = len(roots)
    if not 0 <= m <= n:
        raise ValueError(f"choose_strands: m={m} must be in [0, {n}] (use densify_strands for more)")
    if m == n:
        return np.arange(n)
    w = 1.0 / root_density(roots, k)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=m, replace=False, p=w / w.sum()))


def sample_scalp(vertices: np.ndarray, faces: np.ndarray, count: int, *, seed: int = 0) -> np.ndarray:
    """``count`` points uniform per area on a scalp mesh (``vertices [V, 3]`` m, ``faces [F, 3]``).

    Triangles are drawn ∝ area, points uniformly inside them (the square-root warp). Use the
    result as ``densify_strands(..., new_roots=...)`` or to pick the strands nearest to it.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"sample_scalp: vertices [V, 3] and faces [F, 3], got {v.shape}, {f.shape}")
    if len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"sample_scalp: faces must index the {len(v)} vertices")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise ValueError("sample_scalp: the mesh has no area")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=count, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(count))[:, None], rng.random(count)[:, None]
    return (1 - r1) * a[tri] + r1 * (1 - r2) * b[tri] + r1 * r2 * c[tri]


def densify_strands(strands: np.ndarray, m: int, *, seed: int = 0, k: int = 4,
                    new_roots: np.ndarray | None = None) -> np.ndarray:
    """``strands [N, n, 3]`` → ``[m, n, 3]``: the N input strands first, then m − N interpolated.

    ``new_roots [m − N, 3]`` may be given (e.g. sampled on a scalp mesh); otherwise they are drawn
    in the triangles (root, 1st NN, 2nd NN). Each new strand = its root + Σ wᵢ (sᵢ − sᵢ[0]) over
    its k nearest input strands, wᵢ ∝ 1/dᵢ (an input root hit exactly copies that strand's shape).
    """
    strands = np.asarray(strands, np.float64)
    if strands.ndim != 3 or strands.shape[2] != 3:
        raise ValueError(f"densify_strands: expected [N, n, 3], got {strands.shape}")
    n_in = len(strands)
    if m < n_in:
        raise ValueError(f"densify_strands: m={m} < {n_in} input strands (use choose_strands)")
    if n_in < 3 and new_roots is None:
        raise ValueError("densify_strands: need >= 3 input strands to place new roots (or give new_roots)")
    roots = strands[:, 0]
    tree = cKDTree(roots)
    if new_roots is None:
        new_roots = _roots_in_triangles(roots, tree, m - n_in, np.random.default_rng(seed))
    new_roots = np.asarray(new_roots, np.float64).reshape(-1, 3)
    if len(new_roots) != m - n_in:
        raise ValueError(f"densify_strands: new_roots has {len(new_roots)} rows, need {m - n_in}")
    k = min(k, n_in)
    d, nb = tree.query(new_roots, k=k)
    d, nb = d.reshape(len(new_roots), k), nb.reshape(len(new_roots), k)
    w = 1.0 / np.maximum(d, 1e-9)
    w /= w.sum(axis=1, keepdims=True)
    shape = strands - roots[:, None]                          # root-relative shapes [N, n, 3]
    new = new_roots[:, None] + np.einsum("qk,qkpc->qpc", w, shape[nb])
    return np.concatenate([strands, new], axis=0)


def _roots_in_triangles(roots, tree, count, rng) -> np.ndarray:
    _, nb = tree.query(roots, k=3)
    a, b, c = roots[nb[:, 0]], roots[nb[:, 1]], roots[nb[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    p = area / area.sum() if area.sum() > 0 else None          # collinear roots: uniform choice
    tri = rng.choice(len(roots), size=count, p=p)
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1                                            # uniform in the triangle
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
