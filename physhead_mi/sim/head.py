"""The head a simulation scene declares (mesh + scalp) and its rigid motion over time.

``HeadGeometry`` is what the colliders and the groom need: the rest mesh in the head frame and
the scalp vertices (or an analytic sphere). ``head_motion(config)`` returns a function of time
giving the head's rigid transform ``(R [3, 3], t [3])``, ``world = R · head + t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene_file import HeadConfig, MotionConfig

__all__ = ["HeadGeometry", "load_head", "sphere_head", "head_motion"]


@dataclass
class HeadGeometry:
    """``v_template [V, 3]`` m (head frame), ``f [F, 3]``, ``scalp_mask [V]`` bool;
    ``center``/``radius`` (bounding sphere; the collider itself when ``analytic_sphere``)."""
    v_template: np.ndarray
    f: np.ndarray
    scalp_mask: np.ndarray
    center: np.ndarray
    radius: float
    name: str = "bundled"
    analytic_sphere: bool = False
    collision_f: np.ndarray | None = None  # faces the collider uses (default: all)
    flame: object = None                    # the FlameModel (for FLAME-parameter motion)

    # the names the colliders use
    @property
    def vertices(self) -> np.ndarray:
        return self.v_template

    @property
    def faces(self) -> np.ndarray | None:
        """The collision mesh; None for an analytic sphere (its sphere is exact)."""
        if self.analytic_sphere:
            return None
        return self.f if self.collision_f is None else self.collision_f


def sphere_head(center=(0.0, 0.0, 0.0), radius: float = 0.09, subdivisions: int = 4) -> HeadGeometry:
    """A sphere head (tests, benchmarks): an icosphere mesh for the groom, the exact sphere for collisions."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(s.vertices) + np.asarray(center, float)
    scalp = (v[:, 1] - center[1]) > -0.1 * radius  # the upper half and a bit
    return HeadGeometry(v_template=v, f=np.asarray(s.faces), scalp_mask=scalp,
                        center=np.asarray(center, float), radius=float(radius), name="sphere",
                        analytic_sphere=True)


def load_head(config: HeadConfig) -> HeadGeometry:
    """The declared head: the bundled FLAME-compatible head, a FLAME file, or a sphere."""
    if config.type == "sphere":
        return sphere_head(config.center, config.radius)
    try:
        from ..flame import load_flame  # the FLAME part's loader (bundled head when path is None)
    except ImportError:
        load_flame = None
    if load_flame is not None:
        model = load_flame(config.filename or None)
        v = np.asarray(model.v_template, np.float64)
        f = np.asarray(model.f, np.int64)
        scalp = np.asarray(model.scalp_mask, bool)
        name = getattr(model, "name", "bundled")
        regions = getattr(model, "regions", None) or {}
        flame = model
    else:
        if config.filename:
            raise ValueError(f"head: cannot read {config.filename!r}: physhead_mi.flame.load_flame is not available")
        from ..flame.procedural import bundled_arrays

        a = bundled_arrays()
        v, f, scalp, name = np.asarray(a["v_template"], float), np.asarray(a["f"]), a["regions"]["scalp"], "bundled"
        regions = a["regions"]
        flame = None
    # the eyeballs sit in the sockets behind the lids: a collider with them has thin concave
    # gaps whose signed distance flips sign, so collide with the skin only
    eyes = np.zeros(len(v), bool)
    for key in ("eye_left", "eye_right"):
        if key in regions:
            eyes |= np.asarray(regions[key], bool)
    collision_f = f[~eyes[f].any(axis=1)] if eyes.any() else None
    lo, hi = v.min(0), v.max(0)
    return HeadGeometry(v_template=v, f=f, scalp_mask=scalp, center=(lo + hi) / 2,
                        radius=float((hi - lo).max() / 2), name=name, collision_f=collision_f,
                        flame=flame)


def _rotation(axis, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _flame_sequence(config: MotionConfig, head: HeadGeometry | None, fps: float):
    """Head transforms of a FLAME-parameter sequence (FLAME's head_transform per frame)."""
    from scipy.spatial.transform import Rotation, Slerp

    from ..flame import FlameParams, head_transform

    if head is None or head.flame is None:
        raise ValueError("motion type 'flame' needs a FLAME head (<head type=\"flame\"/>)")
    with np.load(config.filename) as d:
        T = len(np.atleast_2d(d["rotation"])) if "rotation" in d else 1
    Rs, ts = [], []
    for f in range(T):
        R, t = head_transform(head.flame, FlameParams.from_npz(config.filename, frame=f if T > 1 else None))
        Rs.append(R)
        ts.append(t)
    Rs, ts = np.stack(Rs), np.stack(ts)
    if not (np.isfinite(Rs).all() and np.isfinite(ts).all()):
        raise ValueError(f"{config.filename}: FLAME parameters give a non-finite head transform")
    slerp = Slerp(np.arange(T) / fps, Rotation.from_matrix(Rs)) if T > 1 else None

    def transform(time: float):
        u = np.clip(time * fps, 0, T - 1)  # held at the ends
        if slerp is None:
            return Rs[0], ts[0]
        i = min(int(u), T - 2)
        w = u - i
        return slerp([u / fps]).as_matrix()[0], (1 - w) * ts[i] + w * ts[i + 1]

    return transform


def head_motion(config: MotionConfig, head: HeadGeometry | None = None, fps: float = 24.0):
    """``transform(time) -> (R [3, 3], t [3])`` for the declared motion (rotation about ``pivot``;
    ``flame``: the skull transform of each frame of a FLAME-parameter file, interpolated)."""
    if config.type == "flame":
        return _flame_sequence(config, head, fps)
    pivot = np.asarray(config.pivot, float)
    vel = np.asarray(config.translation, float)
    if config.type in ("turn",) and np.linalg.norm(config.axis) == 0:
        raise ValueError("motion: axis must not be zero")

    def angle_axis(time: float):
        if config.type == "still":
            return 0.0, (0.0, 1.0, 0.0)
        if config.type == "shake":  # yaw: "no"
            return np.radians(config.amplitude) * np.sin(2 * np.pi * config.frequency * time), (0.0, 1.0, 0.0)
        if config.type == "nod":    # pitch: "yes"
            return np.radians(config.amplitude) * np.sin(2 * np.pi * config.frequency * time), (1.0, 0.0, 0.0)
        # turn at a constant rate, then stop dead
        return np.radians(config.angular_speed) * min(time, config.stop), config.axis

    def transform(time: float):
        angle, axis = angle_axis(float(time))
        R = _rotation(axis, angle)
        return R, pivot - R @ pivot + vel * time

    return transform
