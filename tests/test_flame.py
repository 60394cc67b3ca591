"""FLAME: the bundled head, the NumPy reference LBS, the Dr.Jit LBS and its gradients."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physhead_mi.flame import (FlameParams, FlameParamsError, flame_vertices_numpy, head_transform,
                               load_flame, posed_joints)
from physhead_mi.flame import procedural


@pytest.fixture(scope="module")
def model():
    return load_flame(n_shape=300, n_expr=100)


def _random_params(model, rng, scale=1.0):
    return FlameParams(shape=rng.normal(size=model.n_shape) * scale,
                       expr=rng.normal(size=model.n_expr) * scale,
                       rotation=rng.normal(size=3) * 0.3 * scale, neck_pose=rng.normal(size=3) * 0.2 * scale,
                       jaw_pose=np.array([0.25, 0.02, -0.03]) * scale, eyes_pose=rng.normal(size=6) * 0.2 * scale,
                       translation=rng.normal(size=3) * 0.05 * scale,
                       static_offset=rng.normal(size=(model.n_vertices, 3)) * 1e-3 * scale)


# ------------------------------------------------------------------ the bundled head

def test01_bundled_head_layout(model):
    V = model.n_vertices
    assert 4500 < V < 6000
    assert model.shapedirs.shape == (V, 3, 400) and model.posedirs.shape == (36, V * 3)
    assert model.J_regressor.shape == (5, V) and model.weights.shape == (V, 5)
    assert model.kintree_table.tolist() == [[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]]
    np.testing.assert_allclose(model.weights.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(model.J_regressor.sum(1), 1.0, atol=1e-12)
    assert model.f.min() == 0 and model.f.max() == V - 1          # every vertex is used
    assert model.uv.min() >= 0 and model.uv.max() <= 1 and model.f_uv.shape == model.f.shape
    # roughly FLAME-sized (metres), FLAME frame: face towards +z, symmetric in x
    v = model.v_template
    ext = np.ptp(v, axis=0)
    assert 0.13 < ext[0] < 0.21 and 0.28 < ext[1] < 0.40 and 0.18 < ext[2] < 0.28
    nose_tip = v[np.argmax(v[:, 2])]
    assert abs(nose_tip[0]) < 1e-9 and model.regions["nose"][np.argmax(v[:, 2])]
    assert np.abs(np.sort(v[:, 0]) + np.sort(v[:, 0])[::-1]).max() < 1e-9


def test02_bundled_is_deterministic(model):
    fresh = procedural.bundled_arrays.__wrapped__()          # bypass the cache: regenerate
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "uv"):
        np.testing.assert_array_equal(fresh[key], procedural.bundled_arrays()[key])


def test03_regions(model):
    r = model.regions
    for name in ("scalp", "face", "lips", "eye_left", "eye_right", "brows", "nose", "neck", "ears"):
        assert r[name].dtype == bool and r[name].sum() > 20, name
    v = model.v_template
    assert not np.any(r["scalp"] & r["face"]) and not np.any(r["scalp"] & r["neck"])
    for part in ("lips", "nose", "brows"):
        assert np.all(r["face"][r[part]]), part                # sub-regions of the face
    assert v[r["scalp"], 1].mean() > v[r["face"], 1].mean() > v[r["neck"], 1].mean()
    assert v[r["eye_left"], 0].min() > 0 > v[r["eye_right"], 0].max()  # subject's left is +x
    assert np.all(model.scalp_mask == r["scalp"])
    assert np.all(model.face_mask == (r["face"] | r["eye_left"] | r["eye_right"]))


def test04_uv_layout(model):
    """The documented layout: skin in v ∈ [0.25, 1] with the face at u ≈ 0.5, eyes in the strip."""
    uv_of_vertex = np.zeros((model.n_vertices, 2))
    uv_of_vertex[model.f.ravel()] = model.uv[model.f_uv.ravel()]
    r = model.regions
    assert np.all(uv_of_vertex[r["skin"], 1] >= 0.25 - 1e-12)
    assert np.all(np.abs(uv_of_vertex[r["face"], 0] - 0.5) < 0.36)
    assert np.all(np.abs(uv_of_vertex[r["nose"] | r["lips"], 0] - 0.5) < 0.15)
    assert np.all(uv_of_vertex[r["eye_left"]] <= 0.25 + 1e-12)
    assert np.all((uv_of_vertex[r["eye_right"], 0] >= 0.25) & (uv_of_vertex[r["eye_right"], 1] <= 0.25))
    # no stretched UV triangles across the seam: every skin triangle is small in UV
    tri = model.uv[model.f_uv]
    assert np.ptp(tri[:, :, 0], axis=1).max() < 0.1


def test05_named_components_move_their_regions(model):
    v0, r = model.v_template, model.regions
    def expr(name):
        return model.shapedirs[:, :, model.n_shape + model.expr_names.index(name)]
    smile = expr("smile")
    corners = r["lips"] & (np.abs(v0[:, 0]) > 0.015)
    assert smile[corners, 1].mean() > 2e-3                   # mouth corners move up
    assert np.abs(smile[r["scalp"]]).max() == 0.0
    brow = expr("brow_raise")
    assert brow[r["brows"], 1].mean() > 3e-3
    width = model.shapedirs[:, :, model.shape_names.index("head_width")]
    assert np.all(width[v0[:, 0] > 0.06, 0] > 0)             # head width pushes the sides out


# ------------------------------------------------------------------ NumPy reference LBS

def test06_zero_params_give_template(model):
    np.testing.assert_allclose(flame_vertices_numpy(model, FlameParams()), model.v_template, atol=1e-15)
    np.testing.assert_allclose(posed_joints(model, FlameParams()), model.rest_joints(), atol=1e-15)


def test07_global_rotation_is_rigid_about_the_root(model, rng):
    aa = np.array([0.3, -0.7, 0.2])
    t = np.array([0.01, -0.02, 0.3])
    v = flame_vertices_numpy(model, FlameParams(rotation=aa, translation=t))
    J0 = model.rest_joints()[0]
    R = Rotation.from_rotvec(aa).as_matrix()                 # independent Rodrigues
    np.testing.assert_allclose(v, (model.v_template - J0) @ R.T + J0 + t, atol=1e-12)


def test08_jaw_opens_the_mouth_and_eyes_rotate(model):
    v0, r = model.v_template, model.regions
    v = flame_vertices_numpy(model, FlameParams(jaw_pose=[0.3, 0, 0]))
    d = v - v0
    lips = r["lips"]
    lower = lips & (model.weights[:, 2] > 0.9)
    upper = lips & (model.weights[:, 2] < 0.1)
    assert lower.sum() > 10 and upper.sum() > 10
    assert d[lower, 1].mean() < -0.01                         # lower lip drops ≥ 1 cm
    assert np.abs(d[upper]).max() < 2e-3                      # upper lip (nearly) still
    assert np.abs(d[r["scalp"]]).max() < 1e-15                 # (rounding only)
    # an eye pose turns the left eyeball about its centre; the pupil (front pole) follows exactly
    aa = np.array([0.0, 0.4, 0.0])
    v = flame_vertices_numpy(model, FlameParams(eyes_pose=np.r_[aa, 0, 0, 0]))
    eye = np.nonzero(r["eye_left"])[0]
    c = model.rest_joints()[3]
    pupil = eye[np.argmax(v0[eye, 2])]
    np.testing.assert_allclose(v[pupil] - c, Rotation.from_rotvec(aa).apply(v0[pupil] - c), atol=1e-12)
    np.testing.assert_allclose(v[r["eye_right"]], v0[r["eye_right"]], atol=1e-15)


def test09_pose_correctives_are_active(model):
    p = FlameParams(jaw_pose=[0.3, 0, 0], neck_pose=[0.2, 0.1, 0])
    v = flame_vertices_numpy(model, p)
    saved = model.posedirs
    try:
        model.posedirs = np.zeros_like(saved)
        v_nopd = flame_vertices_numpy(model, p)
    finally:
        model.posedirs = saved
    diff = np.linalg.norm(v - v_nopd, axis=1)
    assert 2e-4 < diff.max() < 5e-3                          # small but real (< 5 mm)


def test10_head_transform_carries_the_scalp(model, rng):
    p = _random_params(model, rng)
    p.static_offset = None
    v = flame_vertices_numpy(model, p)
    R, t = head_transform(model, p)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    sc = model.scalp_mask
    v_shaped_scalp = model.v_template[sc] + model.shapedirs[sc] @ np.r_[p.shape, p.expr]
    np.testing.assert_allclose(v[sc], v_shaped_scalp @ R.T + t, atol=1e-12)
    Rg = Rotation.from_rotvec(p.rotation).as_matrix() @ Rotation.from_rotvec(p.neck_pose).as_matrix()
    np.testing.assert_allclose(R, Rg, atol=1e-12)


def test11_params_validation_and_npz(model, tmp_path):
    with pytest.raises(FlameParamsError, match="jaw_pose: expected 3"):
        FlameParams(jaw_pose=[0.1, 0.2])
    with pytest.raises(FlameParamsError, match="NaN or inf"):
        FlameParams(expr=[0.0, np.nan])
    with pytest.raises(FlameParamsError, match="model uses 10"):
        flame_vertices_numpy(load_flame(n_shape=10, n_expr=10), FlameParams(shape=np.ones(11)))
    # GaussianAvatars layout: leading time axis, shape without it, static_offset (1, V, 3)
    T = 3
    np.savez(tmp_path / "ga.npz", rotation=np.arange(T * 3.0).reshape(T, 3), expr=np.ones((T, 100)),
             neck_pose=np.zeros((T, 3)), jaw_pose=np.zeros((T, 3)), eyes_pose=np.zeros((T, 6)),
             translation=np.zeros((T, 3)), shape=np.full(300, 0.5), dynamic_offset=np.zeros((T, 5, 3)),
             static_offset=np.zeros((1, model.n_vertices, 3)))
    with pytest.raises(FlameParamsError, match="holds 3 frames"):
        FlameParams.from_npz(tmp_path / "ga.npz")
    p = FlameParams.from_npz(tmp_path / "ga.npz", frame=2)
    assert p.rotation.tolist() == [6.0, 7.0, 8.0] and p.shape.shape == (300,)
    assert p.static_offset.shape == (model.n_vertices, 3)
    p.to_npz(tmp_path / "one.npz")
    q = FlameParams.from_npz(tmp_path / "one.npz")
    for k in ("rotation", "expr", "shape", "static_offset"):
        np.testing.assert_array_equal(getattr(q, k), getattr(p, k))
    with np.load(tmp_path / "one.npz") as z:
        assert z["rotation"].shape == (1, 3) and z["static_offset"].shape == (1, model.n_vertices, 3)


# ------------------------------------------------------------------ Dr.Jit LBS

def test12_drjit_matches_reference(model, rng, variant):
    import mitsuba as mi  # noqa: F401
    from physhead_mi.flame.lbs import flame_vertices

    for scale in (0.0, 1.0, 2.0):
        p = _random_params(model, rng, scale)
        v, j = flame_vertices(model, p, return_joints=True)
        vr, jr = flame_vertices_numpy(model, p, return_joints=True)
        assert v.shape == (model.n_vertices, 3) and j.shape == (5, 3)
        # float32 precision: coordinates ≤ 0.3 m, error ≤ a few ulp after 400-term sums
        np.testing.assert_allclose(v.numpy(), vr, atol=2e-6, rtol=0)
        np.testing.assert_allclose(j.numpy(), jr, atol=2e-6, rtol=0)


def _fd_case(model, rng, field, index, base):
    """AD (forward and reverse) vs central FD of the float64 reference for one parameter."""
    import drjit as dr
    import mitsuba as mi
    from physhead_mi.flame.lbs import flame_vertices

    weights = rng.normal(size=(model.n_vertices, 3))

    def loss_np(p):
        return float(np.sum(weights * flame_vertices_numpy(model, p)))

    eps = 1e-3
    lo, hi = base.to_numpy(), base.to_numpy()
    getattr(lo, field).reshape(-1)[index] -= eps             # index into the flat vector
    getattr(hi, field).reshape(-1)[index] += eps
    fd = (loss_np(hi) - loss_np(lo)) / (2 * eps)

    def ad_params():
        p = base.to_numpy()
        x = mi.Float(np.asarray(getattr(p, field), dtype=np.float32).ravel())
        dr.enable_grad(x)
        setattr(p, field, x)
        return p, x

    w = mi.TensorXf(weights.astype(np.float32))
    p, x = ad_params()                                      # reverse mode
    loss = dr.sum(flame_vertices(model, p) * w, axis=None)
    dr.backward(loss)
    rev = float(x.grad.numpy()[index])
    p, x = ad_params()                                      # forward mode
    tangent = np.zeros(dr.width(x), np.float32)
    tangent[index] = 1.0
    dr.set_grad(x, mi.Float(tangent))
    loss = dr.sum(flame_vertices(model, p) * w, axis=None)
    fwd = float(dr.forward_to(loss).numpy().ravel()[0])
    return fd, fwd, rev


@pytest.mark.parametrize("field, index", [
    ("shape", 0), ("shape", 57), ("expr", 0), ("expr", 2), ("rotation", 1), ("neck_pose", 0),
    ("jaw_pose", 0), ("jaw_pose", 2), ("eyes_pose", 4), ("translation", 2),
])
def test13_gradients_match_finite_differences(model, field, index):
    rng = np.random.default_rng(7)
    base = _random_params(model, rng, 0.5)
    base.static_offset = None
    fd, fwd, rev = _fd_case(model, rng, field, index, base)
    assert abs(fd) > 1e-3                  # not vacuous: float64 FD noise is ~1e-12, AD tol 1e-5
    assert fwd == pytest.approx(fd, rel=2e-4, abs=1e-5)
    assert rev == pytest.approx(fd, rel=2e-4, abs=1e-5)


def test14a_static_offset_gradient(model):
    """static_offset moves its vertex and, through the regressed joints, the skinning."""
    rng = np.random.default_rng(5)
    base = _random_params(model, rng, 0.5)
    jaw_vertex = int(np.argmax(model.J_regressor[2]))         # a vertex the jaw joint reads
    fd, fwd, rev = _fd_case(model, rng, "static_offset", 3 * jaw_vertex + 1, base)
    assert abs(fd) > 1e-3
    assert fwd == pytest.approx(fd, rel=2e-4) and rev == pytest.approx(fd, rel=2e-4)


def test14b_drjit_parameter_lengths_are_checked(model):
    import mitsuba as mi
    from physhead_mi.flame.lbs import flame_vertices

    with pytest.raises(FlameParamsError, match="expr has 101 values but the model uses 100"):
        flame_vertices(model, FlameParams(expr=mi.Float(np.ones(101, np.float32))))
    short = flame_vertices(model, FlameParams(expr=mi.Float(1.0)))      # padded with zeros
    np.testing.assert_allclose(short.numpy(), flame_vertices_numpy(model, FlameParams(expr=[1.0])), atol=2e-6)


def test14_gradient_at_zero_pose_is_finite_and_right(model):
    """Rodrigues at θ = 0 (the default pose): no NaN, the first-order term is exact."""
    rng = np.random.default_rng(3)
    fd, fwd, rev = _fd_case(model, rng, "jaw_pose", 0, FlameParams())
    assert abs(fd) > 1e-2
    assert np.isfinite(fwd) and np.isfinite(rev)
    assert fwd == pytest.approx(fd, rel=2e-4) and rev == pytest.approx(fd, rel=2e-4)


# ------------------------------------------------------------------ helpers for other parts

def test15_region_uv_masks_follow_the_layout(model):
    from physhead_mi.flame.model import region_uv_masks

    size = 128
    masks = region_uv_masks(model, size)
    assert set(masks) == set(model.regions)
    rows, cols = np.nonzero(masks["eye_left"])
    assert rows.min() >= 0.75 * size - 1 and cols.max() <= 0.25 * size   # bottom-left square
    rows, cols = np.nonzero(masks["scalp"])
    assert rows.max() < 0.45 * size                                       # top of the texture
    rows, cols = np.nonzero(masks["nose"])
    assert abs(cols.mean() / size - 0.5) < 0.02                           # centred in u
    assert not np.any(masks["scalp"] & masks["face"])


def test16_subdivided_model(model):
    from physhead_mi.flame.model import subdivide_model

    small = load_flame(n_shape=5, n_expr=5)
    sub = subdivide_model(small)
    V = small.n_vertices
    assert 3.5 * V < sub.n_vertices < 4.5 * V and len(sub.f) == 4 * len(small.f)
    p = FlameParams(shape=np.ones(5), expr=np.ones(5), jaw_pose=[0.3, 0, 0], rotation=[0.1, 0.2, 0])
    vs = flame_vertices_numpy(sub, p)
    np.testing.assert_allclose(vs[:V], flame_vertices_numpy(small, p), atol=1e-15)
    # a new vertex is the midpoint of an edge at rest, and stays near it when posed
    e = small.f[0, :2]
    mid = np.nonzero(np.all(np.isclose(sub.v_template, small.v_template[e].mean(0), atol=1e-12), axis=1))[0]
    assert len(mid) == 1 and mid[0] >= V
    v = flame_vertices_numpy(small, p)
    assert np.linalg.norm(vs[mid[0]] - v[e].mean(0)) < 1e-4
    assert sub.uv is not None and sub.f_uv.shape == sub.f.shape
