"""Animated strands as USD ``BasisCurves`` with time samples (Blender, Houdini, Unreal read them).

``usd-core`` is an optional extra (``pip install physhead-mi[usd]``); without it
:func:`write_strands_usd` raises :class:`UsdExportError` saying so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PhysheadError


class UsdExportError(PhysheadError):
    """The USD export cannot run (no usd-core) or got inconsistent frames."""


def write_strands_usd(path, frames, fps: float, *, width: float = 1e-4,
                      prim_path: str = "/Hair/strands") -> Path:
    """Write strands ``[m, n, 3]`` per frame (an iterable) as one linear ``BasisCurves`` prim with
    one time sample of ``points`` per frame (time code k = frame k at ``fps``), metres, y up."""
    try:
        from pxr import Sdf, Usd, UsdGeom, Vt
    except ImportError:
        raise UsdExportError("USD export needs usd-core (pip install 'physhead-mi[usd]')") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    curves = UsdGeom.BasisCurves.Define(stage, Sdf.Path(prim_path))
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    points = curves.CreatePointsAttr()
    k = -1
    shape = None
    for k, strands in enumerate(frames):
        s = np.asarray(strands, np.float32)
        if s.ndim != 3 or s.shape[2] != 3:
            raise UsdExportError(f"{path}: frame {k} has shape {s.shape}, expected [m, n, 3]")
        if shape is None:
            shape = s.shape
            curves.CreateCurveVertexCountsAttr(Vt.IntArray([int(s.shape[1])] * int(s.shape[0])))
            curves.CreateWidthsAttr(Vt.FloatArray([float(width)]))
            curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        elif s.shape != shape:
            raise UsdExportError(f"{path}: frame {k} has shape {s.shape}, frame 0 had {shape}")
        points.Set(Vt.Vec3fArray.FromNumpy(s.reshape(-1, 3)), Usd.TimeCode(float(k)))
    if shape is None:
        raise UsdExportError(f"{path}: no frames to write")
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(float(k))
    stage.GetRootLayer().Save()
    return path
