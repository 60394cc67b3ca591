"""Image files: linear float EXR and 8-bit sRGB PNG, through ``mi.Bitmap``."""

from __future__ import annotations

import os

import mitsuba as mi
import numpy as np


def write_image(path: str | os.PathLike, image) -> str:
    """Write a linear RGB(A) image ``[H, W, C]`` as ``.exr`` (float) or ``.png``/``.jpg`` (sRGB 8-bit)."""
    path = str(path)
    ext = os.path.splitext(path)[1].lower()
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"refusing to write {path}: image has NaN/inf values")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    bmp = mi.Bitmap(arr)
    if ext == ".exr":
        bmp.write(path)
    elif ext in (".png", ".jpg", ".jpeg"):
        bmp.convert(mi.Bitmap.PixelFormat.RGB if arr.shape[-1] >= 3 else mi.Bitmap.PixelFormat.Y,
                    mi.Struct.Type.UInt8, srgb_gamma=True).write(path)
    else:
        raise ValueError(f"unsupported image extension {ext!r} for {path}; use .exr or .png")
    return path


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as linear float32 ``[H, W, C]`` (sRGB 8-bit files are linearised)."""
    bmp = mi.Bitmap(str(path))
    if bmp.component_format() != mi.Struct.Type.Float32 or bmp.srgb_gamma():
        bmp = bmp.convert(component_format=mi.Struct.Type.Float32, srgb_gamma=False)
    return np.array(bmp)
