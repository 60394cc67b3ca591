"""The ground-truth subject: a FLAME-compatible head (mesh + UVs + regions) and its hair.

:func:`load_head` gives the bundled procedural head (or a FLAME file the user names) with the
posing functions of :mod:`physhead_mi.flame` where they exist. :func:`head_mesh` turns posed
vertices into a Mitsuba mesh (a vertex per distinct position/UV corner, so UV seams stay sharp);
:func:`update_head_mesh` moves it for the next frame. Hair is any ``[m, n, 3]`` strand array
drawn as a ``linearcurve`` (:func:`hair_curves`), moved with :func:`update_hair_curves`.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .texture import mitsuba_texcoords

FACE_REGIONS = ("face", "lips", "nose", "brows", "eyelids", "eye_left", "eye_right", "eyes")


@dataclass
class HeadAsset:
    """A head in FLAME's frame (metres, y up, face along +z)."""

    v_rest: np.ndarray          # [V, 3] template vertices
    faces: np.ndarray           # [F, 3] int
    tex_uv: np.ndarray          # [V_uv, 2] Mitsuba texcoords (t = 1 - v)
    f_uv: np.ndarray            # [F, 3] int, triangles in tex_uv
    regions: dict               # name -> [V] bool
    model: object = None        # the physhead_mi.flame.FlameModel it came from
    name: str = "bundled"
    n_shape: int = 0
    n_expr: int = 0

    def face_triangles(self) -> np.ndarray:
        """``[F]`` bool: triangles of the semantic face (the face mask's region)."""
        from .texture import triangle_regions

        masks = {k: self.regions[k] for k in FACE_REGIONS if k in self.regions}
        tri = triangle_regions(self.faces, masks)
        return np.any(np.stack(list(tri.values())), 0) if tri else np.zeros(len(self.faces), bool)

    def texture_regions(self) -> dict:
        r = dict(self.regions)
        if "eyes" not in r and "eye_left" in r and "eye_right" in r:
            r["eyes"] = r["eye_left"] | r["eye_right"]
        return r

    def flame_params(self, params: dict):
        """A :class:`~physhead_mi.flame.FlameParams` from a dict of GaussianAvatars keys."""
        from ..flame import FlameParams

        names = {f.name for f in dataclasses.fields(FlameParams)}
        return FlameParams(**{k: np.asarray(v, dtype=np.float64) for k, v in params.items()
                              if k in names})

    def posed_vertices(self, params: dict) -> np.ndarray:
        """``[V, 3]`` float64 vertices for FLAME parameters (GaussianAvatars keys), NumPy LBS."""
        from ..flame import flame_vertices_numpy

        return np.asarray(flame_vertices_numpy(self.model, self.flame_params(params)), np.float64)

    def head_transform(self, params: dict) -> tuple[np.ndarray, np.ndarray]:
        """Rigid skull motion ``(R [3, 3], t [3])``, ``x -> R x + t``: what the hair roots follow."""
        from ..flame import head_transform

        R, t = head_transform(self.model, self.flame_params(params))
        return np.asarray(R, np.float64), np.asarray(t, np.float64)


def load_head(filename: str | None = None, n_shape: int = 20, n_expr: int = 10) -> HeadAsset:
    """The bundled head (``filename=None``) or a FLAME ``.pkl``/``.npz``, via ``flame.load_flame``."""
    from ..flame import load_flame

    model = load_flame(filename, n_shape=n_shape, n_expr=n_expr)
    regions = dict(model.regions or {})
    for key in ("scalp", "face"):
        mask = getattr(model, f"{key}_mask", None)
        if key not in regions and mask is not None:
            regions[key] = np.asarray(mask, bool)
    if model.uv is None or model.f_uv is None:
        raise ValueError(f"FLAME model {filename}: has no UV layout (uv / f_uv); the capture needs "
                         f"one for its skin texture")
    if "scalp" not in regions:
        raise ValueError(f"FLAME model {filename}: has no scalp region (hair roots)")
    return HeadAsset(np.asarray(model.v_template, np.float64), np.asarray(model.f, np.int64),
                     mitsuba_texcoords(model.uv), np.asarray(model.f_uv, np.int64), regions, model,
                     model.name, model.n_shape, model.n_expr)


