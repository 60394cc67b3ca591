"""physhead_mi.eval: metrics (:mod:`.metrics`), strand error (:mod:`.strands`), the evaluation
scene (:mod:`.config`), the rows (:mod:`.rows`), the animation-error sweep (:mod:`.animation`)
and the report (:mod:`.report`)."""

from .metrics import flip, flip_available, lpips_status, mse, psnr, rmse, ssim

__all__ = ["flip", "flip_available", "lpips_status", "mse", "psnr", "rmse", "ssim"]
