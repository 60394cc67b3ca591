"""Model (static), State (time-varying) and Control (inputs) of the strand simulator.

The split follows Newton / warp.sim: a :class:`Model` holds what never changes during a run
(rest shape in the head frame, pinned particles, masses); a :class:`State` holds positions and
velocities, by particle column (``x[j]`` is particle ``j`` of every strand: the layout the
one-thread-per-strand kernel reads contiguously); a :class:`Control` holds the inputs of one
frame (the head's rigid transform at its start and end, the mean wind, the time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import check_finite
from ..gaussians.quaternion import rodrigues

__all__ = ["Model", "State", "Control", "build_model", "check_finite", "spatial_order", "HAIR_LINEAR_DENSITY"]

#: kg/m of a 70 µm hair (π·35e-6² m² · 1300 kg/m³)
HAIR_LINEAR_DENSITY = 5.0e-6


@dataclass
class Model:
    """Static description of m strands × n particles (head frame, metres).

    ``rest [m, n, 3]`` rest positions in the head frame; ``pinned [m, n]`` particles that follow
    the head (the root, column 0, by default); ``linear_density`` kg/m (masses are used for the
    kinetic energy only: the dynamics of an arc-length resampled strand do not depend on them);
    ``kept [m]`` / ``dropped`` indices into the input strands (strands with < 2 points are dropped).
    """
    rest: np.ndarray
    pinned: np.ndarray
    linear_density: float = HAIR_LINEAR_DENSITY
    kept: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def strand_count(self) -> int:
        return self.rest.shape[0]

    @property
    def point_count(self) -> int:
        return self.rest.shape[1]

    @property
    def seg_length(self) -> np.ndarray:
        """``[m, n-1]`` rest segment lengths, m."""
        return np.linalg.norm(np.diff(self.rest, axis=1), axis=2)

    @property
    def bend_length(self) -> np.ndarray:
        """``[m, n-2]`` rest distances between particles j and j+2, m."""
        return np.linalg.norm(self.rest[:, 2:] - self.rest[:, :-2], axis=2)

    @property
    def arc_length(self) -> np.ndarray:
        """``[m, n]`` rest arc length from the root, m."""
        return np.concatenate([np.zeros((self.strand_count, 1)), np.cumsum(self.seg_length, axis=1)], axis=1)

    @property
    def particle_mass(self) -> np.ndarray:
        """``[m, n]`` kg: half of each adjacent segment's mass."""
        seg = self.seg_length * self.linear_density
        m = np.zeros(self.rest.shape[:2])
        m[:, :-1] += 0.5 * seg
        m[:, 1:] += 0.5 * seg
        return m


def build_model(strands, *, pinned: np.ndarray | None = None, points: int | None = None,
                linear_density: float = HAIR_LINEAR_DENSITY) -> Model:
    """A :class:`Model` from rest strands (head frame, metres).

    ``strands``: dense ``[m, n, 3]`` or a list of ``(n_i, 3)`` polylines; ragged input (or
    ``points``) is resampled by arc length to ``points`` (default: the longest strand's count).
    Strands with fewer than 2 points are dropped and listed in ``model.dropped``; NaN/inf points
    raise ValueError. ``pinned [m, n]`` bool (after dropping), default: the roots.
    """
    if isinstance(strands, np.ndarray) and strands.dtype != object:
        if strands.ndim != 3 or strands.shape[2] != 3:
            raise ValueError(f"strands: expected [m, n, 3], got shape {strands.shape}")
        check_finite("strands", strands)
        arrays = list(strands)
    else:
        arrays = [check_finite(f"strands[{i}]", s).reshape(-1, 3) for i, s in enumerate(strands)]
    counts = np.array([len(a) for a in arrays], dtype=np.int64)
    kept = np.where(counts >= 2)[0]
    dropped = np.where(counts < 2)[0]
    if len(kept) == 0:
        raise ValueError("strands: no strand has 2 or more points")
    ragged = len(set(counts[kept].tolist())) > 1
    if ragged or (points is not None and points != counts[kept[0]]):
        from ..hair.resample import resample_arclength

        n = int(points or counts[kept].max())
        rest = resample_arclength([arrays[i] for i in kept], n)
    else:
        rest = np.stack([arrays[i] for i in kept]).astype(np.float64)
    if pinned is None:
        pinned = np.zeros(rest.shape[:2], bool)
        pinned[:, 0] = True
    pinned = np.asarray(pinned, bool)
    if pinned.shape != rest.shape[:2]:
        raise ValueError(f"pinned: expected shape {rest.shape[:2]}, got {pinned.shape}")
    if not (linear_density > 0 and np.isfinite(linear_density)):
        raise ValueError(f"linear_density must be a positive finite number (kg/m), got {linear_density}")
    return Model(rest=np.asarray(rest, np.float64), pinned=pinned, linear_density=float(linear_density),
                 kept=kept, dropped=dropped)


def spatial_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """A permutation ``[m]`` of points ``[m, 3]`` (strand roots) along a Morton (Z-order) curve.

    The Dr.Jit step runs one strand per SIMD lane, 16 lanes a packet, and skips contact work for a
    packet none of whose strands needs it; strands that are neighbours on the head move alike, so
    simulating them in this order keeps packets coherent (60k strands: 73 % of packets ran the
    first contact round in this order, 98 % in the groom's random order). Deterministic.
    """
    p = check_finite("points", points).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, np.int64)
    lo = p.min(axis=0)
    extent = float((p.max(axis=0) - lo).max()) or 1.0
    cells = np.minimum(((p - lo) / extent * (1 << bits)).astype(np.int64), (1 << bits) - 1)
    key = np.zeros(len(p), np.int64)
    for b in range(bits):
        for a in range(3):
            key |= ((cells[:, a] >> b) & 1) << (3 * b + a)
    return np.argsort(key, kind="stable")


