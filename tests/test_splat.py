"""gaussian_splat: single rays against the NumPy reference, hit completeness, volprim_rf_basic."""

import sys

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.gaussians.gaussian_set import GaussianSet
from physhead_mi.gaussians.shape import make_gaussian_shape
from physhead_mi.gaussians.sh import SH_C0
from test_splat_reference import composite_ray, quat_to_matrix_wxyz


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def gset(means, scales, quats=None, opacities=None, sh=None):
    means = np.asarray(means, np.float64)
    n = len(means)
    return GaussianSet(
        means=means, scales=np.broadcast_to(np.asarray(scales, np.float64), (n, 3)).copy(),
        quats=np.tile([1.0, 0, 0, 0], (n, 1)) if quats is None else np.asarray(quats),
        opacities=np.full(n, 0.7) if opacities is None else np.asarray(opacities, np.float64),
        sh=np.zeros((n, 1, 3)) if sh is None else np.asarray(sh, np.float64))


def scene_of(g, sensor=None, **shape_kw):
    d = {"type": "scene", "g": make_gaussian_shape("g", g, **shape_kw)}
    if sensor is not None:
        d["sensor"] = sensor
    return mi.load_dict(d)


def perspective(origin, target, res=16, fov=30.0, spp=1):
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin, target, [0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp}}


def trace(scene, integrator, origins, dirs):
    """Primal sample() on explicit rays -> (rgb [M, 3], state channels [C, M])."""
    integrator._scene = scene  # aov_names() (Mitsuba asks it without the scene)
    o = np.asarray(origins, np.float32).reshape(-1, 3)
    d = np.asarray(dirs, np.float32).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    L, valid, aovs, (state, *_) = integrator.sample(dr.ADMode.Primal, scene, None, ray, active=True)
    return np.array(L).T.reshape(-1, 3), np.array([np.array(a) for a in state]).reshape(len(state), -1)


def integ(**kw):
    return mi.load_dict({"type": "gaussian_splat", **kw})


def random_colours(rng, n, k=1):
    return rng.normal(0, 0.8, (n, k, 3))


def needles(rng, n, thin=3e-4, centre=(0, 0, 0.5), spread=0.03, opacity=0.8):
    """n thin needles (long axis σ 1 cm) in random directions around ``centre``, bright colours
    (the image shows the hair)."""
    t = rng.normal(size=(n, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    x = np.array([1.0, 0, 0])
    ax = np.cross(x, t)
    ang = np.arctan2(np.linalg.norm(ax, axis=1), t @ x)
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    quats = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * ax], 1)
    means = rng.uniform(-spread, spread, (n, 3)) + centre
    return gset(means, np.tile([0.01, thin, thin], (n, 1)), quats, np.full(n, opacity),
                0.4 / SH_C0 + 0.3 * random_colours(rng, n))


# ---------------------------------------------------------------------------------------------
def test01_create():
    i = integ(max_hits=64, buffer_size=4, min_transmittance=1e-2)
    assert "buffer_size=4" in str(i) and i.max_hits == 64
    with pytest.raises(Exception, match="buffer_size"):
        integ(buffer_size=0)
    with pytest.raises(Exception, match="unknown parameter"):
        integ(bogus=1)


@pytest.mark.parametrize("k_buf, proxy", [(1, "ellipsoidsmesh"), (4, "ellipsoidsmesh"),
                                          (8, "ellipsoidsmesh"), (8, "hull")])
