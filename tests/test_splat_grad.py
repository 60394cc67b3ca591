"""gaussian_splat gradients: central finite differences, forward and reverse mode, per parameter kind."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.gaussians.shape import make_gaussian_shape
from test_splat import gset, perspective, random_colours, random_quats

SPP, RES, PRIMAL_SEED = 4, 12, 7
SEED = int(mi.sample_tea_32(PRIMAL_SEED, 1)[0])  # the seed mi.render's derivative pass uses

# (key, index into the flat array, ε): centre x, scale y, quaternion z (x y z w layout),
# opacity, an SH coefficient of degree 1
CASES = [
    ("g.data", 0 * 10 + 0, 2e-3, "centre"),
    ("g.data", 1 * 10 + 4, 5e-4, "scale"),
    ("g.data", 2 * 10 + 8, 5e-3, "rotation"),
    ("g.opacities", 1, 5e-3, "opacity"),
    ("g.sh_coeffs", 0 * 12 + 3 * 1 + 0, 2e-2, "sh"),
]


def small_scene(srgb=False, footprint_filter=False, overlap=True, proxy="auto"):
    """Four Gaussians (one thin) seen from 0.5 m. ``overlap``: within 3 cm of each other, so rays
    cross several; else on a 12 cm grid, 5σ apart (no ray meets two)."""
    rng = np.random.default_rng(3)
    n = 4
    if overlap:
        means = rng.uniform(-0.03, 0.03, (n, 3))
        scales = np.exp(rng.uniform(np.log(0.015), np.log(0.03), (n, 3)))
    else:
        means = np.array([[-0.06, -0.06, 0], [0.06, -0.06, 0], [-0.06, 0.06, 0], [0.06, 0.06, 0]])
        scales = np.exp(rng.uniform(np.log(0.006), np.log(0.01), (n, 3)))
    g = gset(means, scales, random_quats(rng, n), rng.uniform(0.3, 0.8, n),
             random_colours(rng, n, 4) * 0.5)
    g.scales[3, 2] = 2e-4  # one thin Gaussian
    return mi.load_dict({
        "type": "scene",
        "g": make_gaussian_shape("g", g, extent=5.0, srgb=srgb, footprint_filter=footprint_filter,
                                 proxy=proxy),
        "sensor": perspective([0, 0, 0.5], [0, 0, 0], res=RES, fov=20, spp=SPP)})


def weights():
    return mi.TensorXf(np.random.default_rng(9).uniform(0.5, 1.5, (RES, RES, 3)).astype(np.float32))


def loss_of(img, w):
    return dr.sum(img * w, axis=None)


def scalar(x) -> float:
    return float(np.asarray(x).ravel()[0])


def fd(scene, integrator, key, i, eps, w):
    params = mi.traverse(scene)
    base = dr.detach(mi.Float(params[key]))
    out = []
    for sgn in (+1, -1):
        v = np.array(base)
        v[i] += sgn * eps
        params[key] = mi.Float(v)
        params.update()
        out.append(scalar(loss_of(mi.render(scene, params, integrator=integrator, seed=SEED), w)))
    params[key] = base
    params.update()
    return (out[0] - out[1]) / (2 * eps)


def reverse(scene, integrator, key, i, w):
    """Reverse mode through mi.render (whose gradient pass uses the seed
    ``sample_tea_32(seed, 1)``: the FD is taken with the same rays)."""
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    loss = loss_of(mi.render(scene, params, integrator=integrator, seed=PRIMAL_SEED), w)
    dr.backward(loss)
    g = np.array(dr.grad(params[key]))
    dr.disable_grad(params[key])
    params.update()
    return float(g[i]), g


def forward(scene, integrator, key, i, w):
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    img = mi.render(scene, params, integrator=integrator, seed=PRIMAL_SEED)
    onehot = np.zeros(dr.width(params[key]), np.float32)
    onehot[i] = 1
    dr.set_grad(params[key], mi.Float(onehot))
    dimg = dr.forward_to(img)
    dr.disable_grad(params[key])
    params.update()
    return scalar(loss_of(dimg, w))


def check(grad, ref, what):
    assert abs(ref) > 2e-2, f"{what}: finite difference {ref:g} too small to test anything"
    assert abs(grad - ref) <= 0.04 * abs(ref) + 2e-3, f"{what}: AD {grad:g} vs FD {ref:g}"


# hits from the BVH of either proxy (tile_size 0), or from the tile lists (mi.render's default)
PATHS = [("ellipsoidsmesh", 0), ("hull", 0), ("auto", 4)]


@pytest.mark.parametrize("proxy, tile_size", PATHS, ids=["bvh-ellipsoidsmesh", "bvh-hull", "tiles"])
@pytest.mark.parametrize("key, i, eps, kind", CASES, ids=[c[3] for c in CASES])
def test01_reverse_and_forward_match_central_fd(key, i, eps, kind, proxy, tile_size):
    scene = small_scene(proxy=proxy)
    integrator = mi.load_dict({"type": "gaussian_splat", "tile_size": tile_size})
    w = weights()
    ref = fd(scene, integrator, key, i, eps, w)
    g_rev, all_rev = reverse(scene, integrator, key, i, w)
    check(g_rev, ref, f"{kind} reverse")
    check(forward(scene, integrator, key, i, w), ref, f"{kind} forward")
    assert np.isfinite(all_rev).all()


def test02_srgb_primitives_gradient_goes_through_the_conversion():
    """volprim_rf_basic gets this wrong by 2.2x (the issue); ours matches the FD."""
    scene = small_scene(srgb=True)
    integrator = mi.load_dict({"type": "gaussian_splat"})
    w = weights()
    key, i = "g.sh_coeffs", 1 * 12 + 0
    ref = fd(scene, integrator, key, i, 2e-2, w)
    check(reverse(scene, integrator, key, i, w)[0], ref, "srgb sh reverse")
    check(forward(scene, integrator, key, i, w), ref, "srgb sh forward")


def test03_footprint_filter_gradients():
    # Apart, so no two peaks swap order within ±ε (peak-ordered compositing jumps where they
    # swap; that is the model, as in 3D Gaussian ray tracing, not a gradient error: measured
    # jumps of 0.05 in single samples when overlapping filtered Gaussians move by 1e-3 m)
    scene = small_scene(footprint_filter=True, overlap=False)
    integrator = mi.load_dict({"type": "gaussian_splat"})
    w = weights()
    for key, i, eps in [("g.data", 3 * 10 + 1, 2e-3), ("g.data", 3 * 10 + 3, 5e-4),
                        ("g.opacities", 3, 5e-3)]:
        ref = fd(scene, integrator, key, i, eps, w)
        check(reverse(scene, integrator, key, i, w)[0], ref, f"filtered {key}[{i}] reverse")


def two_layer_scene():
    """A 'face' layer and a thin 'hair' layer (two Gaussian shapes) seen from 0.5 m."""
    rng = np.random.default_rng(5)
    face = gset(rng.uniform(-0.03, 0.03, (3, 3)), np.exp(rng.uniform(np.log(0.015), np.log(0.03), (3, 3))),
                random_quats(rng, 3), rng.uniform(0.3, 0.8, 3), random_colours(rng, 3, 1) * 0.5)
    hair = gset(rng.uniform(-0.02, 0.02, (4, 3)) + [0, 0, 0.05], np.tile([0.02, 2e-3, 2e-3], (4, 1)),
                random_quats(rng, 4), np.full(4, 0.7), random_colours(rng, 4, 1) * 0.5)
    return mi.load_dict({
        "type": "scene",
        "face": make_gaussian_shape("face", face, extent=5.0),
        "hair": make_gaussian_shape("hair", hair, extent=5.0),
        "sensor": perspective([0, 0, 0.5], [0, 0, 0], res=RES, fov=20, spp=SPP)})


# the hair needles are 2e-3 m thin: ε = 2e-3 there is outside the linear range (FD -150.5 vs
# AD -160.7; ε = 1e-3, 5e-4, 2.5e-4 give -158.1, -160.0, -160.5: converging to AD)
@pytest.mark.parametrize("key, i, eps", [("face.data", 0, 2e-3), ("hair.data", 10 * 1 + 1, 5e-4),
                                         ("hair.opacities", 2, 5e-3)])
def test04_aov_and_two_layer_gradients(key, i, eps):
    """A loss on every channel (rgb, alpha, depth, coverage of each layer) of a two-shape scene,
    through the tile lists: reverse and forward mode against central differences. (Reverse mode
    of AOVs through mi.render needs the integrator's sample_rays fix: Mitsuba 3.9.1's
    render_backward multiplies the AOV seeds by a Color3f ray weight and raises a TypeError.)"""
    scene = two_layer_scene()
    integrator = mi.load_dict({"type": "gaussian_splat", "aovs": True})
    channels = np.array(mi.render(scene, integrator=integrator, seed=PRIMAL_SEED)).shape[-1]
    assert channels >= 3 + 4  # rgb (+ film alpha) + alpha, depth, coverage_face, coverage_hair
    w = mi.TensorXf(np.random.default_rng(2).uniform(0.5, 1.5, (RES, RES, channels)).astype(np.float32))
    ref = fd(scene, integrator, key, i, eps, w)
    check(reverse(scene, integrator, key, i, w)[0], ref, f"{key}[{i}] reverse")
    check(forward(scene, integrator, key, i, w), ref, f"{key}[{i}] forward")
    assert integrator.last_tiles is not None  # the tile path ran


@pytest.mark.parametrize("cap", [1, 2])
def test05_rays_with_more_hits_than_recorded_are_traced_again(monkeypatch, cap):
    """The primal pass of a derivative render records RECORD_CAP hits per ray; rays with more
    are traced once more before the replay. With a cap of 1 or 2 most rays of the overlapping
    scene take that path: gradients still match the finite differences."""
    from physhead_mi.gaussians import replay

    monkeypatch.setattr(replay, "RECORD_CAP", cap)
    scene = small_scene()
    integrator = mi.load_dict({"type": "gaussian_splat"})
    w = weights()
    for key, i, eps, kind in (CASES[0], CASES[3], CASES[4]):
        ref = fd(scene, integrator, key, i, eps, w)
        check(reverse(scene, integrator, key, i, w)[0], ref, f"{kind} reverse, cap {cap}")
        assert integrator.last_retraced > 0.2 * RES * RES * SPP
        check(forward(scene, integrator, key, i, w), ref, f"{kind} forward, cap {cap}")
