"""Masked image losses in Dr.Jit: L1, L2, SSIM and D-SSIM on ``[H, W, C]`` tensors.

Every loss takes a rendered image ``x`` and a target ``y`` (``mi.TensorXf`` ``[H, W, C]``, or
any Dr.Jit tensor type: the tests use ``TensorXf64``), and a coverage mask ``w`` ``[H, W]`` (or
``[H, W, 1]``) of per-pixel weights in [0, 1] (``None``: every pixel weighs 1). It returns a
one-element tensor of the same type, differentiable with respect to ``x`` (and ``y``).

**Normalisation (the mean over mask weight).** For a per-pixel, per-channel error ``e[p, c]``::

    loss = Σ_p Σ_c w[p] · e[p, c]  /  (C · Σ_p w[p])

so a mask of ones gives the plain mean, and halving every weight changes nothing. A mask
whose weights sum to 0 gives a loss of exactly 0 and a zero gradient (nothing to fit), never
NaN. ``e`` is ``|x − y|`` (L1), ``(x − y)²`` (L2) or the SSIM map (SSIM; D-SSIM = 1 − SSIM, as
3DGS / GaussianAvatars use it in ``(1 − λ) L1 + λ (1 − SSIM)``).

**SSIM** (Wang et al. 2004, as ``skimage.metrics.structural_similarity`` computes it with
``gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1``): local means,
variances and covariance under an 11-tap Gaussian window (σ = 1.5 px, radius 5 = int(3.5σ + 0.5),
weights normalised to sum 1), applied separably along rows then columns, with the image
continued past its border by mirror reflection (``d c b a | a b c d | d c b a``, SciPy's
``mode="reflect"``, repeated for images smaller than the window); per channel::

    SSIM = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2)),  C1 = 0.01², C2 = 0.03²

scikit-image's scalar is the plain mean of this map over the pixels at least 5 px from the
border (and over channels); :func:`ssim` with a mask that is 1 there and 0 on the 5-px border
equals it. The window statistics include unmasked pixels: the mask weighs the map, it does not
cut the images (PhysHead's code instead takes SSIM of ``image · mask``; multiply first for that).

Non-finite input (NaN/inf in ``x``, ``y`` or ``w``) raises :class:`LossInputError` naming the
input and the number of bad values; a negative mask weight too. This evaluates the inputs (one
synchronisation per call), which the renderer's output already is.
"""

from __future__ import annotations

from functools import lru_cache

import drjit as dr
import numpy as np

from ..errors import PhysheadError

SSIM_SIGMA = 1.5       # Gaussian window standard deviation, pixels
SSIM_RADIUS = 5        # int(3.5 · σ + 0.5): 11 taps, as scipy/skimage truncate it
SSIM_C1 = 0.01 ** 2    # (K1 · data_range)², data_range 1
SSIM_C2 = 0.03 ** 2    # (K2 · data_range)²

__all__ = ["LossInputError", "l1", "l2", "ssim", "dssim", "ssim_map", "masked_mean", "linear_to_srgb",
           "gaussian_window", "SSIM_SIGMA", "SSIM_RADIUS", "SSIM_C1", "SSIM_C2"]


class LossInputError(PhysheadError, ValueError):
    """A loss input that is not finite, not [H, W, C], or whose shapes disagree."""


# ---- input checks ---------------------------------------------------------------------------

def _shape3(x, name: str) -> tuple[int, int, int]:
    shape = tuple(getattr(x, "shape", ()))
    if not dr.is_tensor_v(x) or len(shape) != 3:
        raise LossInputError(f"{name}: expected a Dr.Jit tensor [H, W, C], got "
                             f"{type(x).__name__} of shape {shape}")
    return shape  # type: ignore[return-value]


def _check_finite(x, name: str) -> None:
    bad = dr.count(~dr.isfinite(dr.detach(x.array)))
    n_bad = int(bad[0]) if hasattr(bad, "__len__") else int(bad)
    if n_bad:
        raise LossInputError(f"{name}: {n_bad} of {dr.width(x.array)} values are NaN or inf; "
                             f"refusing to compute a loss from them")


