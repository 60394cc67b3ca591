"""Filling the texels no view saw: harmonic (membrane) diffusion in UV space, seam-aware.

The texel graph is the 4-neighbour grid plus **seam edges**: where a mesh edge is cut in UV (two
faces share it in 3D but not in the texture), texels along its two UV images are joined, so the
fill runs across a chart border as across the surface and a seam does not become a hard edge.
Seen texels are fixed (Dirichlet); unseen ones solve ``L x = 0`` (SciPy sparse). Large systems
(> ``direct_limit`` unknowns, e.g. 2048²) start from the solution at half resolution and finish
with conjugate gradients.
"""

from __future__ import annotations

import numpy as np


def seam_pairs(faces: np.ndarray, f_uv: np.ndarray, texcoords: np.ndarray, resolution: int) -> np.ndarray:
    """Texel pairs ``[K, 2]`` (flat indices ``row·R + col``) joined across UV seams.

    ``faces [F, 3]`` mesh vertex indices, ``f_uv [F, 3]`` indices into ``texcoords [T, 2]``
    (Mitsuba convention: texel row = ``t_y · R``)."""
    R = resolution
    ea, eb, ta, tb = [], [], [], []
    for k in range(3):
        a, b = faces[:, k], faces[:, (k + 1) % 3]
        ua, ub = f_uv[:, k], f_uv[:, (k + 1) % 3]
        swap = a > b
        ea.append(np.where(swap, b, a)); eb.append(np.where(swap, a, b))
        ta.append(np.where(swap, ub, ua)); tb.append(np.where(swap, ua, ub))
    ea, eb, ta, tb = (np.concatenate(x) for x in (ea, eb, ta, tb))
    order = np.lexsort((tb, ta, eb, ea))
    ea, eb, ta, tb = ea[order], eb[order], ta[order], tb[order]
    same_edge = (ea[1:] == ea[:-1]) & (eb[1:] == eb[:-1])
    cut = same_edge & ((ta[1:] != ta[:-1]) | (tb[1:] != tb[:-1]))
    i = np.nonzero(cut)[0]
    pa0, pa1 = texcoords[ta[i]], texcoords[tb[i]]
    pb0, pb1 = texcoords[ta[i + 1]], texcoords[tb[i + 1]]
    length = np.maximum(np.linalg.norm(pa1 - pa0, axis=1), np.linalg.norm(pb1 - pb0, axis=1))
    out = []
    for n in np.unique(np.ceil(length * R * 2).astype(int) + 2):
        sel = np.ceil(length * R * 2).astype(int) + 2 == n
        s = np.linspace(0.0, 1.0, n)[None, :, None]
        qa = pa0[sel, None] + s * (pa1 - pa0)[sel, None]
        qb = pb0[sel, None] + s * (pb1 - pb0)[sel, None]

        def texel(q):
            c = np.clip(np.floor(q[..., 0] * R), 0, R - 1).astype(np.int64)
            r = np.clip(np.floor(q[..., 1] * R), 0, R - 1).astype(np.int64)
            return r * R + c
        out.append(np.stack([texel(qa).ravel(), texel(qb).ravel()], 1))
    if not out:
        return np.zeros((0, 2), np.int64)
    pairs = np.concatenate(out)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(np.sort(pairs, 1), axis=0)


def _adjacency(R: int, pairs: np.ndarray):
    import scipy.sparse as sp

    idx = np.arange(R * R).reshape(R, R)
    e = [np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
         np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], 1)]
    if len(pairs):
        e.append(np.asarray(pairs, np.int64))
    e = np.concatenate(e)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(R * R, R * R)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    return A.tocsr()


def fill_unseen(texture: np.ndarray, seen: np.ndarray, pairs: np.ndarray | None = None,
                direct_limit: int = 300_000) -> np.ndarray:
    """``texture [R, R, C]`` with the texels where ``seen [R, R]`` is False replaced by the
    harmonic interpolation of the seen ones over the grid + ``pairs`` (seam edges, flat indices)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    R = texture.shape[0]
    C = texture.shape[2]
    pairs = np.zeros((0, 2), np.int64) if pairs is None else np.asarray(pairs, np.int64)
    known = seen.reshape(-1)
    T = texture.reshape(-1, C).astype(np.float64)
    if known.all() or not known.any():
        return texture.copy()
    u = np.nonzero(~known)[0]
    A = _adjacency(R, pairs)
    deg = np.asarray(A.sum(1)).ravel()
    # unseen texels with no path to a seen one drift to the mean (a tiny pull keeps L_uu regular)
    from scipy.sparse.csgraph import connected_components

    Auk = A[u][:, np.nonzero(known)[0]]
    n_comp, comp = connected_components(A[u][:, u], directed=False)
    anchored = np.zeros(n_comp, bool)
    anchored[np.unique(comp[np.asarray(Auk.sum(1)).ravel() > 0])] = True
    eps = np.where(anchored[comp], 0.0, 1e-6)
    Luu = (sp.diags(deg[u] + eps) - A[u][:, u]).tocsc()
    rhs = Auk @ T[known] + eps[:, None] * T[known].mean(0)
    out = T.copy()
    if len(u) <= direct_limit:
        lu = spla.splu(Luu)
        out[u] = lu.solve(rhs)
    else:
        coarse = _coarse_guess(texture, seen, pairs)
        pre = sp.diags(1.0 / Luu.diagonal())
        for c in range(C):
            x, _ = spla.cg(Luu, rhs[:, c], x0=coarse.reshape(-1, C)[u, c], M=pre, maxiter=300,
                           rtol=1e-6)
            out[u, c] = x
    return out.reshape(texture.shape).astype(texture.dtype)


def _coarse_guess(texture, seen, pairs):
    """Solution at half resolution, upsampled (initial guess of the iterative solve)."""
    R, C = texture.shape[0], texture.shape[2]
    h = R // 2
    w = seen[:2 * h, :2 * h].reshape(h, 2, h, 2).astype(np.float64)
    t = texture[:2 * h, :2 * h].reshape(h, 2, h, 2, C) * w[..., None]
    ws = w.sum((1, 3))
    tc = np.where(ws[..., None] > 0, t.sum((1, 3)) / np.maximum(ws, 1e-12)[..., None], 0.0)
    r, c = np.divmod(np.asarray(pairs, np.int64), R)
    ok = (r < 2 * h).all(1) & (c < 2 * h).all(1)
    cp = (r[ok] // 2) * h + c[ok] // 2
    cp = cp[cp[:, 0] != cp[:, 1]]
    filled = fill_unseen(tc, ws > 0, np.unique(np.sort(cp, 1), axis=0) if len(cp) else None)
    up = np.repeat(np.repeat(filled, 2, 0), 2, 1)
    out = np.empty_like(texture, dtype=np.float64)
    out[:2 * h, :2 * h] = up
    out[2 * h:, :] = out[2 * h - 1:2 * h, :] if R > 2 * h else out[2 * h:, :]
    out[:, 2 * h:] = out[:, 2 * h - 1:2 * h] if R > 2 * h else out[:, 2 * h:]
    return out
