"""Strand error: dense strand positions against the ground truth (NumPy, float64)."""

from __future__ import annotations

import numpy as np

from ..errors import PhysheadError


class StrandErrorInputError(PhysheadError, ValueError):
    """Strand arrays that cannot be compared (shapes differ, NaN/inf)."""


def point_distances_mm(pred, gt) -> np.ndarray:
    """Euclidean distance of every point, millimetres ``[m, n]``; ``pred``, ``gt`` ``[m, n, 3]`` m
    (the same strands in the same order and point count)."""
    p, g = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if p.shape != g.shape or p.ndim != 3 or p.shape[-1] != 3:
        raise StrandErrorInputError(f"strands must both be [m, n, 3]; got {p.shape} and {g.shape}")
    if not (np.isfinite(p).all() and np.isfinite(g).all()):
        raise StrandErrorInputError("strands contain NaN/inf")
    return np.linalg.norm(p - g, axis=-1) * 1e3


def strand_error(pred, gt, skip_roots: bool = True) -> dict:
    """``{"mean_mm", "p95_mm", "max_mm"}`` over every point of every strand (roots left out when
    ``skip_roots``: they are pinned to the skull and would dilute the mean)."""
    d = point_distances_mm(pred, gt)
    if skip_roots and d.shape[1] > 1:
        d = d[:, 1:]
    d = d.ravel()
    return {"mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)),
            "max_mm": float(d.max())}


def sequence_error(preds, gts) -> dict:
    """Per-frame :func:`strand_error` of two sequences of ``[m, n, 3]`` and the mean over frames
    of each number (``frames``: list of dicts)."""
    if len(preds) != len(gts):
        raise StrandErrorInputError(f"sequences differ in length: {len(preds)} vs {len(gts)}")
    frames = [strand_error(p, g) for p, g in zip(preds, gts)]
    keys = ("mean_mm", "p95_mm", "max_mm")
    return {"frames": frames, **{k: float(np.mean([f[k] for f in frames])) for k in keys}}
