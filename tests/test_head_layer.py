"""Head layer model (physhead_mi.avatar.head, physhead_mi.optim.head): bound Gaussians follow FLAME, regularisers and their
gradients, the image-plane gradient used for densification, binding files."""

import numpy as np
import pytest

from physhead_mi.errors import PhysheadError
from physhead_mi.flame.lbs_reference import flame_vertices_numpy
from physhead_mi.flame.model import load_flame
from physhead_mi.flame.params import FlameParams
from physhead_mi.gaussians.binding import init_per_triangle
from physhead_mi.avatar.head import HeadLayer
from physhead_mi.optim.head import (HeadRegularizers, image_plane_gradient,
                                    position_regularizer, regularizer, scale_regularizer)


@pytest.fixture(scope="module")
def model():
    return load_flame(None, n_shape=10, n_expr=10)


def _random_binding(n_faces, seed=0):
    rng = np.random.default_rng(seed)
    b = init_per_triangle(n_faces, sh_degree=1)
    b.local_means = rng.normal(scale=0.6, size=(n_faces, 3))
    b.log_scales = rng.normal(scale=0.5, size=(n_faces, 3))
    b.local_quats = rng.normal(size=(n_faces, 4))
    return b


def test01_bound_means_follow_expression_and_jaw(variant, model):
    layer = HeadLayer(model, _random_binding(len(model.f)))
    params = FlameParams(expr=np.r_[1.5, -1.0, np.zeros(8)], jaw_pose=[0.25, 0, 0],
                         rotation=[0.1, 0.3, 0.0], translation=[0.01, -0.02, 0.03])
    g = layer.gaussians(params).to_numpy()
    ref = layer.gaussians_numpy(flame_vertices_numpy(model, params))
    rest = layer.gaussians_numpy(flame_vertices_numpy(model, FlameParams()))
    moved = np.linalg.norm(ref.means - rest.means, axis=1)
    assert moved.max() > 0.02  # the pose moves the Gaussians by centimetres: a signal to compare
    np.testing.assert_allclose(g.means, ref.means, atol=2e-6)
    np.testing.assert_allclose(g.scales, ref.scales, rtol=2e-5, atol=1e-8)
    np.testing.assert_allclose(np.abs(np.sum(g.quats * ref.quats, axis=1)), 1.0, atol=1e-5)


def _numpy_regularizers(b, w):
    pos = np.mean(np.maximum(np.linalg.norm(b.local_means, axis=1) - w.tau_pos, 0.0))
    scale = np.mean(np.maximum(np.exp(b.log_scales) - w.tau_scale, 0.0))
    return pos, scale


def test02_regularizer_values(variant):
    import mitsuba as mi

    b = _random_binding(200, seed=1)
    w = HeadRegularizers()
    pos, scale = _numpy_regularizers(b, w)
    assert pos > 0.05 and scale > 0.1  # both thresholds are crossed by part of the set
    got_pos = position_regularizer(mi.TensorXf(b.local_means.astype(np.float32)), w.tau_pos)
    got_scale = scale_regularizer(mi.TensorXf(b.log_scales.astype(np.float32)), w.tau_scale)
    assert got_pos[0] == pytest.approx(pos, rel=1e-5)
    assert got_scale[0] == pytest.approx(scale, rel=1e-5)
    bd = b.to_drjit()
    assert regularizer(bd, w)[0] == pytest.approx(w.lambda_pos * pos + w.lambda_scale * scale, rel=1e-5)


@pytest.mark.parametrize("field", ["local_means", "log_scales"])
def test03_regularizer_gradient_finite_differences(variant, field):
    import drjit as dr

    b = _random_binding(40, seed=2)
    w = HeadRegularizers(lambda_pos=0.7, lambda_scale=1.3)
    bd = b.to_drjit()
    x = getattr(bd, field)
    dr.enable_grad(x)
    loss = regularizer(bd, w)
    dr.backward(loss)
    grad = np.array(dr.grad(x).numpy()).ravel()
    base = getattr(b, field).astype(np.float64)
    eps = 1e-4
    rng = np.random.default_rng(3)
    checked = 0
    for idx in rng.choice(base.size, 24, replace=False):
        vals = []
        for sign in (1, -1):
            bb = _random_binding(40, seed=2)
            arr = getattr(bb, field).astype(np.float64).ravel()
            arr[idx] += sign * eps
            setattr(bb, field, arr.reshape(base.shape))
            p, s = _numpy_regularizers(bb, w)
            vals.append(w.lambda_pos * p + w.lambda_scale * s)
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert grad[idx] == pytest.approx(fd, rel=2e-3, abs=2e-5)
        checked += abs(fd) > 1e-3
    assert checked >= 5  # enough entries past the threshold that the comparison means something


