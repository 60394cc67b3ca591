"""Masked image losses (physhead_mi.optim.losses): values against scikit-image and a float64
SciPy reference, gradients against central finite differences, and the edge cases."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter
from skimage.metrics import structural_similarity

from physhead_mi.optim import losses as L

T64 = dr.llvm.ad.TensorXf64


def images(rng, h=20, w=17, c=3, noise=0.1):
    a = rng.random((h, w, c))
    b = np.clip(a + noise * rng.standard_normal(a.shape), 0, 1)
    return a, b


def ref_ssim_map(a, b):
    """SSIM map by SciPy (float64), the window and constants of the module docstring."""
    f = lambda z: np.stack([gaussian_filter(z[..., k], 1.5, truncate=3.5, mode="reflect")
                            for k in range(z.shape[-1])], -1)
    mx, my = f(a), f(b)
    vx, vy, vxy = f(a * a) - mx ** 2, f(b * b) - my ** 2, f(a * b) - mx * my
    return ((2 * mx * my + L.SSIM_C1) * (2 * vxy + L.SSIM_C2)
            / ((mx ** 2 + my ** 2 + L.SSIM_C1) * (vx + vy + L.SSIM_C2)))


def ref_masked(e, w):
    return float((w[..., None] * e).sum() / (e.shape[-1] * w.sum()))


REFS = {"l1": lambda a, b, w: ref_masked(np.abs(a - b), w),
        "l2": lambda a, b, w: ref_masked((a - b) ** 2, w),
        "ssim": lambda a, b, w: ref_masked(ref_ssim_map(a, b), w),
        "dssim": lambda a, b, w: ref_masked(1 - ref_ssim_map(a, b), w)}


def value(x) -> float:
    return float(np.asarray(x).ravel()[0])


def test01_ssim_matches_skimage(rng):
    for (h, w, c) in [(20, 17, 3), (11, 11, 1), (32, 24, 3)]:
        a, b = images(rng, h, w, c)
        want = structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=1, channel_axis=-1)
        interior = np.zeros((h, w), np.float32)
        interior[5:h - 5, 5:w - 5] = 1  # skimage averages the map where the window fits
        got = L.ssim(mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32)),
                     mi.TensorXf(interior))
        assert abs(value(got) - want) < 1e-4, (h, w, c)
        assert abs(value(L.dssim(mi.TensorXf(a.astype(np.float32)),
                                 mi.TensorXf(b.astype(np.float32)), mi.TensorXf(interior)))
                   - (1 - want)) < 1e-4
        # in float64 it is the same number, to rounding
        assert abs(value(L.ssim(T64(a), T64(b), T64(interior))) - want) < 1e-12
    same = mi.TensorXf(a.astype(np.float32))
    assert abs(value(L.ssim(same, same)) - 1) < 1e-6


@pytest.mark.parametrize("name", sorted(REFS))
def test02_values_with_a_soft_mask_match_the_reference(rng, name):
    a, b = images(rng)
    w = rng.random(a.shape[:2])
    got = value(getattr(L, name)(T64(a), T64(b), T64(w)))
    assert abs(got - REFS[name](a, b, w)) < 1e-12
    # halving every weight leaves a mean over mask weight unchanged; no mask = mask of ones
    assert abs(value(getattr(L, name)(T64(a), T64(b), T64(w / 2))) - got) < 1e-12
    ones = value(getattr(L, name)(T64(a), T64(b), T64(np.ones(a.shape[:2]))))
    assert abs(value(getattr(L, name)(T64(a), T64(b))) - ones) < 1e-12
    f32 = value(getattr(L, name)(mi.TensorXf(a.astype(np.float32)),
                                 mi.TensorXf(b.astype(np.float32)),
                                 mi.TensorXf(w.astype(np.float32))))
    assert abs(f32 - REFS[name](a, b, w)) < 1e-5


@pytest.mark.parametrize("name", sorted(REFS))
def test03_gradient_matches_central_differences(rng, name):
    a, b = images(rng, 8, 7, 2)
    w = rng.random(a.shape[:2])
    x = T64(a)
    dr.enable_grad(x)
    loss = getattr(L, name)(x, T64(b), T64(w))
    dr.backward(loss)
    grad = np.asarray(dr.grad(x))
    eps = 1e-6
    fd = np.empty_like(a)
    for i in np.ndindex(a.shape):
        hi, lo = a.copy(), a.copy()
        hi[i] += eps
        lo[i] -= eps
        fd[i] = (REFS[name](hi, b, w) - REFS[name](lo, b, w)) / (2 * eps)
    scale = np.abs(fd).max()
    assert scale > 1e-4  # the signal is large enough to mean something
    assert np.abs(grad - fd).max() < 1e-6 * scale + 1e-10
    # float32 (what fitting uses) within float32 rounding of it
    x32 = mi.TensorXf(a.astype(np.float32))
    dr.enable_grad(x32)
    dr.backward(getattr(L, name)(x32, mi.TensorXf(b.astype(np.float32)),
                                 mi.TensorXf(w.astype(np.float32))))
    assert np.abs(np.asarray(dr.grad(x32)) - fd).max() < 1e-3 * scale


@pytest.mark.parametrize("name", sorted(REFS))
def test04_zero_mask_gives_zero_loss_and_zero_gradient(rng, name):
    a, b = images(rng, 12, 12, 3)
    x = mi.TensorXf(a.astype(np.float32))
    dr.enable_grad(x)
    loss = getattr(L, name)(x, mi.TensorXf(b.astype(np.float32)), mi.TensorXf(np.zeros((12, 12))))
    dr.backward(loss)
    assert value(loss) == 0.0
    g = np.asarray(dr.grad(x))
    assert np.all(np.isfinite(g)) and np.all(g == 0)


def test05_one_pixel_mask(rng):
    a, b = images(rng, 14, 13, 3)
    w = np.zeros((14, 13))
    w[6, 4] = 0.3
    x = T64(a)
    dr.enable_grad(x)
    l1 = L.l1(x, T64(b), T64(w))
    assert abs(value(l1) - np.abs(a[6, 4] - b[6, 4]).mean()) < 1e-14
    dr.backward(l1)
    g = np.asarray(dr.grad(x))
    expect = np.zeros_like(a)
    expect[6, 4] = np.sign(a[6, 4] - b[6, 4]) / 3
    assert np.abs(g - expect).max() < 1e-14
    # SSIM: the map at that pixel (its window still sees the neighbours)
    assert abs(value(L.ssim(T64(a), T64(b), T64(w))) - ref_ssim_map(a, b)[6, 4].mean()) < 1e-12
    # the gradient of a one-pixel SSIM reaches exactly the pixels of its 11 x 11 window
    x = T64(a)
    dr.enable_grad(x)
    dr.backward(L.ssim(x, T64(b), T64(w)))
    reach = np.abs(np.asarray(dr.grad(x))).sum(-1) > 0
    window = np.zeros((14, 13), bool)
    window[1:12, 0:10] = True
    assert np.array_equal(reach, window)


def test06_image_smaller_than_the_window(rng):
    # skimage refuses (win_size exceeds image extent); the loss continues the image by repeated
    # reflection, as SciPy's filter does, and matches the SciPy reference
    a, b = images(rng, 4, 6, 3)
    with pytest.raises(ValueError, match="win_size exceeds"):
        structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                              use_sample_covariance=False, data_range=1, channel_axis=-1)
    w = rng.random((4, 6))
    assert abs(value(L.ssim(T64(a), T64(b), T64(w))) - REFS["ssim"](a, b, w)) < 1e-12
    one = rng.random((1, 1, 3))
    assert abs(value(L.ssim(T64(one), T64(one * 0.5))) - REFS["ssim"](one, one * 0.5, np.ones((1, 1)))) < 1e-12


@pytest.mark.parametrize("name", sorted(REFS))
def test07_nan_or_inf_input_is_a_clear_error(rng, name):
    a, b = images(rng, 8, 8, 3)
    bad = a.astype(np.float32).copy()
    bad[2, 3, 1] = np.nan
    bad[5, 5, 0] = np.inf
    good, tgt = mi.TensorXf(a.astype(np.float32)), mi.TensorXf(b.astype(np.float32))
    with pytest.raises(L.LossInputError, match=r"image: 2 of 192 values are NaN or inf"):
        getattr(L, name)(mi.TensorXf(bad), tgt)
    with pytest.raises(L.LossInputError, match=r"target: 2 of 192"):
        getattr(L, name)(good, mi.TensorXf(bad))
    m = np.ones((8, 8), np.float32)
    m[0, 0] = np.nan
    with pytest.raises(L.LossInputError, match=r"mask: 1 of 64"):
        getattr(L, name)(good, tgt, mi.TensorXf(m))


def test08_shape_errors(rng):
    a, b = images(rng, 8, 8, 3)
    x = mi.TensorXf(a.astype(np.float32))
    with pytest.raises(L.LossInputError, match="differs"):
        L.l1(x, mi.TensorXf(b[:7].astype(np.float32)))
    with pytest.raises(L.LossInputError, match="mask shape"):
        L.l1(x, x, mi.TensorXf(np.ones((8, 7), np.float32)))
    with pytest.raises(L.LossInputError, match=r"\[H, W, C\]"):
        L.ssim(mi.TensorXf(a[..., 0].astype(np.float32)), mi.TensorXf(b[..., 0].astype(np.float32)))
    with pytest.raises(L.LossInputError, match="negative"):
        L.l2(x, x, mi.TensorXf(-np.ones((8, 8), np.float32)))
    # a mask given as [H, W, 1] works as [H, W]
    w = rng.random((8, 8)).astype(np.float32)
    assert value(L.l1(x, mi.TensorXf(b.astype(np.float32)), mi.TensorXf(w[..., None]))) == \
        value(L.l1(x, mi.TensorXf(b.astype(np.float32)), mi.TensorXf(w)))


@pytest.mark.parametrize("name", ["ssim", "dssim"])
def test09_forward_mode_matches_reverse_mode(rng, name):
    """The window's custom derivative, forward mode: <∇L, δ> from dr.forward equals the
    reverse-mode gradient dotted with δ (both through the adjoint tables)."""
    a, b = images(rng, 13, 12, 3)
    w = rng.random(a.shape[:2])
    delta = rng.standard_normal(a.shape)
    x = T64(a)
    dr.enable_grad(x)
    loss = getattr(L, name)(x, T64(b), T64(w))
    dr.backward(loss)
    rev = float((np.asarray(dr.grad(x)) * delta).sum())
    x = T64(a)
    dr.enable_grad(x)
    loss = getattr(L, name)(x, T64(b), T64(w))
    dr.set_grad(x, T64(delta))
    fwd = value(dr.forward_to(loss))
    assert abs(rev) > 1e-3 and abs(fwd - rev) < 1e-12 * max(1.0, abs(rev)) * 100


def test10_srgb_transfer(rng):
    lin = np.concatenate([rng.random(200), [0.0, 0.0031308, 1.0, -0.2]])
    want = np.where(lin <= 0.0031308, 12.92 * np.maximum(lin, 0), 1.055 * np.abs(lin) ** (1 / 2.4) - 0.055)
    x = T64(lin.reshape(-1, 1, 1))
    dr.enable_grad(x)
    y = L.linear_to_srgb(x)
    assert np.abs(np.asarray(y).ravel() - want).max() < 1e-12
    dr.backward(dr.sum(y.array))
    g = np.asarray(dr.grad(x)).ravel()[:200]
    eps = 1e-7
    hi = 1.055 * (lin[:200] + eps) ** (1 / 2.4) - 0.055
    lo = 1.055 * (lin[:200] - eps) ** (1 / 2.4) - 0.055
    fd = np.where(lin[:200] <= 0.0031308 + eps, 12.92, (hi - lo) / (2 * eps))
    assert np.abs(g - fd).max() < 1e-5 * np.abs(fd).max()
