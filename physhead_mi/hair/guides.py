"""Guide choice: which strands of a groom are simulated (farthest-point sampling of the roots).

The simulator (:mod:`physhead_mi.sim`) simulates the chosen guides and carries their motion to
every strand (:mod:`physhead_mi.sim.guides`); the procedural groom uses the same sampling for
its clump centres.
"""

from __future__ import annotations

import numpy as np

from ..errors import check_finite

__all__ = ["farthest_point_sampling", "select_guides"]


def farthest_point_sampling(points: np.ndarray, count: int, start: int | None = None) -> np.ndarray:
    """Indices ``[count]`` of points ``[M, 3]`` chosen greedily farthest from those already chosen.

    Deterministic: starts at ``start`` (default: the point nearest the centroid).
    """
    points = check_finite("points", points)
    M = len(points)
    if not 1 <= count <= M:
        raise ValueError(f"farthest_point_sampling: count must be in [1, {M}], got {count}")
    if start is None:
        start = int(np.argmin(np.linalg.norm(points - points.mean(0), axis=1)))
    idx = np.empty(count, np.int64)
    idx[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, count):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


def select_guides(dense_rest: np.ndarray, count: int, points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(indices [G], guides [G, points, 3])``: FPS on the roots, arc-length resampled."""
    idx = farthest_point_sampling(dense_rest[:, 0], count)
    guides = dense_rest[idx]
    if points is not None and points != dense_rest.shape[1]:
        from .resample import resample_arclength

        guides = resample_arclength(guides, points)
    return idx, np.asarray(guides, np.float64)
