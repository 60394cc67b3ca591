"""The appearance proxy: the ``flame`` shape at a capture's FLAME parameters, carrying a
view-independent radiance texture (an ``area`` emitter with a ``bitmap`` radiance on a black
BSDF: what a camera sees is the texel, lighting baked in), and the ray casts that map pixels to UVs.

Rendered by Mitsuba's ``prb`` at ``max_depth = 1`` (emission at the first hit only), which is
differentiable in the texture; silhouettes need no gradient (the geometry is fixed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLAME_POSE_KEYS = {"rotation": "rotation", "neck_pose": "neck_pose", "jaw_pose": "jaw_pose",
                   "eyes_pose": "eyes_pose", "translation": "translation", "shape": "shape",
                   "expr": "expression"}
TEXTURE_KEY = "head.emitter.radiance.data"


@dataclass
class HeadProxy:
    """A Mitsuba scene holding the textured head; ``pose(params)`` moves it (Dr.Jit LBS)."""

    scene: object
    params: object                 # mi.traverse(scene)
    resolution: int
    forward: object = None         # a C++ integrator for plain renders (no AD): path, max_depth 1
    pose_key: object = None        # what pose() was last called for (callers may skip re-posing)

    def pose(self, flame: dict) -> None:
        """Set the FLAME parameters (GaussianAvatars keys, no leading axis) and re-pose."""
        import mitsuba as mi

        for key, name in FLAME_POSE_KEYS.items():
            if key in flame:
                k = f"head.{name}"
                n = len(self.params[k])
                v = np.zeros(n, np.float32)
                src = np.asarray(flame[key], np.float32).ravel()[:n]
                v[:len(src)] = src
                self.params[k] = mi.Float(v)
        self.params.update()

    def set_texture(self, texture) -> None:
        """``texture`` ``[R, R, 3]`` linear radiance (NumPy or ``mi.TensorXf``)."""
        import mitsuba as mi

        self.params[TEXTURE_KEY] = texture if isinstance(texture, mi.TensorXf) else mi.TensorXf(
            np.asarray(texture, np.float32))
        self.params.update()


def build_proxy(resolution: int, *, model: str = "bundled", n_shape: int = -1, n_expr: int = -1,
                flame_file: str | None = None) -> HeadProxy:
    """The proxy scene with a grey ``resolution``² texture; ``flame_file`` (a capture's FLAME
    ``.npz``) gives its static offset; ``n_shape`` / ``n_expr`` the components the capture uses."""
    import mitsuba as mi

    tex = np.full((resolution, resolution, 3), 0.5, np.float32)
    head = {"type": "flame", "id": "head", "model": model, "n_shape": n_shape, "n_expr": n_expr,
            "bsdf": {"type": "diffuse", "reflectance": 0.0},
            "emitter": {"type": "area", "radiance": {"type": "bitmap", "bitmap": mi.Bitmap(tex),
                                                     "raw": True, "filter_type": "bilinear"}}}
    if flame_file:
        head["params"] = str(flame_file)
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "prb", "max_depth": 1},
                          "head": head})
    forward = mi.load_dict({"type": "path", "max_depth": 1})
    return HeadProxy(scene, mi.traverse(scene), resolution, forward)


def pixel_positions(width: int, height: int, k: int):
    """Film positions in [0, 1]² of k x k stratified rays per pixel, pixel-major."""
    import drjit as dr
    import mitsuba as mi

    idx = dr.arange(mi.UInt32, width * height * k * k)
    pix, sub = idx // (k * k), idx % (k * k)
    return mi.Point2f((mi.Float(pix % width) + (mi.Float(sub % k) + 0.5) / k) / width,
                      (mi.Float(pix // width) + (mi.Float(sub // k) + 0.5) / k) / height)


def cast(proxy: HeadProxy, camera, k: int = 1):
    """Ray cast k x k rays per pixel: ``(hit [H·W·k²] bool, uv [H·W·k², 2])`` (Mitsuba texcoords,
    row 0 of the texture at uv.y = 0)."""
    import drjit as dr
    import mitsuba as mi

    from ..data.cameras import camera_to_sensor

    sensor = camera_to_sensor(camera, spp=1)
    ray, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5), pixel_positions(camera.width,
                                                                              camera.height, k),
                               mi.Point2f(0.5, 0.5))
    si = proxy.scene.ray_intersect(ray)
    hit = np.array(si.is_valid())
    uv = np.stack([np.array(si.uv.x), np.array(si.uv.y)], -1)
    uv[~hit] = 0.0
    dr.eval()
    return hit, uv


def coverage(proxy: HeadProxy, camera, k: int = 4) -> np.ndarray:
    """Fraction of each pixel ``[H, W]`` the head covers (k x k stratified rays)."""
    hit, _ = cast(proxy, camera, k)
    return hit.reshape(camera.height, camera.width, k * k).mean(-1).astype(np.float32)


def render(proxy: HeadProxy, camera, spp: int = 16, seed: int = 0) -> np.ndarray:
    """The proxy's linear RGB ``[H, W, 3]`` on black (box filter, as the capture's images)."""
    import mitsuba as mi

    from ..data.cameras import camera_to_sensor

    sensor = camera_to_sensor(camera, spp=spp, sampler="ldsampler" if _pow4(spp) else "independent")
    return np.array(mi.render(proxy.scene, sensor=sensor, spp=spp, seed=seed,
                              integrator=proxy.forward))[..., :3]


def _pow4(n: int) -> bool:
    while n > 1 and n % 4 == 0:
        n //= 4
    return n == 1
