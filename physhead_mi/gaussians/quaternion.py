"""The project's one home for rotations: quaternions (w-first, the 3DGS convention) and
axis-angle (Rodrigues), in NumPy float64 and, where a kernel needs them, in Dr.Jit.

Used by the triangle- and strand-bound Gaussians, FLAME's skinning (and its NumPy reference), the
simulator and the renderer's references. Dr.Jit code otherwise uses Dr.Jit's own quaternion types
(``dr.quat_to_matrix``, ``dr.matrix_to_quat``).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

__all__ = ["quat_to_matrix_numpy", "matrix_to_quat_numpy", "quat_multiply_numpy", "rodrigues",
           "rodrigues_drjit", "quat_from_columns_drjit"]


def quat_to_matrix_numpy(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[N, 4]`` (w, x, y, z; normalised here) → rotation matrices ``[N, 3, 3]``."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                    -1).reshape(-1, 3, 3)


def matrix_to_quat_numpy(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` → unit quaternions ``[N, 4]`` (w, x, y, z), w ≥ 0
    (Shepperd's method: the largest of the four diagonal combinations is the pivot)."""
    m = np.asarray(R, dtype=np.float64).reshape(-1, 9)
    t = np.stack([1 + m[:, 0] + m[:, 4] + m[:, 8], 1 + m[:, 0] - m[:, 4] - m[:, 8],
                  1 - m[:, 0] + m[:, 4] - m[:, 8], 1 - m[:, 0] - m[:, 4] + m[:, 8]], -1)
    i = np.argmax(t, axis=1)
    s = np.sqrt(np.maximum(t[np.arange(len(m)), i], 1e-300)) * 2
    q = np.empty((len(m), 4))
    c = [(m[:, 7] - m[:, 5]), (m[:, 2] - m[:, 6]), (m[:, 3] - m[:, 1])]      # 4·w·(x, y, z)
    p = [(m[:, 1] + m[:, 3]), (m[:, 2] + m[:, 6]), (m[:, 5] + m[:, 7])]      # 4·(xy, xz, yz)
    cand = (np.stack([s / 4, c[0] / s, c[1] / s, c[2] / s], -1),
            np.stack([c[0] / s, s / 4, p[0] / s, p[1] / s], -1),
            np.stack([c[1] / s, p[0] / s, s / 4, p[2] / s], -1),
            np.stack([c[2] / s, p[1] / s, p[2] / s, s / 4], -1))
    for j, qj in enumerate(cand):
        q[i == j] = qj[i == j]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of w-first quaternions ``[N, 4]``."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rodrigues(aa: np.ndarray) -> np.ndarray:
    """Axis-angle [N,3] (radians) → rotation matrices [N,3,3].

    ``R = I + a·K + b·K²`` with K = skew(aa), a = sin θ/θ, b = (1 − cos θ)/θ²; Taylor series
    below θ = 1e-4 (smooth through θ = 0, where a → 1, b → ½).
    """
    aa = np.asarray(aa, dtype=np.float64).reshape(-1, 3)
    th2 = np.sum(aa * aa, axis=1)
    th = np.sqrt(th2)
    small = th < 1e-4
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = aa.T
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def rodrigues_drjit(aa):
    """Axis-angle ``mi.Vector3f`` → ``mi.Matrix3f`` (R = I + a·K + b·K², series near θ = 0).

    θ² is clamped before the square root in the series branch, so the gradient at θ = 0 is
    finite (a plain norm would give NaN there).
    """
    th2 = dr.squared_norm(aa)
    small = th2 < 1e-8
    th = dr.sqrt(dr.select(small, 1.0, th2))
    a = dr.select(small, 1.0 - th2 / 6.0, dr.sin(th) / th)
    b = dr.select(small, 0.5 - th2 / 24.0, (1.0 - dr.cos(th)) / (th * th))
    x, y, z = aa.x, aa.y, aa.z
    zero = dr.zeros(mi.Float, dr.width(x))
    K = mi.Matrix3f(zero, -z, y, z, zero, -x, -y, x, zero)
    return mi.Matrix3f(1.0) + a * K + b * (K @ K)


def quat_from_columns_drjit(c0, c1, c2):
    """Unit quaternion (w, x, y, z) of the rotation with columns c0, c1, c2 (Shepperd, branch-free);
    the Dr.Jit twin of :func:`matrix_to_quat_numpy` (same pivot rule, w ≥ 0)."""
    r00, r10, r20 = c0.x, c0.y, c0.z
    r01, r11, r21 = c1.x, c1.y, c1.z
    r02, r12, r22 = c2.x, c2.y, c2.z
    tr = r00 + r11 + r22
    # the four candidate formulas; the one with the largest divisor is the stable one
    cand = [
        (1.0 + tr, (r21 - r12), (r02 - r20), (r10 - r01), 0),
        (1.0 + r00 - r11 - r22, (r21 - r12), (r01 + r10), (r02 + r20), 1),
        (1.0 - r00 + r11 - r22, (r02 - r20), (r01 + r10), (r12 + r21), 2),
        (1.0 - r00 - r11 + r22, (r10 - r01), (r02 + r20), (r12 + r21), 3),
    ]
    quats = []
    for k, (q4, a, b, c, which) in enumerate(cand):
        sq = dr.sqrt(dr.maximum(q4, 1e-12)) * 2.0        # = 4·|component `which`|
        inv = 1.0 / sq
        if which == 0:
            quats.append((0.25 * sq, a * inv, b * inv, c * inv))
        elif which == 1:
            quats.append((a * inv, 0.25 * sq, b * inv, c * inv))
        elif which == 2:
            quats.append((a * inv, b * inv, 0.25 * sq, c * inv))
        else:
            quats.append((a * inv, b * inv, c * inv, 0.25 * sq))
    d = [cand[0][0], cand[1][0], cand[2][0], cand[3][0]]
    best = quats[0]
    best_d = d[0]
    for k in range(1, 4):
        take = d[k] > best_d
        best = tuple(dr.select(take, qk, qb) for qk, qb in zip(quats[k], best))
        best_d = dr.select(take, d[k], best_d)
    w, xq, yq, zq = best
    sign = dr.select(w < 0, -1.0, 1.0)                    # canonical: w >= 0
    inv_n = sign / dr.sqrt(w * w + xq * xq + yq * yq + zq * zq)
    return (w * inv_n, xq * inv_n, yq * inv_n, zq * inv_n)