def test04_image_plane_gradient_on_axis_is_exact():
    # camera looking down +z (OpenCV) from the origin, rotated about z by 30 degrees
    a = np.deg2rad(30)
    c2w = np.eye(4)
    c2w[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    fx, fy, z = 400.0, 300.0, 0.8
    means = np.array([[0.0, 0.0, z]])
    # L = a_u·u + a_v·v with u = fx·x_cam/z + cx: on the axis ∂L/∂x_cam = a_u·fx/z, ∂L/∂z = 0
    a_u, a_v = 0.3, -0.7
    g_cam = np.array([a_u * fx / z, a_v * fy / z, 0.0])
    grad_world = c2w[:3, :3] @ g_cam
    got = image_plane_gradient(grad_world[None], means, c2w, fx, fy)
    assert got[0] == pytest.approx(np.hypot(a_u, a_v), rel=1e-12)
    # a gradient along the optical axis does not move the projection: zero
    along = image_plane_gradient((c2w[:3, :3] @ [0, 0, 5.0])[None], means, c2w, fx, fy)
    assert along[0] == pytest.approx(0.0, abs=1e-12)


def test05_binding_file_round_trip_and_refusal(tmp_path, model):
    layer = HeadLayer(model, _random_binding(len(model.f), seed=4))
    path = layer.save(tmp_path / "binding.npz")
    b = HeadLayer.load_binding(path, len(model.f))
    for name in ("face_index", "local_means", "log_scales", "local_quats", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(b, name), getattr(layer.binding, name))
    with pytest.raises(PhysheadError, match=f"{len(model.f)} faces"):
        HeadLayer.load_binding(path, len(model.f) - 1)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(PhysheadError, match="not a head binding"):
        HeadLayer.load_binding(tmp_path / "bad.npz", len(model.f))


def test06_densify_and_prune_keeps_bindings_and_sources():
    from physhead_mi.optim.head import DensifyConfig, densify_and_prune

    n_faces = 6
    b = init_per_triangle(n_faces, sh_degree=0, opacity=0.5)
    b.local_means = np.arange(n_faces * 3, dtype=float).reshape(n_faces, 3)  # a tag per Gaussian
    b.opacity_logits = b.opacity_logits.copy()
    b.opacity_logits[4] = -10.0            # faint: pruned... but the only one of face 4: stays
    cfg = DensifyConfig(grad_threshold=1.0, percent_dense=0.1, max_world_size=0.5)
    extent = 1.0
    world = np.full((n_faces, 3), 0.05)
    world[1] = 0.2                          # big → split
    world[5] = 0.9                          # huge → pruned (face 5 keeps it: its only Gaussian)
    grad = np.array([2.0, 2.0, 0.1, 0.1, 0.1, 0.1])  # 0 small+hot → clone, 1 big+hot → split
    out, src = densify_and_prune(b, grad, world, extent, n_faces, cfg, seed=0)
    assert out.count == len(src)
    # every new Gaussian sits on the triangle of its source
    np.testing.assert_array_equal(out.face_index, b.face_index[src])
    assert sorted(src.tolist()) == [0, 0, 1, 1, 2, 3, 4, 5]
    assert np.bincount(out.face_index, minlength=n_faces).min() >= 1
    # clones keep their parameters; split children keep the parent's tag only up to the jitter
    clones = np.nonzero(src == 0)[0]
    np.testing.assert_array_equal(out.local_means[clones], np.tile(b.local_means[0], (2, 1)))
    kids = np.nonzero(src == 1)[0]
    np.testing.assert_allclose(out.log_scales[kids], np.log(1 / 1.6), rtol=1e-12)
    # a second faint Gaussian on face 2 (after a clone) is pruned: face 2 keeps one
    b2 = init_per_triangle(3, opacity=0.5)
    b2, _ = densify_and_prune(b2, np.array([0, 0, 5.0]), np.full((3, 3), 0.01), 1.0, 3, cfg)
    b2.opacity_logits[-1] = -10.0
    out2, src2 = densify_and_prune(b2, np.zeros(4), np.full((4, 3), 0.01), 1.0, 3, cfg)
    assert out2.count == 3 and src2.tolist() == [0, 1, 2]


def test07_point_cloud_ply_is_the_canonical_head(tmp_path, model):
    from physhead_mi.gaussians.ply import read_gaussians_ply

    layer = HeadLayer(model, _random_binding(len(model.f), seed=5))
    g = read_gaussians_ply(layer.write_ply(tmp_path / "point_cloud.ply"))
    ref = layer.gaussians_numpy(flame_vertices_numpy(model, FlameParams()))
    np.testing.assert_allclose(g.means, ref.means, atol=1e-6)
    np.testing.assert_allclose(g.opacities, ref.opacities, rtol=1e-5)
