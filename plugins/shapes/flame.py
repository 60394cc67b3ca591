"""The ``flame`` shape: a triangle mesh posed by a FLAME(-compatible) model.

.. _shape-flame:

FLAME head (:monosp:`flame`)
----------------------------

.. pluginparameters::

 * - model
   - |string|
   - ``bundled`` (the procedural FLAME-compatible head shipped with physhead-mi) or a path to
     an official FLAME ``.pkl`` (FLAME 2020 / 2023, read with a restricted unpickler) or a
     ``.npz`` with the same keys. (Default: bundled)
 * - n_shape, n_expr
   - |int|
   - How many leading shape / expression components to use; −1 = all in the file.
     (Default: -1)
 * - uv_obj
   - |string|
   - Optional template OBJ with ``vt`` for a model file without UVs (FLAME's
     ``head_template.obj``). (Default: none)
 * - params
   - |string|
   - Optional FLAME-parameter ``.npz`` (GaussianAvatars / NeRSemble keys); the values below
     override it. (Default: none)
 * - frame
   - |int|
   - Frame of a multi-frame ``params`` file. (Default: 0)
 * - shape, expression
   - |string|
   - Coefficients, comma- or space-separated floats (at most ``n_shape`` / ``n_expr``; the
     rest are zero), e.g. ``"0.5, -1, 0.2"``. (Default: all zero)
 * - rotation, neck_pose, jaw_pose
   - |string| or |vector|
   - Axis-angle in radians (3 values): global rotation, neck, jaw. (Default: 0, 0, 0)
 * - eyes_pose
   - |string|
   - Axis-angle of the left then the right eye (6 values). (Default: zeros)
 * - translation
   - |string| or |vector|
   - Metres (3 values). (Default: 0, 0, 0)
 * - face_normals
   - |bool|
   - Flat shading; otherwise smooth vertex normals recomputed after every pose. (Default: false)
 * - (nested bsdf)
   - |bsdf|
   - The material (as for any Mitsuba shape). The model's UVs are the mesh's texture
     coordinates (v flipped like Mitsuba's OBJ loader does: image row 0 is v = 1), so
     textures painted for the UV layout work (layout: docs/flame.md).

``mi.traverse`` exposes ``<id>.shape``, ``<id>.expression``, ``<id>.rotation``,
``<id>.neck_pose``, ``<id>.jaw_pose``, ``<id>.eyes_pose`` and ``<id>.translation`` as
differentiable ``mi.Float`` arrays; ``params.update()`` re-poses the mesh through the Dr.Jit LBS
(``physhead_mi.flame.lbs``), so gradients of a render flow to them. Vertices are split at UV
seams (Mitsuba meshes have one UV per vertex); ``render_to_model`` maps them back.

.. code-block:: xml

    <shape type="flame" id="head">
        <string name="model" value="bundled"/>
        <string name="expression" value="0, 1.5"/>
        <vector name="jaw_pose" value="0.2, 0, 0"/>
        <bsdf type="diffuse"/>
    </shape>
"""

from __future__ import annotations

import re

import drjit as dr
import mitsuba as mi
import numpy as np

from physhead_mi.flame.lbs import flame_vertices
from physhead_mi.flame.model import FlameModelError, load_flame
from physhead_mi.flame.params import FlameParams, FlameParamsError, check_param_range
from physhead_mi.props import Param, PluginParameterError, read_props

PLUGIN_NAME = "flame"
POSE_FIELDS = {"rotation": 3, "neck_pose": 3, "jaw_pose": 3, "eyes_pose": 6, "translation": 3}
# scene-file name -> FlameParams field
COEFF_FIELDS = {"shape": "shape", "expression": "expr"}


def _floats(name: str, count: int | None = None):
    """Converter: a string of comma/space separated floats (or a Mitsuba vector) → float64 array."""
    def convert(value):
        if isinstance(value, str):
            items = [s for s in re.split(r"[,\s]+", value.strip()) if s]
            try:
                a = np.array([float(s) for s in items], dtype=np.float64)
            except ValueError:
                raise PluginParameterError(
                    f"{PLUGIN_NAME}: {name}={value!r} must be comma-separated numbers") from None
        else:
            a = np.array(value, dtype=np.float64).reshape(-1)
        if count is not None and a.size != count:
            raise PluginParameterError(f"{PLUGIN_NAME}: {name} needs {count} values, got {a.size}")
        if not np.all(np.isfinite(a)):
            raise PluginParameterError(f"{PLUGIN_NAME}: {name}={value!r} contains NaN or inf")
        try:
            check_param_range(COEFF_FIELDS.get(name, name), a)
        except FlameParamsError as e:
            raise PluginParameterError(f"{PLUGIN_NAME}: {name}: {e}") from None
        return a
    return convert


PARAMS = (
    Param("model", "bundled", "bundled, or a FLAME .pkl/.npz path", convert=str),
    Param("n_shape", -1, "shape components (-1: all)", low=-1, high=10_000, convert=int),
    Param("n_expr", -1, "expression components (-1: all)", low=-1, high=10_000, convert=int),
    Param("uv_obj", None, "template OBJ with UVs", convert=str),
    Param("params", None, "FLAME-parameter .npz", convert=str),
    Param("frame", 0, "frame of the params file", low=0, convert=int),
    Param("shape", None, "shape coefficients", convert=_floats("shape")),
    Param("expression", None, "expression coefficients", convert=_floats("expression")),
    *(Param(k, None, f"{k} ({n} values)", convert=_floats(k, n)) for k, n in POSE_FIELDS.items()),
    Param("face_normals", False, "flat shading", convert=bool),
)


def _resolve(path: str) -> str:
    return str(mi.file_resolver().resolve(path))


