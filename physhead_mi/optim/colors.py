"""Fitting stage ``colors``: the SH DC colours of fixed Gaussians, fitted to a capture.

The geometry (means, scales, rotations), the opacities and any higher SH bands come from a 3DGS
``.ply`` (``<model><string name="gaussians">``) and stay fixed; only the DC coefficients
``sh_dc [N, 3]`` (group ``features``) are optimised. It is the smallest real stage of the
fitting loop, and the pattern the head and hair stages follow: a scene dict with the project's
``gaussians`` shape and the ``gaussian_splat`` integrator, parameters through ``mi.traverse``,
one render function (:meth:`Stage.render`) that is the only place the renderer is called.

:func:`write_gaussian_capture` makes a known-answer capture for it: views of Gaussians with
known colours rendered by the same renderer, written in the capture layout (8-bit sRGB PNG images as the capture generator writes them,
alpha as the fg mask), so a fit can be checked against the colours that made the images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from ..data.cameras import Camera, camera_to_sensor
from ..data.dataset import Capture, FrameRecord, write_capture_index
from ..gaussians.gaussian_set import GaussianSet
from ..gaussians.ply import read_gaussians_ply, write_gaussians_ply
from ..gaussians.sh import SH_C0, rgb_to_sh_dc
from ..gaussians.shape import make_gaussian_shape
from ..io.images import write_image
from ..xmlsyntax import meta
from .config import FitConfig, FitSceneError
from .groups import Schedule

SHAPE_ID = "fit"


@dataclass
class ColorsConfig:
    """``<model>`` keys of ``<fit type="colors">``."""
    gaussians: str = field(default="", metadata=meta("3DGS .ply: fixed geometry, opacity, higher SH"))
    init_rgb: float = field(default=0.5, metadata=meta("initial grey of every Gaussian (-1: the .ply's)", -1.0, 1.0))
    srgb: bool = field(default=False, metadata=meta("SH colours are sRGB (3DGS output)"))
    extent: float = field(default=3.0, metadata=meta("truncation radius, standard deviations", 1.0, 10.0))
    footprint_filter: bool = field(default=False, metadata=meta("pixel-footprint filter"))
    background: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0),
                                                   metadata=meta("linear RGB behind the Gaussians"))


class Stage:
    """The ``colors`` stage (see the module docstring and :mod:`physhead_mi.optim.loop`)."""

    Config = ColorsConfig

    @classmethod
    def default_groups(cls) -> dict[str, Schedule]:
        return {"features": Schedule(lr=0.1, lr_final=0.01)}

    def __init__(self, cfg: FitConfig, capture: Capture):
        m: ColorsConfig = cfg.model
        if not m.gaussians:
            raise FitSceneError(f"{cfg.scene_file or 'scene'}: <fit type='colors'> needs "
                                f"<model><string name='gaussians' value='FILE.ply'/> "
                                f"(e.g. -D gaussians=FILE.ply)")
        self.cfg, self.gaussians = m, read_gaussians_ply(m.gaussians)
        g = self.gaussians
        self.n, self.k = g.count, g.sh.shape[1]
        self.scene = mi.load_dict({"type": "scene", SHAPE_ID: make_gaussian_shape(
            SHAPE_ID, g, srgb=m.srgb, extent=m.extent, footprint_filter=m.footprint_filter)})
        self.integrator = mi.load_dict({"type": "gaussian_splat",
                                        "background": mi.ScalarColor3f(*m.background)})
        self.params = mi.traverse(self.scene)
        self.key = f"{SHAPE_ID}.sh_coeffs"
        flat = np.asarray(g.sh, np.float32).reshape(-1)
        self._rest = mi.Float(flat)                             # higher bands, fixed
        pos = np.arange(flat.size)
        is_dc = (pos // 3) % self.k == 0                        # coefficient 0 of a Gaussian
        self._is_dc = mi.Bool(is_dc)
        self._dc_index = mi.UInt32(((pos // (3 * self.k)) * 3 + pos % 3).astype(np.uint32))
        self._sensors: dict[str, mi.Sensor] = {}

    def variables(self):
        dc = np.asarray(self.gaussians.sh[:, 0], np.float32)
        if self.cfg.init_rgb >= 0:
            dc = np.full_like(dc, rgb_to_sh_dc(self.cfg.init_rgb))
        return {"sh_dc": mi.TensorXf(dc)}, {"sh_dc": "features"}

    def sensor(self, view):
        if view.name not in self._sensors:
            self._sensors[view.name] = camera_to_sensor(view.camera, spp=1)
        return self._sensors[view.name]

    def render(self, opt, view, spp: int, seed: int):
        """The image ``[H, W, 3]`` of ``view`` with the current colours (the one render call)."""
        dc = opt["sh_dc"].array
        sh = dc if self.k == 1 else dr.select(self._is_dc, dr.gather(mi.Float, dc, self._dc_index),
                                              self._rest)
        self.params[self.key] = sh
        self.params.update()
        return mi.render(self.scene, self.params, sensor=self.sensor(view),
                         integrator=self.integrator, spp=spp, seed=seed)

    def colors(self, opt) -> np.ndarray:
        """The fitted DC colours ``0.5 + SH_C0 · dc`` ``[N, 3]`` (linear or sRGB as the shape)."""
        return 0.5 + SH_C0 * np.asarray(dr.detach(opt["sh_dc"]), np.float64)

    def write_result(self, opt, out_dir: Path) -> dict:
        g = self.gaussians.to_numpy()
        sh = np.array(g.sh)
        sh[:, 0] = np.asarray(dr.detach(opt["sh_dc"]))
        write_gaussians_ply(Path(out_dir) / "gaussians.ply",
                            GaussianSet(g.means, g.scales, g.quats, g.opacities, sh))
        np.savez(Path(out_dir) / "colors.npz", sh_dc=sh[:, 0], rgb=self.colors(opt))
        return {"gaussians": self.n}


# ---- a known-answer capture -------------------------------------------------------------------

def _write_mask(path: Path, m: np.ndarray) -> None:
    """8-bit linear coverage (as the capture generator writes masks; not sRGB-encoded)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(np.clip(m, 0, 1) * 255).astype(np.uint8))


