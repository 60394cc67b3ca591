"""The guide → dense propagation.

Guides are chosen among the dense strands by farthest-point sampling of their roots and
resampled by arc length (:mod:`physhead_mi.hair.guides`, re-exported here). A dense strand follows its ``k`` nearest guides (rest root positions)
with weights ``1 / (d + 1e-8)^power`` normalised to sum to 1 — the paper's released code uses
k = 10, power = 1. The guides' displacements from their rest pose are taken in the **head
frame**, blended, added to the dense strand's rest pose and carried back to the world by the
head transform, so a rigid head motion moves the dense hair rigidly, exactly.

The Dr.Jit propagation is one frozen kernel per frame, one thread per dense strand with the
particles unrolled; :func:`propagate_numpy` is its float64 reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..hair.guides import farthest_point_sampling, select_guides  # noqa: F401 (re-exported)
from .model import check_finite

__all__ = ["farthest_point_sampling", "select_guides", "knn_weights", "Propagator", "propagate_numpy"]


def knn_weights(guide_roots: np.ndarray, dense_roots: np.ndarray, k: int = 10,
                power: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(index [M, k] int, weight [M, k])``: k nearest guides by root, weights 1/(d+1e-8)^power, rows sum to 1."""
    from scipy.spatial import cKDTree

    k = min(k, len(guide_roots))
    d, idx = cKDTree(guide_roots).query(dense_roots, k=k)
    d, idx = d.reshape(len(dense_roots), k), idx.reshape(len(dense_roots), k)
    w = 1.0 / (d + 1e-8) ** power
    return idx.astype(np.int64), w / w.sum(axis=1, keepdims=True)


def _column_map(n_guide: int, n_dense: int):
    """Dense column j reads guide columns (j0, j1) with fraction f (same normalised arc length)."""
    u = np.linspace(0.0, n_guide - 1, n_dense)
    j0 = np.minimum(np.floor(u).astype(int), n_guide - 2) if n_guide > 1 else np.zeros(n_dense, int)
    return j0, np.minimum(j0 + 1, n_guide - 1), u - j0


def propagate_numpy(guide_rest, guide_pos, dense_rest, index, weight, R=np.eye(3), t=np.zeros(3)) -> np.ndarray:
    """Float64 reference: dense positions ``[M, n, 3]`` (world) from guides ``[G, n_g, 3]`` (world).

    ``guide_rest``/``dense_rest`` are head-frame rest poses; ``world = R · head + t``.
    """
    R, t = np.asarray(R, float), np.asarray(t, float)
    disp = (np.asarray(guide_pos, float) - t) @ R - guide_rest          # head frame, [G, n_g, 3]
    j0, j1, f = _column_map(guide_rest.shape[1], dense_rest.shape[1])
    dcol = disp[:, j0] * (1 - f)[None, :, None] + disp[:, j1] * f[None, :, None]
    blended = np.einsum("mk,mknc->mnc", weight, dcol[index])
    return (dense_rest + blended) @ R.T + t


@dataclass
class _PropArrays:
    """PyTree of the propagation's static arrays."""
    dense_rest: object   # Vector3f, width M·n, index i·n + j (head frame)
    guide_rest: object   # Vector3f, width n·G, index j·G + g (head frame)
    index: object        # UInt32, width M·k: guide of dense strand i, neighbour c at i·k + c
    weight: object       # Float,  width M·k


def owned(a, kind):
    """A Dr.Jit array holding a copy of NumPy ``a`` in Dr.Jit's own memory.

    ``mi.Float(numpy)`` may map aligned NumPy memory without a copy, and a frozen function
    records mapped and owned inputs separately (one more trace the first time it differs).
    """
    import drjit as dr

    out = kind(a)
    out = out + dr.opaque(type(out), 0)
    dr.eval(out)
    return out


