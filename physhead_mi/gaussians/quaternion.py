"""NumPy float64 quaternion helpers (w-first, the 3DGS convention), shared by the triangle- and
strand-bound Gaussians and their references. Dr.Jit code uses Dr.Jit's own quaternion types."""

from __future__ import annotations

import numpy as np

__all__ = ["quat_to_matrix_numpy", "matrix_to_quat_numpy", "quat_multiply_numpy"]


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