def write_gaussian_capture(out_dir, gaussians: GaussianSet, splits: dict[str, list[Camera]], *,
                           spp: int = 16, seed: int = 0, background=(0.0, 0.0, 0.0),
                           srgb: bool = False) -> None:
    """Render ``gaussians`` through every camera of ``splits`` (``{"train": [...], "val": [...]}``)
    with ``gaussian_splat`` and write a capture folder (one timestep, camera index = position
    in the concatenated lists): ``images/00000_CC.png`` (sRGB 8-bit of the linear render), ``fg_masks/00000_CC.png``
    (the render's alpha), ``transforms_{split}.json``, ``manifest.json``."""
    out = Path(out_dir)
    scene = mi.load_dict({"type": "scene", "g": make_gaussian_shape("g", gaussians, srgb=srgb)})
    integ = mi.load_dict({"type": "gaussian_splat", "aovs": True,
                          "background": mi.ScalarColor3f(*background)})
    records, index = {}, 0
    for split, cams in splits.items():
        records[split] = []
        for cam in cams:
            img = np.asarray(mi.render(scene, sensor=camera_to_sensor(cam, spp=spp),
                                       integrator=integ, spp=spp, seed=seed + index))
            name = f"00000_{index:02d}"
            write_image(out / "images" / f"{name}.png", img[..., :3])
            _write_mask(out / "fg_masks" / f"{name}.png", img[..., 3])
            records[split].append(FrameRecord(
                split=split, index=len(records[split]), camera=cam, timestep_index=0,
                camera_index=index, image_path=out / "images" / f"{name}.png",
                fg_mask_path=out / "fg_masks" / f"{name}.png"))
            index += 1
    write_capture_index(out, records, {"generator": "physhead_mi.optim.colors.write_gaussian_capture",
                                       "spp": spp, "gaussians": gaussians.count})
