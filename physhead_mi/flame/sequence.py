"""FLAME parameter sequences: what drives an animation.

A :class:`FlameSequence` holds every GaussianAvatars key with a leading time axis
(``rotation [T, 3]``, ``expr [T, E]``, …; ``shape [S]`` is shared by all frames) and a frame rate.
Sources:

- :func:`read_sequence` — one ``.npz`` with a time axis (GaussianAvatars' / VHAP's
  ``flame_param.npz``), or a folder of per-timestep ``.npz`` (``00000.npz``, … as a capture's
  ``flame_param/`` holds them);
- :func:`procedural_sequence` — ``shake`` (yaw), ``nod`` (pitch), ``turn`` (a smooth yaw ramp out
  and back), ``still``, and an expression track (``talk``: the jaw and one expression component
  oscillating; ``smile``: one component held), combined freely.

Every parameter count is checked against the FLAME model that will use it; an error names the
file, the key, its shape and what the model expects.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from .params import FlameParams

PER_FRAME = {"rotation": 3, "neck_pose": 3, "jaw_pose": 3, "eyes_pose": 6, "translation": 3}
MOTIONS = ("still", "shake", "nod", "turn")
EXPRESSIONS = ("none", "talk", "smile")


class FlameSequenceError(PhysheadError, ValueError):
    """A FLAME sequence that cannot drive the model: bad file, key, shape or value."""


@dataclass
class FlameSequence:
    """``T`` frames of FLAME parameters at ``fps`` (frame ``k`` at time ``k / fps`` seconds).

    ``per_frame``: key → ``[T, n]`` float64 (``rotation``, ``neck_pose``, ``jaw_pose``,
    ``eyes_pose``, ``translation``, ``expr``); ``shape [S]`` shared; ``source`` for messages.
    """

    per_frame: dict
    shape: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fps: float = 24.0
    source: str = "procedural"

    @property
    def frames(self) -> int:
        return int(next(iter(self.per_frame.values())).shape[0])

    def params(self, k: int) -> FlameParams:
        """The :class:`FlameParams` of frame ``k``."""
        if not 0 <= k < self.frames:
            raise FlameSequenceError(f"{self.source}: frame {k} out of range [0, {self.frames})")
        return FlameParams(shape=self.shape, **{key: a[k] for key, a in self.per_frame.items()})

    def check(self, n_shape: int, n_expr: int) -> "FlameSequence":
        """Refuse counts the model cannot take (more components than it has) and NaN/inf."""
        T = self.frames
        for key, a in self.per_frame.items():
            want = PER_FRAME.get(key)
            if a.ndim != 2 or a.shape[0] != T or (want is not None and a.shape[1] != want):
                raise FlameSequenceError(
                    f"{self.source}: key {key!r} has shape {a.shape}, expected "
                    f"({T}, {want if want is not None else 'n'})")
            if not np.all(np.isfinite(a)):
                raise FlameSequenceError(f"{self.source}: key {key!r} has NaN/inf values")
        for key, a, n in (("expr", self.per_frame.get("expr"), n_expr), ("shape", self.shape, n_shape)):
            size = 0 if a is None else a.shape[-1]
            if size > n:
                raise FlameSequenceError(
                    f"{self.source}: key {key!r} has {size} components but the FLAME model has "
                    f"{n}; use a model with at least {size}, or truncate the file")
        if not np.all(np.isfinite(self.shape)):
            raise FlameSequenceError(f"{self.source}: key 'shape' has NaN/inf values")
        return self


def _per_frame_arrays(data: dict, source: str) -> tuple[dict, np.ndarray]:
    per_frame = {}
    for key in (*PER_FRAME, "expr"):
        if key in data:
            a = np.asarray(data[key], np.float64)
            per_frame[key] = a[None] if a.ndim == 1 else a
    if not per_frame:
        raise FlameSequenceError(f"{source}: none of the keys {', '.join((*PER_FRAME, 'expr'))}")
    lengths = {k: a.shape[0] for k, a in per_frame.items()}
    T = max(lengths.values())
    for k, n in lengths.items():
        if n == 1 and T > 1:
            per_frame[k] = np.repeat(per_frame[k], T, axis=0)  # a constant key
        elif n != T:
            raise FlameSequenceError(f"{source}: key {k!r} has {n} frames, others have {T}")
    shape = np.asarray(data.get("shape", np.zeros(0)), np.float64).reshape(-1)
    return per_frame, shape


def _load_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.array(z[k]) for k in z.files if k in (*PER_FRAME, "expr", "shape")}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise FlameSequenceError(f"{path}: not a readable .npz of arrays ({e})") from None


def read_sequence(path, *, fps: float = 24.0, n_shape: int | None = None,
                  n_expr: int | None = None) -> FlameSequence:
    """A sequence from one ``.npz`` with a time axis, or from a folder of per-timestep ``.npz``
    (sorted by name). With ``n_shape``/``n_expr`` the counts are checked against the model."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.glob("*.npz"))
        if not files:
            raise FlameSequenceError(f"{path}: a FLAME sequence folder with no .npz files")
        frames = [_per_frame_arrays(_load_npz(p), str(p)) for p in files]
        keys = set(frames[0][0])
        for (pf, _), p in zip(frames, files):
            if set(pf) != keys:
                raise FlameSequenceError(f"{p}: keys {sorted(pf)} differ from {files[0].name}'s {sorted(keys)}")
        per_frame = {k: np.concatenate([pf[k] for pf, _ in frames]) for k in keys}
        seq = FlameSequence(per_frame, frames[0][1], fps, str(path))
    elif path.is_file():
        per_frame, shape = _per_frame_arrays(_load_npz(path), str(path))
        seq = FlameSequence(per_frame, shape, fps, str(path))
    else:
        raise FlameSequenceError(f"{path}: no such FLAME sequence (.npz file or folder of .npz)")
    if fps <= 0:
        raise FlameSequenceError(f"{path}: fps must be > 0, got {fps}")
    if n_shape is not None and n_expr is not None:
        seq.check(n_shape, n_expr)
    return seq


