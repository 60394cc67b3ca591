"""Hair removers behind one interface: ``remove(view) -> RemovedView(image, known)``.

``view`` carries the image (linear RGB), the hair and fg masks (coverage) and their files;
the result is the bald image and the pixels of it to trust (``known``, [0, 1]). Chosen in the
scene file (``<remover type="...">``):

- ``texture`` (default, no model): the image itself, trusted only on skin — fg minus the hair
  mask dilated — so the shared texture fit *is* the removal;
- ``oracle``: the capture's ground-truth bald frame (ablations and upper bounds only; refused on
  a capture without one);
- ``command``: an external program (:mod:`physhead_mi.bald.command`), trusted everywhere.

``edits_views`` says whether the remover edits views independently (then views are selected
for consistency before the texture fit, :mod:`physhead_mi.bald.selection`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .command import run_on_view
from .config import BaldConfig, BaldError


@dataclass
class ViewInput:
    name: str                      # TTTTT_CC (static/TTTTT_CC for the static capture)
    record: object                 # data.dataset.FrameRecord
    image: np.ndarray              # [H, W, 3] linear
    hair: np.ndarray               # [H, W] coverage
    fg: np.ndarray                 # [H, W] coverage
    hair_mask_file: str = ""


@dataclass
class RemovedView:
    image: np.ndarray              # [H, W, 3] linear, bald
    known: np.ndarray              # [H, W] in [0, 1]: pixels to fit


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """Binary dilation of ``mask > 0`` by a (2 px + 1)² square."""
    import cv2

    m = (np.asarray(mask) > 0).astype(np.uint8)
    return (cv2.dilate(m, np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0) if px > 0 else m > 0


class TextureRemover:
    name, edits_views = "texture", False

    def __init__(self, skin_dilate: int):
        self.skin_dilate = skin_dilate

    def remove(self, view: ViewInput) -> RemovedView:
        skin = (view.fg >= 0.999) & ~dilate(view.hair, self.skin_dilate)
        return RemovedView(view.image, skin.astype(np.float32))


class OracleRemover:
    name, edits_views = "oracle", True

    def remove(self, view: ViewInput) -> RemovedView:
        from ..data.dataset import read_rgb

        path = view.record.bald_file_path
        if path is None:
            raise BaldError(f"remover 'oracle': view {view.name} has no 'bald_file_path' (the "
                            f"capture has no ground-truth bald frames); use remover 'texture' or "
                            f"'command'")
        return RemovedView(read_rgb(path), np.ones(view.fg.shape, np.float32))


class CommandRemover:
    name, edits_views = "command", True

    def __init__(self, cfg):
        self.cfg = cfg

    def remove(self, view: ViewInput) -> RemovedView:
        import cv2

        r = view.record
        inputs = {"image": str(r.image_path), "hair_mask": view.hair_mask_file,
                  "fg_mask": str(r.fg_mask_path) if r.fg_mask_path else ""}
        inputs = {k: v for k, v in inputs.items() if v}
        img = run_on_view(self.cfg, view.name, inputs, (view.fg.shape[1], view.fg.shape[0]))
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
        scale = 65535.0 if img.dtype == np.uint16 else 255.0
        return RemovedView(srgb_to_linear(img.astype(np.float32) / scale),
                           np.ones(view.fg.shape, np.float32))


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def make_remover(cfg: BaldConfig):
    if cfg.remover == "texture":
        return TextureRemover(cfg.texture.skin_dilate)
    if cfg.remover == "oracle":
        return OracleRemover()
    if cfg.command is None:
        raise BaldError("remover 'command' needs its program: <remover type=\"command\"><string "
                        "name=\"arg\" value=\"...\"/>...</remover>")
    return CommandRemover(cfg.command)
