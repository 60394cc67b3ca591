"""Head colliders in the head frame: spheres, capsules and a signed-distance grid of a mesh.

Everything here is NumPy (float64) and static: colliders are built once per scene. The solver
evaluates the same signed distances in Dr.Jit (``solver.py``); :func:`signed_distance` here is
the reference it is tested against and what ``stats`` use.

The grid SDF of a triangle mesh (:func:`physhead_mi.mesh_proximity.signed_distance`): the
unsigned distance at every grid node is the exact distance to the nearest of the ``candidates``
triangles whose centroids are closest; the sign comes from the interpolated vertex normal at the
closest point (inside = behind the surface), which also works for meshes with holes such as
FLAME's neck and eyes. Near the surface — all a collider needs — this is the
exact distance; far from it the candidate search may overestimate it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..mesh_proximity import signed_distance as mesh_signed_distance

__all__ = ["SDFGrid", "Colliders", "bake_sdf", "fit_spheres", "signed_distance", "build_colliders"]


@dataclass
class SDFGrid:
    """Signed distance samples on a regular grid (head frame).

    ``values [nx, ny, nz]`` metres (negative inside), node ``(i, j, k)`` at ``origin + (i, j, k)·spacing``.
    """
    origin: np.ndarray   # [3] metres
    spacing: float       # metres
    values: np.ndarray   # [nx, ny, nz] metres

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)

    def sample(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear distance ``[P]`` and its gradient ``[P, 3]`` at points ``p [P, 3]`` (clamped to the grid)."""
        res = np.array(self.values.shape)
        u = (np.asarray(p, np.float64) - self.origin) / self.spacing
        u = np.clip(u, 0.0, res - 1 - 1e-6)
        i0 = np.floor(u).astype(np.int64)
        f = u - i0
        v = self.values
        c = np.zeros((len(u), 2, 2, 2))
        for a in (0, 1):
            for b in (0, 1):
                for e in (0, 1):
                    c[:, a, b, e] = v[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + e]
        fx, fy, fz = f[:, 0, None, None], f[:, 1, None], f[:, 2]
        cx = c[:, 0] * (1 - fx) + c[:, 1] * fx            # [P, 2, 2]
        cxy = cx[:, 0] * (1 - fy) + cx[:, 1] * fy         # [P, 2]
        d = cxy[:, 0] * (1 - fz) + cxy[:, 1] * fz
        gz = cxy[:, 1] - cxy[:, 0]
        gy = (cx[:, 1] - cx[:, 0])[:, 0] * (1 - fz) + (cx[:, 1] - cx[:, 0])[:, 1] * fz
        dxp = c[:, 1] - c[:, 0]                            # [P, 2, 2] along x
        dx_y = dxp[:, 0] * (1 - fy) + dxp[:, 1] * fy
        gx = dx_y[:, 0] * (1 - fz) + dx_y[:, 1] * fz
        return d, np.stack([gx, gy, gz], axis=1) / self.spacing


