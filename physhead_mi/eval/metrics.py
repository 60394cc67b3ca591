"""Image error metrics used to judge renders against references (NumPy, float64).

``rmse``, ``psnr`` and ``ssim`` take images ``[H, W]`` or ``[H, W, C]`` and an optional mask
``[H, W]`` of per-pixel weights in [0, 1] (e.g. a coverage mask): the error is then the weighted
mean over pixels. Unmasked PSNR is scikit-image's ``peak_signal_noise_ratio``; SSIM is
scikit-image's ``structural_similarity`` with the Gaussian window of Wang et al. (σ = 1.5,
population covariance: the settings the differentiable loss ``physhead_mi.optim.losses.ssim``
matches), and masked SSIM the mask-weighted mean of its SSIM map.
"""

from __future__ import annotations

import numpy as np


def _pair(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("images contain NaN/inf")
    return a, b


def mse(a, b, mask=None) -> float:
    a, b = _pair(a, b)
    err = (a - b) ** 2
    if err.ndim == 3:
        err = err.mean(-1)
    if mask is None:
        return float(err.mean())
    w = np.asarray(mask, np.float64)
    if w.shape != err.shape:
        raise ValueError(f"mask shape {w.shape} does not match the image {err.shape}")
    if w.sum() <= 0:
        raise ValueError("mask is empty: no pixel to compare")
    return float((w * err).sum() / w.sum())


def rmse(a, b, mask=None) -> float:
    """Root-mean-square error (over pixels and channels; mask-weighted over pixels)."""
    return float(np.sqrt(mse(a, b, mask)))


def psnr(a, b, data_range: float = 1.0, mask=None) -> float:
    """Peak signal-to-noise ratio in dB for values in ``[0, data_range]`` (inf when identical)."""
    if mask is None:
        from skimage.metrics import peak_signal_noise_ratio

        a, b = _pair(a, b)
        with np.errstate(divide="ignore"):
            return float(peak_signal_noise_ratio(a, b, data_range=data_range))
    m = mse(a, b, mask)
    return float("inf") if m == 0 else float(10.0 * np.log10(data_range ** 2 / m))


def ssim(a, b, data_range: float = 1.0, mask=None) -> float:
    """Structural similarity (scikit-image, Gaussian window σ = 1.5, ``use_sample_covariance=
    False``), mean over channels. Unmasked: scikit-image's scalar (the map's mean away from a
    5-px border). Masked: the mask-weighted mean of the full SSIM map (border included)."""
    from skimage.metrics import structural_similarity

    a, b = _pair(a, b)
    kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
              data_range=data_range, channel_axis=-1 if a.ndim == 3 else None)
    if mask is None:
        return float(structural_similarity(a, b, **kw))
    _, smap = structural_similarity(a, b, full=True, **kw)
    if smap.ndim == 3:
        smap = smap.mean(-1)
    w = np.asarray(mask, np.float64)
    if w.shape != smap.shape:
        raise ValueError(f"mask shape {w.shape} does not match the image {smap.shape}")
    if w.sum() <= 0:
        raise ValueError("mask is empty: no pixel to compare")
    return float((w * smap).sum() / w.sum())


def flip_available() -> bool:
    """Whether NVIDIA ꟻLIP (``flip-evaluator``, the optional extra ``flip``) is installed."""
    import importlib.util

    return importlib.util.find_spec("flip_evaluator") is not None


def flip(a, b, mask=None) -> float:
    """Mean LDR-ꟻLIP error (0 = identical, 1 = most different) of sRGB images ``[H, W, 3]`` in
    [0, 1]; ``a`` the test image, ``b`` the reference (``flip_evaluator.evaluate(reference, test,
    "LDR")``); masked: the mask-weighted mean of its error map. Needs the extra ``flip``."""
    if not flip_available():
        raise ImportError("ꟻLIP needs flip-evaluator: pip install 'physhead-mi[flip]'")
    import flip_evaluator

    a, b = _pair(a, b)
    emap, mean, _ = flip_evaluator.evaluate(np.ascontiguousarray(b, np.float32),
                                            np.ascontiguousarray(a, np.float32), "LDR",
                                            applyMagma=False)   # the error map, not its colours
    if mask is None:
        return float(mean)
    emap = np.asarray(emap, np.float64).reshape(a.shape[:2])
    w = np.asarray(mask, np.float64)
    if w.shape != emap.shape or w.sum() <= 0:
        raise ValueError(f"mask {w.shape} must match the image {emap.shape} and not be empty")
    return float((w * emap).sum() / w.sum())


def lpips_status() -> str:
    """``"available"`` when ``lpips`` and its AlexNet weights are installed locally, else why not
    (LPIPS is never downloaded at run time: its weights cannot be fetched here)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("lpips")
    if spec is None:
        return "not computed: the lpips package is not installed"
    weights = Path(spec.origin).parent / "weights" / "v0.1" / "alex.pth"
    torch_hub = Path.home() / ".cache" / "torch" / "hub" / "checkpoints"
    if not weights.is_file() or not any(torch_hub.glob("alexnet-*.pth")):
        return "not computed: lpips is installed but its weights are not present locally"
    return "available"


def lpips(a, b) -> float:
    """LPIPS (AlexNet) of sRGB images ``[H, W, 3]`` in [0, 1]; only when :func:`lpips_status` is
    ``"available"`` (raises otherwise)."""
    status = lpips_status()
    if status != "available":
        raise ImportError(f"LPIPS {status}")
    import lpips as _lpips
    import torch

    net = _lpips.LPIPS(net="alex", verbose=False)
    t = [torch.from_numpy(np.asarray(x, np.float32)).permute(2, 0, 1)[None] * 2 - 1 for x in (a, b)]
    with torch.no_grad():
        return float(net(*t).item())
