"""The ``flame`` shape plugin: scene values, validation, re-posing, UVs, render gradients."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.flame import FlameParams, flame_vertices_numpy, load_flame
from physhead_mi.props import PluginParameterError
from physhead_mi.mitsuba_scene import load_scene

SCENE = "scenes/flame/head.xml"
SEED_GRAD = 2


def _flame_dict(**kw):
    return dict({"type": "flame", "id": "head", "n_shape": 10, "n_expr": 10}, **kw)


def _model_vertices(shape):
    """Render-vertex positions mapped back to model vertices [V,3]."""
    v = np.array(mi.traverse(shape)["vertex_positions"]).reshape(-1, 3)
    out = np.full((shape.model.n_vertices, 3), np.nan)
    out[shape.render_to_model] = v
    return out


def test01_scene_values_pose_the_mesh():
    shape = mi.load_dict(_flame_dict(expression="0.5, -1, 2", jaw_pose=mi.ScalarVector3f(0.2, 0, 0),
                                     eyes_pose="0, 0.1, 0, 0, 0.1, 0", translation="0 0 0.05"))
    model = load_flame(n_shape=10, n_expr=10)
    ref = flame_vertices_numpy(model, FlameParams(expr=[0.5, -1, 2], jaw_pose=[0.2, 0, 0],
                                                  eyes_pose=[0, 0.1, 0, 0, 0.1, 0], translation=[0, 0, 0.05]))
    np.testing.assert_allclose(_model_vertices(shape), ref, atol=2e-6)
    params = mi.traverse(shape)
    for key in ("shape", "expression", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "translation"):
        assert key in params and not params.flags(key) & mi.ParamFlags.NonDifferentiable.value, key
    # UVs: every render vertex carries the UV of the model corner it came from
    uv = np.array(params["vertex_texcoords"]).reshape(-1, 2)
    uv[:, 1] = 1.0 - uv[:, 1]                                # Mitsuba's v points down
    faces = np.array(params["faces"]).reshape(-1, 3)
    np.testing.assert_allclose(uv[faces], model.uv[model.f_uv], atol=1e-6)
    assert np.array_equal(shape.render_to_model[faces], model.f)


@pytest.mark.parametrize("kw, message", [
    (dict(jaw_pose="0.1, 0.2"), "jaw_pose needs 3 values, got 2"),
    (dict(expression="0, nan"), "contains NaN or inf"),
    (dict(expression="1, 2, x"), "must be comma-separated numbers"),
    (dict(expression=",".join(["1"] * 11)), "expression has 11 values but the model uses 10"),
    (dict(model="/nonexistent/generic_model.pkl"), "not found"),
    (dict(jaw="0, 0, 0"), "unknown parameter.*'jaw'"),
])
def test02_bad_values_are_named(kw, message):
    with pytest.raises(Exception, match=message) as e:
        mi.load_dict(_flame_dict(**kw))
    assert isinstance(e.value, (PluginParameterError, RuntimeError))


def test03_update_reposes():
    shape = mi.load_dict(_flame_dict())
    params = mi.traverse(shape)
    params["jaw_pose"] = mi.Float(0.3, 0.0, 0.0)
    params["expression"] = mi.Float(np.r_[0.0, 1.0, np.zeros(8)].astype(np.float32))
    params.update()
    model = load_flame(n_shape=10, n_expr=10)
    ref = flame_vertices_numpy(model, FlameParams(jaw_pose=[0.3, 0, 0], expr=np.r_[0.0, 1.0]))
    np.testing.assert_allclose(_model_vertices(shape), ref, atol=2e-6)
    params["expression"] = mi.Float(np.zeros(3, np.float32))
    with pytest.raises(Exception, match="must keep 10 values"):
        params.update()
    params["expression"] = mi.Float(np.zeros(10, np.float32))
    params["jaw_pose"] = mi.Float(0.1, np.nan, 0.0)
    with pytest.raises(Exception, match="'jaw_pose' contains NaN or inf"):
        params.update()


def _interior_mask(scene, res):
    """Pixels whose centre ray hits the forehead (0.056 < y < 0.085, |x| < 0.035 m): above the
    brow ridge (which hides a strip of forehead from this camera), so no visibility edges, and
    `prb` (no silhouette gradients) is exact there."""
    sensor = scene.sensors()[0]
    ij = np.stack(np.meshgrid(np.arange(res), np.arange(res), indexing="xy"), -1).reshape(-1, 2)
    pos = mi.Point2f(*((ij + 0.5) / res).T.astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    p = np.array(si.p).T if np.array(si.p).shape[0] == 3 else np.array(si.p)
    ok = np.array(si.is_valid()) & (p[:, 1] > 0.056) & (p[:, 1] < 0.085) & (np.abs(p[:, 0]) < 0.035)
    return ok.reshape(res, res)


def test04_render_gradient_matches_finite_differences():
    """d(mean forehead radiance)/d(brow_raise): prb (reverse and forward) vs a central FD.

    Like with like: direct light only (max_depth 2, no ambient) and a forehead window, so there
    are no shadow or silhouette edges and prb's interior derivative is the whole derivative.
    mi.render's gradient pass samples with ``seed_grad`` (it must differ from ``seed``), so the
    FD renders use that seed: the FD and the AD then differentiate the same sampled estimate.
    """
    res, spp = 64, 16
    scene = load_scene(SCENE, res=str(res), spp=str(spp), ambient="0", max_depth="2")
    params = mi.traverse(scene)
    key = "head.expression"
    brow = scene.shapes()[0].model.expr_names.index("brow_raise")
    base = np.array(params[key])
    mask_np = _interior_mask(scene, res)
    assert mask_np.sum() > 40
    mask = mi.TensorXf(np.repeat(mask_np[..., None], 3, -1).astype(np.float32) / (3 * mask_np.sum()))

    def loss_at(delta):
        e = base.copy()
        e[brow] += delta
        params[key] = mi.Float(e)
        params.update()
        return float(dr.sum(mi.render(scene, params, seed=SEED_GRAD) * mask, axis=None).numpy())

    eps = 0.1
    fd = (loss_at(eps) - loss_at(-eps)) / (2 * eps)
    fd_half = (loss_at(eps / 2) - loss_at(-eps / 2)) / eps
    assert fd == pytest.approx(fd_half, rel=0.01)            # the FD itself is converged

    params[key] = mi.Float(base)
    dr.enable_grad(params[key])
    params.update()
    loss = dr.sum(mi.render(scene, params, seed=1, seed_grad=SEED_GRAD) * mask, axis=None)
    dr.backward(loss)
    rev = float(dr.grad(params[key]).numpy()[brow])

    params[key] = mi.Float(base)
    dr.enable_grad(params[key])
    params.update()
    tangent = np.zeros(len(base), np.float32)
    tangent[brow] = 1.0
    dr.set_grad(params[key], mi.Float(tangent))
    img = mi.render(scene, params, seed=1, seed_grad=SEED_GRAD)
    fwd = float(dr.sum(dr.forward_to(img) * mask, axis=None).numpy())

    print(f"FD {fd:.5g} (half step {fd_half:.5g}), reverse {rev:.5g}, forward {fwd:.5g}")
    # not vacuous: brow raise changes the forehead shading by far more than the FD's error
    assert abs(fd) > 1e-3 and abs(fd) > 50 * abs(fd - fd_half)
    assert rev == pytest.approx(fd, rel=0.02)
    assert fwd == pytest.approx(fd, rel=0.02)


def test05_texture_orientation(tmp_path):
    """An image red in its top half (v > 0.5, where the UV layout puts the scalp) paints the
    crown red and the neck (v < 0.5) blue."""
    img = np.zeros((64, 64, 3), np.float32)
    img[:32, :, 0] = 1.0
    img[32:, :, 2] = 1.0
    mi.Bitmap(img).write(str(tmp_path / "halves.exr"))
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 2},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0.03, 0.6], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "head": _flame_dict(bsdf={"type": "diffuse", "reflectance": {
            "type": "bitmap", "filename": str(tmp_path / "halves.exr"), "filter_type": "nearest"}}),
        "env": {"type": "constant"}})
    im = np.array(mi.render(scene))
    crown, neck = im[4, 16], im[30, 16]
    assert crown[0] > 0.5 and crown[2] < 0.05 and neck[2] > 0.5 and neck[0] < 0.05


@pytest.mark.slow
def test06_silhouette_gradient_needs_prb_projective():
    """d(image sum)/d(head_width) moves the silhouette: prb_projective matches a seed-averaged
    FD; prb (interior only) is far off — why the interior test above uses a forehead window."""
    res, key = 48, "head.shape"

    def setup(integrator):
        scene = load_scene(SCENE, res=str(res), spp="64", integrator=integrator, ambient="0.35",
                           max_depth="2")
        params = mi.traverse(scene)
        return scene, params, scene.shapes()[0].model.shape_names.index("head_width")

    scene, params, idx = setup("prb_projective")
    base = np.array(params[key])

    def loss_at(delta, seed):
        e = base.copy()
        e[idx] += delta
        params[key] = mi.Float(e)
        params.update()
        return float(dr.sum(mi.render(scene, params, seed=seed), axis=None).numpy())

    fd = np.mean([(loss_at(0.2, s) - loss_at(-0.2, s)) / 0.4 for s in range(10, 26)])

    def ad(scene, params, seeds):
        out = []
        for s in seeds:
            params[key] = mi.Float(base)
            dr.enable_grad(params[key])
            params.update()
            dr.backward(dr.sum(mi.render(scene, params, seed=1, seed_grad=s), axis=None))
            out.append(float(dr.grad(params[key]).numpy()[idx]))
        return np.mean(out)

    projective = ad(scene, params, (5, 6))
    prb = ad(*setup("prb")[:2], (5,))
    print(f"FD {fd:.4g}, prb_projective {projective:.4g}, prb {prb:.4g}")
    assert abs(fd) > 1.0
    assert projective == pytest.approx(fd, rel=0.15)
    assert abs(prb - fd) > 0.3 * abs(fd)
