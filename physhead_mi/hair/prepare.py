"""From a strand file to render-ready strands: read → clean → resample → choose/densify → transform.

The one library call behind the ``strand_hair`` shape and the benchmark; each step is its own
module (:mod:`.io`, :mod:`.clean`, :mod:`.resample`, :mod:`.roots`, :mod:`.neighbours`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .clean import CleanConfig, CleanReport, clean_strands
from .io import read_strands
from .neighbours import strand_knn
from .roots import choose_strands, densify_strands
from .strands import Strands


@dataclass
class StrandHairConfig:
    """What :func:`prepare_strands` does (named like the ``strand_hair`` scene keys).

    filename           strand file (.hair, .data, .npz, .npy, .ply)
    up, units          the file's up axis ("y"/"z") and length unit ("m"/"cm"/"mm")
    strand_count       strands to keep: 0 = all; fewer = chosen evenly over the root area;
                       more = densified by interpolation in root space
    points_per_strand  points per strand after arc-length resampling (the paper: 16)
    min_length         cleaning: drop strands shorter than this (metres)
    knn                neighbours per strand for the colour-consistency loss (0 = none)
    seed               for choosing / densifying
    placement          "none": drawn where the file (and to_world) puts them; "check": refuse
                       roots farther than root_tolerance_mm from the scalp of ``head`` (or
                       strands starting inside it); "auto": fit the roots onto that scalp
                       first (hair.placement), then check
    head               FLAME model file of the head the strands grow on ("" = the bundled one)
    root_tolerance_mm  the check's tolerance on the root-scalp distance
    """

    filename: str
    up: str = "y"
    units: str = "m"
    strand_count: int = 0
    points_per_strand: int = 16
    min_length: float = 1e-3
    knn: int = 0
    seed: int = 0
    placement: str = "none"
    head: str = ""
    root_tolerance_mm: float = 5.0

    def __post_init__(self):
        if self.placement not in PLACEMENT_MODES:
            raise ValueError(f"placement={self.placement!r}: choose one of {', '.join(PLACEMENT_MODES)}")
        if self.points_per_strand < 2:
            raise ValueError(f"points_per_strand={self.points_per_strand} must be >= 2")
        if self.strand_count < 0 or self.knn < 0:
            raise ValueError("strand_count and knn must be >= 0")


@dataclass
class PreparedStrands:
    """Output of :func:`prepare_strands`."""

    strands: Strands                     # dense [m, n, 3] metres, world (after to_world);
                                         # .colors [m·n, 3] when the file had per-point colours
    report: CleanReport                  # what cleaning removed
    source_strands: int                  # strands after cleaning, before choose/densify
    notes: list[str] = field(default_factory=list)

    @property
    def dense(self) -> np.ndarray:
        return self.strands.dense()

    def segment_colors(self) -> np.ndarray | None:
        """``[m, n−1, 3]`` per-segment colours (mean of the two end points) or None."""
        if self.strands.colors is None:
            return None
        m, n = len(self.strands), int(self.strands.counts[0])
        c = self.strands.colors.reshape(m, n, 3)
        return 0.5 * (c[:, 1:] + c[:, :-1])


PLACEMENT_MODES = ("none", "check", "auto")


def _placed_on_head(dense: np.ndarray, config: StrandHairConfig, notes: list) -> np.ndarray:
    """The strands checked against (``"auto"``: first fitted onto) the scalp of the head."""
    from ..flame.model import load_flame
    from .placement import place_strands

    model = load_flame(config.head or None)
    placed, stats = place_strands(dense, model.v_template, model.f, model.scalp_mask,
                                  placement="auto" if config.placement == "auto" else "none",
                                  source=str(config.filename),
                                  tolerance=config.root_tolerance_mm * 1e-3)
    notes.append(f"roots on the scalp of {config.head or 'the bundled head'}: median "
                 f"{stats['median_root_mm']:.2f} mm, max {stats['max_root_mm']:.2f} mm"
                 + (f" (placement auto, scale {stats['scale']:.4f})" if config.placement == "auto" else ""))
    return placed


def prepare_strands(config: StrandHairConfig, to_world: np.ndarray | None = None,
                    nonfinite: str = "keep") -> PreparedStrands:
    """Read and prepare strands (see :class:`StrandHairConfig`); ``to_world`` a 4×4 matrix."""
    raw = read_strands(config.filename, up=config.up, units=config.units, nonfinite=nonfinite)
    clean, report = clean_strands(raw, CleanConfig(min_length=config.min_length))
    if len(clean) == 0:
        raise ValueError(f"{config.filename}: no strands left after cleaning\n{report}")
    resampled = clean.resampled(config.points_per_strand)
    n = config.points_per_strand
    dense = resampled.dense().astype(np.float64)
    colors = None if resampled.colors is None else resampled.colors.reshape(-1, n, 3)
    notes = []
    m = config.strand_count or len(dense)
    if m < len(dense):
        pick = choose_strands(dense[:, 0], m, seed=config.seed)
        dense = dense[pick]
        colors = None if colors is None else colors[pick]
        notes.append(f"chose {m} of {len(clean)} strands evenly over the root area")
    elif m > len(dense):
        n_in = len(dense)
        dense = densify_strands(dense, m, seed=config.seed)
        if colors is not None:   # a new strand takes the colours of the input strand nearest its root
            _, near = cKDTree(dense[:n_in, 0]).query(dense[n_in:, 0])
            colors = np.concatenate([colors, colors[near]])
        notes.append(f"densified {len(clean)} → {m} strands in root space")
    if to_world is not None:
        t = np.asarray(to_world, np.float64).reshape(4, 4)
        dense = dense @ t[:3, :3].T + t[:3, 3]
    if config.placement != "none":
        dense = _placed_on_head(dense, config, notes)
    out = Strands.from_dense(dense.astype(np.float32), source=str(config.filename),
                             colors=None if colors is None else colors.reshape(-1, 3))
    if config.knn:
        out.neighbours = strand_knn(dense, min(config.knn, len(dense) - 1))[0]
    return PreparedStrands(out, report, len(clean), notes)


def write_reference_curves(config: StrandHairConfig, path, *, thickness: float = 1e-4,
                           radius: float | None = None, to_world: np.ndarray | None = None,
                           kind: str = "linearcurve"):
    """Write the very strands a ``strand_hair`` shape with ``config`` draws as a curve file.

    Same reading, cleaning, resampling, choosing/densifying (same seed) and transform, so a
    ``path`` render of the file is a reference of the same geometry. ``radius`` defaults to the
    equal-coverage radius √(2π)/2 · ``thickness`` (docs/hair.md). Returns the path.
    """
    from .curves import write_curve_file

    prepared = prepare_strands(config, to_world)
    r = np.sqrt(2 * np.pi) / 2 * thickness if radius is None else radius
    return write_curve_file(path, prepared.strands, r, kind=kind)