@dataclass
class ProceduralMotion:
    """A procedural head motion + expression track (the keys of ``<motion type="procedural">``).

    ``motion``: one of :data:`MOTIONS`; ``amplitude_deg`` of the yaw (shake, turn) or pitch (nod);
    ``period`` seconds of one back-and-forth; ``expression``: one of :data:`EXPRESSIONS`;
    ``expression_index`` the expression component it moves; ``jaw`` radians of the jaw opening.
    """

    motion: str = "shake"
    amplitude_deg: float = 30.0
    period: float = 1.0
    expression: str = "none"
    expression_index: int = 0
    expression_amount: float = 1.0
    jaw: float = 0.2

    def __post_init__(self):
        if self.motion not in MOTIONS:
            raise FlameSequenceError(f"motion {self.motion!r}: allowed {', '.join(MOTIONS)}")
        if self.expression not in EXPRESSIONS:
            raise FlameSequenceError(f"expression {self.expression!r}: allowed {', '.join(EXPRESSIONS)}")
        if not self.period > 0:
            raise FlameSequenceError(f"period must be > 0 s, got {self.period}")
        if not math.isfinite(self.amplitude_deg) or abs(self.amplitude_deg) > 90:
            raise FlameSequenceError(f"amplitude_deg must be in [-90, 90], got {self.amplitude_deg}")


def procedural_sequence(cfg: ProceduralMotion, frames: int, fps: float, n_expr: int,
                        n_shape: int = 0) -> FlameSequence:
    """``frames`` frames of the motion at ``fps``; every motion starts at rest at frame 0 with
    zero velocity where it can (shake and nod are sines, so they start at rest with speed)."""
    if frames < 1 or not fps > 0:
        raise FlameSequenceError(f"procedural motion: need frames >= 1 and fps > 0, got {frames}, {fps}")
    t = np.arange(frames) / fps
    ph = 2 * math.pi * t / cfg.period
    amp = math.radians(cfg.amplitude_deg)
    rot = np.zeros((frames, 3))
    neck = np.zeros((frames, 3))
    if cfg.motion == "shake":
        rot[:, 1] = amp * np.sin(ph)
    elif cfg.motion == "nod":
        neck[:, 0] = amp * np.sin(ph)
    elif cfg.motion == "turn":
        rot[:, 1] = amp * 0.5 * (1 - np.cos(ph))        # out to amp and back, smooth at rest
    jaw = np.zeros((frames, 3))
    expr = np.zeros((frames, n_expr))
    if cfg.expression != "none" and n_expr:
        if not 0 <= cfg.expression_index < n_expr:
            raise FlameSequenceError(f"expression_index {cfg.expression_index} out of range "
                                     f"[0, {n_expr}) for this FLAME model")
        if cfg.expression == "talk":          # syllables at ~4 Hz on the jaw, slower expression
            jaw[:, 0] = cfg.jaw * 0.5 * (1 - np.cos(2 * math.pi * 4.0 * t))
            expr[:, cfg.expression_index] = cfg.expression_amount * np.sin(math.pi * t / cfg.period) ** 2
        else:                                  # smile: eased in over the first period, then held
            ramp = np.clip(t / cfg.period, 0, 1)
            expr[:, cfg.expression_index] = cfg.expression_amount * (3 * ramp ** 2 - 2 * ramp ** 3)
    per_frame = {"rotation": rot, "neck_pose": neck, "jaw_pose": jaw, "eyes_pose": np.zeros((frames, 6)),
                 "translation": np.zeros((frames, 3)), "expr": expr}
    return FlameSequence(per_frame, np.zeros(n_shape), fps, f"procedural {cfg.motion}/{cfg.expression}")


def interpolated_motion(transforms: list, dt: float):
    """``time (s) -> (R [3, 3], t [3])`` through per-frame rigid transforms ``k·dt`` apart
    (slerp of the rotations, linear translations; held constant outside the frames)."""
    from scipy.spatial.transform import Rotation, Slerp

    if len(transforms) == 1:
        return lambda time: transforms[0]
    times = np.arange(len(transforms)) * dt
    slerp = Slerp(times, Rotation.from_matrix(np.stack([R for R, _ in transforms])))
    ts = np.stack([t for _, t in transforms])

    def motion(time: float):
        u = float(np.clip(time, times[0], times[-1]))
        t = np.array([np.interp(u, times, ts[:, k]) for k in range(3)])
        return slerp([u]).as_matrix()[0], t
    return motion


def skull_transforms(sequence: FlameSequence, model) -> list:
    """The skull's rigid transform ``(R, t)`` of every frame (what the hair roots follow)."""
    from .lbs_reference import head_transform

    return [head_transform(model, sequence.params(k)) for k in range(sequence.frames)]
