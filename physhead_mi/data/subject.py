"""The ground-truth subject: a FLAME-compatible head (mesh + UVs + regions) and its hair.

:func:`load_head` gives the bundled procedural head (or a FLAME file the user names) with the
posing functions of :mod:`physhead_mi.flame` where they exist. :func:`head_mesh` turns posed
vertices into a Mitsuba mesh (a vertex per distinct position/UV corner, so UV seams stay sharp);
:func:`update_head_mesh` moves it for the next frame. Hair is any ``[m, n, 3]`` strand array
drawn as a ``linearcurve`` (:func:`hair_curves`), moved with :func:`update_hair_curves`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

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
    model: object = None        # physhead_mi.flame FlameModel where available
    name: str = "bundled"
    n_shape: int = 0
    n_expr: int = 0
    notes: list = field(default_factory=list)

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

    def posed_vertices(self, params: dict) -> np.ndarray:
        """``[V, 3]`` float64 vertices for FLAME parameters (GaussianAvatars keys)."""
        try:
            from ..flame.lbs_reference import flame_vertices_numpy
            from ..flame.params import FlameParams
        except ImportError:
            return _rigid_pose(self.v_rest, params)
        return np.asarray(flame_vertices_numpy(self.model, _flame_params(FlameParams, params, self)),
                          dtype=np.float64)


def _flame_params(cls, params: dict, head: HeadAsset):
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: np.asarray(v, dtype=np.float64) for k, v in params.items() if k in names})


def _axis_angle(r) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(r, dtype=np.float64)).as_matrix()


def _rigid_pose(v: np.ndarray, params: dict) -> np.ndarray:
    """Fallback without FLAME's LBS: global rotation x neck rotation about the origin + translation."""
    R = _axis_angle(params.get("rotation", np.zeros(3))) @ _axis_angle(params.get("neck_pose", np.zeros(3)))
    return v @ R.T + np.asarray(params.get("translation", np.zeros(3)))


def load_head(filename: str | None = None, n_shape: int = 20, n_expr: int = 10) -> HeadAsset:
    """The bundled head (``filename=None``) or a FLAME ``.pkl``/``.npz`` through ``load_flame``."""
    try:
        from ..flame import load_flame
    except ImportError:
        load_flame = None
    if load_flame is not None:
        model = load_flame(filename, n_shape=n_shape, n_expr=n_expr)
        regions = dict(getattr(model, "regions", None) or {})
        for key, attr in (("scalp", "scalp_mask"), ("face", "face_mask")):
            if key not in regions and getattr(model, attr, None) is not None:
                regions[key] = np.asarray(getattr(model, attr), bool)
        if getattr(model, "uv", None) is None:
            raise ValueError(f"FLAME model {filename}: has no UV layout (uv / f_uv); the capture "
                             f"needs one for its skin texture")
        return HeadAsset(np.asarray(model.v_template, np.float64), np.asarray(model.f, np.int64),
                         mitsuba_texcoords(model.uv), np.asarray(model.f_uv, np.int64), regions,
                         model, getattr(model, "name", filename or "bundled"),
                         model.n_shape, model.n_expr)
    if filename is not None:
        raise ValueError(f"cannot read FLAME file {filename}: physhead_mi.flame.load_flame is "
                         f"not available in this checkout")
    from ..flame.procedural import bundled_arrays

    a = bundled_arrays()
    return HeadAsset(np.asarray(a["v_template"], np.float64), np.asarray(a["f"], np.int64),
                     mitsuba_texcoords(a["uv"]), np.asarray(a["f_uv"], np.int64), dict(a["regions"]),
                     None, "bundled", 0, 0,
                     ["FLAME LBS not available: rigid head motion (rotation, neck, translation) only"])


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


def head_mesh(head: HeadAsset, vertices: np.ndarray, bsdf: dict, shape_id: str = "head"):
    """A Mitsuba mesh of ``head`` at ``vertices`` ``[V, 3]`` with ``bsdf`` (a load_dict entry)."""
    import mitsuba as mi

    split = split_corners(head.faces, head.f_uv)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh(shape_id, len(split.vertex_of), len(split.faces), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32)[split.vertex_of].ravel())
    params["vertex_texcoords"] = mi.Float(np.asarray(head.tex_uv, np.float32)[split.uv_of].ravel())
    params["faces"] = mi.UInt32(split.faces.ravel())
    params.update()
    mesh.recompute_vertex_normals()
    return mesh


def update_head_mesh(params, key_prefix: str, split: CornerSplit, vertices: np.ndarray) -> None:
    """Move the mesh ``<key_prefix>`` in scene ``params`` to new FLAME ``vertices`` ``[V, 3]``."""
    import mitsuba as mi

    params[f"{key_prefix}.vertex_positions"] = mi.Float(np.asarray(vertices, np.float32)[split.vertex_of].ravel())


# ---- hair curves ---------------------------------------------------------------------------

def write_curve_file(path, strands: np.ndarray, radius) -> str:
    """``x y z r`` per point, a blank line between strands (Mitsuba's ``linearcurve`` file)."""
    try:
        from ..hair.curves import write_curve_file as _theirs
    except ImportError:
        _theirs = None
    if _theirs is not None:
        _theirs(path, strands, radius)
        return str(path)
    strands = np.asarray(strands, dtype=np.float64)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), strands.shape[:2])
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        for s, rs in zip(strands, r):
            fh.write("\n".join(f"{p[0]:.7g} {p[1]:.7g} {p[2]:.7g} {q:.7g}" for p, q in zip(s, rs)))
            fh.write("\n\n")
    return str(path)


def hair_curves(strands: np.ndarray, radius: float, bsdf: dict, path: str) -> dict:
    """``mi.load_dict`` entry of a ``linearcurve`` shape for ``strands`` ``[m, n, 3]``."""
    write_curve_file(path, strands, radius)
    return {"type": "linearcurve", "filename": str(path), "bsdf": bsdf}


def update_hair_curves(params, key_prefix: str, strands: np.ndarray, radius: float) -> None:
    """Move the curves ``<key_prefix>`` in scene ``params`` to ``strands`` ``[m, n, 3]``."""
    import mitsuba as mi

    s = np.asarray(strands, np.float32)
    cp = np.concatenate([s, np.full(s.shape[:2] + (1,), radius, np.float32)], -1)
    params[f"{key_prefix}.control_points"] = mi.Float(cp.ravel())
