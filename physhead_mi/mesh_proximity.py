"""Closest points on a triangle mesh and signed distances (NumPy, no spatial-index package).

For each query point the ``candidates`` triangles whose centroids are nearest (``scipy.cKDTree``)
are tested exactly (``trimesh.triangles.closest_point``); the sign comes from the interpolated
vertex normal at the closest point (inside = behind the surface), which also works for meshes
that are not watertight (the head's open neck). Used by the collision SDF bake and by the
strand-placement checks.
"""

from __future__ import annotations

import numpy as np


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, candidates: int = 12):
    """``(distance [P], closest [P, 3], triangle [P])`` of ``points [P, 3]`` on the mesh
    ``vertices [V, 3]``, ``faces [F, 3]`` (metres)."""
    import trimesh
    from scipy.spatial import cKDTree

    tris = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    p = np.asarray(points, np.float64).reshape(-1, 3)
    k = min(candidates, len(tris))
    _, cand = cKDTree(tris.mean(axis=1)).query(p, k=k)
    cand = cand.reshape(len(p), k)
    best = np.full(len(p), np.inf)
    best_pt = np.zeros((len(p), 3))
    best_tri = np.zeros(len(p), np.int64)
    for c in range(k):  # k vectorised passes over all points
        q = trimesh.triangles.closest_point(tris[cand[:, c]], p)
        d = np.linalg.norm(q - p, axis=1)
        better = d < best
        best[better], best_pt[better], best_tri[better] = d[better], q[better], cand[better, c]
    return best, best_pt, best_tri


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, candidates: int = 12,
                    vertex_normals: np.ndarray | None = None) -> np.ndarray:
    """Signed distance ``[P]`` (metres, negative inside) of ``points [P, 3]`` to the mesh."""
    import trimesh

    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    dist, pt, tri = closest_points(vertices, faces, p, candidates)
    if vertex_normals is None:
        vertex_normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    bary = trimesh.triangles.points_to_barycentric(vertices[faces[tri]], pt)
    normal = np.einsum("pk,pkc->pc", bary, np.asarray(vertex_normals)[faces[tri]])
    side = np.einsum("pc,pc->p", p - pt, normal)
    return np.where(side < 0, -dist, dist)