def close_holes(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Close every boundary loop with a fan around its centroid (consistent winding).

    An open mesh (FLAME's neck, a mouth slit) has no inside near its holes; closed, the sign
    of the distance is that of a solid head.
    """
    f = np.asarray(faces, np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = {tuple(e) for e in directed.tolist()}
    # a boundary edge a→b has no twin b→a; the fan triangle runs b→a→centre
    nxt = {}
    for a, b in directed.tolist():
        if (b, a) not in key:
            nxt[b] = a
    v = [np.asarray(vertices, np.float64)]
    new_f = [f]
    count = len(vertices)
    seen = set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, cur = [], start
        while cur not in seen and cur in nxt:
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        if len(loop) < 3:
            continue
        v.append(v[0][loop].mean(0, keepdims=True))
        loop = np.array(loop)
        new_f.append(np.stack([loop, np.roll(loop, -1), np.full(len(loop), count)], axis=1))
        count += 1
    return np.concatenate(v), np.concatenate(new_f)


def bake_sdf(vertices: np.ndarray, faces: np.ndarray, resolution: int = 64, margin: float = 0.03,
             candidates: int = 12) -> SDFGrid:
    """Signed distance grid of the mesh ``vertices [V, 3]``, ``faces [F, 3]`` (head frame, metres)."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if not np.isfinite(vertices).all():
        raise ValueError("bake_sdf: mesh vertices contain NaN/inf")
    lo, hi = vertices.min(0) - margin, vertices.max(0) + margin
    spacing = float((hi - lo).max() / (resolution - 1))
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    vertices, faces = close_holes(vertices, faces)
    values = mesh_signed_distance(vertices, faces, grid, candidates).reshape(*shape)
    return SDFGrid(origin=lo, spacing=spacing, values=values)


def groom_sdf(model, resolution: int = 48, margin: float = 0.05):
    """The head's signed distance for :func:`physhead_mi.hair.groom.generate_groom`'s ``sdf``:
    a callable ``points [N, 3] -> (distance [N] m, unit gradient [N, 3])`` from a grid baked of
    ``model``'s skin (``faces`` where it has them, else ``f``); None for a sphere head
    (``analytic_sphere``: the groom uses the exact sphere)."""
    if getattr(model, "analytic_sphere", False):
        return None
    v = np.asarray(model.v_template, np.float64)
    faces = getattr(model, "faces", None)
    grid = bake_sdf(v, np.asarray(model.f, np.int64) if faces is None else faces, resolution=resolution, margin=margin)

    def sample(p):
        d, g = grid.sample(p)
        return d, g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
    return sample


def fit_spheres(grid: SDFGrid, count: int = 12) -> list[tuple[np.ndarray, float]]:
    """Greedy inscribed spheres: repeatedly take the deepest grid node not yet covered."""
    nodes = np.stack(np.meshgrid(*[grid.origin[i] + grid.spacing * np.arange(grid.shape[i])
                                   for i in range(3)], indexing="ij"), axis=-1).reshape(-1, 3)
    depth = -grid.values.reshape(-1)
    inside = depth > 0
    nodes, depth = nodes[inside], depth[inside]
    if len(nodes) == 0:
        raise ValueError("fit_spheres: the mesh has no inside (is it closed and outward-facing?)")
    covered = np.zeros(len(nodes), bool)
    spheres = []
    for _ in range(count):
        free = np.where(~covered)[0]
        if len(free) == 0:
            break
        i = free[np.argmax(depth[free])]
        c, r = nodes[i], float(depth[i])
        spheres.append((c.copy(), r))
        covered |= np.linalg.norm(nodes - c, axis=1) < r + 0.5 * depth
    return spheres


@dataclass
class Colliders:
    """The head's colliders (head frame): analytic spheres/capsules and at most one SDF grid."""
    spheres: list = field(default_factory=list)    # [(center [3], radius)]
    capsules: list = field(default_factory=list)   # [(a [3], b [3], radius)]
    grid: SDFGrid | None = None

    def names(self) -> list[str]:
        return (["sphere"] * len(self.spheres) + ["capsule"] * len(self.capsules)
                + (["sdf"] if self.grid is not None else []))


def signed_distance(col: Colliders, p: np.ndarray) -> np.ndarray:
    """Minimum signed distance ``[P]`` of points ``p [P, 3]`` (head frame) to all colliders."""
    p = np.asarray(p, np.float64)
    d = np.full(len(p), np.inf)
    for c, r in col.spheres:
        d = np.minimum(d, np.linalg.norm(p - c, axis=1) - r)
    for a, b, r in col.capsules:
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-30), 0, 1)
        d = np.minimum(d, np.linalg.norm(p - a - t[:, None] * ab, axis=1) - r)
    if col.grid is not None:
        d = np.minimum(d, col.grid.sample(p)[0])
    return d


_SDF_CACHE: dict = {}


def build_colliders(specs, head) -> Colliders:
    """Colliders from the scene's ``ColliderSpec`` list and the head (see ``run.HeadGeometry``)."""
    col = Colliders()
    for s in specs:
        if s.type == "sphere":
            col.spheres.append((np.array(s.center, float), float(s.radius)))
        elif s.type == "capsule":
            col.capsules.append((np.array(s.a, float), np.array(s.b, float), float(s.radius)))
        elif s.type in ("sdf", "fitted"):
            if head.faces is None:  # an analytic sphere head: its sphere is exact
                col.spheres.append((np.asarray(head.center, float), float(head.radius)))
                continue
            import hashlib

            digest = hashlib.sha1(np.ascontiguousarray(head.vertices, np.float64).tobytes()
                                  + np.ascontiguousarray(head.faces, np.int64).tobytes()).hexdigest()
            key = (digest, s.resolution, s.margin)
            if key not in _SDF_CACHE:
                _SDF_CACHE[key] = bake_sdf(head.vertices, head.faces, s.resolution, s.margin)
            grid = _SDF_CACHE[key]
            if s.type == "sdf":
                if col.grid is not None:
                    raise ValueError("collision: only one <collider type=\"sdf\"> per scene")
                col.grid = grid
            else:
                col.spheres.extend(fit_spheres(grid, s.count))
        else:
            raise ValueError(f"unknown collider type {s.type!r}")
    return col
