"""What the head layer's fit needs beyond the model (:class:`physhead_mi.avatar.head.HeadLayer`).

The regularisers are GaussianAvatars', in triangle-local units:

- position  ``λ_pos · mean_i ReLU(|μ_local,i| − τ_pos)``       (λ_pos 1e-2, τ_pos 1.0)
- scale     ``λ_scale · mean_{i,a} ReLU(exp(s_i,a) − τ_scale)`` (λ_scale 1.0, τ_scale 0.6)

Densification needs a screen-space gradient: a ray tracer has no projected means, so
:func:`image_plane_gradient` turns the gradient of the loss with respect to each world mean into
the gradient with respect to its image position, in pixels (the equivalent of 3DGS's view-space
positional gradient).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..gaussians.binding import TriangleBinding


@dataclass
class HeadRegularizers:
    """GaussianAvatars' regulariser weights and thresholds (triangle-local units)."""

    lambda_pos: float = 1e-2
    tau_pos: float = 1.0
    lambda_scale: float = 1.0
    tau_scale: float = 0.6


def position_regularizer(local_means, tau: float):
    """``mean_i ReLU(|μ_i| − τ)`` over ``local_means`` ``mi.TensorXf [N, 3]``: a Gaussian that
    drifts further than ``τ`` triangle sizes from its triangle's centroid is pulled back."""
    import drjit as dr
    import mitsuba as mi

    n = local_means.shape[0]
    mu = dr.unravel(mi.Vector3f, local_means.array)
    return dr.sum(dr.maximum(dr.norm(mu) - tau, 0.0)) / n


def scale_regularizer(log_scales, tau: float):
    """``mean_{i,a} ReLU(exp(s_ia) − τ)`` over ``log_scales`` ``mi.TensorXf [N, 3]``."""
    import drjit as dr

    s = log_scales.array
    return dr.sum(dr.maximum(dr.exp(s) - tau, 0.0)) / dr.width(s)


def regularizer(binding: TriangleBinding, weights: HeadRegularizers):
    """The weighted sum of both regularisers (a ``mi.Float`` of width 1)."""
    return (weights.lambda_pos * position_regularizer(binding.local_means, weights.tau_pos)
            + weights.lambda_scale * scale_regularizer(binding.log_scales, weights.tau_scale))


def image_plane_gradient(grad_means: np.ndarray, means: np.ndarray, c2w: np.ndarray,
                         fx: float, fy: float) -> np.ndarray:
    """Norm of ∂L/∂(u, v) per Gaussian, in loss per pixel.

    ``grad_means [N, 3]`` = ∂L/∂μ (world), ``means [N, 3]`` world metres, ``c2w [4, 4]`` OpenCV
    camera-to-world (x right, y down, z forward), ``fx``, ``fy`` pixels. Moving a mean at depth z
    by one pixel along u moves it by z/fx metres along the camera's x axis, so
    ∂L/∂u = (z/fx)·∂L/∂x_cam at fixed depth (and likewise v). The component along the optical
    axis is dropped: exact on the axis, an approximation off it (3DGS's 2-D mean gradient has no
    depth component either).
    """
    R, t = c2w[:3, :3], c2w[:3, 3]
    g_cam = grad_means @ R                    # Rᵀ g, per row
    z = (means - t) @ R[:, 2]
    return np.hypot(g_cam[:, 0] * z / fx, g_cam[:, 1] * z / fy)


# ---------------------------------------------------------------- densification

@dataclass
class DensifyConfig:
    """GaussianAvatars' densification, in our units.

    ``grad_threshold``: mean image-plane gradient (loss per pixel, :func:`image_plane_gradient`)
    above which a Gaussian is densified; ``percent_dense``: a Gaussian whose largest world scale
    is above ``percent_dense · extent`` (metres) is split, below it cloned; ``min_opacity``:
    pruned below it; ``max_world_size``: pruned above ``max_world_size · extent``.
    """

    grad_threshold: float = 2e-4
    percent_dense: float = 0.01
    min_opacity: float = 0.005
    max_world_size: float = 0.1
    n_split: int = 2


def densify_and_prune(binding: TriangleBinding, grad_mean: np.ndarray, world_scales: np.ndarray,
                      extent: float, n_faces: int, config: DensifyConfig, seed: int = 0):
    """One densify-and-prune round: clone small, split large, prune faint or huge Gaussians.

    ``grad_mean [N]``: the image-plane gradient averaged over the views that saw each Gaussian;
    ``world_scales [N, 3]`` metres; ``extent`` the scene's radius in metres. Every triangle keeps
    at least one Gaussian (:func:`~physhead_mi.gaussians.binding.prune`). Returns
    ``(binding, source)``: per new Gaussian the index of the one it came from, to carry the
    optimiser's moments (``source`` composes clone → split → prune).
    """
    from ..gaussians.binding import densify_clone, densify_split, prune

    big = world_scales.max(axis=1) > config.percent_dense * extent
    hot = np.asarray(grad_mean) >= config.grad_threshold
    b, src = densify_clone(binding, hot & ~big)
    split_mask = np.zeros(b.count, bool)
    split_mask[: binding.count] = hot & big
    b, src2 = densify_split(b, split_mask, n_split=config.n_split, seed=seed)
    src = src[src2]
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(b.opacity_logits)))
    scales = world_scales[src] * np.where(split_mask[src2], 1.0 / (0.8 * config.n_split), 1.0)[:, None]
    dead = (opacity < config.min_opacity) | (scales.max(axis=1) > config.max_world_size * extent)
    b, src3 = prune(b, dead, n_faces)
    return b, src[src3]
