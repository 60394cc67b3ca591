"""FLAME model data: the :class:`FlameModel` container and its readers / writers.

Sources, all with the keys of the official FLAME files:

- ``None`` — the bundled procedural head (:mod:`physhead_mi.flame.procedural`), no licensed data;
- ``.pkl`` — the official FLAME 2020 ``generic_model.pkl`` / FLAME 2023 ``flame2023.pkl``, read
  with the restricted unpickler (:mod:`physhead_mi.flame.safe_pickle`);
- ``.npz`` — the same keys as plain arrays (:func:`save_flame_npz` writes it), plus optional
  ``uv``, ``f_uv``, ``region_<name>`` masks, ``lmk_faces_idx`` / ``lmk_bary_coords`` and
  ``n_shape`` / ``n_expr`` (the split of ``shapedirs``; official files hold 300 + 100).

Official keys: ``v_template [V,3]``, ``shapedirs [V,3,S+E]`` (shape first, then expression),
``posedirs [V,3,(J-1)·9]``, ``J_regressor [J,V]`` (dense or scipy sparse), ``weights [V,J]``,
``kintree_table [2,J]``, ``f [F,3]``; J = 5 (global, neck, jaw, eye_left, eye_right).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..io.npz import NpzError, NpzReader

JOINT_NAMES = ("global", "neck", "jaw", "eye_left", "eye_right")
N_JOINTS = 5
FLAME_N_SHAPE, FLAME_N_EXPR = 300, 100      # the split of the official 400 components
REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")


class FlameModelError(PhysheadError, ValueError):
    """A FLAME model file is missing a key or has an array of the wrong shape / values."""


class FlameFileError(FlameModelError):
    """A FLAME model / landmark file that cannot be read at all (corrupt, hostile, unbounded)."""


@dataclass
class LandmarkEmbedding:
    """Landmarks as barycentric points on faces: ``faces_idx [L]`` int, ``bary [L,3]``."""

    faces_idx: np.ndarray
    bary: np.ndarray


@dataclass(eq=False)
class FlameModel:
    """A FLAME(-compatible) morphable head model, NumPy arrays in FLAME's frame (metres, y up,
    the face looks along +z).

    ``shapedirs [V,3,n_shape+n_expr]`` holds the shape components, then the expression ones;
    ``posedirs [(J-1)·9, V·3]`` is laid out as FLAME's PyTorch code uses it (pose feature
    ``(R_k − I)`` flattened row-major for joints 1…4, times posedirs, gives flat ``[V·3]``
    offsets); ``J_regressor [5,V]`` is dense.
    """

    v_template: np.ndarray        # [V, 3] m
    shapedirs: np.ndarray         # [V, 3, S+E] m per unit coefficient
    n_shape: int
    n_expr: int
    posedirs: np.ndarray          # [(J-1)*9, V*3]
    J_regressor: np.ndarray       # [J, V]
    weights: np.ndarray           # [V, J], rows sum to 1
    kintree_table: np.ndarray     # [2, J]; row 0 parents (-1 for the root), row 1 joint ids
    f: np.ndarray                 # [F, 3] int64
    uv: np.ndarray | None = None           # [V_uv, 2] in [0, 1], v up (OBJ convention)
    f_uv: np.ndarray | None = None         # [F, 3] indices into uv
    regions: dict = field(default_factory=dict)   # name -> bool [V]
    landmarks: LandmarkEmbedding | None = None
    shape_names: list = field(default_factory=list)  # names of the leading components (bundled)
    expr_names: list = field(default_factory=list)
    name: str = "bundled"
    _cache: dict = field(default_factory=dict, repr=False)  # per-variant Dr.Jit arrays

    @property
    def n_vertices(self) -> int:
        return len(self.v_template)

    @property
    def n_joints(self) -> int:
        return self.kintree_table.shape[1]

    @property
    def parents(self) -> np.ndarray:
        """Parent of each joint [J] (−1 for the root)."""
        return self.kintree_table[0].copy()

    @property
    def scalp_mask(self) -> np.ndarray | None:
        """bool [V]: where hair roots may grow."""
        return self.regions.get("scalp")

    @property
    def face_mask(self) -> np.ndarray | None:
        """bool [V]: the face skin and the eyeballs (for image masks and the head-layer loss)."""
        if "face" not in self.regions:
            return None
        m = self.regions["face"].copy()
        for k in ("eye_left", "eye_right"):
            if k in self.regions:
                m |= self.regions[k]
        return m

    def rest_joints(self) -> np.ndarray:
        """Joint positions of the template [J, 3]."""
        return self.J_regressor @ self.v_template

    def __repr__(self) -> str:
        return (f"FlameModel(name={self.name!r}, V={self.n_vertices}, F={len(self.f)}, "
                f"n_shape={self.n_shape}, n_expr={self.n_expr}, uv={self.uv is not None}, "
                f"regions={sorted(self.regions)})")


# ---------------------------------------------------------------------------- validation

def _shape_error(source, key, got, want):
    return FlameModelError(f"{source}: key '{key}' has shape {tuple(got)}, expected {want}")


def _finite(source, key, a):
    if not np.all(np.isfinite(a)):
        raise FlameModelError(f"{source}: key '{key}' contains NaN or inf")


def _indices(source, key, a) -> np.ndarray:
    """Integer index array: integer dtypes, or floats that are all whole numbers (never truncated)."""
    a = np.asarray(a)
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a) | (a != np.round(a))
        if not bad.any():
            return a.astype(np.int64)
        i = tuple(int(j) for j in np.argwhere(bad)[0])
        raise FlameModelError(f"{source}: key '{key}' holds index {a[i]} at {i}: indices must be "
                              "whole numbers (not truncated)")
    raise FlameModelError(f"{source}: key '{key}' has dtype {a.dtype}, expected integer indices")


def _dense(a):
    return np.asarray(a.toarray() if hasattr(a, "toarray") else a, dtype=np.float64)


def _check_arrays(d: dict, source: str) -> dict:
    """Check keys, shapes and values of a raw FLAME dict; return plain float64/int64 arrays."""
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise FlameModelError(f"{source}: missing key(s) {', '.join(map(repr, missing))}; a FLAME "
                              f"model needs {', '.join(REQUIRED_KEYS)}")
    v = np.asarray(d["v_template"], dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise _shape_error(source, "v_template", v.shape, "(V, 3)")
    V = len(v)
    kt = _indices(source, "kintree_table", d["kintree_table"])
    if kt.shape != (2, N_JOINTS):
        raise _shape_error(source, "kintree_table", kt.shape, f"(2, {N_JOINTS})")
    kt[0, kt[0] >= N_JOINTS] = -1      # official files store the root's parent as 2**32-1
    kt[0, 0] = -1
    if np.any(kt[0, 1:] < 0) or np.any(kt[0, 1:] >= np.arange(1, N_JOINTS)):
        raise FlameModelError(f"{source}: kintree_table parents {kt[0].tolist()} are not a tree "
                              f"with parents before children")
    out = dict(v_template=v, kintree_table=kt)
    sd = np.asarray(d["shapedirs"], dtype=np.float64)
    if sd.ndim != 3 or sd.shape[:2] != (V, 3):
        raise _shape_error(source, "shapedirs", sd.shape, f"({V}, 3, S+E) with V={V} from v_template")
    pd = np.asarray(d["posedirs"], dtype=np.float64)
    P = (N_JOINTS - 1) * 9
    if pd.shape != (V, 3, P):
        raise _shape_error(source, "posedirs", pd.shape, f"({V}, 3, {P})")
    if tuple(np.shape(d["J_regressor"])) != (N_JOINTS, V):   # before densifying a sparse one
        raise _shape_error(source, "J_regressor", np.shape(d["J_regressor"]), f"({N_JOINTS}, {V})")
    jr = _dense(d["J_regressor"])
    w = np.asarray(d["weights"], dtype=np.float64)
    if w.shape != (V, N_JOINTS):
        raise _shape_error(source, "weights", w.shape, f"({V}, {N_JOINTS})")
    f = _indices(source, "f", d["f"])
    if f.ndim != 2 or f.shape[1] != 3:
        raise _shape_error(source, "f", f.shape, "(F, 3)")
    if f.min() < 0 or f.max() >= V:
        raise FlameModelError(f"{source}: key 'f' indexes vertices outside [0, {V})")
    for k, a in (("v_template", v), ("shapedirs", sd), ("posedirs", pd), ("J_regressor", jr), ("weights", w)):
        _finite(source, k, a)
    if (w < -1e-6).any():
        i, j = (int(x) for x in np.argwhere(w < -1e-6)[0])
        raise FlameModelError(f"{source}: key 'weights': vertex {i} has weight {w[i, j]:.4g} for "
                              f"joint {j}; skinning weights must be >= 0")
    if np.max(np.abs(w.sum(axis=1) - 1.0)) > 1e-3:
        raise FlameModelError(f"{source}: key 'weights': rows must sum to 1 (skinning weights)")
    out.update(shapedirs=sd, posedirs=pd, J_regressor=jr, weights=w, f=f)
    return out


def _check_uv(uv, f_uv, n_faces: int, source: str):
    uv = np.asarray(uv, dtype=np.float64)
    f_uv = _indices(source, "f_uv", f_uv)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise _shape_error(source, "uv", uv.shape, "(V_uv, 2)")
    if f_uv.shape != (n_faces, 3):
        raise _shape_error(source, "f_uv", f_uv.shape, f"({n_faces}, 3) (one row per face of 'f')")
    if f_uv.min() < 0 or f_uv.max() >= len(uv):
        raise FlameModelError(f"{source}: key 'f_uv' indexes outside [0, {len(uv)})")
    _finite(source, "uv", uv)
    return uv, f_uv


# ---------------------------------------------------------------------------- assembly

def _split_counts(total: int, n_shape_file: int | None, n_shape: int, n_expr: int, source: str):
    n_shape_file = n_shape_file if n_shape_file is not None else min(FLAME_N_SHAPE, total)
    n_expr_file = total - n_shape_file
    if not 0 <= n_shape <= n_shape_file:
        raise FlameModelError(f"{source}: n_shape={n_shape} but the file has {n_shape_file} shape components")
    if not 0 <= n_expr <= n_expr_file:
        raise FlameModelError(f"{source}: n_expr={n_expr} but the file has {n_expr_file} expression components")
    return n_shape_file


def _assemble(d: dict, source: str, name: str, n_shape: int | None, n_expr: int | None,
              n_shape_file: int | None = None, extras: dict | None = None) -> FlameModel:
    a = _check_arrays(d, source)
    total = a["shapedirs"].shape[2]
    n_shape_file = _split_counts(total, n_shape_file, 0, 0, source)
    n_shape = n_shape_file if n_shape is None else int(n_shape)
    n_expr = (total - n_shape_file) if n_expr is None else int(n_expr)
    _split_counts(total, n_shape_file, n_shape, n_expr, source)
    sd = np.concatenate([a["shapedirs"][:, :, :n_shape],
                         a["shapedirs"][:, :, n_shape_file:n_shape_file + n_expr]], axis=2)
    V = len(a["v_template"])
    posedirs = a["posedirs"].reshape(V * 3, -1).T.copy()       # FLAME's PyTorch layout
    extras = extras or {}
    model = FlameModel(v_template=a["v_template"], shapedirs=sd, n_shape=n_shape, n_expr=n_expr,
                       posedirs=posedirs, J_regressor=a["J_regressor"], weights=a["weights"],
                       kintree_table=a["kintree_table"], f=a["f"], name=name)
    if extras.get("uv") is not None:
        model.uv, model.f_uv = _check_uv(extras["uv"], extras["f_uv"], len(model.f), source)
    for rname, mask in (extras.get("regions") or {}).items():
        mask = np.asarray(mask).astype(bool)
        if mask.shape != (V,):
            raise _shape_error(source, f"region_{rname}", mask.shape, f"({V},)")
        model.regions[rname] = mask
    model.shape_names = list(extras.get("shape_names") or [])[:n_shape]
    model.expr_names = list(extras.get("expr_names") or [])[:n_expr]
    return model


def load_flame(path=None, n_shape: int | None = None, n_expr: int | None = None, *,
               uv_obj=None, landmarks=None) -> FlameModel:
    """Load a FLAME model: ``None``/``"bundled"`` (the procedural head), ``.pkl`` or ``.npz``.

    ``n_shape`` / ``n_expr`` choose how many leading shape / expression components to keep
    (default: all in the file; official and bundled: 300 / 100). ``uv_obj`` is an optional
    template OBJ with ``vt`` whose vertices are the model's (FLAME's ``head_template.obj``);
    ``landmarks`` an optional landmark embedding (``.npy``/``.pkl``/``.npz``).
    """
    if path is None or str(path) == "bundled":
        from .procedural import bundled_arrays

        b = bundled_arrays()
        model = _assemble(b, "bundled head", "bundled", n_shape, n_expr, n_shape_file=FLAME_N_SHAPE,
                          extras=b)
    else:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"FLAME model file not found: {path}")
        suffix = path.suffix.lower()
        if suffix == ".pkl":
            from .safe_pickle import load_pickle

            d = load_pickle(path)
            if not isinstance(d, dict):
                raise FlameModelError(f"{path}: expected a dict of arrays, found {type(d).__name__}")
            model = _assemble(d, str(path), str(path), n_shape, n_expr)
            model.regions = geometric_regions(model.v_template, model.weights)
        elif suffix == ".npz":
            model = _load_npz(path, n_shape, n_expr)
        else:
            raise FlameModelError(f"{path}: unknown FLAME model format {suffix!r}; use .pkl or .npz")
    if uv_obj is not None:
        model.uv, model.f_uv = read_template_uv(uv_obj, model)
    if landmarks is not None:
        model.landmarks = load_landmark_embedding(landmarks, len(model.f))
    return model


NPZ_MODEL_KEYS = (*REQUIRED_KEYS, "uv", "f_uv", "n_shape", "n_expr", "shape_names", "expr_names",
                  "lmk_faces_idx", "lmk_bary_coords")


def _read_npz(path, wanted=None) -> dict:
    """Members of a model ``.npz`` (only ``wanted`` ones and ``region_*``; sizes checked first)."""
    try:
        with NpzReader(path) as z:
            keys = [k for k in z.files if wanted is None or k in wanted or k.startswith("region_")]
            return {k: z[k] for k in keys}
    except NpzError as e:
        raise FlameFileError(str(e)) from None


def _load_npz(path: Path, n_shape, n_expr) -> FlameModel:
    d = _read_npz(path, NPZ_MODEL_KEYS)
    extras = dict(uv=d.get("uv"), f_uv=d.get("f_uv"),
                  regions={k[len("region_"):]: v for k, v in d.items() if k.startswith("region_")},
                  shape_names=[str(s) for s in d.get("shape_names", [])],
                  expr_names=[str(s) for s in d.get("expr_names", [])])
    if (extras["uv"] is None) != (extras["f_uv"] is None):
        raise FlameModelError(f"{path}: 'uv' and 'f_uv' must be given together")
    n_file = int(d["n_shape"]) if "n_shape" in d else None
    model = _assemble(d, str(path), str(path), n_shape, n_expr, n_shape_file=n_file, extras=extras)
    if not model.regions:
        model.regions = geometric_regions(model.v_template, model.weights)
    if "lmk_faces_idx" in d:
        model.landmarks = _check_landmarks(d, len(model.f), str(path))
    return model


def save_flame_npz(path, model: FlameModel) -> None:
    """Write ``model`` as ``.npz`` with the official keys (+ uv, regions, landmarks, split)."""
    V = model.n_vertices
    out = dict(v_template=model.v_template, shapedirs=model.shapedirs,
               posedirs=model.posedirs.T.reshape(V, 3, -1), J_regressor=model.J_regressor,
               weights=model.weights, kintree_table=model.kintree_table, f=model.f,
               n_shape=np.int64(model.n_shape), n_expr=np.int64(model.n_expr),
               shape_names=np.array(model.shape_names, dtype=str),
               expr_names=np.array(model.expr_names, dtype=str))
    if model.uv is not None:
        out.update(uv=model.uv, f_uv=model.f_uv)
    for k, m in model.regions.items():
        out[f"region_{k}"] = m
    if model.landmarks is not None:
        out.update(lmk_faces_idx=model.landmarks.faces_idx, lmk_bary_coords=model.landmarks.bary)
    np.savez(path, **out)


# ---------------------------------------------------------------------------- extras

def _read_obj_v_vt_f(path):
    """The ``v``, ``vt`` and triangle ``f v/vt`` records of an OBJ (1-based or negative indices).

    A deliberately small reader: mesh libraries merge or split vertices at UV seams, while FLAME
    needs the file's own vertex order and its separate UV indices.
    """
    v, vt, f, f_uv = [], [], [], []
    with open(path) as fh:
        for line_no, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    v.append([float(x) for x in parts[1:4]])
                elif parts[0] == "vt":
                    vt.append([float(x) for x in parts[1:3]])
                elif parts[0] == "f":
                    corners = [c.split("/") for c in parts[1:]]
                    if len(corners) != 3:
                        raise FlameModelError(f"{path}:{line_no}: only triangles are supported")
                    f.append([int(c[0]) for c in corners])
                    f_uv.append([int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners])
            except (ValueError, IndexError):
                raise FlameModelError(f"{path}:{line_no}: cannot parse {line.strip()!r}") from None

    def to_index(a, n):
        a = np.asarray(a, dtype=np.int64).reshape(-1, 3)
        return np.where(a < 0, a + n, a - 1)

    return (np.asarray(v, dtype=np.float64).reshape(-1, 3), np.asarray(vt, dtype=np.float64).reshape(-1, 2),
            to_index(f, len(v)), to_index(f_uv, len(vt)))


def read_template_uv(obj_path, model: FlameModel):
    """UVs from a template OBJ (``v``/``vt``/``f v/vt``) whose vertices and faces are the model's
    (FLAME's ``head_template.obj``). Returns ``(uv [V_uv,2], f_uv [F,3])``."""
    v, vt, f, f_uv = _read_obj_v_vt_f(obj_path)
    if len(vt) == 0:
        raise FlameModelError(f"{obj_path}: the OBJ has no texture coordinates (vt)")
    scale = np.ptp(model.v_template, axis=0).max()
    if (v.shape != model.v_template.shape or not np.array_equal(f, model.f)
            or np.abs(v - model.v_template).max() > 1e-4 * scale):
        dist = np.abs(v - model.v_template).max() if v.shape == model.v_template.shape else np.inf
        raise FlameModelError(f"{obj_path}: its vertices/faces are not the model's ({len(v)} vertices, "
                              f"{len(f)} faces vs {model.n_vertices}, {len(model.f)}; max vertex "
                              f"distance {dist:.3g} m)")
    return _check_uv(vt, f_uv, len(model.f), str(obj_path))


def write_template_obj(path, model: FlameModel, vertices: np.ndarray | None = None) -> None:
    """Write the model (or ``vertices [V,3]``) as an OBJ with ``vt`` and ``f v/vt`` (1-based)."""
    v = model.v_template if vertices is None else np.asarray(vertices)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    if model.uv is not None:
        lines += [f"vt {u:.9g} {t:.9g}" for u, t in model.uv]
        lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
                  for (a, b, c), (ta, tb, tc) in zip(model.f, model.f_uv)]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in model.f]
    Path(path).write_text("\n".join(lines) + "\n")


