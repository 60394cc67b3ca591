"""The :class:`Strands` container: a set of hair polylines, ragged or dense, with per-point extras.

Storage is flat (all strands concatenated, root first) plus a count per strand, so a ragged set of
60 000 strands costs two arrays, not 60 000 Python objects; :meth:`Strands.dense` gives the
``[m, n, 3]`` view when every strand has the same number of points.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from .resample import point_index, resample_flat


@dataclass
class Strands:
    """Hair strands, metres, y up (FLAME's frame), every strand ordered root → tip.

    Attributes
    ----------
    points : ``[P, 3]`` float32, all strands' points concatenated
    counts : ``[m]`` int64, points per strand (``counts.sum() == P``)
    thickness : ``[P]`` float32 metres (the `.hair` format's per-point thickness) or None
    transparency : ``[P]`` float32 in [0, 1] or None
    colors : ``[P, 3]`` float32 linear RGB in [0, 1] or None
    neighbours : ``[m, k]`` int64 strand indices (k-NN graph, see :mod:`physhead_mi.hair.neighbours`) or None
    source : where the strands came from (file name) for messages
    """

    points: np.ndarray
    counts: np.ndarray
    thickness: np.ndarray | None = None
    transparency: np.ndarray | None = None
    colors: np.ndarray | None = None
    neighbours: np.ndarray | None = None
    source: str = ""
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        self.counts = np.asarray(self.counts, dtype=np.int64).reshape(-1)
        where = f" ({self.source})" if self.source else ""
        if np.any(self.counts < 0):
            raise ValueError(f"Strands{where}: negative point counts")
        if int(self.counts.sum()) != len(self.points):
            raise ValueError(f"Strands{where}: counts sum to {int(self.counts.sum())} but there are "
                             f"{len(self.points)} points")
        for name, width in (("thickness", 1), ("transparency", 1), ("colors", 3)):
            a = getattr(self, name)
            if a is None:
                continue
            a = np.ascontiguousarray(a, dtype=np.float32)
            a = a.reshape(-1) if width == 1 else a.reshape(-1, width)
            if len(a) != len(self.points):
                raise ValueError(f"Strands{where}: {name} has {len(a)} entries for "
                                 f"{len(self.points)} points")
            setattr(self, name, a)

    # construction --------------------------------------------------------------------------
    @classmethod
    def from_dense(cls, strands: np.ndarray, **kw) -> "Strands":
        """From ``[m, n, 3]``."""
        strands = np.asarray(strands)
        if strands.ndim != 3 or strands.shape[2] != 3:
            raise ValueError(f"Strands.from_dense: expected [m, n, 3], got {strands.shape}")
        m, n, _ = strands.shape
        return cls(strands.reshape(-1, 3), np.full(m, n), **kw)

    @classmethod
    def from_list(cls, strands: Sequence[np.ndarray], **kw) -> "Strands":
        """From a list of ``(n_i, 3)`` arrays."""
        arrays = [np.asarray(s, dtype=np.float32).reshape(-1, 3) for s in strands]
        points = np.concatenate(arrays) if arrays else np.zeros((0, 3), np.float32)
        return cls(points, [len(a) for a in arrays], **kw)

    # views -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.counts)

    @property
    def strand_count(self) -> int:
        return len(self.counts)

    @property
    def offsets(self) -> np.ndarray:
        """``[m + 1]`` start of every strand in :attr:`points` (last entry = P)."""
        return np.concatenate([[0], np.cumsum(self.counts)])

    @property
    def is_dense(self) -> bool:
        return len(self.counts) > 0 and bool(np.all(self.counts == self.counts[0]))

    def dense(self) -> np.ndarray:
        """``[m, n, 3]`` (a view); raises if the strands have different point counts."""
        if len(self.counts) == 0:
            return np.zeros((0, 0, 3), np.float32)
        if not self.is_dense:
            raise ValueError(f"Strands{' (' + self.source + ')' if self.source else ''}: strands have "
                             f"{self.counts.min()}…{self.counts.max()} points; resample first "
                             "(Strands.resampled(n))")
        return self.points.reshape(len(self.counts), int(self.counts[0]), 3)

    def as_list(self) -> list[np.ndarray]:
        """List of ``(n_i, 3)`` views."""
        return np.split(self.points, np.cumsum(self.counts)[:-1]) if len(self.counts) else []

    to_list = as_list  # the name other parts of the project call it by

    @property
    def roots(self) -> np.ndarray:
        """``[m, 3]`` first point of every strand (strands need ≥ 1 point)."""
        return self.points[self.offsets[:-1]]

    def per_point(self, name: str) -> list[np.ndarray] | None:
        a = getattr(self, name)
        return None if a is None else np.split(a, np.cumsum(self.counts)[:-1])

    def select(self, index) -> "Strands":
        """The strands ``index`` (bool mask or integer array), extras carried along."""
        idx = np.arange(len(self))[index]
        take = point_index(self.offsets, self.counts, idx)
        return replace(self, points=self.points[take], counts=self.counts[idx],
                       thickness=None if self.thickness is None else self.thickness[take],
                       transparency=None if self.transparency is None else self.transparency[take],
                       colors=None if self.colors is None else self.colors[take],
                       neighbours=None, extras=dict(self.extras))

    def resampled(self, n: int) -> "Strands":
        """Every strand resampled to ``n`` points uniformly in arc length; per-point thickness,
        transparency and colours are interpolated with the points (neighbours are kept)."""
        names = [k for k in ("thickness", "transparency", "colors") if getattr(self, k) is not None]
        res = resample_flat(self.points, self.counts, n, np.float32,
                            attributes=[getattr(self, k) for k in names])
        dense, extra = (res[0], res[1]) if names else (res, [])
        kw = {k: a.reshape(-1, 3) if k == "colors" else a.reshape(-1) for k, a in zip(names, extra)}
        return Strands.from_dense(dense, source=self.source, neighbours=self.neighbours,
                                  extras=dict(self.extras), **kw)
