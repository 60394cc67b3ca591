"""Per-segment frames of strands: rotation-minimizing (double reflection) and Frenet (TNB).

A frame is a 3×3 rotation whose **columns** are (T, N, B): T the unit segment direction, N and B
unit normals, B = T × N (right-handed, det = +1). It is the local → world rotation of the
segment's Gaussian (local x = the long axis).

``mode="rmf"``: rotation-minimizing frames by the double-reflection method (Wang, Jüttler, Zheng,
Liu 2008, "Computation of rotation minimizing frames", ACM TOG 27(1)), with the segment midpoints
as the sample points and the segment directions as their tangents. The first normal is a fixed
function of the first tangent, so identical strands get identical frames.

``mode="tnb"``: Frenet frames, B ∝ the mean of the turning binormals t_{j−1}×t_j and t_j×t_{j+1};
where that is undefined (straight run, zero-length segment, 180° fold back, the ends of a straight
strand) the previous frame is carried on by one rotation-minimizing step instead.

Degenerate input never gives NaN: a zero-length segment takes the direction of the nearest
non-degenerate segment before it (else after it; a strand with no length at all points along +y).
"""

from __future__ import annotations

import numpy as np

EPS_LEN = 1e-12     # segment lengths below this (metres) have no direction
EPS_ORTHO = 1e-6    # a transported normal this close to the tangent is replaced (never seen in practice)
EPS_TURN = 1e-6     # |t_a × t_b| below this: no well-defined curvature (sin of the turn angle)
MODES = ("rmf", "tnb")


def segment_tangents(strands: np.ndarray) -> np.ndarray:
    """Unit direction of every segment ``[m, n−1, 3]`` (float64), degenerate ones filled in."""
    strands = np.asarray(strands, np.float64)
    if strands.ndim != 3 or strands.shape[2] != 3 or strands.shape[1] < 2:
        raise ValueError(f"segment frames need strands [m, n >= 2, 3], got {strands.shape}")
    if not np.isfinite(strands).all():
        raise ValueError("segment frames: strands contain NaN/inf (clean them first)")
    d = np.diff(strands, axis=1)
    length = np.linalg.norm(d, axis=2)
    valid = length > EPS_LEN
    t = np.where(valid[..., None], d / np.where(valid, length, 1.0)[..., None], 0.0)
    return _fill_invalid(t, valid)


def _fill_invalid(t: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Forward-fill invalid tangents from the previous valid one, back-fill the leading ones."""
    m, s, _ = t.shape
    j = np.arange(s)
    last = np.maximum.accumulate(np.where(valid, j, -1), axis=1)              # previous valid
    nxt = np.minimum.accumulate(np.where(valid, j, s)[:, ::-1], axis=1)[:, ::-1]  # next valid
    src = np.where(last >= 0, last, nxt)
    none = src >= s                                                           # no valid segment
    src = np.where(none, 0, src)
    out = np.take_along_axis(t, src[..., None], axis=1)
    out[none] = (0.0, 1.0, 0.0)
    return out


def initial_normal(t0: np.ndarray) -> np.ndarray:
    """A unit vector ⟂ ``t0`` ``[m, 3]``: the world axis least aligned with t0, projected out."""
    a = np.abs(t0)
    axis = np.zeros_like(t0)
    axis[np.arange(len(t0)), np.argmin(a, axis=1)] = 1.0
    n = axis - np.sum(axis * t0, axis=1, keepdims=True) * t0
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _orthonormal(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``r`` made ⟂ unit ``t`` and unit; where that fails, :func:`initial_normal`."""
    r = r - np.sum(r * t, axis=-1, keepdims=True) * t
    norm = np.linalg.norm(r, axis=-1, keepdims=True)
    bad = norm[..., 0] < EPS_ORTHO
    out = r / np.where(norm > 0, norm, 1.0)
    if bad.any():
        out[bad] = initial_normal(t[bad])
    return out


def _reflect(v: np.ndarray, a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Reflect ``v`` in the plane ⟂ ``a`` (``c = a·a``); identity where c = 0."""
    safe = np.where(c > 0, c, 1.0)
    return v - np.where(c > 0, 2.0 * np.sum(a * v, axis=-1, keepdims=True) / safe, 0.0) * a


def rmf_step(x0, x1, t0, t1, r0):
    """One double-reflection step: frame normal ``r0`` at (x0, t0) → normal at (x1, t1). ``[m, 3]``."""
    v1 = x1 - x0
    c1 = np.sum(v1 * v1, axis=-1, keepdims=True)
    r_l = _reflect(r0, v1, c1)
    t_l = _reflect(t0, v1, c1)
    v2 = t1 - t_l
    c2 = np.sum(v2 * v2, axis=-1, keepdims=True)
    return _orthonormal(t1, _reflect(r_l, v2, c2))


def _assemble(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    b = np.cross(t, n)
    return np.stack([t, n, b], axis=-1)          # columns T, N, B


def segment_frames(strands: np.ndarray, mode: str = "rmf") -> np.ndarray:
    """Frames ``[m, n−1, 3, 3]`` (float64, columns T, N, B) of strands ``[m, n, 3]``."""
    if mode not in MODES:
        raise ValueError(f"segment_frames: mode={mode!r}; choose one of {', '.join(MODES)}")
    strands = np.asarray(strands, np.float64)
    t = segment_tangents(strands)
    x = 0.5 * (strands[:, 1:] + strands[:, :-1])              # segment midpoints
    m, s, _ = t.shape
    frenet, defined = (frenet_normals(t) if mode == "tnb" else (None, np.zeros((m, s), bool)))
    normals = np.empty_like(t)
    r = initial_normal(t[:, 0])
    if mode == "tnb":
        r = np.where(defined[:, :1], frenet[:, 0], r)
    normals[:, 0] = r
    for j in range(1, s):
        r = rmf_step(x[:, j - 1], x[:, j], t[:, j - 1], t[:, j], r)
        if mode == "tnb":
            r = np.where(defined[:, j:j + 1], frenet[:, j], r)
        normals[:, j] = r
    return _assemble(t, normals)


def frenet_normals(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frenet normals ``[m, s, 3]`` and where they are defined ``[m, s]`` from unit tangents."""
    m, s, _ = t.shape
    zero = np.zeros((m, 1, 3))
    turn = np.cross(t[:, :-1], t[:, 1:])                      # at the s−1 interior points
    b = np.concatenate([zero, turn], axis=1) + np.concatenate([turn, zero], axis=1)
    norm = np.linalg.norm(b, axis=2)
    defined = norm > EPS_TURN
    b = b / np.where(defined, norm, 1.0)[..., None]
    n = np.cross(b, t)                                         # N = B × T
    return _orthonormal(t, n), defined
