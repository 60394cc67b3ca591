"""FLAME parameters of one frame, with the GaussianAvatars / NeRSemble ``.npz`` key names."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..io.npz import NpzError, read_npz_members

# key -> length of the vector (None: set by the model)
NPZ_KEYS = ("translation", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "shape", "expr", "static_offset")
_FIXED = {"rotation": 3, "neck_pose": 3, "jaw_pose": 3, "eyes_pose": 6, "translation": 3}


class FlameParamsError(PhysheadError, ValueError):
    """Bad FLAME parameters: wrong length, NaN/inf, or a file without the expected keys."""


# Largest magnitude a parameter may have: far beyond any real head (components are ~unit σ,
# angles in radians), well before the vertices leave float32's precise range.
PARAM_LIMITS = {"shape": 100.0, "expr": 100.0, "rotation": 4 * np.pi, "neck_pose": 4 * np.pi,
                "jaw_pose": 4 * np.pi, "eyes_pose": 4 * np.pi, "translation": 100.0,
                "static_offset": 1.0}
PARAM_UNITS = {"translation": "m", "static_offset": "m", "shape": "σ", "expr": "σ"}


def check_param_range(name: str, values) -> None:
    """Raise :class:`FlameParamsError` if ``values`` (NumPy) exceed :data:`PARAM_LIMITS` [name]."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    limit = PARAM_LIMITS.get(name)
    if limit is None or not a.size:
        return
    i = int(np.argmax(np.abs(a)))
    if not np.abs(a[i]) <= limit:
        unit = PARAM_UNITS.get(name, "rad")
        raise FlameParamsError(f"FlameParams.{name}[{i}] = {a[i]:.4g} is outside ±{limit:.4g} {unit} "
                               "(the largest value a FLAME parameter may take here)")


def _zeros(n):
    return field(default_factory=lambda: np.zeros(n))


@dataclass
class FlameParams:
    """Parameters of one frame (all optional, zeros by default).

    ``shape [S]`` and ``expr [E]`` are coefficients (units of the model's components; a model
    uses the first ``min(len, n)`` and pads with zeros, a longer vector is an error);
    ``rotation [3]`` (global), ``neck_pose [3]``, ``jaw_pose [3]`` are axis-angle in radians,
    ``eyes_pose [6]`` the left then the right eye; ``translation [3]`` metres;
    ``static_offset [V,3]`` metres, added to the template before blend shapes (GaussianAvatars).
    Fields may be NumPy arrays or Dr.Jit arrays (``mi.Float`` / ``mi.TensorXf``, for gradients).
    """

    shape: object = _zeros(0)
    expr: object = _zeros(0)
    rotation: object = _zeros(3)
    neck_pose: object = _zeros(3)
    jaw_pose: object = _zeros(3)
    eyes_pose: object = _zeros(6)
    translation: object = _zeros(3)
    static_offset: object = None

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None or not isinstance(v, (np.ndarray, list, tuple, float, int)):
                continue  # Dr.Jit arrays are checked where they are used
            a = np.asarray(v, dtype=np.float64)
            if f.name == "static_offset":
                a = a.reshape(-1, 3) if a.size else a.reshape(0, 3)
            else:
                a = a.reshape(-1)
                if f.name in _FIXED and a.size != _FIXED[f.name]:
                    raise FlameParamsError(f"FlameParams.{f.name}: expected {_FIXED[f.name]} values, got {a.size}")
            if not np.all(np.isfinite(a)):
                raise FlameParamsError(f"FlameParams.{f.name} contains NaN or inf")
            check_param_range(f.name, a)
            setattr(self, f.name, a)

    @property
    def full_pose(self) -> np.ndarray:
        """[15] axis-angle of the 5 joints (global, neck, jaw, eye_left, eye_right), NumPy only."""
        return np.concatenate([self.rotation, self.neck_pose, self.jaw_pose, self.eyes_pose])

    @classmethod
    def from_npz(cls, path, frame: int | None = None) -> "FlameParams":
        """Read a GaussianAvatars / NeRSemble FLAME-parameter file.

        Those store per-frame arrays with a leading time axis (``rotation (T,3)``, ``expr
        (T,100)``, ``shape (300,)``, ``static_offset (1,V,3)``); ``frame`` picks one (needed when
        T > 1). Unknown keys (e.g. ``dynamic_offset``) are ignored; missing keys are zeros.
        """
        path = Path(path)
        try:
            data = read_npz_members(path, NPZ_KEYS)
        except NpzError as e:
            raise FlameParamsError(str(e)) from None
        if not data:
            raise FlameParamsError(f"{path}: none of the FLAME parameter keys {', '.join(NPZ_KEYS)}")
        out = {}
        for k, a in data.items():
            a = np.asarray(a, dtype=np.float64)
            per_frame = k not in ("shape", "static_offset") and a.ndim == 2
            if k == "static_offset" and a.ndim == 3:
                a = a[0]
            if per_frame:
                if a.shape[0] > 1 and frame is None:
                    raise FlameParamsError(f"{path}: key '{k}' holds {a.shape[0]} frames; pass frame=")
                idx = 0 if frame is None else frame
                if not 0 <= idx < a.shape[0]:
                    raise FlameParamsError(f"{path}: frame {idx} out of range [0, {a.shape[0]})")
                a = a[idx]
            out[k] = a
        try:
            return cls(**out)
        except FlameParamsError as e:
            raise FlameParamsError(f"{path}: {e}") from None

    def to_npz(self, path) -> None:
        """Write with the GaussianAvatars key names and shapes (one frame: leading axis 1)."""
        p = self.to_numpy()
        out = {k: np.asarray(getattr(p, k))[None] for k in ("translation", "rotation", "neck_pose",
                                                            "jaw_pose", "eyes_pose", "expr")}
        out["shape"] = np.asarray(p.shape)
        if p.static_offset is not None:
            out["static_offset"] = np.asarray(p.static_offset)[None]
        np.savez(path, **out)

    def to_numpy(self) -> "FlameParams":
        """A copy with every field as a float64 NumPy array."""
        vals = {}
        for f in fields(self):
            v = getattr(self, f.name)
            vals[f.name] = None if v is None else np.array(v, dtype=np.float64)
        return FlameParams(**vals)


def padded(vec, n: int, name: str) -> np.ndarray:
    """``vec`` as a float64 [n] vector padded with zeros; error if it has more than n values."""
    a = np.asarray(vec, dtype=np.float64).reshape(-1)
    if a.size > n:
        raise FlameParamsError(f"FlameParams.{name} has {a.size} values but the model uses {n} "
                               f"(load the model with more components, or truncate the vector)")
    return np.concatenate([a, np.zeros(n - a.size)])