def _check_landmarks(d: dict, n_faces: int, source: str) -> LandmarkEmbedding:
    fi = next((d[k] for k in ("lmk_faces_idx", "lmk_face_idx", "static_lmk_faces_idx") if k in d), None)
    bc = next((d[k] for k in ("lmk_bary_coords", "lmk_b_coords", "static_lmk_bary_coords") if k in d), None)
    if fi is None or bc is None:
        raise FlameModelError(f"{source}: a landmark embedding needs 'lmk_faces_idx' (or "
                              f"'lmk_face_idx') and 'lmk_bary_coords' (or 'lmk_b_coords')")
    fi = _indices(source, "lmk_faces_idx", fi).reshape(-1)
    bc = np.asarray(bc, dtype=np.float64).reshape(-1, 3)
    if len(fi) != len(bc):
        raise FlameModelError(f"{source}: {len(fi)} landmark faces but {len(bc)} barycentric rows")
    if fi.min() < 0 or fi.max() >= n_faces:
        raise FlameModelError(f"{source}: landmark face indices outside [0, {n_faces})")
    return LandmarkEmbedding(fi, bc)


def load_landmark_embedding(path, n_faces: int) -> LandmarkEmbedding:
    """FLAME landmark embeddings: ``.npy`` (pickled dict, read safely), ``.pkl`` or ``.npz``."""
    path = Path(path)
    if path.suffix == ".npz":
        d = _read_npz(path, ("lmk_faces_idx", "lmk_face_idx", "static_lmk_faces_idx",
                             "lmk_bary_coords", "lmk_b_coords", "static_lmk_bary_coords"))
    elif path.suffix == ".npy":
        from .safe_pickle import load_object_npy

        d = load_object_npy(path)
    else:
        from .safe_pickle import load_pickle

        d = load_pickle(path)
    if not isinstance(d, dict):
        raise FlameModelError(f"{path}: expected a dict of landmark arrays")
    return _check_landmarks(d, n_faces, str(path))


