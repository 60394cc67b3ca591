"""Spherical harmonics in the 3DGS convention (degree 0–3), Dr.Jit and NumPy.

colour(d) = max(0.5 + Σ_k Y_k(d) · c_k, 0), with the real SH basis and signs of the 3D Gaussian
Splatting code (``SH_C0 = 0.28209479…``, ``-SH_C1·y, +SH_C1·z, -SH_C1·x``, …). ``d`` is the unit
viewing direction (from the camera towards the Gaussian). Coefficients are ``[N, K, 3]``,
K = (degree+1)²; Mitsuba's ``sh_coeffs`` is the same array flattened (coefficient-major).
Dr.Jit's ``dr.sh_eval`` uses this basis (checked against :func:`sh_basis_numpy` in the tests).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
         -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def rgb_to_sh_dc(rgb):
    """DC coefficient whose colour is ``rgb`` (3DGS ``RGB2SH``): (rgb − 0.5) / SH_C0."""
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh_basis_numpy(dirs: np.ndarray, degree: int) -> np.ndarray:
    """Real SH basis ``[M, (degree+1)²]`` (float64) at unit directions ``dirs [M, 3]``."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    out = [np.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz,
                SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return np.stack(out, axis=1)


def eval_sh_numpy(dirs: np.ndarray, sh: np.ndarray) -> np.ndarray:
    """Colours ``[M, 3]`` (float64) of coefficients ``sh [M, K, 3]`` seen along ``dirs [M, 3]``."""
    k = sh.shape[1]
    degree = int(round(np.sqrt(k))) - 1
    basis = sh_basis_numpy(dirs, degree)
    return np.maximum(np.einsum("mk,mkc->mc", basis, np.asarray(sh, np.float64)) + 0.5, 0.0)


def eval_sh(d, coeffs, degree: int):
    """Colour ``mi.Color3f`` (per lane) of SH ``coeffs`` (a list of K ``mi.Color3f``) along unit ``d``.

    Differentiable in the coefficients (and in ``d``).
    """
    basis = dr.sh_eval(d, degree)
    c = mi.Color3f(0.5)
    for y, ck in zip(basis, coeffs):
        c += y * ck
    return dr.maximum(c, 0.0)
