"""Uniform arc-length resampling of hair strands (vectorized NumPy, ragged or dense input).

A strand is a polyline ``(n_i, 3)``. :func:`resample_arclength` puts ``n`` points on every strand
at arc lengths ``s_j = j · L / (n − 1)``, ``j = 0 … n−1``, by linear interpolation on the input
polyline, so the first and last points are kept exactly and the output polyline's segments all
have the same length (up to the chords of the input's corners).

All strands are handled in one pass without a Python loop over strands: every point gets a key
``2·strand + t`` (``t`` in [0, 1] its normalized arc length; the factor 2 keeps strands apart), and
one ``np.searchsorted`` finds the input segment of every output sample.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def flatten_strands(points) -> tuple[np.ndarray, np.ndarray]:
    """``points`` (dense ``[m, n, 3]`` or a sequence of ``(n_i, 3)``) → (``[P, 3]`` float64, counts ``[m]``)."""
    if isinstance(points, np.ndarray) and points.dtype != object:
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"strands: expected an array [m, n, 3], got shape {points.shape}")
        m, n, _ = points.shape
        return points.reshape(-1, 3).astype(np.float64, copy=False), np.full(m, n, dtype=np.int64)
    arrays = []
    for i, p in enumerate(points):
        a = np.asarray(p, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"strands: strand {i} has shape {a.shape}, expected (n_i, 3)")
        arrays.append(a)
    counts = np.array([len(a) for a in arrays], dtype=np.int64)
    flat = np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 3))
    return flat, counts


def strand_lengths(points) -> np.ndarray:
    """Arc length of every strand, ``[m]`` (units of the input)."""
    flat, counts = flatten_strands(points)
    seglen, _ = _segment_lengths(flat, counts)
    ends = np.cumsum(counts)
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    starts = ends - counts
    # the segments of strand i are flat indices starts[i] … ends[i]-2
    last = np.maximum(ends - 1, starts)
    return cum[last] - cum[starts]


def _segment_lengths(flat: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of the ``P−1`` consecutive-point segments; the ones that join two strands are 0."""
    d = np.diff(flat, axis=0)
    seglen = np.sqrt(np.einsum("ij,ij->i", d, d)) if len(flat) > 1 else np.zeros(0)
    ends = np.cumsum(counts)
    joins = ends[:-1] - 1  # segment from the last point of strand i to the first of strand i+1
    joins = joins[(joins >= 0) & (joins < len(seglen))]
    seglen[joins] = 0.0
    return seglen, joins


def resample_arclength(points, n: int, *, dtype=None) -> np.ndarray:
    """Resample every strand to ``n`` points equally spaced in arc length.

    Parameters
    ----------
    points : ``[m, n_in, 3]`` array or a sequence of ``(n_i, 3)`` arrays (ragged)
        Strand polylines, any length unit. Strands with one point give ``n`` copies of it; a
        strand of zero length (all points equal) likewise. Zero-length segments inside a strand
        are skipped naturally (they take no arc length).
    n : int
        Points per output strand, ``n >= 2``.
    dtype : optional
        Output dtype; default: the input's floating dtype (float64 for lists / integers).

    Returns
    -------
    ``[m, n, 3]`` array. Raises ``ValueError`` for ``n < 2``, strands with no points, or NaN/inf.
    """
    n = int(n)
    if n < 2:
        raise ValueError(f"resample_arclength: n must be >= 2, got {n}")
    out_dtype = dtype or _input_dtype(points)
    flat, counts = flatten_strands(points)
    return resample_flat(flat, counts, n, out_dtype)


