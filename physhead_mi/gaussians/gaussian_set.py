"""`GaussianSet`: a set of 3D Gaussians in the 3DGS conventions (the one exchange type).

Fields are NumPy arrays (file I/O, tests) or Dr.Jit tensors (``mi.TensorXf``, differentiable);
:meth:`GaussianSet.to_numpy` / :meth:`GaussianSet.to_drjit` convert. :meth:`GaussianSet.validate`
checks shapes, finiteness, ranges and unit quaternions and names the offending field.

Conventions (those of the 3D Gaussian Splatting code base):

- ``means``      ``[N, 3]``  metres, world space
- ``scales``     ``[N, 3]``  standard deviations along the local axes, metres (linear, not log)
- ``quats``      ``[N, 4]``  unit quaternion, **w first**, local → world rotation
- ``opacities``  ``[N]``     in [0, 1] (not logit)
- ``sh``         ``[N, K, 3]`` spherical-harmonic coefficients, K = (degree + 1)²,
  ``sh[:, 0]`` the DC term; colour = 0.5 + SH_C0 · dc + … (linear or sRGB, as the shape says)

The Mitsuba ``ellipsoids`` family stores the same Gaussian as 10 floats ``(centre xyz, scale xyz,
quaternion x y z w)``: Dr.Jit's quaternion order is **w last**. :func:`to_ellipsoid_data` and
:func:`from_ellipsoid_data` convert (and are the only place that knows this).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import PhysheadError

ELLIPSOID_STRUCT_SIZE = 10  # centre(3), scale(3), quaternion x, y, z, w (Mitsuba's layout)
UNIT_QUAT_TOL = 1e-3        # |‖q‖ − 1| allowed by validate()


class GaussianSetError(PhysheadError, ValueError):
    """A malformed GaussianSet; the message names the field and what is wrong."""


def sh_degree_from_count(k: int) -> int:
    """SH degree for K = (degree+1)² coefficients per channel; raises for other K."""
    degree = int(round(np.sqrt(k))) - 1
    if degree < 0 or (degree + 1) ** 2 != k or degree > 3:
        raise GaussianSetError(f"sh: K={k} coefficients per channel is not (degree+1)^2 for "
                               f"degree 0..3 (allowed K: 1, 4, 9, 16)")
    return degree


def _is_drjit(x) -> bool:
    return type(x).__module__.startswith("drjit")


def _np(x, dtype=np.float32) -> np.ndarray:
    if _is_drjit(x):
        return np.asarray(dr.detach(x).numpy(), dtype=dtype)
    return np.asarray(x, dtype=dtype)


@dataclass
class GaussianSet:
    """N Gaussians (see the module docstring for units and conventions)."""

    means: Any = None      # [N, 3] metres
    scales: Any = None     # [N, 3] metres (standard deviations)
    quats: Any = None      # [N, 4] unit, w first, local → world
    opacities: Any = None  # [N] in [0, 1]
    sh: Any = None         # [N, K, 3]
    # (defaults only so that Dr.Jit can rebuild the PyTree, e.g. in dr.detach / dr.while_loop)

    DRJIT_STRUCT = {"means": object, "scales": object, "quats": object,
                    "opacities": object, "sh": object}

    # ------------------------------------------------------------------ shape
    @property
    def count(self) -> int:
        return int(_shape(self.means)[0])

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_count(int(_shape(self.sh)[1]))

    # ------------------------------------------------------------- conversion
    def to_numpy(self) -> "GaussianSet":
        """A copy with float32 NumPy arrays (detached from any AD graph)."""
        return GaussianSet(**{f.name: _np(getattr(self, f.name)) for f in fields(self)})

    def to_drjit(self) -> "GaussianSet":
        """A copy with ``mi.TensorXf`` fields (needs a Mitsuba variant set)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v if isinstance(v, mi.TensorXf) else mi.TensorXf(_np(v))
        return GaussianSet(**out)

    # ------------------------------------------------------------- validation
    def validate(self, where: str = "GaussianSet") -> "GaussianSet":
        """Check shapes, finite values, scales > 0, opacities in [0, 1], unit quaternions.

        Returns ``self``; raises :class:`GaussianSetError` naming ``where`` and the field.
        """
        n = _shape(self.means)[0] if len(_shape(self.means)) == 2 else -1
        expect = {"means": (n, 3), "scales": (n, 3), "quats": (n, 4), "opacities": (n,)}
        for name, shp in expect.items():
            got = tuple(_shape(getattr(self, name)))
            if got != shp:
                raise GaussianSetError(f"{where}: {name} has shape {got}, expected "
                                       f"{tuple('N' if s == n else s for s in shp)} with N={n}")
        sh_shape = tuple(_shape(self.sh))
        if len(sh_shape) != 3 or sh_shape[0] != n or sh_shape[2] != 3:
            raise GaussianSetError(f"{where}: sh has shape {sh_shape}, expected (N, K, 3), N={n}")
        sh_degree_from_count(sh_shape[1])
        arrays = {f.name: _np(getattr(self, f.name), np.float64) for f in fields(self)}
        for name, a in arrays.items():
            bad = ~np.isfinite(a)
            if bad.any():
                idx = np.argwhere(bad)[0]
                raise GaussianSetError(f"{where}: {name} has a non-finite value ({a[tuple(idx)]}) "
                                       f"at index {tuple(int(i) for i in idx)}")
        if n and (arrays["scales"] <= 0).any():
            raise GaussianSetError(f"{where}: scales must be > 0 (metres, linear; not log scale); "
                                   f"min is {arrays['scales'].min():g}")
        o = arrays["opacities"]
        if n and ((o < 0) | (o > 1)).any():
            raise GaussianSetError(f"{where}: opacities must lie in [0, 1] (not logit); "
                                   f"range is [{o.min():g}, {o.max():g}]")
        qn = np.linalg.norm(arrays["quats"], axis=-1)
        if n and (np.abs(qn - 1) > UNIT_QUAT_TOL).any():
            i = int(np.argmax(np.abs(qn - 1)))
            raise GaussianSetError(f"{where}: quats must be unit length (w first); quats[{i}] "
                                   f"has norm {qn[i]:.6g} (normalise, e.g. with normalized())")
        return self

    def normalized(self) -> "GaussianSet":
        """A NumPy copy with unit quaternions (for input from unnormalised sources)."""
        g = self.to_numpy()
        qn = np.linalg.norm(g.quats, axis=-1, keepdims=True)
        if (qn == 0).any():
            raise GaussianSetError("GaussianSet: a quaternion of norm 0 cannot be normalised")
        g.quats = (g.quats / qn).astype(np.float32)
        return g


def _shape(x) -> tuple:
    return tuple(x.shape)


def to_ellipsoid_data(g: GaussianSet) -> np.ndarray:
    """``[N * 10]`` float32 in Mitsuba's ``ellipsoids`` layout (quaternion x, y, z, w)."""
    g = g.to_numpy()
    q = g.quats
    data = np.concatenate([g.means, g.scales, q[:, 1:4], q[:, :1]], axis=1)
    return np.ascontiguousarray(data, dtype=np.float32).reshape(-1)


def from_ellipsoid_data(data, opacities, sh_coeffs) -> GaussianSet:
    """Inverse of :func:`to_ellipsoid_data`; ``sh_coeffs`` flat ``[N * K * 3]`` (coefficient-major)."""
    d = _np(data).reshape(-1, ELLIPSOID_STRUCT_SIZE)
    n = d.shape[0]
    sh = _np(sh_coeffs).reshape(n, -1, 3)
    quats = np.concatenate([d[:, 9:10], d[:, 6:9]], axis=1)
    return GaussianSet(means=d[:, 0:3].copy(), scales=d[:, 3:6].copy(), quats=quats,
                       opacities=_np(opacities).reshape(n).copy(), sh=sh.copy())
