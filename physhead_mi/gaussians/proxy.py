"""Triangle hulls that find every ray crossing of a Gaussian (the hit proxy of ``gaussian_splat``).

Each Gaussian gets an icosahedron (20 triangles) scaled to *circumscribe* the ellipsoid at
``extent`` standard deviations: the unit-sphere template is scaled by 1 / inradius (its faces touch
the sphere from outside) times a small safety margin, then mapped by ``R · diag(h)``,
``h = extent · sqrt(σ² + s²)`` with ``s`` the pixel footprint the hull must also cover (0 without
the footprint filter). An affine image of a polytope that contains the unit ball contains the
affine image of the ball, so every ray through the ellipsoid crosses the hull. Triangles are hit
robustly at any thickness (Mitsuba's analytic ``ellipsoids`` are not, see the notes).

Faces are oriented outwards; the integrator keeps entry hits (``n · d < 0``) and skips exits using
:func:`face_normals_local` (in the hull's unit-template frame). Mitsuba meshes are two-sided, so
every exit costs the integrator a loop iteration; when all rays come from one point (the centre
of a pinhole ``perspective`` sensor), ``cull_origin`` drops the faces that point cannot see: a
ray from it can only leave the (convex) hull through them. They become degenerate triangles
(three equal indices), which ray tracers never hit, so the mesh keeps its size.
"""

from __future__ import annotations

import numpy as np

FACES_PER_GAUSSIAN = 20
VERTS_PER_GAUSSIAN = 12
HULL_MARGIN = 1.01  # float32 vertices and Embree's watertight test need a little slack
CULL_SLACK = 1e-3  # faces seen edge-on (within this, template units) stay: an exit kept is harmless


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """Unit-circumradius icosahedron: vertices [12, 3] float64, outward faces [20, 3]."""
    p = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
                  [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    # orient every face outwards (its normal points away from the centre)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[f].mean(axis=1)) < 0
    f[flip] = f[flip][:, ::-1]
    return v, f


_V, _F = _icosahedron()
_INRADIUS = float(np.min(np.abs(np.einsum(
    "ij,ij->i",
    np.cross(_V[_F[:, 1]] - _V[_F[:, 0]], _V[_F[:, 2]] - _V[_F[:, 0]]) /
    np.linalg.norm(np.cross(_V[_F[:, 1]] - _V[_F[:, 0]], _V[_F[:, 2]] - _V[_F[:, 0]]), axis=1,
                   keepdims=True),
    _V[_F[:, 0]]))))
TEMPLATE_VERTICES = (_V / _INRADIUS * HULL_MARGIN).astype(np.float32)  # [12, 3] contains unit ball
TEMPLATE_FACES = _F.astype(np.uint32)                                    # [20, 3]


def face_normals_local() -> np.ndarray:
    """Outward normals [20, 3] of the template faces (unit-ball frame, before ``R · diag(h)``).

    A world normal is ``R · diag(1/h) · n``, so ``sign(n_world · d) = sign(n · diag(1/h) Rᵀ d)``.
    """
    v = TEMPLATE_VERTICES.astype(np.float64)
    n = np.cross(v[_F[:, 1]] - v[_F[:, 0]], v[_F[:, 2]] - v[_F[:, 0]])
    return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)


def hull_buffers(data, extent: float, footprint=None, cull_origin=None):
    """Vertex positions ``[N·12·3]`` and faces ``[N·20·3]`` (flat Dr.Jit arrays) for the hulls.

    ``data``: flat ``mi.Float`` in Mitsuba's ellipsoid layout ``[N·10]`` (centre, scale, quat xyzw);
    ``footprint``: ``mi.Float [N]`` metres the hull must also cover (σ → sqrt(σ² + s²)), or None;
    ``cull_origin``: a point (metres, 3 floats) all rays will start from or pass through, or None:
    faces facing away from it (never entered by such rays) are made degenerate.
    Quaternions are normalised here (optimizers let them drift).
    """
    import drjit as dr
    import mitsuba as mi

    data = dr.detach(data)
    n = dr.width(data) // 10
    idx = dr.arange(mi.UInt32, n)
    centre = mi.Point3f(*[dr.gather(mi.Float, data, idx * 10 + k) for k in range(3)])
    scale = mi.Vector3f(*[dr.gather(mi.Float, data, idx * 10 + 3 + k) for k in range(3)])
    q = mi.Quaternion4f(*[dr.gather(mi.Float, data, idx * 10 + 6 + k) for k in range(4)])
    rot = dr.quat_to_matrix(mi.Matrix3f, dr.normalize(q))
    if footprint is not None:
        s = dr.detach(footprint)
        scale = dr.sqrt(dr.square(scale) + dr.square(s))
    h = scale * extent
    vertices = dr.empty(mi.Float, n * VERTS_PER_GAUSSIAN * 3)
    for k in range(VERTS_PER_GAUSSIAN):
        t = mi.Vector3f(*[float(c) for c in TEMPLATE_VERTICES[k]])
        p = centre + rot @ (h * t)
        base = (idx * VERTS_PER_GAUSSIAN + k) * 3
        for c in range(3):
            dr.scatter(vertices, p[c], base + c)
    c_t = None
    if cull_origin is not None:  # the origin in each hull's template frame: diag(1/h) Rᵀ (c − μ)
        c = mi.Point3f(*[float(v) for v in cull_origin])
        c_t = (rot.T @ (c - centre)) / h
    normals = face_normals_local()
    faces = dr.empty(mi.UInt32, n * FACES_PER_GAUSSIAN * 3)
    for k in range(FACES_PER_GAUSSIAN):
        base = (idx * FACES_PER_GAUSSIAN + k) * 3
        first = idx * VERTS_PER_GAUSSIAN + int(TEMPLATE_FACES[k, 0])
        keep = mi.Bool(True)
        if c_t is not None:  # visible from c: c lies on the outer side of the face's plane
            nk = mi.Vector3f(*[float(v) for v in normals[k]])
            plane = float(np.dot(normals[k], TEMPLATE_VERTICES[TEMPLATE_FACES[k, 0]]))
            keep = dr.dot(nk, c_t) > plane - CULL_SLACK
        for j in range(3):
            vert = idx * VERTS_PER_GAUSSIAN + int(TEMPLATE_FACES[k, j])
            dr.scatter(faces, dr.select(keep, vert, first), base + j)
    dr.eval(vertices, faces)
    return vertices, faces