def _inputs(x, y, w):
    """Checked inputs: ``x``, ``y`` ``[H, W, C]`` and the flat weight per pixel (or None)."""
    h, wd, c = _shape3(x, "image")
    if tuple(_shape3(y, "target")) != (h, wd, c):
        raise LossInputError(f"target shape {tuple(y.shape)} differs from the image's {(h, wd, c)}")
    _check_finite(x, "image")
    _check_finite(y, "target")
    if w is None:
        return h, wd, c, None
    wshape = tuple(w.shape)
    if wshape not in ((h, wd), (h, wd, 1)):
        raise LossInputError(f"mask shape {wshape} does not match the image: expected ({h}, {wd})")
    _check_finite(w, "mask")
    neg = dr.count(dr.detach(w.array) < 0)
    if int(neg[0] if hasattr(neg, "__len__") else neg):
        raise LossInputError("mask: negative weights; a coverage mask lies in [0, 1]")
    return h, wd, c, dr.detach(w.array)


def masked_mean(err, w_pixels, channels: int):
    """``Σ_p Σ_c w[p] e[p, c] / (C Σ_p w[p])`` for a flat ``err`` of ``[H, W, C]`` values and a
    flat ``w_pixels`` of ``[H, W]`` weights (None: plain mean). 0 when the weights sum to 0."""
    Float = type(err)
    if w_pixels is None:
        return dr.sum(err) / Float(dr.width(err))
    idx = dr.arange(dr.uint32_array_t(Float), dr.width(err)) // channels
    weighted = err * dr.gather(Float, w_pixels, idx)
    total = dr.sum(w_pixels) * channels
    safe = dr.select(total > 0, total, 1)  # zero weight: Σ w e is exactly 0 too
    return dr.sum(weighted) / safe


def _result(x, value):
    return type(x)(value, (1,))


# ---- L1 / L2 --------------------------------------------------------------------------------

def l1(x, y, w=None):
    """Masked mean absolute error (module docstring for the normalisation); one-element tensor."""
    _, _, c, wp = _inputs(x, y, w)
    return _result(x, masked_mean(dr.abs(x.array - y.array), wp, c))


def l2(x, y, w=None):
    """Masked mean squared error; one-element tensor."""
    _, _, c, wp = _inputs(x, y, w)
    return _result(x, masked_mean(dr.square(x.array - y.array), wp, c))


# ---- SSIM -----------------------------------------------------------------------------------