def geometric_regions(v: np.ndarray, weights: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Approximate 'scalp', 'face', 'neck' (and eyeball) masks of a FLAME-frame head.

    Used for official model files, which carry no masks: directions from a point inside the
    cranium (40 % down from the top, mid-depth); scalp above a hairline that is high at the
    front and low at the back, face in front below it, the rest (below the jaw) neck. With
    skinning ``weights [V,5]``, the eyeballs are the vertices carried by the eye joints, named
    by side (x > 0 is the subject's left), and left out of the other regions.
    """
    out = _hairline_regions(v)
    if weights is not None:
        eyes = [weights[:, 3] > 0.5, weights[:, 4] > 0.5]
        if all(e.any() for e in eyes):
            left_first = v[eyes[0], 0].mean() > v[eyes[1], 0].mean()
            out["eye_left"], out["eye_right"] = eyes if left_first else eyes[::-1]
            either = eyes[0] | eyes[1]
            for k in ("scalp", "face", "neck"):
                out[k] = out[k] & ~either
    return out


def _hairline_regions(v: np.ndarray) -> dict[str, np.ndarray]:
    lo, hi = v.min(0), v.max(0)
    c = np.array([(lo[0] + hi[0]) / 2, hi[1] - 0.4 * (hi[1] - lo[1]) * 0.75, (lo[2] + hi[2]) / 2])
    rel = v - c
    el = np.degrees(np.arctan2(rel[:, 1], np.hypot(rel[:, 0], rel[:, 2])))
    az = np.degrees(np.abs(np.arctan2(rel[:, 0], rel[:, 2])))
    hairline = np.interp(az, [0, 35, 60, 80, 100, 125, 180], [40, 36, 24, 20, 16, -15, -42])
    height = (v[:, 1] - lo[1]) / (hi[1] - lo[1])
    scalp = (el > hairline) & (height > 0.3)
    face = ~scalp & (az < 80) & (height > 0.25)
    return dict(scalp=scalp, face=face, neck=~scalp & ~face)


def subdivide_model(model: FlameModel) -> FlameModel:
    """A 4× denser model: every triangle split in four at its edge midpoints (trimesh).

    New vertices average their edge's endpoints in every per-vertex array (template, blend
    shapes, pose correctives, skinning weights, regions: True only if both ends are). The
    original vertices keep their indices and pose exactly as before; new ones follow their
    edge (up to the product of averaged weights and positions, second order in the edge
    length). Joints are unchanged (the regressor is zero on new vertices). UVs are subdivided
    alike.
    """
    import trimesh.remesh

    V, K = model.n_vertices, model.shapedirs.shape[2]
    attrs = {"sd": model.shapedirs.reshape(V, -1), "pd": model.posedirs.T.reshape(V, -1),
             "w": model.weights, **{f"r_{k}": m.astype(np.float64) for k, m in model.regions.items()}}
    v, f, a = trimesh.remesh.subdivide(model.v_template, model.f, vertex_attributes=attrs)
    V2 = len(v)
    jr = np.zeros((model.n_joints, V2))
    jr[:, :V] = model.J_regressor
    sub = FlameModel(v_template=v, shapedirs=a["sd"].reshape(V2, 3, K), n_shape=model.n_shape,
                     n_expr=model.n_expr, posedirs=np.ascontiguousarray(a["pd"].reshape(V2 * 3, -1).T),
                     J_regressor=jr, weights=a["w"], kintree_table=model.kintree_table.copy(),
                     f=np.asarray(f, dtype=np.int64), name=f"{model.name} (subdivided)",
                     shape_names=list(model.shape_names), expr_names=list(model.expr_names))
    sub.regions = {k[2:]: a[k] > 0.999 for k in a if k.startswith("r_")}
    if model.uv is not None:
        uv, f_uv = trimesh.remesh.subdivide(np.c_[model.uv, np.zeros(len(model.uv))], model.f_uv)[:2]
        sub.uv, sub.f_uv = uv[:, :2], np.asarray(f_uv, dtype=np.int64)
    return sub


def region_uv_masks(model: FlameModel, size: int = 512, regions=None) -> dict[str, np.ndarray]:
    """Texture-space masks of the semantic regions: name → bool ``[size, size]`` image.

    Row 0 is the top of the texture (v = 1), as in image files painted for the UV layout; a
    triangle belongs to a region when all three of its vertices do. For texture painting and
    for masking a fitted texture (e.g. only the face region of a bald texture).
    """
    import cv2

    if model.uv is None:
        raise FlameModelError(f"{model.name}: the model has no UVs (load it with uv_obj=...)")
    px = np.stack([model.uv[:, 0] * size, (1.0 - model.uv[:, 1]) * size], -1)
    out = {}
    for name in regions or sorted(model.regions):
        inside = model.regions[name][model.f].all(axis=1)
        img = np.zeros((size, size), np.uint8)
        tris = np.round(px[model.f_uv[inside]] * 16).astype(np.int32)   # 4 fractional bits
        cv2.fillPoly(img, list(tris), 1, lineType=cv2.LINE_8, shift=4)
        out[name] = img.astype(bool)
    return out
