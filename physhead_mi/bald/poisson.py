"""Poisson blending with a SciPy sparse solve: inside a region, the image takes the guide's
gradients and keeps the original's values on the region's border.

For every pixel p of the region Ω and each 4-neighbour q inside the image:
``Σ_q (x_p − x_q) = Σ_q (g_p − g_q)``, with ``x_q`` = the original where q ∉ Ω (Dirichlet).
Neighbours outside the image are left out (Neumann), so a region touching the border needs no
padding; pieces of Ω are solved together (one system). A piece with no border pixel at all (Ω the
whole image) is pinned to the guide's mean offset by a tiny regulariser. Pixels outside Ω are
returned unchanged.
"""

from __future__ import annotations

import numpy as np


def poisson_blend(image: np.ndarray, guide: np.ndarray, region: np.ndarray) -> np.ndarray:
    """``image``, ``guide`` ``[H, W, C]`` float; ``region [H, W]`` bool -> blended ``[H, W, C]``."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    image = np.asarray(image, np.float64)
    guide = np.asarray(guide, np.float64)
    if image.shape != guide.shape or image.shape[:2] != region.shape:
        raise ValueError(f"poisson_blend: image {image.shape}, guide {guide.shape} and region "
                         f"{region.shape} must agree")
    out = image.copy()
    H, W = region.shape
    ys, xs = np.nonzero(region)
    n = len(ys)
    if n == 0:
        return out
    index = -np.ones((H, W), np.int64)
    index[ys, xs] = np.arange(n)
    rows, cols, vals = [], [], []
    diag = np.zeros(n)
    rhs = np.zeros((n, image.shape[2]))
    me = np.arange(n)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        qy, qx = ys + dy, xs + dx
        inside = (qy >= 0) & (qy < H) & (qx >= 0) & (qx < W)
        p, qy, qx = me[inside], qy[inside], qx[inside]
        diag[p] += 1
        rhs[p] += guide[ys[p], xs[p]] - guide[qy, qx]
        q = index[qy, qx]
        unknown = q >= 0
        rows.append(p[unknown]); cols.append(q[unknown]); vals.append(-np.ones(unknown.sum()))
        rhs[p[~unknown]] += image[qy[~unknown], qx[~unknown]]
    # pieces without a Dirichlet border (4-connected components no pixel of which has a
    # neighbour outside the region): pull weakly towards guide + the mean image-guide offset
    from scipy import ndimage

    labels, n_pieces = ndimage.label(region)
    bordered = np.zeros(n_pieces + 1, bool)
    outside = ~region
    touch = np.zeros_like(region)
    touch[:-1] |= outside[1:]
    touch[1:] |= outside[:-1]
    touch[:, :-1] |= outside[:, 1:]
    touch[:, 1:] |= outside[:, :-1]
    bordered[np.unique(labels[touch & region])] = True
    eps = np.where(bordered[labels[ys, xs]], 0.0, 1e-6)
    offset = (image - guide).mean((0, 1))
    rhs += eps[:, None] * (guide[ys, xs] + offset)
    A = sp.coo_matrix((np.concatenate(vals + [diag + eps]),
                       (np.concatenate(rows + [me]), np.concatenate(cols + [me]))), shape=(n, n))
    x = spla.splu(A.tocsc()).solve(rhs)
    out[ys, xs] = x
    return out
