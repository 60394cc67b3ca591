"""Strand cleaning with a report: NaN/inf points, repeated points, zero-length segments, short strands.

:func:`clean_strands` never changes a point it keeps; it only removes points and strands, and its
:class:`CleanReport` says how many of each, and why, so that a repair is never silent.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .resample import point_index
from .strands import Strands


@dataclass
class CleanConfig:
    """What :func:`clean_strands` removes.

    min_length     strands shorter than this (arc length, metres) are dropped
    min_points     strands with fewer points (after removing points) are dropped; ≥ 2
    merge_distance consecutive points closer than this (metres) are merged (the later one is
                   removed); 0 removes only exact repeats
    nonfinite      "drop_points": remove NaN/inf points (the strand joins its neighbours);
                   "drop_strands": remove every strand with a NaN/inf point
    """

    min_length: float = 1e-3
    min_points: int = 2
    merge_distance: float = 1e-7
    nonfinite: str = "drop_points"

    def __post_init__(self):
        if self.nonfinite not in ("drop_points", "drop_strands"):
            raise ValueError(f"CleanConfig.nonfinite={self.nonfinite!r}; choose 'drop_points' or "
                             "'drop_strands'")
        if self.min_points < 2:
            raise ValueError(f"CleanConfig.min_points={self.min_points}; must be >= 2 (a strand "
                             "needs a segment)")
        if self.min_length < 0 or self.merge_distance < 0:
            raise ValueError("CleanConfig.min_length and merge_distance must be >= 0")


@dataclass
class CleanReport:
    """What :func:`clean_strands` did (counts refer to the input unless said otherwise)."""

    strands_in: int
    points_in: int
    strands_out: int = 0
    points_out: int = 0
    nonfinite_points: int = 0            # NaN/inf points found
    nonfinite_strands: int = 0           # strands that had at least one
    repeated_points: int = 0             # points exactly equal to their predecessor, removed
    zero_length_segments: int = 0        # further segments shorter than merge_distance, merged
    dropped_few_points: int = 0          # strands with < min_points points (after the above)
    dropped_short: int = 0               # strands shorter than min_length
    kept: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # input index per output strand

    @property
    def changed(self) -> bool:
        return self.points_out != self.points_in or self.strands_out != self.strands_in

    def __str__(self) -> str:
        rows = [("strands in / out", f"{self.strands_in} / {self.strands_out}"),
                ("points in / out", f"{self.points_in} / {self.points_out}"),
                ("NaN/inf points (strands)", f"{self.nonfinite_points} ({self.nonfinite_strands})"),
                ("repeated points removed", self.repeated_points),
                ("zero-length segments merged", self.zero_length_segments),
                ("strands with too few points", self.dropped_few_points),
                ("strands too short", self.dropped_short)]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def clean_strands(strands: Strands, config: CleanConfig | None = None) -> tuple[Strands, CleanReport]:
    """Remove bad points and strands; returns (clean strands, report). Vectorized over all points."""
    cfg = config or CleanConfig()
    m, P = len(strands), len(strands.points)
    rep = CleanReport(strands_in=m, points_in=P)
    strand_of = np.repeat(np.arange(m), strands.counts)
    keep = np.ones(P, bool)

    finite = np.isfinite(strands.points).all(axis=1)
    rep.nonfinite_points = int((~finite).sum())
    bad_strand = np.zeros(m, bool)
    bad_strand[strand_of[~finite]] = True
    rep.nonfinite_strands = int(bad_strand.sum())
    keep &= finite
    if cfg.nonfinite == "drop_strands":
        keep &= ~bad_strand[strand_of]

    rep.repeated_points, rep.zero_length_segments, length = _merge_close(
        strands.points, strand_of, keep, cfg.merge_distance, m)

    counts = np.bincount(strand_of[keep], minlength=m)
    few = counts < cfg.min_points
    if cfg.nonfinite == "drop_strands":
        few &= ~bad_strand            # those are counted as NaN/inf strands
    short = ~few & (counts >= cfg.min_points) & (length < cfg.min_length)
    rep.dropped_few_points = int(few.sum())
    rep.dropped_short = int(short.sum())
    alive = (counts >= cfg.min_points) & ~short
    keep &= alive[strand_of]

    rep.kept = np.flatnonzero(alive)
    out = _take_points(strands, keep, counts=np.bincount(strand_of[keep], minlength=m)[alive])
    rep.strands_out, rep.points_out = len(out), len(out.points)
    return out, rep


def _steps(points, strand_of, keep):
    """Over the kept points: (flat index of each step's later point, same strand?, step length).

    The common case (nothing removed yet) needs no gather: plain neighbouring differences.
    """
    if keep.all():
        later = np.arange(1, len(points))
        diff = np.diff(points, axis=0)
        same = strand_of[1:] == strand_of[:-1]
    else:
        idx = np.flatnonzero(keep)
        later = idx[1:]
        diff = points[later] - points[idx[:-1]]
        same = strand_of[later] == strand_of[idx[:-1]]
    return later, same, np.sqrt(np.einsum("ij,ij->i", diff, diff))


def _merge_close(points, strand_of, keep, tol, m) -> tuple[int, int, np.ndarray]:
    """Remove (in ``keep``) points within ``tol`` of the previous kept point of the same strand.

    Returns (exact repeats removed, near repeats merged, arc length per strand after merging).
    """
    repeated = merged = 0
    while True:  # every pass removes at least one point of each run of near-repeats
        if keep.sum() < 2:
            return repeated, merged, np.zeros(m)
        later, same, d = _steps(points, strand_of, keep)
        exact = same & (d == 0)
        close = same & (d <= tol) & ~exact
        if not (exact.any() or close.any()):
            length = np.bincount(strand_of[later], weights=d * same, minlength=m)
            return repeated, merged, length
        # in a run of close points drop only the first per pass, so that spacing is re-measured
        drop = exact | close
        drop[1:] &= ~drop[:-1] | exact[1:]
        repeated += int((drop & exact).sum())
        merged += int((drop & close).sum())
        keep[later[drop]] = False


def _take_points(strands: Strands, keep: np.ndarray, counts: np.ndarray) -> Strands:
    pick = lambda a: None if a is None else a[keep]  # noqa: E731
    return replace(strands, points=strands.points[keep], counts=counts,
                   thickness=pick(strands.thickness), transparency=pick(strands.transparency),
                   colors=pick(strands.colors), neighbours=None, extras=dict(strands.extras))


__all__ = ["CleanConfig", "CleanReport", "clean_strands", "point_index"]