# ---- Mitsuba mesh -------------------------------------------------------------------------

@dataclass
class CornerSplit:
    """Mesh vertices = distinct (position, UV) corner pairs; ``vertex_of[k]`` its FLAME vertex."""

    vertex_of: np.ndarray   # [Vm] index into FLAME vertices
    uv_of: np.ndarray       # [Vm] index into tex_uv
    faces: np.ndarray       # [F, 3] into the mesh vertices


def split_corners(faces: np.ndarray, f_uv: np.ndarray) -> CornerSplit:
    pairs = np.stack([faces.ravel(), f_uv.ravel()], -1)
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    return CornerSplit(uniq[:, 0], uniq[:, 1], inv.reshape(faces.shape).astype(np.uint32))


def vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals ``[V, 3]`` (as Mitsuba's), summed in a fixed order.

    Mitsuba's own ``recompute_vertex_normals`` sums with parallel atomics, so normals (and the
    renders) change in the last bits each time a scene is built; this keeps captures bit-exact.
    """
    v = np.asarray(v, np.float64)
    p = v[faces]                                                    # [F, 3, 3]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    out = np.zeros_like(v)
    for k in range(3):
        e1 = p[:, (k + 1) % 3] - p[:, k]
        e2 = p[:, (k + 2) % 3] - p[:, k]
        cos = (e1 * e2).sum(1) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-30)
        np.add.at(out, faces[:, k], n * np.arccos(np.clip(cos, -1.0, 1.0))[:, None])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)


def head_mesh(head: HeadAsset, vertices: np.ndarray, bsdf: dict, shape_id: str = "head"):
    """A Mitsuba mesh of ``head`` at ``vertices`` ``[V, 3]`` with ``bsdf`` (a load_dict entry)."""
    split = split_corners(head.faces, head.f_uv)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh(shape_id, len(split.vertex_of), len(split.faces), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32)[split.vertex_of].ravel())
    params["vertex_texcoords"] = mi.Float(np.asarray(head.tex_uv, np.float32)[split.uv_of].ravel())
    params["faces"] = mi.UInt32(split.faces.ravel())
    params["vertex_normals"] = mi.Float(vertex_normals(vertices, head.faces).astype(np.float32)
                                        [split.vertex_of].ravel())
    params.update()
    return mesh


def update_head_mesh(params, key_prefix: str, split: CornerSplit, vertices: np.ndarray,
                     faces: np.ndarray) -> None:
    """Move the mesh ``<key_prefix>`` in scene ``params`` to new FLAME ``vertices`` ``[V, 3]``
    (``faces [F, 3]`` the FLAME triangles, for the normals)."""
    params[f"{key_prefix}.vertex_positions"] = mi.Float(np.asarray(vertices, np.float32)[split.vertex_of].ravel())
    # given with the positions, Mitsuba keeps them instead of recomputing (non-deterministically)
    params[f"{key_prefix}.vertex_normals"] = mi.Float(
        vertex_normals(vertices, faces).astype(np.float32)[split.vertex_of].ravel())


# ---- hair curves ---------------------------------------------------------------------------

def write_curve_file(path, strands: np.ndarray, radius) -> str:
    """The ``linearcurve`` file of ``strands`` ``[m, n, 3]`` (``hair.curves.write_curve_file``)."""
    from ..hair.curves import write_curve_file as _write

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    return str(_write(path, np.asarray(strands, dtype=np.float64), radius))


def hair_curves(strands: np.ndarray, radius: float, bsdf: dict, path: str) -> dict:
    """``mi.load_dict`` entry of a ``linearcurve`` shape for ``strands`` ``[m, n, 3]``."""
    write_curve_file(path, strands, radius)
    return {"type": "linearcurve", "filename": str(path), "bsdf": bsdf}


def update_hair_curves(params, key_prefix: str, strands: np.ndarray, radius: float) -> None:
    """Move the curves ``<key_prefix>`` in scene ``params`` to ``strands`` ``[m, n, 3]``."""
    s = np.asarray(strands, np.float32)
    cp = np.concatenate([s, np.full(s.shape[:2] + (1,), radius, np.float32)], -1)
    params[f"{key_prefix}.control_points"] = mi.Float(cp.ravel())