def test02_overlapping_rays_match_numpy_reference(rng, k_buf, proxy):
    """K overlapping Gaussians of very different sizes along each ray: shell order ≠ peak order."""
    n = 12
    means = np.stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n),
                      rng.uniform(-0.3, 0.3, n)], axis=1)
    scales = np.exp(rng.uniform(np.log(0.005), np.log(0.15), (n, 3)))
    g = gset(means, scales, random_quats(rng, n), rng.uniform(0.2, 0.9, n),
             random_colours(rng, n, 4))
    sc = scene_of(g, proxy=proxy)
    origins = np.stack([rng.uniform(-0.01, 0.01, 32), rng.uniform(-0.01, 0.01, 32),
                        np.full(32, -1.5)], axis=1)
    dirs = np.stack([rng.uniform(-0.01, 0.01, 32), rng.uniform(-0.01, 0.01, 32),
                     np.ones(32)], axis=1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    i = integ(buffer_size=k_buf, min_transmittance=0.0)
    rgb, state = trace(sc, i, origins, dirs)
    overflows = int(dr.sum(i.last_overflows)[0])
    ref = np.array([composite_ray(g, o, d, min_transmittance=0.0)[0] for o, d in zip(origins, dirs)])
    counts = [len(composite_ray(g, o, d)[3]) for o, d in zip(origins, dirs)]
    assert min(counts) >= 4  # each ray really crosses several Gaussians
    # exact for every K: a full buffer drops its latest hit and the ray restarts from its origin
    assert np.abs(rgb - ref).max() < 1e-4
    if k_buf == 1:
        assert overflows > 0  # the restarts really were exercised
    # alpha and expected depth channels (state: rgb, alpha, depth·alpha)
    ref_a = np.array([composite_ray(g, o, d, min_transmittance=0.0)[1] for o, d in zip(origins, dirs)])
    assert np.abs(state[3] - ref_a).max() < 1e-4


def test03_order_matters_and_volprim_is_wrong_but_we_are_not():
    """A large faint Gaussian around a small one just in front of its centre: the small one's
    shell is entered second but peaks first. volprim_rf_basic composites in shell order."""
    g = gset([[0, 0, 0.0], [0, 0, -0.05]], [[0.1, 0.1, 0.1], [0.01, 0.01, 0.01]],
             opacities=[0.6, 0.9],
             sh=np.array([[[0.5 / SH_C0, -0.5 / SH_C0, -0.5 / SH_C0]],    # red
                          [[-0.5 / SH_C0, -0.5 / SH_C0, 0.5 / SH_C0]]]))  # blue
    sc = scene_of(g, extent=5.0)
    o, d = np.array([[0.0, 0, -1.0]]), np.array([[0.0, 0, 1.0]])
    rgb, _ = trace(sc, integ(), o, d)
    ref, _, _, order = composite_ray(g, o[0], d[0], extent=5.0)
    assert order == [1, 0]
    assert np.abs(rgb[0] - ref).max() < 1e-5
    # shell-order compositing (what volprim_rf_basic does) gives a clearly different colour
    a0, a1 = 0.6, 0.9
    shell = a0 * np.array([1, 0, 0]) + (1 - a0) * a1 * np.array([0, 0, 1])
    assert np.abs(shell - ref).max() > 0.1
    ell = mi.load_dict({"type": "scene", "e": volprim_shape(g)})
    vp = mi.load_dict({"type": "volprim_rf_basic", "srgb_primitives": False})
    ray = mi.Ray3f(mi.Point3f(0, 0, -1), mi.Vector3f(0, 0, 1))
    L_vp = np.array(vp.sample(dr.ADMode.Primal, ell, None, ray, None, None, True)[0]).ravel()
    assert np.abs(L_vp - ref).max() > 0.1 and np.abs(L_vp - shell).max() < 0.02


def volprim_shape(g, extent=5.0):
    """The same Gaussians as Mitsuba's ``ellipsoidsmesh`` for volprim_rf_basic.

    Not ``ellipsoids``: in Mitsuba 3.9.1, volprim_rf_basic re-hits the same analytic ellipsoid
    after its fixed 1e-4 m step (measured: ~50 % of the rays through one sphere 1–2 m away are
    composited twice). ``extent`` 5 makes the hull-vs-ellipsoid truncation difference
    negligible (G(5σ) = 4e-6).
    """
    from physhead_mi.gaussians.gaussian_set import to_ellipsoid_data

    n = len(g.means)
    return {"type": "ellipsoidsmesh", "extent": extent,
            "data": mi.TensorXf(to_ellipsoid_data(g).reshape(-1, 10)),
            "opacities": mi.TensorXf(np.asarray(g.opacities, np.float32)[:, None]),
            "sh_coeffs": mi.TensorXf(np.asarray(g.sh, np.float32).reshape(n, -1))}


def thin_stack(rng, distance, thick, n=6):
    """n discs and needles (alternating) on the z axis from ``distance`` on, tilted up to 1.2 rad,
    full 3σ thickness ``thick``, opacity 0.5, distinct colours; returns (gaussians, n, long axis σ)."""
    spacing = max(4 * thick, 2e-3)
    z = distance + spacing * np.arange(n)
    tilt = rng.uniform(0.0, 1.2, n)
    axis = rng.normal(size=(n, 3))
    axis[:, 2] = 0
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    quats = np.concatenate([np.cos(tilt / 2)[:, None], np.sin(tilt / 2)[:, None] * axis], 1)
    long = 0.01 * distance
    scales = np.stack([np.full(n, long), np.where(np.arange(n) % 2, long * 0.2, long),
                       np.full(n, thick / 6)], axis=1)  # full 3σ thickness = thick
    g = gset(np.stack([np.zeros(n), np.zeros(n), z], 1), scales, quats, np.full(n, 0.5),
             random_colours(rng, n))
    return g, n, long


@pytest.mark.parametrize("proxy", ["ellipsoidsmesh", "hull"])
@pytest.mark.parametrize("distance", [0.3, 1.0, 5.0])
def test04_hit_completeness_thin_flat_tilted_stacks(rng, distance, proxy):
    """Stacks of discs and needles 1e-5..1e-2 m thick, tilted up to 1.2 rad: every Gaussian is
    composited exactly once, in peak order (distinct colours make order and count visible)."""
    rgbs, refs = [], []
    for thick in (1e-5, 1e-4, 1e-3, 1e-2):
        g, n, long = thin_stack(rng, distance, thick)
        sc = scene_of(g, proxy=proxy)
        m = 24
        offs = rng.uniform(-0.15, 0.15, (m, 2)) * long
        origins = np.concatenate([offs, np.zeros((m, 1))], axis=1)
        dirs = np.tile([0.0, 0, 1], (m, 1))
        rgb, _ = trace(sc, integ(min_transmittance=0.0), origins, dirs)
        ref = [composite_ray(g, o, d, min_transmittance=0.0) for o, d in zip(origins, dirs)]
        assert all(len(r[3]) == n for r in ref)  # the reference sees all six on every ray
        rgbs.append(rgb), refs.append(np.array([r[0] for r in ref]))
    rgbs, refs = np.concatenate(rgbs), np.concatenate(refs)
    # one Gaussian missing, doubled or swapped changes the colour by ≥ 0.5·0.5⁵·|Δc| ≫ 1e-4
    assert np.abs(rgbs - refs).max() < 2e-4


def test05_thin_gaussian_facing_camera_keeps_its_opacity():
    """A disc 1e-5 m thin facing the camera: alpha = opacity·exp(−r²/2σ²) exactly."""
    sigma, opacity = 0.02, 0.8
    g = gset([[0, 0, 1.0]], [[sigma, sigma, 1e-5 / 6]], opacities=[opacity])
    r = np.array([0.0, 0.5, 1.0, 2.0]) * sigma
    origins = np.stack([r, np.zeros(4), np.zeros(4)], 1)
    _, state = trace(scene_of(g), integ(), origins, np.tile([0, 0, 1.0], (4, 1)))
    assert np.allclose(state[3], opacity * np.exp(-0.5 * (r / sigma) ** 2), rtol=1e-5, atol=1e-6)


def test06_quaternion_convention_end_to_end():
    """A needle along local x rotated 90° about z (w first) lies along world y."""
    c = np.cos(np.pi / 4)
    g = gset([[0, 0, 1.0]], [[0.05, 0.002, 0.002]], quats=[[c, 0, 0, c]], opacities=[0.9])
    origins = np.array([[0, 0.05, 0], [0.05, 0, 0]])
    _, state = trace(scene_of(g), integ(), origins, np.tile([0, 0, 1.0], (2, 1)))
    assert abs(state[3][0] - 0.9 * np.exp(-0.5)) < 1e-4 and state[3][1] == 0.0
    assert np.allclose(quat_to_matrix_wxyz(g.quats)[0] @ [1, 0, 0], [0, 1, 0])


def _random_scene(rng, n, spread, scale_range):
    means = rng.uniform(-spread, spread, (n, 3))
    scales = np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]), (n, 3)))
    return gset(means, scales, random_quats(rng, n), rng.uniform(0.3, 0.9, n),
                random_colours(rng, n, 4))


