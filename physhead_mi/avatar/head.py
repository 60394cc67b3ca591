"""The head layer of an avatar: FLAME-bound Gaussians (GaussianAvatars).

A :class:`HeadLayer` holds a FLAME model and a :class:`~physhead_mi.gaussians.binding.TriangleBinding`
whose local parameters are the fitted ones (``physhead_mi.optim.head_stage`` fits them). For a
frame's FLAME parameters it poses the mesh (Dr.Jit LBS) and binds the Gaussians to it
(:meth:`HeadLayer.gaussians`), differentiably in the local parameters; ``binding.npz`` and a
standard 3DGS ``point_cloud.ply`` are its files in ``AVATAR/head/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..flame.model import FlameModel
from ..flame.params import FlameParams
from ..gaussians.binding import (TriangleBinding, binding_table, bound_gaussians,
                                 bound_gaussians_numpy, init_per_triangle, triangle_frames_numpy)

# the fitted fields of a TriangleBinding, in optimiser-group order
PARAMETERS = ("local_means", "log_scales", "local_quats", "opacity_logits", "sh")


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