def resample_flat(flat: np.ndarray, counts: np.ndarray, n: int, out_dtype=np.float64,
                  attributes=()):
    """:func:`resample_arclength` on concatenated points ``[P, 3]`` and ``counts [m]``.

    ``attributes``: per-point arrays ``[P, …]`` (thickness, colours) interpolated with the same
    weights; when given, returns ``(points [m, n, 3], [each attribute [m, n, …]])``.
    """
    n = int(n)
    if n < 2:
        raise ValueError(f"resample_arclength: n must be >= 2, got {n}")
    flat = np.asarray(flat, np.float64)
    counts = np.asarray(counts, np.int64)
    m = len(counts)
    if m == 0:
        return np.zeros((0, n, 3), dtype=out_dtype)
    if np.any(counts == 0):
        bad = np.flatnonzero(counts == 0)
        raise ValueError(f"resample_arclength: strand(s) {bad[:10].tolist()} have no points "
                         f"({len(bad)} in all); clean the strands first")
    if not np.isfinite(flat).all():
        finite = np.isfinite(flat).all(axis=1)
        strand_of = np.repeat(np.arange(m), counts)
        bad = np.unique(strand_of[~finite])
        raise ValueError(f"resample_arclength: NaN/inf points in strand(s) {bad[:10].tolist()} "
                         f"({len(bad)} in all); clean the strands first")
    reps = _single_point_repeats(counts)
    if reps is not None:
        flat = np.repeat(flat, reps, axis=0)
        attributes = [np.repeat(np.asarray(a), reps, axis=0) for a in attributes]
        counts = np.where(counts == 1, 2, counts)

    ends = np.cumsum(counts)
    starts = ends - counts
    seglen, _ = _segment_lengths(flat, counts)
    cum = np.concatenate([[0.0], np.cumsum(seglen)])       # global running arc length
    length = cum[ends - 1] - cum[starts]                   # [m]
    has_length = length > 0
    # key = 2i + (cum − cum[start_i]) / L_i = cum·a_i + b_i: two repeats instead of a dozen
    # full-size temporaries (the loads of 60 000 × 100-point strands are memory bound)
    inv = np.where(has_length, 1.0 / np.where(has_length, length, 1.0), 0.0)
    key = cum * np.repeat(inv, counts) + np.repeat(2.0 * np.arange(m) - cum[starts] * inv, counts)
    if not has_length.all():                               # zero-length strands: by point index
        zero = np.flatnonzero(~has_length)
        idx = point_index(starts, counts, zero)
        j_in = idx - np.repeat(starts[zero], counts[zero])
        key[idx] = 2.0 * np.repeat(zero, counts[zero]) + j_in / np.repeat(counts[zero] - 1, counts[zero])

    u = np.linspace(0.0, 1.0, n)
    target = (2.0 * np.arange(m)[:, None] + u[None, :]).ravel()   # [m·n]
    k = np.searchsorted(key, target, side="right") - 1
    s_rep = np.repeat(starts, n)
    k = np.clip(k, s_rep, np.repeat(ends, n) - 2)                # segment start index in strand
    k0, k1 = key[k], key[k + 1]
    dk = k1 - k0
    w = np.where(dk > 0, (target - k0) / np.where(dk > 0, dk, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)

    def lerp(a):
        a = np.asarray(a, np.float64)
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        return (a[k] * (1.0 - ww) + a[k + 1] * ww).reshape((m, n) + a.shape[1:])

    out = lerp(flat)
    out[:, 0] = flat[starts]       # keep roots and tips bit-exact
    out[:, -1] = flat[ends - 1]
    out = out.astype(out_dtype, copy=False)
    if attributes:
        return out, [lerp(a).astype(np.asarray(a).dtype, copy=False) for a in attributes]
    return out


def _single_point_repeats(counts: np.ndarray):
    """Per-point repeat counts that duplicate the point of every one-point strand (or None)."""
    single = counts == 1
    if not single.any():
        return None
    reps = np.ones(int(counts.sum()), dtype=np.int64)
    reps[(np.cumsum(counts) - 1)[single]] = 2
    return reps


def _input_dtype(points):
    if isinstance(points, np.ndarray) and points.dtype != object:
        return points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    if isinstance(points, Sequence) and len(points) > 0:
        first = np.asarray(points[0])
        if np.issubdtype(first.dtype, np.floating):
            return first.dtype
    return np.float64


def point_index(offsets: np.ndarray, counts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Flat point indices of strands ``idx`` (in that order), without a Python loop."""
    c = counts[idx]
    first = np.cumsum(c) - c
    return np.arange(int(c.sum())) - np.repeat(first, c) + np.repeat(offsets[idx], c)