class State:
    """Positions ``x[j]`` and velocities ``v[j]`` by particle column (world frame, m and m/s).

    Each column is a vector over the m strands: ``mi.Vector3f`` (Dr.Jit) or ``[3, m]`` (NumPy).
    A Dr.Jit state is held *packed*: one flat ``mi.Float`` ``[m, 2, n, 3]`` (strand-major: per
    strand x then v, by particle and component), the frozen frame's single input and output — a
    frozen call costs ≈1 µs per input/output variable, and 2·3·n columns of 300 strands cost more
    than the kernel itself; strand-major, the frame loads a strand's 6n values in packets of 16
    contiguous floats. ``x`` / ``v`` unpack it on demand (for NumPy states they are plain lists).
    """

    def __init__(self, x: list | None = None, v: list | None = None, packed=None, n: int | None = None):
        if packed is None and (x is None or v is None):
            raise ValueError("State: give x and v (columns) or packed (flat Dr.Jit array) and n")
        self._x, self._v, self.packed, self.n = x, v, packed, n if n is not None else len(x)

    def set_packed(self, packed) -> None:
        """Replace the contents by a packed Dr.Jit array ``[m, 2, n, 3]``."""
        self.packed, self._x, self._v = packed, None, None

    def set_columns(self, x: list, v: list) -> None:
        self.packed, self._x, self._v = None, list(x), list(v)

    def _unpack(self, which: int) -> list:
        import drjit as dr
        import mitsuba as mi

        m = dr.width(self.packed) // (6 * self.n)
        i = dr.arange(mi.UInt32, m)
        off = which * 3 * self.n
        return [mi.Vector3f(*(dr.gather(mi.Float, self.packed, i * (6 * self.n) + off + 3 * j + c) for c in range(3)))
                for j in range(self.n)]

    @property
    def x(self) -> list:
        if self._x is None:
            self._x = self._unpack(0)
        return self._x

    @property
    def v(self) -> list:
        if self._v is None:
            self._v = self._unpack(1)
        return self._v

    def _array(self, which: int) -> np.ndarray:
        if self.packed is not None:
            return np.asarray(self.packed, dtype=np.float64).reshape(-1, 2, self.n, 3)[:, which].copy()
        return _stack(self.x if which == 0 else self.v)

    def positions(self) -> np.ndarray:
        """``[m, n, 3]`` float64 positions."""
        return self._array(0)

    def velocities(self) -> np.ndarray:
        return self._array(1)


def _stack(cols: list) -> np.ndarray:
    return np.stack([np.asarray(c, dtype=np.float64).reshape(3, -1).T for c in cols], axis=1)


def _axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (closed form; SciPy near π where it is ill-posed)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle > 3.0:  # near π the skew part vanishes
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(R).as_rotvec()
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    # angle / (2 sin angle) → 1/2 as angle → 0
    scale = 0.5 if angle < 1e-8 else angle / (2.0 * np.sin(angle))
    return skew * scale


def slerp_rotations(R0: np.ndarray, R1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``[K, 3, 3]``: R0 · exp(u · log(R0ᵀ R1)) for fractions ``u [K]`` (the slerp); fast path
    without SciPy when the frame's rotation is the identity (a still head)."""
    rel = R0.T @ R1
    if np.array_equal(rel, np.eye(3)):  # exact test (allclose with zero tolerances, 10× cheaper)
        return np.broadcast_to(R0, (len(u), 3, 3)).copy()
    w = _axis_angle(rel)
    return R0[None] @ rodrigues(np.outer(u, w))


@dataclass
class Control:
    """Inputs of one frame: the head transform at its start and end, the mean wind, the time.

    ``world = R · head + t``; ``R*`` [3, 3], ``t*`` [3] metres; ``wind_*`` [3] m/s (mean wind
    including gusts; turbulence is added in space by the solver); ``time`` s at the frame start.
    Inside the frame the rotation is slerped and the rest interpolated linearly per substep.
    """
    rotation_start: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_start: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_end: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_end: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wind_start: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wind_end: np.ndarray = field(default_factory=lambda: np.zeros(3))
    time: float = 0.0

    def rows(self, substeps: int, dt: float) -> np.ndarray:
        """``[substeps + 1, 16]``: per substep boundary R (9), t (3), wind (3), time (1)."""
        for name in ("rotation_start", "translation_start", "rotation_end", "translation_end",
                     "wind_start", "wind_end"):
            check_finite(f"control.{name}", getattr(self, name))
        check_finite("control.time", self.time)
        u = np.arange(substeps + 1) / substeps
        R = slerp_rotations(np.asarray(self.rotation_start, float), np.asarray(self.rotation_end, float), u)
        t = (1 - u)[:, None] * np.asarray(self.translation_start) + u[:, None] * np.asarray(self.translation_end)
        w = (1 - u)[:, None] * np.asarray(self.wind_start) + u[:, None] * np.asarray(self.wind_end)
        time = self.time + u * dt
        return np.concatenate([R.reshape(-1, 9), t, w, time[:, None]], axis=1)