def _render_topology(model):
    """Split vertices at UV seams: (render→model vertex [Vr], render UV [Vr,2] or None, faces [F,3])."""
    if model.uv is None:
        return np.arange(model.n_vertices), None, model.f
    pairs = np.stack([model.f.ravel(), model.f_uv.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return unique[:, 0], model.uv[unique[:, 1]], inverse.reshape(-1, 3)


class FlameShape(mi.Mesh):
    __doc__ = __doc__

    def __init__(self, props):
        where = f"{PLUGIN_NAME} shape {props.id()!r}" if props.id() else f"{PLUGIN_NAME} shape"
        cfg = read_props(props, PLUGIN_NAME, PARAMS,
                         extra_ok=lambda k: isinstance(props.get(k), mi.Object))
        self.model = self._load_model(cfg, where)
        self.params = self._initial_params(cfg, where)
        r2m, uv, faces = _render_topology(self.model)
        super().__init__(props.id() or PLUGIN_NAME, len(r2m), len(faces), props,
                         has_vertex_normals=not cfg["face_normals"],
                         has_vertex_texcoords=uv is not None)
        self.render_to_model = r2m
        self._gather_index = mi.UInt32((3 * r2m[:, None] + np.arange(3)).ravel().astype(np.uint32))
        self.face_normals = cfg["face_normals"]
        mesh = mi.traverse(self)
        mesh["faces"] = mi.UInt32(faces.ravel().astype(np.uint32))
        if uv is not None:
            # model UVs are OBJ-style (v up); Mitsuba's bitmap has v down, as its OBJ loader
            # flips too: so an image drawn for the OBJ layout (row 0 at v = 1) maps correctly
            tex = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)
            mesh["vertex_texcoords"] = mi.Float(tex.astype(np.float32).ravel())
        mesh.update()
        self._pose()

    # ---------------------------------------------------------------- set-up
    @staticmethod
    def _load_model(cfg, where):
        path = cfg["model"] if cfg["model"] == "bundled" else _resolve(cfg["model"])
        n_shape = None if cfg["n_shape"] < 0 else cfg["n_shape"]
        n_expr = None if cfg["n_expr"] < 0 else cfg["n_expr"]
        try:
            return load_flame(path, n_shape, n_expr,
                              uv_obj=_resolve(cfg["uv_obj"]) if cfg["uv_obj"] else None)
        except (FlameModelError, FileNotFoundError) as e:
            raise PluginParameterError(f"{where}: {e}") from None

    def _initial_params(self, cfg, where) -> dict:
        """The parameters as ``mi.Float`` arrays of the model's sizes (file, then scene values)."""
        m = self.model
        base = FlameParams()
        if cfg["params"]:
            try:
                base = FlameParams.from_npz(_resolve(cfg["params"]), frame=cfg["frame"])
            except (FlameParamsError, OSError) as e:
                raise PluginParameterError(f"{where}: {e}") from None
        sizes = {"shape": m.n_shape, "expression": m.n_expr, **POSE_FIELDS}
        out = {}
        for key, n in sizes.items():
            field = COEFF_FIELDS.get(key, key)
            value = cfg[key] if cfg[key] is not None else np.asarray(getattr(base, field))
            value = np.asarray(value, dtype=np.float64).reshape(-1)
            if value.size > n:
                raise PluginParameterError(f"{where}: {key} has {value.size} values but the model "
                                           f"uses {n} (set n_shape / n_expr)")
            out[key] = np.concatenate([value, np.zeros(n - value.size)])
        self.static_offset = (None if base.static_offset is None or not np.size(base.static_offset)
                              else np.asarray(base.static_offset))
        return {k: mi.Float(v.astype(np.float32)) for k, v in out.items()}

    # ---------------------------------------------------------------- posing
    def flame_params(self) -> FlameParams:
        """The current parameters (Dr.Jit arrays, gradients attached) as :class:`FlameParams`."""
        p = self.params
        return FlameParams(shape=p["shape"], expr=p["expression"], rotation=p["rotation"],
                           neck_pose=p["neck_pose"], jaw_pose=p["jaw_pose"],
                           eyes_pose=p["eyes_pose"], translation=p["translation"],
                           static_offset=self.static_offset)

    def _pose(self):
        v = flame_vertices(self.model, self.flame_params())
        mesh = mi.traverse(self)
        mesh["vertex_positions"] = dr.gather(mi.Float, v.array, self._gather_index)
        mesh.update()
        if not self.face_normals:
            self.recompute_vertex_normals()

    # -------------------------------------------------------------- Mitsuba
    def traverse(self, cb):
        super().traverse(cb)
        for key, value in self.params.items():
            cb.put(key, value, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        changed = [k for k in keys if k in self.params]
        if changed or not keys:
            sizes = {"shape": self.model.n_shape, "expression": self.model.n_expr, **POSE_FIELDS}
            for k in changed:
                if dr.width(self.params[k]) != sizes[k]:
                    raise PluginParameterError(f"{PLUGIN_NAME} {self.id()!r}: '{k}' must keep "
                                               f"{sizes[k]} values (got {dr.width(self.params[k])})")
                if not np.all(np.isfinite(dr.detach(self.params[k]).numpy())):
                    raise PluginParameterError(f"{PLUGIN_NAME} {self.id()!r}: '{k}' contains NaN or inf")
            self._pose()
        super().parameters_changed([k for k in keys if k not in self.params])

    def to_string(self):
        return (f"FlameShape[id={self.id()!r}, model={self.model.name!r}, "
                f"vertices={self.vertex_count()} (model {self.model.n_vertices}), "
                f"faces={self.face_count()}, n_shape={self.model.n_shape}, "
                f"n_expr={self.model.n_expr}]")


mi.register_shape(PLUGIN_NAME, lambda props: FlameShape(props))
