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
