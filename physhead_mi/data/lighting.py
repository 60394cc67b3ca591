"""Procedural lighting for the synthetic capture: a generated environment map and area lights.

No downloaded maps: :func:`sky_envmap` paints a latitude-longitude image (sky gradient, darker
ground, one soft key light) for Mitsuba's ``envmap`` emitter. Mitsuba's lat-long convention,
checked in ``tests/test_capture_assets.py``: texel ``(row, col)`` at ``u = (col + .5) / W``,
``v = (row + .5) / H`` is the direction ``(sin t sin p, cos t, -sin t cos p)`` with ``t = pi v``
(from +y) and ``p = 2 pi u``; so the image centre looks along +z, towards the face.
"""

from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi
import numpy as np


@dataclass
class EnvLightConfig:
    width: int = 256
    height: int = 128
    zenith_rgb: tuple = (0.35, 0.45, 0.65)     # linear radiance
    horizon_rgb: tuple = (0.85, 0.82, 0.78)
    ground_rgb: tuple = (0.20, 0.18, 0.16)
    key_direction: tuple = (0.55, 0.55, 0.65)  # towards the key light (world, normalised here)
    key_rgb: tuple = (30.0, 28.0, 25.0)        # peak radiance of the key lobe
    key_width_deg: float = 10.0                # std of the lobe, degrees
    scale: float = 1.0

    def __post_init__(self):
        if self.width < 4 or self.height < 2:
            raise ValueError(f"envmap size must be at least 4x2, got {self.width}x{self.height}")
        if np.linalg.norm(self.key_direction) < 1e-9:
            raise ValueError("key_direction must be a non-zero vector")


def envmap_directions(width: int, height: int) -> np.ndarray:
    """World direction ``[H, W, 3]`` of each texel centre in Mitsuba's lat-long envmap."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    t, p = np.meshgrid(np.pi * v, 2.0 * np.pi * u, indexing="ij")
    return np.stack([np.sin(t) * np.sin(p), np.cos(t), -np.sin(t) * np.cos(p)], -1)


def sky_envmap(cfg: EnvLightConfig | None = None) -> np.ndarray:
    """Linear RGB radiance ``[H, W, 3]`` float32: sky gradient, ground, soft key light."""
    cfg = cfg or EnvLightConfig()
    d = envmap_directions(cfg.width, cfg.height)
    y = d[..., 1:2]
    sky = np.where(y >= 0,
                   np.array(cfg.horizon_rgb) + (np.array(cfg.zenith_rgb) - cfg.horizon_rgb) * np.sqrt(np.clip(y, 0, 1)),
                   np.array(cfg.ground_rgb) + (np.array(cfg.horizon_rgb) - cfg.ground_rgb) * np.exp(8.0 * np.clip(y, -1, 0)))
    k = np.asarray(cfg.key_direction, dtype=np.float64)
    k /= np.linalg.norm(k)
    ang = np.arccos(np.clip(d @ k, -1.0, 1.0))
    lobe = np.exp(-0.5 * (ang / np.radians(cfg.key_width_deg)) ** 2)[..., None]
    return (cfg.scale * (sky + lobe * np.asarray(cfg.key_rgb))).astype(np.float32)


def envmap_emitter(image: np.ndarray, scale: float = 1.0) -> dict:
    """``mi.load_dict`` entry of an ``envmap`` emitter showing ``image`` ``[H, W, 3]`` (linear)."""
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3 or not np.all(np.isfinite(image)) or image.min() < 0:
        raise ValueError(f"envmap image must be finite, >= 0, [H, W, 3]; got shape {image.shape}")
    return {"type": "envmap", "bitmap": mi.Bitmap(image), "scale": float(scale)}


def area_light(position, target, size: float = 0.3, radiance=(5.0, 5.0, 5.0)) -> dict:
    """A square ``rectangle`` area light of side ``size`` (m) at ``position`` facing ``target``."""
    position = np.asarray(position, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    d = target - position
    up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.99 * np.linalg.norm(d) else [1.0, 0.0, 0.0]
    # rectangle's normal is its local +z: look_at points +z from position to target
    to_world = mi.ScalarTransform4f().look_at(origin=position.tolist(), target=target.tolist(), up=up) \
        @ mi.ScalarTransform4f().scale([size / 2, size / 2, 1.0])
    return {"type": "rectangle", "to_world": to_world,
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": list(map(float, radiance))}}}
