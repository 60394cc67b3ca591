"""Triangle-bound Gaussians: frames, following a deformation, Dr.Jit vs NumPy, gradients through
FLAME, densify / prune invariants, the hand-off to a ``gaussians`` shape."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.flame import FlameParams, flame_vertices_numpy, load_flame
from physhead_mi.flame.lbs import flame_vertices
from physhead_mi.gaussians.binding import (TriangleBinding, binding_table, bound_gaussians,
                                           bound_gaussians_numpy, densify_clone, densify_split,
                                           ellipsoid_data, init_per_triangle, prune,
                                           triangle_frames_numpy)
from physhead_mi.gaussians.quaternion import quat_to_matrix_numpy


@pytest.fixture(scope="module")
def model():
    return load_flame(n_shape=10, n_expr=10)


def _random_binding(n_faces, rng, per_face=1):
    b = init_per_triangle(n_faces)
    if per_face > 1:
        b, _ = densify_clone(b, np.ones(n_faces, bool))
    n = b.count
    b.local_means = rng.normal(size=(n, 3)) * 0.3
    b.log_scales = rng.normal(size=(n, 3)) * 0.3
    b.local_quats = rng.normal(size=(n, 4))
    b.opacity_logits = rng.normal(size=n)
    return b


def test01_frame_of_a_known_triangle():
    v = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 3.0], [1.0, 2.0, 0.0]])  # edge +x (2), then -z (3)
    R, k, c = triangle_frames_numpy(v, np.array([[0, 1, 2]]))
    # a0 = +x; a1 = a0 × (v2 − v0) = x × (−3 z) ∝ +y; a2 = −(a1 × a0) = −(y × x) = +z
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-15)
    assert k[0] == pytest.approx((2.0 + 3.0) / 2)
    np.testing.assert_allclose(c[0], [5 / 3, 2.0, 2.0])
    b = init_per_triangle(1)
    b.local_means = np.array([[0.5, 0.0, -1.0]])
    b.log_scales = np.log([[1.0, 2.0, 0.5]])
    g = bound_gaussians_numpy(b, v, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(g.means[0], c[0] + np.array([0.5, 0.0, -1.0]) * 2.5)
    np.testing.assert_allclose(g.scales[0], [2.5, 5.0, 1.25])
    np.testing.assert_allclose(g.quats[0], [1, 0, 0, 0], atol=1e-15)
    assert g.opacities[0] == pytest.approx(0.1)


def test02_frames_are_rotations(model):
    R, k, _ = triangle_frames_numpy(model.v_template, model.f)
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert np.all(k > 0)


def test03_gaussians_follow_the_deformation(model):
    """A Gaussian at the local origin sits on the moving centroid; its axes stay the frame."""
    b = init_per_triangle(len(model.f))
    for p in (FlameParams(), FlameParams(expr=np.r_[2.0, 1.0, 1.0], jaw_pose=[0.3, 0, 0.05],
                                         rotation=[0.2, 0.6, -0.1], translation=[0.1, 0, 0])):
        v = flame_vertices_numpy(model, p)
        R, k, c = triangle_frames_numpy(v, model.f)
        g = bound_gaussians_numpy(b, v, model.f)
        np.testing.assert_allclose(g.means, c, atol=1e-15)
        np.testing.assert_allclose(quat_to_matrix_numpy(g.quats), R, atol=1e-12)
        np.testing.assert_allclose(g.scales, np.repeat(k[:, None], 3, 1), atol=1e-15)
        # and the same in Dr.Jit
        gd = bound_gaussians(b, flame_vertices(model, p), model.f)
        np.testing.assert_allclose(gd.means.numpy(), c, atol=2e-6)
        # float32 frames: the slender crown-fan triangles (0.4 mm wide) lose ~1e-4, the rest ~1e-7
        err = np.abs(quat_to_matrix_numpy(gd.quats.numpy().astype(np.float64)) - R).max(axis=(1, 2))
        assert err.max() < 2e-4 and np.median(err) < 2e-6


def test04_drjit_matches_reference(model, rng, variant):
    b = _random_binding(len(model.f), rng, per_face=2)
    p = FlameParams(expr=rng.normal(size=10), jaw_pose=[0.2, 0, 0], neck_pose=[0.1, 0.3, 0])
    ref = bound_gaussians_numpy(b, flame_vertices_numpy(model, p), model.f)
    g = bound_gaussians(b.to_drjit(), flame_vertices(model, p), model.f)
    assert g.means.shape == (b.count, 3) and g.quats.shape == (b.count, 4)
    np.testing.assert_allclose(g.means.numpy(), ref.means, atol=2e-6)
    np.testing.assert_allclose(g.scales.numpy(), ref.scales, rtol=2e-5, atol=1e-9)
    q_err = np.abs(g.quats.numpy() - ref.quats).max(axis=1)     # float32 frames (see test03)
    assert q_err.max() < 2e-4 and np.median(q_err) < 2e-6
    np.testing.assert_allclose(g.opacities.numpy(), ref.opacities, atol=1e-6)
    g.validate("bound")                                          # a valid GaussianSet


@pytest.mark.parametrize("target, index", [
    ("local_means", (7, 0)), ("log_scales", (3, 2)), ("local_quats", (11, 1)), ("opacity_logits", (5,)),
    ("expr", (0,)), ("jaw_pose", (0,)),
])
def test05_gradients_match_finite_differences(model, target, index):
    """Loss on world means, scales, quats, opacities; AD (fwd, rev) vs central FD (float64 ref)."""
    rng = np.random.default_rng(11)
    # a patch around the mouth (moved by expressions and the jaw) keeps the test fast
    centroids = model.v_template[model.f].mean(1)
    faces = model.f[np.argsort(np.linalg.norm(centroids - [0.0, -0.03, 0.09], axis=1))[:400]]
    b = _random_binding(len(faces), rng)
    p = FlameParams(expr=rng.normal(size=10) * 0.5, jaw_pose=[0.15, 0.0, 0.0])
    w = {k: rng.normal(size=s) for k, s in (("means", (b.count, 3)), ("scales", (b.count, 3)),
                                             ("quats", (b.count, 4)), ("opacities", (b.count,)))}
    w["means"] *= 10.0
    w["scales"] *= 100.0

    def loss_np(b_, p_):
        g = bound_gaussians_numpy(b_, flame_vertices_numpy(model, p_), faces)
        return sum(float(np.sum(w[k] * getattr(g, k))) for k in w)

    eps = 1e-3
    vals = []
    for sign in (1, -1):
        b_, p_ = b.to_numpy(), p.to_numpy()
        obj = p_ if target in ("expr", "jaw_pose") else b_
        arr = np.array(getattr(obj, target), dtype=np.float64)
        arr[index] += sign * eps
        setattr(obj, target, arr)
        vals.append(loss_np(b_, p_))
    fd = (vals[0] - vals[1]) / (2 * eps)

    def ad_loss(mode):
        bd = b.to_drjit()
        pd = p.to_numpy()
        if target in ("expr", "jaw_pose"):
            x = mi.Float(np.asarray(getattr(pd, target), np.float32))
            setattr(pd, target, x)
            flat_index = index[0]
        else:
            x = getattr(bd, target)
            flat_index = int(np.ravel_multi_index(index, x.shape))
        dr.enable_grad(x)
        if mode == "fwd":
            t = np.zeros(dr.width(x.array if isinstance(x, mi.TensorXf) else x), np.float32)
            t[flat_index] = 1.0
            dr.set_grad(x, mi.TensorXf(t, x.shape) if isinstance(x, mi.TensorXf) else mi.Float(t))
        g = bound_gaussians(bd, flame_vertices(model, pd), faces)
        loss = sum(dr.sum(getattr(g, k) * mi.TensorXf(w[k].astype(np.float32)), axis=None) for k in w)
        if mode == "fwd":
            return float(dr.forward_to(loss).numpy().ravel()[0])
        dr.backward(loss)
        grad = dr.grad(x)
        return float((grad.array if isinstance(grad, mi.TensorXf) else grad).numpy()[flat_index])

    fwd, rev = ad_loss("fwd"), ad_loss("rev")
    assert abs(fd) > 1e-3                       # not vacuous: float64 FD noise ~1e-10
    assert fwd == pytest.approx(fd, rel=1e-3, abs=1e-4)
    assert rev == pytest.approx(fd, rel=1e-3, abs=1e-4)


def test06_densify_and_prune_keep_bindings(model, rng):
    F = len(model.f)
    b = _random_binding(F, rng)
    v = flame_vertices_numpy(model, FlameParams(jaw_pose=[0.2, 0, 0]))
    before = bound_gaussians_numpy(b, v, model.f)
    # clone: copies sit exactly on their originals
    clone_mask = rng.random(F) < 0.3
    bc, src = densify_clone(b, clone_mask)
    assert bc.count == F + clone_mask.sum() and np.all(bc.face_index == b.face_index[src])
    after = bound_gaussians_numpy(bc, v, model.f)
    np.testing.assert_allclose(after.means, before.means[src], atol=1e-15)
    # split: children on the parent's triangle, within its extent, smaller
    split_mask = rng.random(bc.count) < 0.2
    bs, src2 = densify_split(bc, split_mask, n_split=2, seed=3)
    assert bs.count == bc.count + split_mask.sum()
    assert np.all(bs.face_index == bc.face_index[src2])
    children = np.arange(bs.count) >= (~split_mask).sum()
    assert np.all(split_mask[src2[children]])
    np.testing.assert_allclose(bs.log_scales[children], bc.log_scales[src2[children]] - np.log(1.6))
    local_offset = np.linalg.norm(bs.local_means[children] - bc.local_means[src2[children]], axis=1)
    assert np.median(local_offset / np.exp(bc.log_scales[src2[children]]).max(1)) < 3
    assert np.all(bs.counts_per_face(F) >= 1)
    # prune everything: every triangle keeps exactly its most opaque Gaussian
    bp, src3 = prune(bs, np.ones(bs.count, bool), F)
    assert np.array_equal(bp.counts_per_face(F), np.ones(F, dtype=int))
    for f in rng.choice(F, 20, replace=False):
        on_face = np.nonzero(bs.face_index == f)[0]
        assert src3[bp.face_index == f][0] == on_face[np.argmax(bs.opacity_logits[on_face])]
    # prune a random half: the unmarked stay, no triangle empties
    mask = rng.random(bs.count) < 0.5
    bq, src4 = prune(bs, mask, F)
    assert set(np.nonzero(~mask)[0]) <= set(src4) and np.all(bq.counts_per_face(F) >= 1)


def test07_into_a_gaussians_shape_differentiably(model):
    """The bound set goes into the project's ``gaussians`` shape and Mitsuba's ``ellipsoids``;
    gradients reach FLAME's expression through either."""
    from physhead_mi.gaussians.shape import make_gaussian_shape

    b = init_per_triangle(len(model.f), color=(0.8, 0.6, 0.5), opacity=0.5)
    table = binding_table(model.f, b)
    g = bound_gaussians(b, flame_vertices(model, FlameParams()), model.f, table=table)
    shape = make_gaussian_shape("face", g)
    params = mi.traverse(shape)
    data = np.array(params["data"]).reshape(-1, 10)
    np.testing.assert_allclose(data[:, :3], g.means.numpy(), atol=1e-7)
    np.testing.assert_allclose(data[:, 6:], g.quats.numpy()[:, [1, 2, 3, 0]], atol=1e-6)
    # a new expression, differentiably: d(sum of data)/d(expr) is non-zero and matches FD
    expr = mi.Float(np.zeros(10, np.float32))
    dr.enable_grad(expr)
    g = bound_gaussians(b, flame_vertices(model, FlameParams(expr=expr)), model.f, table=table)
    params["data"] = ellipsoid_data(g)
    params.update()
    weights = np.random.default_rng(0).normal(size=10 * b.count).astype(np.float32)
    loss = dr.sum(params["data"] * mi.Float(weights))
    dr.backward(loss)
    grad = dr.grad(expr).numpy()[0]

    def loss_np(e0):
        gn = bound_gaussians_numpy(b, flame_vertices_numpy(model, FlameParams(expr=[e0])), model.f)
        d = np.concatenate([gn.means, gn.scales, gn.quats[:, [1, 2, 3, 0]]], axis=1).ravel()
        return float(np.sum(d * weights))

    fd = (loss_np(1e-3) - loss_np(-1e-3)) / 2e-3
    assert abs(fd) > 1e-2 and grad == pytest.approx(fd, rel=2e-3)

    # the same data drives Mitsuba's own `ellipsoids` shape (its layout, its `data` parameter)
    ell = mi.load_dict({"type": "ellipsoids", "id": "e",
                        "data": mi.TensorXf(np.array(params["data"]).reshape(b.count, 10))})
    eparams = mi.traverse(ell)
    expr = mi.Float(np.zeros(10, np.float32))
    dr.enable_grad(expr)
    g = bound_gaussians(b, flame_vertices(model, FlameParams(expr=expr)), model.f, table=table)
    eparams["data"] = ellipsoid_data(g)
    eparams.update()
    dr.backward(dr.sum(eparams["data"] * mi.Float(weights)))
    assert dr.grad(expr).numpy()[0] == pytest.approx(fd, rel=2e-3)
