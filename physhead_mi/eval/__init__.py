"""physhead_mi.eval: metrics (see :mod:`.metrics`)."""

from .metrics import mse, psnr, rmse, ssim

__all__ = ["mse", "psnr", "rmse", "ssim"]
