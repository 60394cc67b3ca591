"""Triangle-bound Gaussians (GaussianAvatars): the head layer's primitives.

Each Gaussian is bound to one triangle (v0, v1, v2) of a deforming mesh (FLAME) and keeps its
parameters in that triangle's frame:

- frame ``R = [a0 a1 a2]`` (columns) with ``a0 = normalize(v1 − v0)``,
  ``a1 = normalize(a0 × (v2 − v0))`` (the normal), ``a2 = −normalize(a1 × a0)``;
- scale ``k = (|v1 − v0| + |a2 · (v2 − v0)|) / 2``;
- world mean ``R · μ_local · k + centroid``, world scale ``exp(s_local) · k`` (standard
  deviations, metres), world rotation ``q_triangle ⊗ q_local`` (w-first quaternions),
  opacity ``sigmoid(opacity_logit)``.

:func:`bound_gaussians` evaluates this in Dr.Jit (differentiable in the local parameters and in
the vertices, hence in FLAME's parameters through :func:`physhead_mi.flame.lbs.flame_vertices`)
and returns a :class:`~physhead_mi.gaussians.gaussian_set.GaussianSet` of ``mi.TensorXf``;
:func:`bound_gaussians_numpy` is the float64 reference. :func:`init_per_triangle`,
:func:`densify_clone`, :func:`densify_split` and :func:`prune` edit a :class:`TriangleBinding`
so that every Gaussian stays bound and every triangle keeps at least one Gaussian; each returns
the source index of every new Gaussian (to carry optimizer state across, on purpose).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import drjit as dr
import mitsuba as mi
import numpy as np

from .gaussian_set import GaussianSet
from .quaternion import matrix_to_quat_numpy, quat_multiply_numpy, quat_to_matrix_numpy

SH_C0 = 0.28209479177387814


@dataclass
class TriangleBinding:
    """N Gaussians bound to triangles; NumPy arrays (or Dr.Jit tensors while optimizing).

    ``face_index [N]`` int (the triangle of each Gaussian), ``local_means [N,3]`` (triangle
    frame, units of k), ``log_scales [N,3]`` (s_local), ``local_quats [N,4]`` (w first, need
    not be unit), ``opacity_logits [N]``, ``sh [N,K,3]`` (3DGS convention).
    """

    face_index: object
    local_means: object
    log_scales: object
    local_quats: object
    opacity_logits: object
    sh: object

    DRJIT_STRUCT = {"local_means": object, "log_scales": object, "local_quats": object,
                    "opacity_logits": object, "sh": object}

    @property
    def count(self) -> int:
        return int(np.asarray(self.face_index).shape[0])

    def to_numpy(self) -> "TriangleBinding":
        return TriangleBinding(**{f.name: _np(getattr(self, f.name)) for f in fields(self)})

    def to_drjit(self) -> "TriangleBinding":
        """Local parameters as ``mi.TensorXf`` (for ``dr.enable_grad`` / an optimizer)."""
        out = {"face_index": np.asarray(self.face_index, dtype=np.int64)}
        for f in fields(self):
            if f.name != "face_index":
                v = getattr(self, f.name)
                out[f.name] = v if isinstance(v, mi.TensorXf) else mi.TensorXf(_np(v).astype(np.float32))
        return TriangleBinding(**out)

    def counts_per_face(self, n_faces: int) -> np.ndarray:
        """Gaussians on each triangle [F]."""
        return np.bincount(np.asarray(self.face_index), minlength=n_faces)


def _np(x) -> np.ndarray:
    if type(x).__module__.startswith("drjit"):
        return np.array(dr.detach(x).numpy())
    return np.asarray(x)


# ---------------------------------------------------------------- initialization

def init_per_triangle(n_faces: int, sh_degree: int = 0, color=(0.5, 0.5, 0.5),
                      opacity: float = 0.1) -> TriangleBinding:
    """One Gaussian per triangle at its centroid, aligned with its frame, world scale = k."""
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n_faces, k, 3))
    sh[:, 0] = (np.asarray(color, dtype=np.float64) - 0.5) / SH_C0
    quats = np.zeros((n_faces, 4))
    quats[:, 0] = 1.0
    return TriangleBinding(face_index=np.arange(n_faces), local_means=np.zeros((n_faces, 3)),
                           log_scales=np.zeros((n_faces, 3)), local_quats=quats,
                           opacity_logits=np.full(n_faces, np.log(opacity / (1.0 - opacity))), sh=sh)


# ---------------------------------------------------------------- NumPy reference

def triangle_frames_numpy(vertices: np.ndarray, faces: np.ndarray):
    """Per triangle: frame R [F,3,3] (columns a0 a1 a2), scale k [F], centroid [F,3] (float64)."""
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]

    def normalize(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    a0 = normalize(v1 - v0)
    a1 = normalize(np.cross(a0, v2 - v0))
    a2 = -normalize(np.cross(a1, a0))
    R = np.stack([a0, a1, a2], axis=-1)
    k = 0.5 * (np.linalg.norm(v1 - v0, axis=-1) + np.abs(np.sum(a2 * (v2 - v0), axis=-1)))
    return R, k, (v0 + v1 + v2) / 3.0


def bound_gaussians_numpy(binding: TriangleBinding, vertices: np.ndarray, faces: np.ndarray) -> GaussianSet:
    """World-space Gaussians (float64 NumPy) of ``binding`` on the mesh (vertices [V,3], faces [F,3])."""
    b = binding.to_numpy()
    R, k, c = triangle_frames_numpy(vertices, faces)
    fi = np.asarray(b.face_index)
    R, k, c = R[fi], k[fi], c[fi]
    means = np.einsum("nij,nj->ni", R, b.local_means) * k[:, None] + c
    scales = np.exp(b.log_scales) * k[:, None]
    q_local = b.local_quats / np.linalg.norm(b.local_quats, axis=-1, keepdims=True)
    quats = quat_multiply_numpy(matrix_to_quat_numpy(R), q_local)
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    quats *= np.where(quats[:, :1] < 0, -1.0, 1.0)          # canonical sign: w ≥ 0
    return GaussianSet(means=means, scales=scales, quats=quats,
                       opacities=1.0 / (1.0 + np.exp(-b.opacity_logits)), sh=np.asarray(b.sh, np.float64))


# ---------------------------------------------------------------- Dr.Jit

def _flat_vertices(vertices):
    if isinstance(vertices, mi.TensorXf):
        return vertices.array
    if isinstance(vertices, mi.Float):
        return vertices
    return mi.Float(np.asarray(vertices, dtype=np.float32).ravel())


def _gather3(flat, index):
    return mi.Vector3f(*(dr.gather(mi.Float, flat, 3 * index + i) for i in range(3)))


def _columns(t, n: int, width: int):
    """Columns of a [n, width] tensor (or numpy array) as Dr.Jit Floats."""
    flat = t.array if isinstance(t, mi.TensorXf) else mi.Float(np.asarray(t, np.float32).ravel())
    idx = dr.arange(mi.UInt32, n) * width
    return [dr.gather(mi.Float, flat, idx + i) for i in range(width)]


class _FaceTable:
    """Per-Gaussian vertex indices of the bound triangle, cached per (faces, binding) pair."""

    def __init__(self, faces: np.ndarray, face_index: np.ndarray):
        tri = np.asarray(faces, dtype=np.int64)[np.asarray(face_index, dtype=np.int64)]
        self.i0, self.i1, self.i2 = (mi.UInt32(tri[:, j].astype(np.uint32)) for j in range(3))


def triangle_frames(vertices, i0, i1, i2):
    """Dr.Jit frames of the triangles (i0, i1, i2): ``(R mi.Matrix3f, k mi.Float, centroid)``."""
    flat = _flat_vertices(vertices)
    v0, v1, v2 = _gather3(flat, i0), _gather3(flat, i1), _gather3(flat, i2)
    a0 = dr.normalize(v1 - v0)
    a1 = dr.normalize(dr.cross(a0, v2 - v0))
    a2 = -dr.normalize(dr.cross(a1, a0))
    R = mi.Matrix3f(a0.x, a1.x, a2.x, a0.y, a1.y, a2.y, a0.z, a1.z, a2.z)
    k = 0.5 * (dr.norm(v1 - v0) + dr.abs(dr.dot(a2, v2 - v0)))
    return R, k, (v0 + v1 + v2) / 3.0


def bound_gaussians(binding: TriangleBinding, vertices, faces: np.ndarray, *, table=None) -> GaussianSet:
    """World-space Gaussians of ``binding`` on the mesh, as ``mi.TensorXf`` fields (differentiable).

    ``vertices``: ``mi.TensorXf [V,3]`` (e.g. from ``flame_vertices``), ``mi.Float [V·3]`` or
    NumPy; ``faces [F,3]`` NumPy. Pass ``table=binding_table(faces, binding)`` to reuse the
    per-Gaussian index arrays across frames.
    """
    n = binding.count
    t = table or _FaceTable(faces, binding.face_index)
    R, k, c = triangle_frames(vertices, t.i0, t.i1, t.i2)
    mu = mi.Vector3f(*_columns(binding.local_means, n, 3))
    means = R @ mu * k + c
    s = _columns(binding.log_scales, n, 3)
    scales = mi.Vector3f(dr.exp(s[0]), dr.exp(s[1]), dr.exp(s[2])) * k
    qw, qx, qy, qz = _columns(binding.local_quats, n, 4)
    q_local = dr.normalize(mi.Quaternion4f(qx, qy, qz, qw))          # Dr.Jit stores w last
    q = dr.normalize(dr.matrix_to_quat(R) * q_local)                  # Hamilton product
    q = dr.select(q.w < 0, -q, q)                                     # canonical sign: w ≥ 0
    logits = _columns(binding.opacity_logits, n, 1)[0]
    opac = dr.rcp(1.0 + dr.exp(-logits))
    sh = binding.sh if isinstance(binding.sh, mi.TensorXf) else mi.TensorXf(np.asarray(binding.sh, np.float32))
    quats = mi.TensorXf(dr.ravel(mi.Vector4f(q.w, q.x, q.y, q.z)), (n, 4))  # w first (3DGS)
    return GaussianSet(means=mi.TensorXf(dr.ravel(means), (n, 3)),
                       scales=mi.TensorXf(dr.ravel(scales), (n, 3)), quats=quats,
                       opacities=mi.TensorXf(opac, (n,)), sh=sh)


def binding_table(faces: np.ndarray, binding: TriangleBinding) -> _FaceTable:
    """Index arrays for :func:`bound_gaussians` (rebuild after densify / prune)."""
    return _FaceTable(faces, binding.face_index)


def ellipsoid_data(g: GaussianSet):
    """``mi.Float [N·10]`` in Mitsuba's ``ellipsoids`` layout (centre, scale, quaternion x y z w),
    differentiable: assign it to ``mi.traverse(scene)['<id>.data']`` of a ``gaussians`` shape."""
    n = int(g.means.shape[0])
    m, s, q = _columns(g.means, n, 3), _columns(g.scales, n, 3), _columns(g.quats, n, 4)
    cols = m + s + [q[1], q[2], q[3], q[0]]
    out = dr.zeros(mi.Float, 10 * n)
    idx = dr.arange(mi.UInt32, n) * 10
    for i, col in enumerate(cols):
        dr.scatter(out, col, idx + i)
    return out


# ---------------------------------------------------------------- densify / prune

def _take(binding: TriangleBinding, index: np.ndarray) -> TriangleBinding:
    b = binding.to_numpy()
    return TriangleBinding(**{f.name: np.asarray(getattr(b, f.name))[index] for f in fields(b)})


def _concat(a: TriangleBinding, b: TriangleBinding) -> TriangleBinding:
    return TriangleBinding(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)])
                              for f in fields(a)})


def densify_clone(binding: TriangleBinding, mask: np.ndarray):
    """Duplicate the Gaussians in ``mask`` [N] (same triangle, same local parameters).

    Returns ``(binding, source)``: the new binding and, per new Gaussian, the index it came from.
    """
    mask = np.asarray(mask, dtype=bool)
    source = np.concatenate([np.arange(binding.count), np.nonzero(mask)[0]])
    return _take(binding, source), source


def densify_split(binding: TriangleBinding, mask: np.ndarray, n_split: int = 2, seed: int = 0):
    """Replace each Gaussian in ``mask`` by ``n_split`` children on the same triangle.

    Children are drawn from the parent (positions sampled from its local Gaussian) with scales
    shrunk by ``0.8 · n_split`` (3DGS / GaussianAvatars). Returns ``(binding, source)``.
    """
    mask = np.asarray(mask, dtype=bool)
    b = binding.to_numpy()
    parents = np.repeat(np.nonzero(mask)[0], n_split)
    child = _take(b, parents)
    rng = np.random.default_rng(seed)
    R = quat_to_matrix_numpy(np.asarray(child.local_quats, np.float64))
    offset = np.einsum("nij,nj->ni", R, rng.normal(size=(len(parents), 3)) * np.exp(child.log_scales))
    child.local_means = child.local_means + offset
    child.log_scales = child.log_scales - np.log(0.8 * n_split)
    keep = np.nonzero(~mask)[0]
    return _concat(_take(b, keep), child), np.concatenate([keep, parents])


def prune(binding: TriangleBinding, mask: np.ndarray, n_faces: int):
    """Remove the Gaussians in ``mask`` [N] — except that a triangle never loses its last one.

    Where every Gaussian of a triangle is marked, the one with the highest opacity stays.
    Returns ``(binding, source)``.
    """
    mask = np.asarray(mask, dtype=bool).copy()
    fi = np.asarray(binding.face_index)
    kept = np.bincount(fi[~mask], minlength=n_faces)
    orphaned = np.nonzero(kept[fi] == 0)[0]              # Gaussians on faces that would be empty
    if len(orphaned):
        logits = _np(binding.opacity_logits)[orphaned]
        order = np.lexsort((-logits, fi[orphaned]))      # per face, highest opacity first
        sorted_faces = fi[orphaned][order]
        first = np.ones(len(order), bool)
        first[1:] = sorted_faces[1:] != sorted_faces[:-1]
        mask[orphaned[order[first]]] = False
    source = np.nonzero(~mask)[0]
    return _take(binding, source), source
