"""k-nearest-neighbour graph between strands (roots plus shape), for the colour-consistency loss.

Each strand is described by a feature vector: its root, followed by ``shape_weight`` times its
root-relative points at a few places along it (``samples`` fractions of its points, strands
resampled to equal arc length first). Two strands are close when they grow from nearby roots
*and* run alongside each other; ``shape_weight = 0`` gives plain root neighbours.

The graph is stored as ``neighbours [m, k]`` (``Strands.neighbours``; strand i's k nearest, self
excluded, nearest first). :func:`knn_edges` turns it into the undirected edge list the loss
``λ_c Σ_i Σ_{j∈N(i)} ‖c_i − c_j‖²`` sums over: ``"union"`` (i~j if either lists the other, a
symmetric graph), ``"mutual"`` (both list each other) or ``"directed"`` (as listed).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

EDGE_MODES = ("union", "mutual", "directed")


def strand_features(strands: np.ndarray, shape_weight: float = 1.0,
                    samples=(1 / 3, 2 / 3, 1.0)) -> np.ndarray:
    """``[m, 3 + 3·len(samples)]`` float64 features of strands ``[m, n, 3]`` (metres)."""
    strands = np.asarray(strands, np.float64)
    if strands.ndim != 3 or strands.shape[2] != 3:
        raise ValueError(f"strand_features: expected [m, n, 3], got {strands.shape}")
    if not np.isfinite(strands).all():
        raise ValueError("strand_features: strands contain NaN/inf (clean them first)")
    n = strands.shape[1]
    root = strands[:, 0]
    idx = np.clip(np.round(np.asarray(samples) * (n - 1)).astype(int), 0, n - 1)
    shape = (strands[:, idx] - root[:, None]).reshape(len(strands), -1)
    # scaled so that shape_weight = 1 weighs the shape like one point's worth of distance
    return np.concatenate([root, shape_weight * shape / np.sqrt(len(idx))], axis=1)


def strand_knn(strands: np.ndarray, k: int = 8, *, shape_weight: float = 1.0,
               samples=(1 / 3, 2 / 3, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(neighbours ``[m, k]`` int64, distances ``[m, k]`` in feature space), self excluded."""
    feats = strand_features(strands, shape_weight, samples)
    m = len(feats)
    if not 1 <= k < m:
        raise ValueError(f"strand_knn: k={k} must be in [1, {m - 1}] for {m} strands")
    dist, nb = cKDTree(feats).query(feats, k=k + 1)
    # drop self; with duplicate strands self may not come first, so remove it by value
    is_self = nb == np.arange(m)[:, None]
    has_self = is_self.any(axis=1)
    keep = ~is_self
    keep[~has_self, -1] = False           # self not found (ties): drop the farthest instead
    nb = nb[keep].reshape(m, k)
    dist = dist[keep].reshape(m, k)
    return nb.astype(np.int64), dist


def knn_edges(neighbours: np.ndarray, mode: str = "union") -> np.ndarray:
    """Edges ``[E, 2]`` int64 from ``neighbours [m, k]``; undirected modes give i < j, unique, sorted."""
    if mode not in EDGE_MODES:
        raise ValueError(f"knn_edges: mode={mode!r}; choose one of {', '.join(EDGE_MODES)}")
    nb = np.asarray(neighbours, np.int64)
    m, k = nb.shape
    src = np.repeat(np.arange(m), k)
    dst = nb.reshape(-1)
    if mode == "directed":
        return np.stack([src, dst], axis=1)
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    key = lo * m + hi
    uniq, count = np.unique(key, return_counts=True)
    if mode == "mutual":
        uniq = uniq[count == 2]           # listed from both ends (each end lists a strand once)
    return np.stack([uniq // m, uniq % m], axis=1)
