"""The strands a hair fit draws: the capture's own, a placed strand file, or perturbed ones.

- **capture** (default): the rest pose in the head frame — ``static/strands/00000.npz`` (the
  capture's 360° ring is the rest pose), else the first timestep's strands moved back by its skull
  transform — and, per timestep, the capture's own strands of that timestep (the simulated hair
  the images show).
- **file**: any strand file :func:`physhead_mi.hair.io.read_strands` reads, resampled to
  ``points``, put on the head by ``to_world`` and/or ``placement="auto"`` and refused when its
  roots miss the scalp (:func:`physhead_mi.hair.placement.place_strands`); per timestep it moves
  rigidly with the skull.
- **perturbation** of either (the sensitivity of the fit to the geometry error of a real strand
  reconstruction): positional noise ``noise_mm`` (Gaussian, per point, standard deviation in
  mm, the same offsets in the head frame at every timestep, roots kept) and keeping a random
  ``keep_fraction`` of the strands.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PhysheadError


class FitStrandsError(PhysheadError):
    """Strands a fit cannot use (none in the capture, a bad perturbation)."""


def _npz_strands(path: Path) -> np.ndarray:
    from .io import read_strands

    return np.asarray(read_strands(path).dense(), np.float64)


@dataclass
class FitStrands:
    """Rest strands ``[m, n, 3]`` (head frame) and how to pose them at a timestep."""

    rest: np.ndarray
    source: str
    from_capture: bool
    kept: np.ndarray            # [m] indices into the source's strands
    offsets: np.ndarray | None  # [m, n, 3] head-frame noise (metres) or None
    info: dict

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.rest.shape[0]), int(self.rest.shape[1])

    def posed(self, R: np.ndarray, t: np.ndarray, timestep_strands: np.ndarray | None = None) -> np.ndarray:
        """Strands ``[m, n, 3]`` (world) at a timestep of skull transform ``x ↦ R x + t``: the
        capture's ``timestep_strands`` when drawn from the capture, else the rest pose moved
        rigidly; the perturbation offsets turn with the skull."""
        if self.from_capture and timestep_strands is not None:
            s = np.asarray(timestep_strands, np.float64)[self.kept]
            if s.shape[1] != self.rest.shape[1]:
                raise FitStrandsError(f"{self.source}: a timestep has {s.shape[1]} points per "
                                      f"strand, the rest pose {self.rest.shape[1]}")
            return s if self.offsets is None else s + self.offsets @ R.T
        return self.rest @ R.T + t


def capture_rest_strands(capture, first_transform) -> tuple[np.ndarray, str]:
    """The capture's rest strands ``[m, n, 3]`` (head frame) and where they came from."""
    static = Path(capture.root) / "static" / "strands" / "00000.npz"
    if static.is_file():
        return _npz_strands(static), str(static)
    for f in capture.frames():
        if f.strands_path is not None and f.timestep_index == min(
                g.timestep_index for g in capture.frames() if g.strands_path is not None):
            R, t = first_transform(f.timestep_index)
            s = _npz_strands(f.strands_path)
            return (s - t) @ R, str(f.strands_path)   # R⁻¹ (x − t) row-wise
    raise FitStrandsError(f"{capture.root}: the capture has no strands (no strands_path in its "
                          f"frames, no static/strands/00000.npz); give a strand file: "
                          f"-D strands=FILE")


def perturb(rest: np.ndarray, noise_mm: float, keep_fraction: float, seed: int):
    """``(kept [m'], offsets [m', n, 3] or None)``: a ``keep_fraction`` of the strands chosen at
    random (sorted), and Gaussian noise of ``noise_mm`` per point (the roots keep theirs: 0)."""
    m = len(rest)
    if not 0 < keep_fraction <= 1:
        raise FitStrandsError(f"keep_fraction={keep_fraction}: must be in (0, 1]")
    if noise_mm < 0:
        raise FitStrandsError(f"noise_mm={noise_mm}: must be >= 0")
    rng = np.random.default_rng(seed)
    kept = np.arange(m) if keep_fraction == 1 else \
        np.sort(rng.choice(m, max(2, int(round(keep_fraction * m))), replace=False))
    offsets = None
    if noise_mm > 0:
        offsets = rng.normal(scale=noise_mm * 1e-3, size=(len(kept),) + rest.shape[1:])
        offsets[:, 0] = 0.0
    return kept, offsets


def fit_strands(cfg, capture, model, first_transform) -> FitStrands:
    """The :class:`FitStrands` of a hair-fit config ``cfg`` (``strands``, ``up``, ``units``,
    ``points``, ``to_world``, ``placement``, ``root_tolerance_mm``, ``noise_mm``,
    ``keep_fraction``, ``perturb_seed``) for ``capture`` on the FLAME ``model``'s head."""
    from .placement import check_roots_on_scalp, place_strands

    v, f, scalp = np.asarray(model.v_template, np.float64), np.asarray(model.f), model.scalp_mask
    tol = cfg.root_tolerance_mm * 1e-3
    if cfg.strands:
        from .clean import clean_strands
        from .io import read_strands

        raw = read_strands(cfg.strands, up=cfg.up, units=cfg.units)
        cleaned, _ = clean_strands(raw)
        dense = np.asarray(cleaned.resampled(cfg.points).dense(), np.float64)
        rest, info = place_strands(dense, v, f, scalp, to_world=cfg.to_world or None,
                                   placement=cfg.placement, source=str(cfg.strands),
                                   tolerance=tol, allowed_fraction=cfg.root_allowed_fraction)
        source, from_capture = str(cfg.strands), False
    else:
        rest, source = capture_rest_strands(capture, first_transform)
        info = check_roots_on_scalp(rest, v, f, scalp, tolerance=tol, source=source,
                                    allowed_fraction=cfg.root_allowed_fraction)
        from_capture = True
    kept, offsets = perturb(rest, cfg.noise_mm, cfg.keep_fraction, cfg.perturb_seed)
    rest = rest[kept] + (0.0 if offsets is None else offsets)
    info = {**info, "source": source, "strands": int(len(kept)), "points": int(rest.shape[1]),
            "noise_mm": cfg.noise_mm, "keep_fraction": cfg.keep_fraction}
    return FitStrands(rest, source, from_capture, kept, offsets, info)