def _grid_positions(n_side, spacing):
    ax = (np.arange(n_side) - (n_side - 1) / 2) * spacing
    x, y = np.meshgrid(ax, ax)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


def test07_matches_volprim_rf_basic_without_overlap(rng):
    """Non-overlapping, not-thin Gaussians, same rays: image RMSE ≤ 1e-3 against volprim."""
    means = _grid_positions(5, 0.12) + rng.uniform(-0.01, 0.01, (25, 3))
    n = len(means)
    g = gset(means, np.exp(rng.uniform(np.log(0.01), np.log(0.018), (n, 3))),
             random_quats(rng, n), rng.uniform(0.3, 0.9, n), random_colours(rng, n, 4))
    sensor = perspective([0, 0, 2.0], [0, 0, 0], res=48, fov=20)
    ours = np.array(mi.render(scene_of(g, sensor, extent=5.0), integrator=integ(), seed=3))
    ell = mi.load_dict({"type": "scene", "sensor": sensor, "e": volprim_shape(g)})
    theirs = np.array(mi.render(ell, integrator=mi.load_dict(
        {"type": "volprim_rf_basic", "srgb_primitives": False}), seed=3))
    assert ours.mean() > 0.01  # not an empty image
    rmse = np.sqrt(np.mean((ours - theirs) ** 2))
    assert rmse <= 1e-3, rmse


