"""The ``strand_hair`` shape: hair strands from a file, drawn as one thin Gaussian per segment.

.. _shape-strand_hair:

Strand hair (:monosp:`strand_hair`)
-----------------------------------

.. pluginparameters::

 * - filename
   - |string|
   - Strand file: Cem Yuksel ``.hair``, USC-HairSalon ``.data``, ``.npz`` / ``.npy``, strand
     ``.ply`` (NeuralHaircut / GaussianHaircut). See docs/hair.md.
 * - up
   - |string|
   - The file's up axis, ``y`` or ``z`` (z-up files are turned y-up). (Default: y)
 * - units
   - |string|
   - The file's length unit, ``m``, ``cm`` or ``mm``. (Default: m)
 * - strand_count
   - |int|
   - Strands to draw: 0 = all; fewer = chosen evenly over the root area; more = densified by
     interpolation in root space. (Default: 0)
 * - points_per_strand
   - |int|
   - Points per strand after uniform arc-length resampling (segments = points − 1). (Default: 16)
 * - thickness
   - |float|
   - Standard deviation of the thin axes, metres. (Default: 1e-4)
 * - frame
   - |string|
   - Segment frames: ``rmf`` (rotation-minimizing) or ``tnb`` (Frenet, transported where
     undefined). (Default: rmf)
 * - long_axis_factor
   - |float|
   - Long-axis standard deviation / segment length; ½ covers a strand evenly (docs/hair.md).
     (Default: 0.5)
 * - color
   - |color|
   - Base linear RGB of every strand (the starting point of the colour optimization).
     (Default: 0.08, 0.05, 0.03)
 * - file_colors
   - |bool|
   - Start from the file's per-point colours (``.hair`` colour array, ``.ply`` red/green/blue,
     ``.npz`` ``colors``) as per-segment colours instead of ``color``; files without colours
     fall back to ``color``. (Default: false)
 * - sh_degree
   - |int|
   - SH degree of the colour (0–3). (Default: 0)
 * - min_length
   - |float|
   - Cleaning: strands shorter than this (metres, after unit conversion) are dropped. (Default: 1e-3)
 * - seed
   - |int|
   - Seed for choosing / densifying strands. (Default: 0)
 * - footprint_filter
   - |bool|
   - Widen the thin Gaussians to the pixel footprint (see the ``gaussians`` shape). (Default: true)
 * - footprint_scale
   - |float|
   - Footprint standard deviation in pixels; 0.29 matches a ``box`` pixel filter, with samples
     at the pixel (stratum) centres (docs/rendering.md). (Default: 0.5)
 * - extent
   - |float|
   - Truncation radius of the Gaussians in standard deviations. (Default: 3)
 * - to_world
   - |transform|
   - Applied to the strand points (thickness stays in world metres). (Default: identity)
 * - placement
   - |string|
   - ``none``: drawn where the file and ``to_world`` put them; ``check``: refuse roots farther
     than ``root_tolerance_mm`` from the scalp of ``head`` (or strands starting inside it), with
     the file, how many strands and how far; ``auto``: fit the roots onto that scalp (similarity
     transform, after ``to_world``), then check. (Default: none)
 * - head
   - |string|
   - FLAME model file (``.pkl``/``.npz``) of the head the strands grow on, for ``placement``.
     (Default: the bundled head)
 * - root_tolerance_mm
   - |float|
   - Root-scalp distance refused above, mm. (Default: 5)

The constructor returns the project's ``gaussians`` shape (through
``physhead_mi.gaussians.shape.make_strand_gaussian_shape``) under this shape's ``id``, so
``mi.traverse`` names its parameters ``<id>.data``, ``<id>.opacities``, ``<id>.sh_coeffs``.
Gaussian ``i·(n−1) + j`` is segment j of strand i.

.. code-block:: xml

    <shape type="strand_hair" id="hair">
        <string name="filename" value="strands.data"/>
        <integer name="strand_count" value="5000"/>
        <rgb name="color" value="0.1, 0.06, 0.03"/>
    </shape>
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from physhead_mi.gaussians.shape import make_strand_gaussian_shape
from physhead_mi.gaussians.strands import (DEFAULT_HAIR_COLOR, DEFAULT_LONG_AXIS_FACTOR,
                                           DEFAULT_THICKNESS, FRAMES, strand_gaussians)
from physhead_mi.hair.io import UNITS, UPS
from physhead_mi.hair.prepare import StrandHairConfig, prepare_strands
from physhead_mi.props import Param, PluginParameterError, read_props

PLUGIN_NAME = "strand_hair"


def _rgb(value):
    c = np.asarray(value, np.float64).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all() or (c < 0).any():
        raise PluginParameterError(f"{PLUGIN_NAME}: color={value!r} must be three finite "
                                   "non-negative linear RGB values")
    return tuple(float(v) for v in c)


PARAMS = (
    Param("filename", None, "strand file", convert=str),
    Param("up", "y", "the file's up axis", choices=UPS),
    Param("units", "m", "the file's length unit", choices=tuple(UNITS)),
    Param("strand_count", 0, "strands to draw (0: all)", low=0, high=10_000_000, convert=int),
    Param("points_per_strand", 16, "points per strand", low=2, high=1024, convert=int),
    Param("thickness", DEFAULT_THICKNESS, "thin-axis std (m)", low=1e-7, high=1e-1, convert=float),
    Param("frame", "rmf", "segment frames", choices=FRAMES),
    Param("long_axis_factor", DEFAULT_LONG_AXIS_FACTOR, "long std / segment length", low=0.05,
          high=4.0, convert=float),
    Param("color", DEFAULT_HAIR_COLOR, "base linear RGB", convert=_rgb),
    Param("file_colors", False, "use the file's per-point colours", convert=bool),
    Param("sh_degree", 0, "SH degree", choices=(0, 1, 2, 3), convert=int),
    Param("min_length", 1e-3, "drop shorter strands (m)", low=0.0, convert=float),
    Param("seed", 0, "seed", low=0, convert=int),
    Param("footprint_filter", True, "pixel-footprint filter", convert=bool),
    Param("footprint_scale", 0.5, "footprint std (pixels)", low=0.0, high=8.0, convert=float),
    Param("extent", 3.0, "truncation radius (standard deviations)", low=1.0, high=10.0,
          convert=float),
    Param("to_world", None, "object-to-world transform"),
    Param("placement", "none", "roots on a head: none | check | auto", choices=("none", "check", "auto")),
    Param("head", "", "FLAME model the strands grow on (placement; empty: bundled)", convert=str),
    Param("root_tolerance_mm", 5.0, "root-scalp distance refused above (mm)", low=0.0, convert=float),
)


def _matrix(transform) -> np.ndarray | None:
    if transform is None:
        return None
    return np.array(transform.matrix, dtype=np.float64).reshape(4, 4)


def make_strand_hair(props) -> mi.Shape:
    """Read, clean, resample, choose/densify the strands and build their Gaussian shape."""
    cfg = read_props(props, PLUGIN_NAME, PARAMS)
    where = f"{PLUGIN_NAME} shape {props.id()!r}" if props.id() else f"{PLUGIN_NAME} shape"
    if not cfg["filename"]:
        raise PluginParameterError(f"{where}: 'filename' is required (a strand file)")
    path = mi.file_resolver().resolve(cfg["filename"])
    hair = StrandHairConfig(filename=str(path), up=cfg["up"], units=cfg["units"],
                            strand_count=cfg["strand_count"],
                            points_per_strand=cfg["points_per_strand"],
                            min_length=cfg["min_length"], seed=cfg["seed"],
                            placement=cfg["placement"], head=cfg["head"],
                            root_tolerance_mm=cfg["root_tolerance_mm"])
    prepared = prepare_strands(hair, _matrix(cfg["to_world"]))
    if prepared.report.changed:
        mi.Log(mi.LogLevel.Info, f"{where}: cleaned {cfg['filename']}:\n{prepared.report}")
    dense = prepared.dense
    colors = cfg["color"]
    if cfg["file_colors"]:
        from_file = prepared.segment_colors()
        if from_file is None:
            mi.Log(mi.LogLevel.Warn, f"{where}: {cfg['filename']} has no colours; using 'color'")
        else:
            colors = from_file
    gaussians = strand_gaussians(dense, cfg["thickness"], cfg["frame"], colors=colors,
                                 sh_degree=cfg["sh_degree"],
                                 long_axis_factor=cfg["long_axis_factor"])
    return make_strand_gaussian_shape(props.id() or PLUGIN_NAME, dense, gaussians,
                                      footprint_filter=cfg["footprint_filter"],
                                      footprint_scale=cfg["footprint_scale"],
                                      extent=cfg["extent"])


mi.register_shape(PLUGIN_NAME, make_strand_hair)
