"""The head layer's model: FLAME-bound Gaussians (GaussianAvatars) and what its fit needs.

A :class:`HeadLayer` holds a FLAME model and a :class:`~physhead_mi.gaussians.binding.TriangleBinding`
whose local parameters are the optimised ones. For a frame's FLAME parameters it poses the mesh
(Dr.Jit LBS) and binds the Gaussians to it (:meth:`HeadLayer.gaussians`), differentiably in the
local parameters. The regularisers are GaussianAvatars', in triangle-local units:

- position  ``λ_pos · mean_i ReLU(|μ_local,i| − τ_pos)``       (λ_pos 1e-2, τ_pos 1.0)
- scale     ``λ_scale · mean_{i,a} ReLU(exp(s_i,a) − τ_scale)`` (λ_scale 1.0, τ_scale 0.6)

Densification needs a screen-space gradient: a ray tracer has no projected means, so
:func:`image_plane_gradient` turns the gradient of the loss with respect to each world mean into
the gradient with respect to its image position, in pixels (the equivalent of 3DGS's view-space
positional gradient).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..flame.model import FlameModel
from ..flame.params import FlameParams
from ..gaussians.binding import (TriangleBinding, binding_table, bound_gaussians,
                                 bound_gaussians_numpy, init_per_triangle, triangle_frames_numpy)

# the optimised fields of a TriangleBinding, in optimiser-group order
PARAMETERS = ("local_means", "log_scales", "local_quats", "opacity_logits", "sh")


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


class HeadLayer:
    """FLAME-bound Gaussians: a FLAME model, its faces, and a binding being fitted.

    ``binding`` fields are NumPy until :meth:`to_drjit`; after that they are ``mi.TensorXf`` with
    gradients enabled by the caller (or the optimiser), and :meth:`gaussians` is differentiable.
    """

    def __init__(self, model: FlameModel, binding: TriangleBinding | None = None, *,
                 sh_degree: int = 3, opacity: float = 0.1, color=(0.5, 0.5, 0.5)):
        self.model = model
        self.faces = np.asarray(model.f, dtype=np.int64)
        self.binding = binding if binding is not None else init_per_triangle(
            len(self.faces), sh_degree=sh_degree, color=color, opacity=opacity)
        self._table = None

    @property
    def count(self) -> int:
        return self.binding.count

    def set_binding(self, binding: TriangleBinding) -> None:
        """A new binding (after densify / prune): the face table is rebuilt on next use."""
        self.binding, self._table = binding, None

    def vertices(self, params: FlameParams):
        """Posed FLAME vertices ``mi.TensorXf [V, 3]`` (detached from FLAME's parameters unless
        the caller made them differentiable)."""
        from ..flame.lbs import flame_vertices

        return flame_vertices(self.model, params)

    def gaussians(self, params: FlameParams, vertices=None):
        """World-space ``GaussianSet`` (``mi.TensorXf``) at a frame's FLAME parameters."""
        if self._table is None:
            self._table = binding_table(self.faces, self.binding)
        v = self.vertices(params) if vertices is None else vertices
        return bound_gaussians(self.binding, v, self.faces, table=self._table)

    def gaussians_numpy(self, vertices: np.ndarray):
        """The float64 reference of :meth:`gaussians` on given vertices ``[V, 3]``."""
        return bound_gaussians_numpy(self.binding, vertices, self.faces)

    def triangle_sizes(self, vertices: np.ndarray) -> np.ndarray:
        """k of every face ``[F]`` (metres) on ``vertices`` — the unit of the local parameters."""
        return triangle_frames_numpy(vertices, self.faces)[1]

    # ------------------------------------------------------------ files

    def save(self, path, *, flame_model: str = "bundled") -> Path:
        """``binding.npz``: the binding's arrays and the FLAME model reference (no pickles)."""
        from ..io.output import atomic_write

        b = self.binding.to_numpy()
        arrays = {name: np.asarray(getattr(b, name)) for name in ("face_index",) + PARAMETERS}
        with atomic_write(path, "wb") as f:
            np.savez(f, flame_model=np.array(flame_model), n_faces=np.array(len(self.faces)), **arrays)
        return Path(path)

    def write_ply(self, path, params: FlameParams | None = None) -> Path:
        """A standard 3DGS ``point_cloud.ply`` of the head posed at ``params`` (default: the
        canonical zero pose), for any splat viewer."""
        from ..flame.lbs_reference import flame_vertices_numpy
        from ..gaussians.ply import write_gaussians_ply

        v = flame_vertices_numpy(self.model, params or FlameParams())
        write_gaussians_ply(path, self.gaussians_numpy(v))
        return Path(path)

    @staticmethod
    def load_binding(path, n_faces: int) -> TriangleBinding:
        """Read ``binding.npz``; refuses a binding made for another mesh (face count, indices)."""
        from ..errors import PhysheadError

        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {name: np.array(z[name]) for name in ("face_index",) + PARAMETERS}
                saved_faces = int(z["n_faces"])
        except (OSError, KeyError, ValueError) as e:
            raise PhysheadError(f"{path}: not a head binding ({e})") from None
        fi = arrays["face_index"]
        if saved_faces != n_faces or fi.size and (fi.min() < 0 or fi.max() >= n_faces):
            raise PhysheadError(f"{path}: binding made for a mesh of {saved_faces} faces, "
                                f"this FLAME model has {n_faces}")
        return TriangleBinding(**arrays)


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