def test08_background_and_emitter():
    g = gset([[0, 0, 1.0]], [[0.02, 0.02, 0.02]], opacities=[0.5])
    o, d = np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.tile([0, 0, 1.0], (2, 1))
    rgb, _ = trace(scene_of(g), integ(background=[0.2, 0.4, 0.6]), o, d)
    assert np.allclose(rgb[1], [0.2, 0.4, 0.6], atol=1e-6)  # miss: the background
    assert np.allclose(rgb[0], 0.5 * 0.5 + 0.5 * np.array([0.2, 0.4, 0.6]), atol=1e-5)
    sc = mi.load_dict({"type": "scene", "g": make_gaussian_shape("g", g),
                       "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}}})
    rgb, _ = trace(sc, integ(background=[1, 0, 0]), o, d)  # the emitter wins
    assert np.allclose(rgb[1], 0.3, atol=1e-6)


def test09_srgb_primitives_convert_after_compositing():
    g = gset([[0, 0, 1.0]], [[0.02, 0.02, 0.02]], opacities=[0.5],
             sh=np.full((1, 1, 3), (0.8 - 0.5) / SH_C0))
    rgb_lin, _ = trace(scene_of(g), integ(), [[0, 0, 0]], [[0, 0, 1]])
    rgb_srgb, _ = trace(scene_of(g, srgb=True), integ(), [[0, 0, 0]], [[0, 0, 1]])
    assert np.allclose(rgb_lin[0], 0.4, atol=1e-5)
    x = 0.4  # sRGB → linear of the composited value
    assert np.allclose(rgb_srgb[0], ((x + 0.055) / 1.055) ** 2.4, atol=2e-4)


def test10_aovs_alpha_depth_coverage():
    g1 = gset([[0, 0, 1.0]], [[0.02, 0.02, 0.02]], opacities=[0.5])
    g2 = gset([[0, 0, 2.0]], [[0.02, 0.02, 0.02]], opacities=[0.5])
    sc = mi.load_dict({"type": "scene", "face": make_gaussian_shape("face", g1),
                       "hair": make_gaussian_shape("hair", g2),
                       "sensor": perspective([0, 0, 0], [0, 0, 1], res=3, fov=0.05)})
    i = integ(aovs=True)
    img = np.array(mi.render(sc, integrator=i))
    assert i.aov_names() == ["alpha", "depth", "coverage_face", "coverage_hair"]
    c = img[1, 1]
    assert img.shape[-1] == 3 + 4
    assert np.allclose(c[3], 0.75, atol=2e-3)                        # alpha
    # expected depth, along the ray from its origin: Mitsuba's perspective rays start on the
    # near plane (near_clip = 0.01 m by default)
    assert np.allclose(c[4], (0.5 * 0.99 + 0.25 * 1.99) / 0.75, atol=2e-4)
    assert np.allclose(c[5:], [0.5, 0.25], atol=2e-3)                 # per-layer coverage


def test11_other_shapes_occlude():
    g = gset([[0, 0, 1.0]], [[0.02, 0.02, 0.02]], opacities=[0.5])
    sc = mi.load_dict({"type": "scene", "g": make_gaussian_shape("g", g),
                       "wall": {"type": "rectangle",
                                "to_world": mi.ScalarTransform4f().translate([0, 0, 0.5])}})
    rgb, state = trace(sc, integ(background=[1, 1, 1]), [[0, 0, 0]], [[0, 0, 1]])
    assert np.allclose(rgb, 0.0) and np.allclose(state[3], 0.0)


def test12_termination_threshold_and_max_hits(rng):
    n = 20
    g = gset(np.stack([np.zeros(n), np.zeros(n), 1 + 0.05 * np.arange(n)], 1), 0.01,
             opacities=np.full(n, 0.9), sh=random_colours(rng, n))
    o, d = [[0, 0, 0]], [[0, 0, 1]]
    rgb, state = trace(scene_of(g), integ(min_transmittance=2e-2), o, d)
    ref, a, _, used = composite_ray(g, np.zeros(3), np.array([0, 0, 1.0]), min_transmittance=2e-2)
    assert len(used) == 2 and np.abs(rgb[0] - ref).max() < 1e-5  # T: 1, 0.1 ≥ 2e-2 > 0.01
    # max_hits counts hull crossings: entries only for ellipsoidsmesh, entries and exits for
    # our two-sided hull (5 = in, out, in, out, in); both give three Gaussians here
    for proxy, hits in (("ellipsoidsmesh", 3), ("hull", 5)):
        _, state = trace(scene_of(g, proxy=proxy), integ(max_hits=hits, min_transmittance=0.0), o, d)
        assert np.isclose(state[3][0], 1 - 0.1 ** 3, atol=1e-5), proxy


def test13_footprint_filter_keeps_projected_coverage():
    """A needle 1e-4 m thin seen from the side, 1 m away: with the filter every axis widens to
    σ′ = sqrt(σ² + s²) and the peak alpha becomes o·Π(σ/σ′) over the axes across the ray
    (= o·σ/σ′ of the thin axis for a long needle), so its coverage ∫∫α (what a converged render
    integrates) is unchanged; a disc seen face-on keeps its coverage too."""
    from physhead_mi.plugins.integrators._splat_scene import pixel_angle

    k, long, opacity, dist = 1e-4, 0.02, 0.5, 1.0
    sensor = perspective([0, 0, 0], [0, 0, 1], res=64, fov=30)
    g = gset([[0, 0, dist]], [[long, k, k]], opacities=[opacity])
    sc_off, sc_on = scene_of(g, sensor), scene_of(g, sensor, footprint_filter=True,
                                                   footprint_scale=1.0)
    s = 1.0 * pixel_angle(sc_on.sensors()[0]) * dist
    k_f, long_f = np.sqrt(k * k + s * s), np.sqrt(long * long + s * s)
    assert s > 5 * k  # the filter really widens this needle
    cov = {}
    for name, sc, hy, hx in (("off", sc_off, 6 * k, 6 * long), ("on", sc_on, 6 * k_f, 6 * long_f)):
        y, x = np.linspace(-hy, hy, 601), np.linspace(-hx, hx, 61)
        xx, yy = np.meshgrid(x, y)
        o = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
        _, state = trace(sc, integ(), o, np.tile([0, 0, 1.0], (len(o), 1)))
        cov[name] = state[3].sum() * (y[1] - y[0]) * (x[1] - x[0])
        if name == "on":
            assert np.isclose(state[3].max(), opacity * (k / k_f) * (long / long_f), rtol=1e-3)
    analytic = opacity * 2 * np.pi * k * long * (1 - np.exp(-9 / 2))  # truncated at 3σ
    assert np.isclose(cov["off"], analytic, rtol=3e-3) and np.isclose(cov["on"], analytic, rtol=3e-3)
    # face-on disc: centre alpha o·(σ/σ′)² (its area grew by (σ′/σ)²)
    sd = 0.002
    disc = gset([[0, 0, dist]], [[sd, sd, 1e-5]], opacities=[opacity])
    _, state = trace(scene_of(disc, sensor, footprint_filter=True, footprint_scale=1.0), integ(),
                     [[0, 0, 0]], [[0, 0, 1]])
    assert np.isclose(state[3][0], opacity * sd ** 2 / (sd ** 2 + s ** 2), rtol=1e-3)


def test14_proxy_grows_for_a_closer_sensor_footprint():
    """Hulls cover the footprint of the sensor being rendered (grown on demand, BVH rebuilt)."""
    g = gset([[0, 0, 1.0]], [[0.02, 1e-4, 1e-4]], opacities=[0.5])
    sc = scene_of(g, perspective([0, 0, 0], [0, 0, 1], res=8, fov=30), footprint_filter=True)
    shape = sc.shapes()[0]
    i = integ(tile_size=0)  # the BVH path (tile lists need no proxy)
    mi.render(sc, integrator=i)
    first = float(np.array(shape.proxy_footprint)[0])
    coarse = mi.load_dict(perspective([0, 0, 0], [0, 0, 1], res=2, fov=30))  # 4x the footprint
    img = np.array(mi.render(sc, sensor=coarse, integrator=i, spp=64))
    assert float(np.array(shape.proxy_footprint)[0]) > 3.5 * first  # 4x coarser pixels
    # with the grown hull the needle's (now wider) filtered image is found by the rays
    assert img.mean() > 0


@pytest.mark.parametrize("distance", [0.3, 1.0, 5.0])
def test15_camera_culled_hull_is_complete_for_rays_from_its_centre(rng, distance):
    """Hulls culled for a point c (faces c cannot see dropped): rays fanning out from c through
    stacks of thin, tilted discs and needles still composite every Gaussian once, in peak order,
    and no longer spend iterations on exits (one crossing per Gaussian instead of two)."""
    rgbs, refs = [], []
    c = np.zeros(3)
    for thick in (1e-5, 1e-4, 1e-3, 1e-2):
        g, n, long = thin_stack(rng, distance, thick)
        m = 24
        aim = np.concatenate([rng.uniform(-0.15, 0.15, (m, 2)) * long, np.full((m, 1), distance)], 1)
        dirs = aim / np.linalg.norm(aim, axis=1, keepdims=True)
        origins = np.tile(c, (m, 1))
        crossings = {}
        for cull in (False, True):
            sc = scene_of(g, proxy="hull")
            i = integ(min_transmittance=0.0)
            # what render() notes for a pinhole sensor (its centre; tile lists off)
            i._pass = sys.modules[type(i).__module__].SensorPass(None, None, tuple(c), False) \
                if cull else None
            rgb, _ = trace(sc, i, origins, dirs)
            assert sc.shapes()[0].cull_origin == (tuple(c) if cull else None)
            crossings[cull] = np.array(i.last_iterations)
            if cull:
                rgbs.append(rgb)
        ref = [composite_ray(g, o, d, min_transmittance=0.0) for o, d in zip(origins, dirs)]
        assert all(len(r[3]) == n for r in ref)
        refs.append(np.array([r[0] for r in ref]))
        # unculled: in and out of each of the six; culled: in only (+1: the final miss; a ray
        # through a shared edge may cross twice, the re-hit being skipped)
        assert (crossings[True] <= crossings[False] - n).all()
        assert np.median(crossings[True]) == n + 1 and np.median(crossings[False]) == 2 * n + 1
    rgbs, refs = np.concatenate(rgbs), np.concatenate(refs)
    assert np.abs(rgbs - refs).max() < 2e-4


def test16_render_culls_hulls_for_pinhole_sensors_only_while_rendering(rng):
    """mi.render through a perspective sensor culls the filtered hair hulls for its centre: the
    image is the one of the unculled hulls (same hits, same order) with about half the loop
    iterations; a direct sample() on arbitrary rays afterwards un-culls them."""
    g = needles(rng, 150, thin=1e-4, spread=0.02, opacity=0.9)
    sensor = perspective([0, 0, 0], [0, 0, 1], res=32, fov=8)
    out = {}
    for cull in (False, True):
        sc = scene_of(g, sensor, footprint_filter=True, footprint_scale=0.5, camera_cull=cull)
        i = integ(tile_size=0)  # the BVH path (tile lists need no proxy)
        img = np.array(mi.render(sc, integrator=i, spp=4, seed=7))
        out[cull] = (img, np.array(i.last_iterations), np.array(i.last_overflows))
        assert sc.shapes()[0].cull_origin == ((0.0, 0.0, 0.0) if cull else None)
    (img0, it0, ov0), (img1, it1, ov1) = out[False], out[True]
    assert img0.mean() > 0.05 and (img0.max(axis=2) > 0.02).mean() > 0.4 and ov0.sum() == 0 and ov1.sum() == 0  # not vacuous, exact order
    assert np.abs(img1 - img0).max() < 1e-6
    assert it1.mean() < 0.6 * it0.mean() and it0.mean() > 4
    trace(sc, i, [[0.001, 0, 0]], [[0, 0, 1]])  # arbitrary rays: the hulls are whole again
    assert sc.shapes()[0].cull_origin is None