def gaussian_window(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    """The normalised 1-D window ``[2·radius + 1]`` (float64), as ``scipy.ndimage`` builds it."""
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    return g / g.sum()


def _reflect(i: np.ndarray, n: int) -> np.ndarray:
    """SciPy's ``reflect`` boundary (``d c b a | a b c d``), for any offset (period 2n)."""
    i = np.mod(i, 2 * n)
    return np.where(i < n, i, 2 * n - 1 - i)


@lru_cache(maxsize=8)
def _tap_indices(h: int, w: int, c: int, axis: int) -> tuple:
    """Per tap, the flat source index of every element of an ``[h, w, c]`` array blurred along
    ``axis`` (0: rows move, 1: columns move), as NumPy uint32 arrays."""
    ii, jj, cc = np.meshgrid(np.arange(h), np.arange(w), np.arange(c), indexing="ij")
    out = []
    for k in range(-SSIM_RADIUS, SSIM_RADIUS + 1):
        if axis == 0:
            src = (_reflect(ii + k, h) * w + jj) * c + cc
        else:
            src = (ii * w + _reflect(jj + k, w)) * c + cc
        out.append(src.ravel().astype(np.uint32))
    return tuple(out)


@lru_cache(maxsize=8)
def _transposed_taps(h: int, w: int, c: int, axis: int) -> tuple:
    """The adjoint of the blur along ``axis`` as gathers: ``(index [K', N], weight [K', N])``
    with ``grad_in[s] = Σ_j weight[j, s] · grad_out[index[j, s]]`` (zero-weight padding; K' = 11
    for images of at least 11 px, more where reflections fold several taps onto one pixel)."""
    taps = _tap_indices(h, w, c, axis)
    n = h * w * c
    src = np.concatenate(taps).astype(np.int64)
    dst = np.tile(np.arange(n), len(taps))
    wt = np.repeat(gaussian_window(), n)
    order = np.argsort(src, kind="stable")
    src, dst, wt = src[order], dst[order], wt[order]
    counts = np.bincount(src, minlength=n)
    rank = np.arange(src.size) - np.concatenate([[0], np.cumsum(counts)[:-1]])[src]
    index = np.zeros((counts.max(), n), np.uint32)
    weight = np.zeros((counts.max(), n), np.float64)
    index[rank, src], weight[rank, src] = dst, wt
    return index, weight


_DEVICE_TABLES: dict = {}


def _tables(Float, shape: tuple, axis: int, adjoint: bool) -> list:
    """The gather tables of one blur pass as Dr.Jit arrays (cached: uploading them per call
    costs more than the blur): ``[(index, weight)]``, weight a Python float (forward) or an
    array (adjoint)."""
    key = (Float, shape, axis, adjoint)
    if key not in _DEVICE_TABLES:
        UInt = dr.uint32_array_t(Float)
        if adjoint:
            index, weight = _transposed_taps(*shape, axis)
            t = [(UInt(i), Float(w)) for i, w in zip(index, weight)]
        else:
            t = [(UInt(i), float(w)) for i, w in zip(_tap_indices(*shape, axis), gaussian_window())]
        dr.eval(t)
        if len(_DEVICE_TABLES) >= 16:
            _DEVICE_TABLES.pop(next(iter(_DEVICE_TABLES)))
        _DEVICE_TABLES[key] = t
    return _DEVICE_TABLES[key]


def _blur_pass(flats: tuple, shape: tuple, axis: int, adjoint: bool = False) -> tuple:
    """One pass of the window (or its adjoint) over several signals at once: each table entry
    is read once for all of them (one kernel per pass)."""
    Float = type(flats[0])
    acc = [Float(0)] * len(flats)
    for idx, weight in _tables(Float, shape, axis, adjoint):
        acc = [dr.fma(dr.gather(Float, f, idx), weight, a) for f, a in zip(flats, acc)]
    return tuple(acc)


class _Blur(dr.CustomOp):
    """The separable SSIM window over a tuple of signals as one differentiable operation whose
    adjoint is a gather too (the default adjoint of a gather is an atomic scatter-add: the
    backward pass was 5x slower at 256²)."""

    def eval(self, xs, shape):
        self.shape = shape
        return _blur_pass(_blur_pass(xs, shape, 1), shape, 0)

    def forward(self):
        g = self.grad_in("xs")
        self.set_grad_out(_blur_pass(_blur_pass(tuple(g), self.shape, 1), self.shape, 0))

    def backward(self):
        g = tuple(self.grad_out())
        self.set_grad_in("xs", _blur_pass(_blur_pass(g, self.shape, 0, True), self.shape, 1, True))

    def name(self):
        return "ssim_window"


def _blur(flats: tuple, shape: tuple[int, int, int]) -> tuple:
    """Separable Gaussian blur of flat ``[H, W, C]`` arrays (the SSIM window)."""
    return dr.custom(_Blur, tuple(flats), tuple(shape))


def ssim_map(x, y):
    """The SSIM map ``[H, W, C]`` (flat, the type of ``x.array``) of images ``x``, ``y``."""
    shape = tuple(x.shape)
    a, b = x.array, y.array
    mx, my, mxx, myy, mxy = _blur((a, b, a * a, b * b, a * b), shape)
    vx, vy, vxy = mxx - mx * mx, myy - my * my, mxy - mx * my
    num = (2 * mx * my + SSIM_C1) * (2 * vxy + SSIM_C2)
    den = (mx * mx + my * my + SSIM_C1) * (vx + vy + SSIM_C2)
    return num / den


def ssim(x, y, w=None):
    """Masked mean SSIM (module docstring); one-element tensor, 1 for identical images."""
    _, _, c, wp = _inputs(x, y, w)
    return _result(x, masked_mean(ssim_map(x, y), wp, c))


def dssim(x, y, w=None):
    """D-SSIM = 1 − masked mean SSIM (the 3DGS / GaussianAvatars loss term); 0 for a zero mask."""
    _, _, c, wp = _inputs(x, y, w)
    m = ssim_map(x, y)
    return _result(x, masked_mean(1 - m, wp, c))


def linear_to_srgb(x):
    """The sRGB transfer function (IEC 61966-2-1) of a tensor, differentiable; values below 0
    are clamped to 0 first (renders may undershoot)."""
    a = dr.maximum(x.array, 0)
    lo = a * 12.92
    hi = 1.055 * dr.power(dr.maximum(a, 0.0031308), 1 / 2.4) - 0.055
    return type(x)(dr.select(a <= 0.0031308, lo, hi), x.shape)