class Propagator:
    """Guide → dense propagation in Dr.Jit (frozen), see the module docstring.

    ``guide_rest [G, n_g, 3]`` and ``dense_rest [M, n, 3]`` are head-frame rest poses. With
    ``world = R·head + t`` the dense particle is ``R·rest_ij + Σ_c w_ic (x_gj − R·rest_gj)``
    (the weights sum to 1, so t cancels): two kernels per call — guide displacements laid out by
    (column, guide), then one thread per dense strand looping over its particles.
    """

    def __init__(self, guide_rest: np.ndarray, dense_rest: np.ndarray, k: int = 10, power: float = 1.0):
        import drjit as dr
        import mitsuba as mi

        self.dr, self.mi = dr, mi
        self.guide_rest = check_finite("guide_rest", guide_rest)
        self.dense_rest = check_finite("dense_rest", dense_rest)
        if self.guide_rest.shape[1] != self.dense_rest.shape[1]:
            raise ValueError("Propagator: guides and dense strands need the same number of points "
                             f"({self.guide_rest.shape[1]} vs {self.dense_rest.shape[1]}); resample them")
        self.index, self.weight = knn_weights(self.guide_rest[:, 0], self.dense_rest[:, 0], k, power)
        self.k = self.index.shape[1]
        G, n = self.guide_rest.shape[:2]
        V = lambda a: owned(np.ascontiguousarray(a.T, dtype=np.float32), mi.Vector3f)  # noqa: E731
        self.arrays = _PropArrays(
            dense_rest=V(self.dense_rest.reshape(-1, 3)),
            guide_rest=V(self.guide_rest.transpose(1, 0, 2).reshape(-1, 3)),
            index=owned(self.index.reshape(-1).astype(np.uint32), mi.UInt32),
            weight=owned(self.weight.reshape(-1).astype(np.float32), mi.Float))
        # a module-level kernel: no reference cycle through self (see solver._frozen_frame)
        self._frozen = dr.freeze(_propagation_kernel(self.k, G, self.dense_rest.shape[:2]))

    def __call__(self, guide_x: list, R=np.eye(3), t=np.zeros(3)):
        """Dense positions, flat ``mi.Float`` of ``M·n·3`` (strand-major [M, n, 3]), world frame.

        ``guide_x``: the guides' State (its packed Dr.Jit array is read directly) or a list of
        n Vector3f of width G (world frame).
        """
        mi = self.mi
        tr = np.concatenate([check_finite("R", R).reshape(-1), check_finite("t", t)]).astype(np.float32)
        packed = getattr(guide_x, "packed", None)
        if packed is None:
            packed = list(guide_x.x if hasattr(guide_x, "x") else guide_x)
        return self._frozen(self.arrays, packed, owned(tr, mi.Float))

    def numpy(self, flat) -> np.ndarray:
        return np.asarray(flat, np.float64).reshape(self.dense_rest.shape)


def _propagation_kernel(k: int, G: int, shape):
    import drjit as dr
    import mitsuba as mi

    M, n = shape

    def rotate(R, v):
        return mi.Vector3f(*(R[c][0] * v[0] + R[c][1] * v[1] + R[c][2] * v[2] for c in range(3)))

    def kernel(arrays, guide_x, transform):
        val = [dr.gather(mi.Float, transform, mi.UInt32(i)) for i in range(12)]
        R = [[val[3 * i + c] for c in range(3)] for i in range(3)]
        # 1. E[j·G + g] = x_gj − R·rest_gj (width n·G: small); column j read by masked gathers
        q = dr.arange(mi.UInt32, n * G)
        col, g = q // G, q % G
        if isinstance(guide_x, mi.Float):  # a packed state [G, 2, n, 3]: x of column j at g·6n + 3j + c
            x = mi.Vector3f(*(dr.gather(mi.Float, guide_x, g * (6 * n) + col * 3 + c) for c in range(3)))
        else:
            x = mi.Vector3f(0.0)
            for j in range(n):
                x = dr.select(col == j, dr.gather(mi.Vector3f, guide_x[j], g, col == j), x)
        E = x - rotate(R, arrays.guide_rest)
        dr.eval(E)
        # 2. one thread per dense strand, neighbours and weights read once, a symbolic loop over
        #    its particles scattering into the [M, n, 3] output (recorded once: one kernel;
        #    measured 7.7 ms vs 16 ms for a thread per particle + interleave, 60k × 16, k = 10)
        i = dr.arange(mi.UInt32, M)
        gis = [dr.gather(mi.UInt32, arrays.index, i * k + c) for c in range(k)]
        ws = [dr.gather(mi.Float, arrays.weight, i * k + c) for c in range(k)]
        out = dr.empty(mi.Float, M * n * 3)
        base = i * (3 * n)

        def body(j):
            acc = rotate(R, dr.gather(mi.Vector3f, arrays.dense_rest, i * n + j))
            for c in range(k):
                acc += dr.gather(mi.Vector3f, E, j * G + gis[c]) * ws[c]
            for d in range(3):
                dr.scatter(out, acc[d], base + 3 * j + d)
            return (j + 1,)

        dr.while_loop(state=(mi.UInt32(0),), cond=lambda j: j < n, body=body)
        return out

    return kernel
