"""Strands from other tools placed on the head — or refused.

Strand files live in their authors' frames (a USC-HairSalon head near y ≈ 1.7 m, a
NeuralHaircut ``.ply`` in its scene's units). Two tools:

- :func:`fit_similarity_to_scalp` — the similarity transform ``x ↦ s·R·x + t`` that puts the
  roots on the scalp of a head mesh: a coarse start (medians, robust spreads), then robust
  symmetric ICP with Umeyama's closed-form similarity (roots of strands that do not start on a
  scalp are outliers and weigh nothing);
- :func:`check_roots_on_scalp` — refuses strands whose roots are farther than a tolerance from
  the scalp, or that start inside the head, with the file, how many strands and how far, and the
  option that fixes it.

Units are metres, FLAME's frame (y up); the head is ``vertices [V, 3]``, ``faces [F, 3]`` and a
per-vertex ``scalp_mask [V]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import PhysheadError


class StrandPlacementError(PhysheadError):
    """Strands that do not sit on the head they are given to."""


@dataclass
class Similarity:
    """``x ↦ scale · R · x + t`` (``R [3, 3]`` a rotation, ``t [3]`` metres)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x, np.float64) @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        """``[4, 4]``: the ``to_world`` of a scene file."""
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.scale * self.R, self.t
        return M


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> Similarity:
    """The least-squares similarity taking ``src [N, 3]`` onto ``dst [N, 3]`` (Umeyama 1991)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = float(np.sum(w * np.sum(a * a, axis=1)))
    scale = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 else 1.0
    return Similarity(scale, R, mu_d - scale * R @ mu_s)


def scalp_points(vertices: np.ndarray, faces: np.ndarray, scalp_mask: np.ndarray, count: int = 50000,
                 seed: int = 0) -> np.ndarray:
    """Points area-uniform on the scalp triangles (every vertex in the mask) ``[count, 3]``."""
    from .roots import sample_scalp

    f = np.asarray(faces)[np.all(np.asarray(scalp_mask, bool)[np.asarray(faces)], axis=1)]
    if not len(f):
        raise StrandPlacementError("the head has no scalp triangles (every vertex in the scalp mask)")
    return sample_scalp(vertices, f, count, seed=seed)


def fit_similarity_to_scalp(roots: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                            scalp_mask: np.ndarray, *, iterations: int = 150, robust: float = 3.0,
                            seed: int = 0) -> Similarity:
    """The similarity that puts ``roots [m, 3]`` onto the scalp (see the module docstring).

    Robust, symmetric ICP: roots → nearest scalp point with Cauchy weights at ``robust`` × the
    median distance (roots off the scalp weigh nothing), plus scalp → nearest inlier root (the
    roots must cover the scalp, which pins the sliding along it that a one-sided fit leaves
    free); Umeyama's weighted similarity each step. Measured on the bundled head with 10 %
    outlier roots: 5.4 mm mean root error at 400 roots, 2.4 mm at 3000 (the coverage term is
    only as exact as the roots sample the scalp).
    """
    from scipy.spatial import cKDTree

    roots = np.asarray(roots, np.float64)
    if roots.ndim != 2 or roots.shape[1] != 3 or len(roots) < 3 or not np.isfinite(roots).all():
        raise StrandPlacementError(f"placement needs ≥ 3 finite roots [m, 3], got {roots.shape}")
    target = scalp_points(vertices, faces, scalp_mask, seed=seed)
    tree = cKDTree(target)
    cover = target[np.random.default_rng(seed).choice(len(target), min(len(target), 2 * len(roots)),
                                                      replace=False)]
    c_r, c_s = np.median(roots, axis=0), np.median(target, axis=0)
    spread_r = np.median(np.linalg.norm(roots - c_r, axis=1))
    spread_s = np.median(np.linalg.norm(target - c_s, axis=1))
    if spread_r <= 0:
        raise StrandPlacementError("placement: all roots are at one point")
    # coarse start: medians on medians, robust spreads; the axes as read (the readers' ``up``
    # option turns files y-up), refined by the ICP
    cur = Similarity(spread_s / spread_r, np.eye(3), c_s - spread_s / spread_r * c_r)
    for _ in range(iterations):
        moved = cur.apply(roots)
        d1, i1 = tree.query(moved)
        sc = robust * max(float(np.median(d1)), 1e-5)
        w1 = 1.0 / (1.0 + (d1 / sc) ** 2)
        inl = moved[w1 > 0.5]
        d2, i2 = cKDTree(inl).query(cover)
        w2 = (len(roots) / len(cover)) / (1.0 + (d2 / sc) ** 2)
        step = umeyama(np.concatenate([moved, inl[i2]]), np.concatenate([target[i1], cover]),
                       np.concatenate([w1, w2]))
        cur = Similarity(step.scale * cur.scale, step.R @ cur.R, step.scale * step.R @ cur.t + step.t)
        if abs(step.scale - 1) < 1e-7 and np.abs(step.R - np.eye(3)).max() < 1e-7 and \
                np.abs(step.t).max() < 1e-7:
            break
    return cur


def root_distances(roots: np.ndarray, vertices: np.ndarray, faces: np.ndarray, scalp_mask: np.ndarray) -> np.ndarray:
    """Distance ``[m]`` (metres) of each root to the nearest point of the scalp surface."""
    from ..mesh_proximity import closest_points

    f = np.asarray(faces)[np.all(np.asarray(scalp_mask, bool)[np.asarray(faces)], axis=1)]
    return closest_points(vertices, f, roots)[0]


def check_roots_on_scalp(strands: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                         scalp_mask: np.ndarray, *, tolerance: float = 0.005, inside_depth: float = 0.002,
                         source: str = "strands", allowed_fraction: float = 0.0) -> dict:
    """Refuse strands that do not start on the scalp (see the module docstring).

    ``strands [m, n, 3]`` metres; ``tolerance`` metres (default 5 mm) on the root–scalp distance;
    a strand whose second point lies deeper than ``inside_depth`` inside the head starts inside
    it. Up to ``allowed_fraction`` of the strands may fail. Returns the statistics
    (``max_root_mm``, ``median_root_mm``, ``far``, ``inside``) when the strands pass.
    """
    from ..mesh_proximity import signed_distance

    s = np.asarray(strands, np.float64)
    if s.ndim != 3 or s.shape[2] != 3 or s.shape[1] < 2:
        raise StrandPlacementError(f"{source}: strands must be [m, n ≥ 2, 3], got {s.shape}")
    d = root_distances(s[:, 0], vertices, faces, scalp_mask)
    far = d > tolerance
    inside = signed_distance(vertices, faces, s[:, 1]) < -inside_depth
    m = len(s)
    stats = {"strands": m, "max_root_mm": float(d.max() * 1e3), "median_root_mm": float(np.median(d) * 1e3),
             "far": int(far.sum()), "inside": int(inside.sum())}
    fix = ("give the file's placement: to_world (<transform name=\"to_world\"> on strand_hair; "
           "<string name=\"to_world\" value=\"s tx ty tz\"/> or 16 numbers on <groom type=\"file\"> "
           "and in the hair fit, -D to_world=...), or placement=\"auto\" to fit the roots onto the scalp")
    if far.sum() > allowed_fraction * m:
        raise StrandPlacementError(
            f"{source}: {far.sum()} of {m} strands have roots farther than {tolerance * 1e3:g} mm from the "
            f"scalp (median {stats['median_root_mm']:.1f} mm, max {stats['max_root_mm']:.1f} mm): "
            f"the strands are in another frame or unit, or grown on another head; {fix}")
    if inside.sum() > allowed_fraction * m:
        raise StrandPlacementError(
            f"{source}: {inside.sum()} of {m} strands start inside the head (their second point "
            f"deeper than {inside_depth * 1e3:g} mm); {fix}")
    return stats


PLACEMENTS = ("none", "auto")


def parse_to_world(text) -> np.ndarray | None:
    """A ``to_world`` given as text: 16 numbers (row-major 4 × 4), or ``"s"``, ``"s tx ty tz"``
    (uniform scale, then translation, metres); empty / None → None. An ``[4, 4]`` array passes."""
    if text is None:
        return None
    if not isinstance(text, str):
        M = np.asarray(text, np.float64)
        if M.shape != (4, 4):
            raise StrandPlacementError(f"to_world must be 4 x 4, got {M.shape}")
        return M
    vals = [float(v) for v in text.replace(",", " ").split()]
    if not vals:
        return None
    M = np.eye(4)
    if len(vals) == 16:
        M = np.asarray(vals).reshape(4, 4)
    elif len(vals) in (1, 4):
        M[:3, :3] *= vals[0]
        M[:3, 3] = vals[1:4] if len(vals) == 4 else 0.0
    else:
        raise StrandPlacementError(f"to_world {text!r}: give 16 numbers (4 x 4, row-major), "
                                   f"'s' or 's tx ty tz'")
    if not np.isfinite(M).all() or abs(np.linalg.det(M[:3, :3])) < 1e-12:
        raise StrandPlacementError(f"to_world {text!r}: not an invertible finite transform")
    return M


def place_strands(strands: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  scalp_mask: np.ndarray, *, to_world=None, placement: str = "none",
                  source: str = "strands", tolerance: float = 0.005,
                  allowed_fraction: float = 0.0, seed: int = 0) -> tuple[np.ndarray, dict]:
    """Strands ``[m, n, 3]`` from a file's frame onto the head, then checked.

    ``to_world`` (``[4, 4]``, applied first) is the file's placement as the user knows it;
    ``placement="auto"`` then fits the similarity that puts the roots on the scalp
    (:func:`fit_similarity_to_scalp`); finally :func:`check_roots_on_scalp` refuses roots
    farther than ``tolerance`` (metres) from the scalp or strands starting inside the head,
    naming ``source``. Returns ``(placed strands float64, stats)`` (stats: the check's numbers,
    ``placement``, and the fitted ``to_world`` matrix under ``"matrix"`` when automatic)."""
    if placement not in PLACEMENTS:
        raise StrandPlacementError(f"{source}: placement={placement!r}; choose one of "
                                   f"{', '.join(PLACEMENTS)}")
    s = np.asarray(strands, np.float64)
    if s.ndim != 3 or s.shape[2] != 3:
        raise StrandPlacementError(f"{source}: strands must be [m, n, 3], got {s.shape}")
    M = parse_to_world(to_world)
    if M is not None:
        s = s @ M[:3, :3].T + M[:3, 3]
    info = {"placement": placement}
    if placement == "auto":
        sim = fit_similarity_to_scalp(s[:, 0], vertices, faces, scalp_mask, seed=seed)
        s = sim.apply(s.reshape(-1, 3)).reshape(s.shape)
        info["matrix"] = (sim.matrix() @ (M if M is not None else np.eye(4))).tolist()
        info["scale"] = sim.scale
    stats = check_roots_on_scalp(s, vertices, faces, scalp_mask, tolerance=tolerance,
                                 source=source, allowed_fraction=allowed_fraction)
    return s, {**stats, **info}
