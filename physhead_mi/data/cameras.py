"""Pinhole cameras: OpenCV intrinsics + camera-to-world, camera rigs, and the Mitsuba sensor.

Conventions (also in ``docs/capture.md``)
-----------------------------------------
* **Intrinsics** ``fx, fy, cx, cy`` in pixels, image ``width x height``. Pixel coordinates are
  continuous: the image spans ``[0, w] x [0, h]``, pixel ``(i, j)`` (column, row) covers
  ``[i, i+1] x [j, j+1]`` and its centre is ``(i + 0.5, j + 0.5)``; a centred principal point is
  ``cx = w / 2``. This is what GaussianAvatars / VHAP write (``cx = w / 2`` for a centred camera,
  projection ``-1 + 2 cx / w`` in NDC) and what Mitsuba's film does.
* **Camera-to-world** ``c2w`` ``[4, 4]`` in OpenCV axes: x right, y down, z forward (the camera
  looks along its +z), metres, world = FLAME's frame (y up, the face looks along +z).
* **On disk** (``transform_matrix`` in ``transforms_*.json``) the camera-to-world is in the
  OpenGL / Blender / NeRF axes (x right, y up, z back), exactly as GaussianAvatars reads it
  (``c2w[:3, 1:3] *= -1`` turns one into the other, in both directions).
* **Mitsuba's** ``perspective`` sensor looks along +z of its ``to_world`` with +x to the *left*
  and +y up, so ``to_world = c2w_opencv @ diag(-1, -1, 1, 1)`` (a rotation: no scale, which
  Mitsuba refuses). Its ``principal_point_offset_x/y`` is the film-relative shift of the sample
  position, so the optical axis lands on pixel ``(0.5 - ppo_x) w``: ``ppo_x = 0.5 - cx / w``,
  ``ppo_y = 0.5 - cy / h``. Its field of view along x is ``2 atan(w / (2 fx))``; the y focal
  length is then ``fx`` (square pixels), see :func:`sensor_dict` for ``fx != fy``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import mitsuba as mi
import numpy as np

from ..errors import PhysheadError

# OpenCV camera axes (x right, y down, z forward) -> OpenGL/NeRF axes (x right, y up, z back)
# and -> Mitsuba's sensor axes (x left, y up, z forward); both are their own inverse.
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
CV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])


class CameraError(PhysheadError, ValueError):
    """Invalid camera parameters; the message names the camera and the value."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV intrinsics and a camera-to-world transform (OpenCV axes)."""

    fx: float          # focal length along x, pixels
    fy: float          # focal length along y, pixels
    cx: float          # principal point, pixels (continuous coordinates, image = [0, w])
    cy: float
    width: int         # pixels
    height: int
    c2w: np.ndarray = field(repr=False)   # [4, 4] camera-to-world, OpenCV axes, metres
    camera_id: str = ""

    def __post_init__(self):
        name = self.camera_id or "camera"
        c2w = np.asarray(self.c2w, dtype=np.float64)
        if c2w.shape != (4, 4):
            raise CameraError(f"{name}: c2w must be 4x4, got shape {c2w.shape}")
        vals = np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(c2w))):
            raise CameraError(f"{name}: NaN/inf in intrinsics {vals.tolist()} or c2w")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"{name}: focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise CameraError(f"{name}: image size must be >= 1, got {self.width}x{self.height}")
        R = c2w[:3, :3]
        if (np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0
                or np.abs(c2w[3] - [0, 0, 0, 1]).max() > 1e-9):
            raise CameraError(f"{name}: c2w is not a rigid transform (rotation + translation):\n{c2w}")
        object.__setattr__(self, "c2w", c2w)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ---- derived quantities -------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """``[3, 3]`` intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def w2c(self) -> np.ndarray:
        """``[4, 4]`` world-to-camera (OpenCV axes)."""
        R, t = self.c2w[:3, :3], self.c2w[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def position(self) -> np.ndarray:
        """Camera centre ``[3]``, metres."""
        return self.c2w[:3, 3].copy()

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def fov_y_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Project world points ``[N, 3]`` -> pixel coordinates ``[N, 2]`` and depth ``[N]`` (m)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        pc = p @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], -1)
        return uv, z

    def c2w_opengl(self) -> np.ndarray:
        """Camera-to-world in OpenGL/NeRF axes: the ``transform_matrix`` of the JSON files."""
        return self.c2w @ CV_TO_GL

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera rendered at another resolution (intrinsics scaled)."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height,
                      self.c2w, self.camera_id)

    @classmethod
    def from_opengl(cls, fx, fy, cx, cy, width, height, transform_matrix, camera_id="") -> "Camera":
        """From a NeRF / GaussianAvatars ``transform_matrix`` (OpenGL camera-to-world)."""
        return cls(float(fx), float(fy), float(cx), float(cy), int(width), int(height),
                   np.asarray(transform_matrix, dtype=np.float64) @ CV_TO_GL, camera_id)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV camera-to-world ``[4, 4]`` at ``eye`` looking at ``target``; world ``up`` is image up."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) < 1e-12:
        raise CameraError(f"look_at: eye {eye.tolist()} equals target")
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)  # image y points down, i.e. along -up
    if np.linalg.norm(x) < 1e-9:
        raise CameraError(f"look_at: view direction {z.tolist()} is parallel to up {up.tolist()}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


# ---- the one conversion to Mitsuba -----------------------------------------------------------

def sensor_dict(cam: Camera, *, spp: int = 16, sampler: str = "independent", seed: int = 0,
                rfilter: str = "box", pixel_format: str = "rgb", film: dict | None = None,
                near_clip: float = 1e-2, far_clip: float = 1e3,
                max_pixel_aspect_error_px: float = 0.5) -> dict:
    """The ``mi.load_dict`` description of a Mitsuba ``perspective`` sensor for ``cam``.

    Mitsuba's perspective camera has square pixels. With ``fx != fy`` the sensor uses ``fx``
    (x is exact) and the vertical position of a point is off by up to
    ``|1 - fx/fy| * max(cy, h - cy)`` pixels at the image border; above
    ``max_pixel_aspect_error_px`` this raises :class:`CameraError` instead of rendering a
    mismatched image. The default ``box`` reconstruction filter makes a pixel the average over
    its own square, the same footprint the masks are computed on.
    """
    err = abs(1.0 - cam.fx / cam.fy) * max(cam.cy, cam.height - cam.cy)
    if err > max_pixel_aspect_error_px:
        raise CameraError(
            f"{cam.camera_id or 'camera'}: non-square pixels (fx={cam.fx}, fy={cam.fy}) would put "
            f"points up to {err:.2f} px off vertically in Mitsuba's square-pixel perspective "
            f"sensor (allowed {max_pixel_aspect_error_px} px); resample the image to square pixels")

    film = dict(film) if film is not None else {}
    film.setdefault("type", "hdrfilm")
    film.update(width=cam.width, height=cam.height)
    film.setdefault("rfilter", {"type": rfilter})
    film.setdefault("pixel_format", pixel_format)
    return {
        "type": "perspective",
        "fov": cam.fov_x_deg,
        "fov_axis": "x",
        "principal_point_offset_x": 0.5 - cam.cx / cam.width,
        "principal_point_offset_y": 0.5 - cam.cy / cam.height,
        "near_clip": near_clip,
        "far_clip": far_clip,
        "to_world": mi.ScalarTransform4f((cam.c2w @ CV_TO_MITSUBA).tolist()),
        "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
        "film": film,
    }


def camera_to_sensor(cam: Camera, **kw):
    """The Mitsuba ``perspective`` sensor (``mi.Sensor``) of ``cam``; options as :func:`sensor_dict`."""
    return mi.load_dict(sensor_dict(cam, **kw))


# ---- rigs ----------------------------------------------------------------------------------

@dataclass
class RigConfig:
    """Cameras on a sphere cap around ``target``, all looking at it (world y up).

    Views are spread area-uniformly (a Fibonacci lattice in azimuth x sin(elevation)).
    Azimuth 0 is in front of the face (+z), positive azimuth towards +x.
    """

    n_views: int = 16
    radius: float = 1.0                          # m, camera distance to target
    target: tuple = (0.0, 0.0, 0.0)              # m
    azimuth_deg: tuple = (-75.0, 75.0)
    elevation_deg: tuple = (-15.0, 30.0)
    width: int = 512
    height: int = 512
    fov_x_deg: float = 24.0
    pixel_aspect: float = 1.0                    # fy / fx
    principal_jitter: float = 0.0                # max |cx - w/2| / w (uniform, seeded)
    seed: int = 0

    def __post_init__(self):
        if self.n_views < 1:
            raise CameraError(f"rig: n_views must be >= 1, got {self.n_views}")
        if self.radius <= 0 or not (0 < self.fov_x_deg < 180):
            raise CameraError(f"rig: need radius > 0 and 0 < fov_x_deg < 180, got "
                              f"{self.radius}, {self.fov_x_deg}")
        if not (-90 < self.elevation_deg[0] <= self.elevation_deg[1] < 90):
            raise CameraError(f"rig: elevation_deg must lie in (-90, 90), got {self.elevation_deg}")


def _camera_at(cfg: RigConfig, az_deg: float, el_deg: float, index: int, prefix: str,
               rng: np.random.Generator) -> Camera:
    a, e = math.radians(az_deg), math.radians(el_deg)
    target = np.asarray(cfg.target, dtype=np.float64)
    eye = target + cfg.radius * np.array([math.cos(e) * math.sin(a), math.sin(e),
                                          math.cos(e) * math.cos(a)])
    fx = cfg.width / (2.0 * math.tan(math.radians(cfg.fov_x_deg) / 2.0))
    jx, jy = rng.uniform(-cfg.principal_jitter, cfg.principal_jitter, 2)
    return Camera(fx, fx * cfg.pixel_aspect, cfg.width * (0.5 + jx), cfg.height * (0.5 + jy),
                  cfg.width, cfg.height, look_at(eye, target), f"{prefix}{index:02d}")


def sphere_cap_rig(cfg: RigConfig) -> list[Camera]:
    """``cfg.n_views`` cameras on the sphere cap of ``cfg`` (deterministic for a seed)."""
    rng = np.random.default_rng(cfg.seed)
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    s0, s1 = (math.sin(math.radians(e)) for e in cfg.elevation_deg)
    a0, a1 = cfg.azimuth_deg
    cams = []
    for k in range(cfg.n_views):
        t = (k + 0.5) / cfg.n_views
        el = math.degrees(math.asin(s0 + t * (s1 - s0)))
        az = a0 + ((k * golden + 0.5) % 1.0) * (a1 - a0) if cfg.n_views > 1 else 0.5 * (a0 + a1)
        cams.append(_camera_at(cfg, az, el, k, "cam_", rng))
    return cams


def ring_rig(cfg: RigConfig, elevations_deg: Sequence[float] = (5.0,)) -> list[Camera]:
    """A 360 degree static capture: ``cfg.n_views`` cameras per ring, one ring per elevation."""
    rng = np.random.default_rng(cfg.seed + 7919)
    cams = []
    for r, el in enumerate(elevations_deg):
        for k in range(cfg.n_views):
            az = 360.0 * (k + 0.5 * r) / cfg.n_views
            cams.append(_camera_at(cfg, az, el, len(cams), "static_", rng))
    return cams
