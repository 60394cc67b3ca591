"""render_gaussians: the renderer as a function of arrays and a Camera (no scene, no plugin),
against the NumPy peak-order reference, mi.render through gaussian_splat, and central finite
differences (reverse and forward mode)."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.data.cameras import Camera, camera_to_sensor, look_at, sensor_dict
from physhead_mi.gaussians.composite import CompositeConfig
from physhead_mi.gaussians.gaussian_set import GaussianSet
from physhead_mi.gaussians.render import gaussian_layer, render_gaussians
from physhead_mi.gaussians.shape import make_gaussian_shape
from test_splat import gset, random_colours, random_quats
from test_splat_reference import composite_ray

RES = 12


def camera(res=RES, eye=(0.02, -0.01, 0.5)):
    f = res / (2 * np.tan(np.radians(10)))
    return Camera(f, f, res / 2 + 0.3, res / 2 - 0.2, res, res, look_at(eye, [0, 0, 0]))


def overlapping(seed=3, n=6, thin=True):
    """``n`` Gaussians within 3 cm of each other (rays cross several), SH degree 1."""
    rng = np.random.default_rng(seed)
    g = gset(rng.uniform(-0.03, 0.03, (n, 3)), np.exp(rng.uniform(np.log(0.012), np.log(0.03),
                                                                   (n, 3))),
             random_quats(rng, n), rng.uniform(0.3, 0.8, n), random_colours(rng, n, 4) * 0.5)
    if thin:
        g.scales[n - 1, 2] = 2e-4
    return g


def centre_rays(cam):
    """The rays render_gaussians(jitter=False) traces: one per pixel centre, row-major."""
    s = camera_to_sensor(cam)
    x, y = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    ray, _ = s.sample_ray(0.0, 0.5, mi.Point2f((x / cam.width).ravel(), (y / cam.height).ravel()),
                          mi.Point2f(0.5, 0.5))
    return (np.stack([np.array(ray.o[k]) for k in range(3)], 1),
            np.stack([np.array(ray.d[k]) for k in range(3)], 1))


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("k_buf", [1, 8])
def test01_image_matches_the_numpy_reference(k_buf):
    """Pixel-centre rays, every hit in peak order: rgb, alpha and depth per pixel against the
    float64 reference (K = 1 restarts on almost every hit: the order is exact whatever K)."""
    g, cam = overlapping(), camera()
    cfg = CompositeConfig(min_transmittance=0.0, buffer_size=k_buf)
    out = render_gaussians(g, cam, jitter=False, extent=4.0, config=cfg, aovs=True,
                           background=(0.1, 0.2, 0.3))
    img, alpha, depth = (np.array(a).reshape(RES * RES, -1) for a in (out.image, out.alpha,
                                                                       out.depth))
    o, d = centre_rays(cam)
    ref = [composite_ray(g, o[k], d[k], extent=4.0, min_transmittance=0.0,
                         background=(0.1, 0.2, 0.3)) for k in range(len(o))]
    hit = np.array([len(r[3]) > 1 for r in ref])
    assert hit.mean() > 0.3  # many rays composite several Gaussians
    np.testing.assert_allclose(img, np.array([r[0] for r in ref]), atol=2e-5)
    np.testing.assert_allclose(alpha[:, 0], [r[1] for r in ref], atol=2e-5)
    np.testing.assert_allclose(depth[:, 0], [r[2] for r in ref], atol=2e-5)
    if k_buf == 1:
        assert int(dr.sum(out.stats["restarts"])[0]) > 0


def test02_image_matches_mi_render_through_the_plugin():
    """The same Gaussians, camera and spp through gaussian_splat (a scene, the box filter) give
    the same image up to the sampling of the jitter: both converge to one picture; at pixel
    centres (stratified, no jitter) they are the same rays and agree to float32."""
    g, cam = overlapping(n=8), camera(res=16)
    sensor = sensor_dict(cam, spp=1)
    sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    sc = mi.load_dict({"type": "scene", "g": make_gaussian_shape("g", g, srgb=True),
                       "sensor": sensor})
    mi_img = np.array(mi.render(sc, integrator=mi.load_dict({"type": "gaussian_splat"})))
    ours = np.array(render_gaussians(g, cam, jitter=False, srgb=True).image)
    assert mi_img.mean() > 0.02
    np.testing.assert_allclose(ours, mi_img, atol=1e-5)


def _loss(img, w):
    return dr.sum(img * w, axis=None)


CASES = [("means", (0, 0), 5e-4), ("scales", (2, 0), 5e-4), ("quats", (2, 3), 5e-3),
         ("opacities", (1,), 5e-3), ("sh", (1, 2, 0), 2e-2)]


@pytest.mark.parametrize("field, index, eps", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("srgb", [False, True], ids=["linear", "srgb"])
def test03_gradients_match_central_differences(field, index, eps, srgb):
    """d(Σ w·image)/d(parameter) by dr.backward and dr.forward through render_gaussians against
    central finite differences of the same rays (4 jittered spp, same seed)."""
    g, cam = overlapping(thin=False), camera()
    w = mi.TensorXf(np.random.default_rng(9).uniform(0.5, 1.5, (RES, RES, 3)).astype(np.float32))
    kw = dict(spp=4, seed=5, extent=5.0, srgb=srgb)

    def loss_at(delta):
        h = g.to_numpy()
        a = getattr(h, field).astype(np.float64)
        a[index] += delta
        setattr(h, field, a)
        return float(_loss(render_gaussians(GaussianSet(**vars(h)), cam, **kw).image, w).array[0])

    ref = (loss_at(eps) - loss_at(-eps)) / (2 * eps)
    assert abs(ref) > 2e-2, f"finite difference {ref:g} too small to test anything"
    gd = g.to_drjit()
    x = getattr(gd, field)
    dr.enable_grad(x)
    dr.backward(_loss(render_gaussians(gd, cam, **kw).image, w))
    rev = float(dr.grad(x).numpy()[index])
    assert abs(rev - ref) <= 0.04 * abs(ref) + 2e-3, f"reverse {rev:g} vs FD {ref:g}"
    gd = g.to_drjit()
    x = getattr(gd, field)
    dr.enable_grad(x)
    img = render_gaussians(gd, cam, **kw).image
    onehot = np.zeros(x.shape, np.float32)
    onehot[index] = 1
    dr.set_grad(x, mi.TensorXf(onehot))
    fwd = float(_loss(dr.forward_to(img), w).array[0])
    assert abs(fwd - ref) <= 0.04 * abs(ref) + 2e-3, f"forward {fwd:g} vs FD {ref:g}"


def test04_layers_and_a_shared_cache():
    """Two layers render as their union (coverages sum to alpha), and a cache shared by calls
    keeps the lists of a camera while the arrays are the same."""
    from physhead_mi.gaussians.tiles import TileListCache

    g = overlapping(n=8)
    a, b = (GaussianSet(**{k: v[s] for k, v in vars(g.to_numpy()).items()})
            for s in (slice(0, 4), slice(4, 8)))
    cam = camera()
    cache = TileListCache()
    layers = [gaussian_layer(a.to_drjit()), gaussian_layer(b.to_drjit())]
    cfg = CompositeConfig(min_transmittance=0.0)
    two = render_gaussians(layers, cam, jitter=False, config=cfg, aovs=True, cache=cache)
    render_gaussians(layers, cam, jitter=False, config=cfg, cache=cache)
    assert cache.built == 1
    one = render_gaussians(g, cam, jitter=False, config=cfg, aovs=True)
    np.testing.assert_allclose(np.array(two.image), np.array(one.image), atol=1e-6)
    cov = np.array(two.coverage[0]) + np.array(two.coverage[1])
    np.testing.assert_allclose(cov, np.array(two.alpha), atol=1e-6)
    assert np.array(two.coverage[1]).max() > 0.1 and np.array(two.coverage[0]).max() > 0.1
