"""The same strands as Mitsuba curves, for path-traced reference renders of the very same geometry.

Mitsuba's ``linearcurve`` and ``bsplinecurve`` load only from a text file: one control point per
line, ``x y z r`` (metres; r the radius), a blank line between strands, at least two points per
linear curve (four per B-spline). :func:`write_curve_file` writes it; :func:`curve_shape_dict`
builds the shape dict with Mitsuba's ``hair`` BSDF (Chiang et al. 2016, melanin
parameterization), ready for ``mi.load_dict`` inside a scene.

A ``linearcurve`` through the strand points is exactly the polyline the strand Gaussians are
built on (segment ``j`` of strand ``i`` is its primitive ``i·(n−1) + j``); a ``bsplinecurve``
uses the points as control points, so it is smoother and slightly shorter (it does not pass
through them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

CURVE_KINDS = ("linearcurve", "bsplinecurve")
MIN_POINTS = {"linearcurve": 2, "bsplinecurve": 4}


@dataclass
class HairBSDF:
    """Parameters of Mitsuba's ``hair`` BSDF (melanin concentrations, roughness, tilt, IOR).

    Defaults: a dark brown (eumelanin 1.3, pheomelanin 0.2), Mitsuba's roughness defaults.
    """

    eumelanin: float = 1.3
    pheomelanin: float = 0.2
    longitudinal_roughness: float = 0.3
    azimuthal_roughness: float = 0.3
    scale_tilt: float = 2.0      # degrees
    eta: float = 1.55

    def to_dict(self) -> dict:
        for name in ("eumelanin", "pheomelanin"):
            if getattr(self, name) < 0:
                raise ValueError(f"HairBSDF.{name}={getattr(self, name)} must be >= 0")
        for name in ("longitudinal_roughness", "azimuthal_roughness"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"HairBSDF.{name}={getattr(self, name)} must lie in (0, 1]")
        return {"type": "hair", "eumelanin": float(self.eumelanin),
                "pheomelanin": float(self.pheomelanin),
                "longitudinal_roughness": float(self.longitudinal_roughness),
                "azimuthal_roughness": float(self.azimuthal_roughness),
                "scale_tilt": float(self.scale_tilt), "int_ior": float(self.eta)}


def write_curve_file(path, strands, radius=5e-5, *, kind: str = "linearcurve") -> Path:
    """Write ``x y z r`` lines, a blank line between strands; returns the path.

    ``strands``: ``[m, n, 3]`` array, a list of ``(n_i, 3)`` or a :class:`Strands` (metres).
    ``radius``: a float, per strand ``[m]`` or per point (``[m, n]`` / flat ``[P]``), metres.
    Mitsuba does not apply ``to_world`` to radii, so they are written as world sizes. The radius
    drawing the same coverage as strand Gaussians of std σ is √(2π)/2·σ ≈ 1.25σ (docs/hair.md).
    """
    from .strands import Strands

    if kind not in CURVE_KINDS:
        raise ValueError(f"write_curve_file: kind={kind!r}; choose one of {', '.join(CURVE_KINDS)}")
    if not isinstance(strands, Strands):
        strands = Strands.from_dense(strands) if isinstance(strands, np.ndarray) and \
            np.asarray(strands).ndim == 3 else Strands.from_list(strands)
    pts = strands.points.astype(np.float64)
    if len(strands) == 0:
        raise ValueError("write_curve_file: no strands")
    if strands.counts.min() < MIN_POINTS[kind]:
        raise ValueError(f"write_curve_file: {kind} needs >= {MIN_POINTS[kind]} points per strand; "
                         f"the shortest has {strands.counts.min()} (clean or resample first)")
    if not np.isfinite(pts).all():
        raise ValueError("write_curve_file: strands contain NaN/inf (clean them first)")
    r = np.asarray(radius, np.float64).reshape(-1)
    if r.size == len(strands) and r.size != len(pts):
        r = np.repeat(r, strands.counts)                # one radius per strand
    elif r.size not in (1, len(pts)):
        raise ValueError(f"write_curve_file: radius has {r.size} values; give one, one per strand "
                         f"({len(strands)}) or one per point ({len(pts)})")
    r = np.broadcast_to(r, (len(pts),))
    if (r <= 0).any() or not np.isfinite(r).all():
        raise ValueError("write_curve_file: radius must be finite and > 0 (metres)")
    table = np.concatenate([pts, r[:, None]], axis=1)
    formats: dict[int, str] = {}       # one format string per strand length (fast, no row loop)
    blocks, start = [], 0
    for c in strands.counts.tolist():
        fmt = formats.setdefault(c, "%.9g %.9g %.9g %.9g\n" * c)
        blocks.append(fmt % tuple(table[start:start + c].ravel()))
        start += c
    path = Path(path)
    path.write_text("\n".join(blocks))
    return path


def read_curve_file(path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Read an ``x y z r`` file back: (points per strand, radii per strand)."""
    pts, rad, cur = [], [], []
    for ln, line in enumerate(Path(path).read_text().splitlines(), start=1):
        tok = line.split()
        if not tok:
            if cur:
                a = np.asarray(cur)
                pts.append(a[:, :3])
                rad.append(a[:, 3])
                cur = []
            continue
        if len(tok) != 4:
            raise ValueError(f"{path}: line {ln}: expected 'x y z r', got {line!r}")
        cur.append([float(t) for t in tok])
    if cur:
        a = np.asarray(cur)
        pts.append(a[:, :3])
        rad.append(a[:, 3])
    return pts, rad


def curve_shape_dict(path, *, kind: str = "linearcurve", bsdf: HairBSDF | None = None,
                     shape_id: str | None = None, to_world=None) -> dict:
    """A ``linearcurve`` / ``bsplinecurve`` shape dict with the ``hair`` BSDF for ``mi.load_dict``."""
    if kind not in CURVE_KINDS:
        raise ValueError(f"curve_shape_dict: kind={kind!r}; choose one of {', '.join(CURVE_KINDS)}")
    d = {"type": kind, "filename": str(path), "bsdf": (bsdf or HairBSDF()).to_dict()}
    if shape_id:
        d["id"] = shape_id
    if to_world is not None:
        d["to_world"] = to_world
    return d
