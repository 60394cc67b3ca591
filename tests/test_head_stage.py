"""The head stage (physhead_mi.optim.head_stage): densification keeps bindings and moments, the NaN
guard, a short fit on a tiny synthetic capture, the avatar folder it writes."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

TINY_HEAD = """<scene version="3.0.0">
    <capture type="synthetic">
        <boolean name="static" value="false"/>
        <rig><integer name="n_views" value="2"/><integer name="width" value="32"/>
             <integer name="height" value="32"/><float name="fov_x_deg" value="20"/>
             <vector name="target" value="0, 0.02, 0"/></rig>
        <render><integer name="spp" value="4"/><integer name="bald_spp" value="16"/>
                <integer name="heldout_spp" value="4"/><integer name="max_depth" value="3"/>
                <integer name="mask_samples" value="2"/><boolean name="measure_noise" value="false"/></render>
        <head><integer name="texture_resolution" value="64"/></head>
        <hair><string name="source" value="groom"/><integer name="count" value="30"/>
              <integer name="points" value="5"/><float name="radius" value="1.5e-3"/></hair>
        <motion><integer name="frames" value="2"/><float name="turn_deg" value="10"/></motion>
        <envmap><integer name="width" value="32"/><integer name="height" value="16"/></envmap>
        <split><integer name="val_camera" value="1"/></split>
    </capture>
</scene>
"""


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    """2 views x 2 timesteps, 32²: train (t0, cam 0), val (t0, cam 1), test (t1, both)."""
    import physhead_mi

    physhead_mi.set_variant("llvm_ad_rgb")
    from physhead_mi.data.capture_scene import parse_capture_string
    from physhead_mi.data.synthetic import generate_capture

    folder = tmp_path_factory.mktemp("headcap") / "cap"
    generate_capture(parse_capture_string(TINY_HEAD), folder, progress=False)
    return folder


def _setup(capture_dir, **defines):
    from physhead_mi.optim import loop
    from physhead_mi.optim.config import load_fit_scene

    cfg = load_fit_scene(Path(__file__).parents[1] / "scenes/fit/head.xml",
                         capture=str(capture_dir), bald="oracle", **{"res": "32", **defines})
    return cfg, *loop._setup(cfg)


def _moments(opt, key):
    from physhead_mi.optim.groups import _adam_extra

    _, _, _, (t, m, v, _) = _adam_extra(opt.adam, key)
    return np.array(m), np.array(v)


def test01_densify_keeps_bindings_and_moments(variant_llvm_ad_rgb, capture_dir):
    """After a clone/split/prune round every Gaussian is bound to a valid triangle, every triangle
    keeps one, and each Gaussian's Adam moments are its source's (rows follow the Gaussians)."""
    import drjit as dr
    import mitsuba as mi

    cfg, stage, train, held, opt = _setup(capture_dir)
    n0 = len(stage.face_index)
    rng = np.random.default_rng(3)
    for key in opt.keys():                       # one Adam step on random gradients: moments ≠ 0
        dr.set_grad(opt[key], mi.TensorXf(rng.normal(size=dr.shape(opt[key])).astype(np.float32)))
    opt.set_step(0)
    opt.step()
    # distinct opacities and colours (same shape: Adam keeps the moments) to recognise each
    # Gaussian afterwards; a third faint (pruned unless the last of their triangle)
    logits = rng.uniform(-2, 2, n0)
    logits[rng.random(n0) < 0.33] -= 8.0
    opt.adam["opacity_logits"] = mi.TensorXf(logits.astype(np.float32))
    opt.adam["sh_dc"] = mi.TensorXf(rng.normal(size=(n0, 3)).astype(np.float32))
    old_m = {k: _moments(opt, k)[0].reshape(n0, -1) for k in opt.keys()}
    old_v = {k: _moments(opt, k)[1].reshape(n0, -1) for k in opt.keys()}
    old_dc = np.array(dr.detach(opt["sh_dc"])).reshape(n0, 3)
    old_face = stage.face_index.copy()
    hot = rng.choice(n0, 200, replace=False)
    stage._grad_sum[hot], stage._grad_count[:] = 1.0, 1.0
    rec = stage.densify_now(opt, 500)
    n1 = len(stage.face_index)
    counts = np.bincount(stage.face_index, minlength=stage.n_faces)
    assert stage.face_index.min() >= 0 and stage.face_index.max() < stage.n_faces
    assert counts.min() >= 1                      # every triangle keeps a Gaussian
    assert rec["densified"] == 200 and n0 < n1 < n0 + 400
    # faint Gaussians are pruned wherever their triangle keeps another one
    opacity = 1 / (1 + np.exp(-np.array(dr.detach(opt["opacity_logits"])).reshape(n1)))
    shared = counts[stage.face_index] > 1
    assert np.all(opacity[shared] >= stage.densify.min_opacity)
    assert np.sum(opacity < stage.densify.min_opacity) > 2000  # the lone faint ones stay
    # each new row's source, recognised by its colour (a clone or split child keeps it)
    row_of = {tuple(c): i for i, c in enumerate(old_dc)}
    src = np.array([row_of[tuple(c)] for c in np.array(dr.detach(opt["sh_dc"])).reshape(n1, 3)])
    np.testing.assert_array_equal(stage.face_index, old_face[src])  # bound where it was
    assert np.sum(np.bincount(src, minlength=n0) > 1) >= 100       # the hot ones were copied
    for key in opt.keys():
        m_new, v_new = [a.reshape(n1, -1) for a in _moments(opt, key)]
        np.testing.assert_array_equal(m_new, old_m[key][src], err_msg=key)
        np.testing.assert_array_equal(v_new, old_v[key][src], err_msg=key)
        assert np.abs(m_new).max() > 0, key       # the carried moments are not zeros


def test02_nan_step_is_skipped_not_applied(variant_llvm_ad_rgb, capture_dir):
    """A step whose gradients (or render) are not finite leaves parameters and Adam's state as
    they were, is recorded, and the next finite step is applied."""
    import drjit as dr

    from physhead_mi.optim.loop import train_step

    cfg, stage, train, held, opt = _setup(capture_dir, densify_every="0")
    train_step(stage, opt, train, cfg, 0)
    before = {k: (np.array(dr.detach(opt[k])), *_moments(opt, k)) for k in opt.keys()}
    original, render = stage.regularizers, stage.render

    def poisoned(o, step):                      # a NaN in one Gaussian's gradient
        g = np.array(dr.grad(o["local_means"]))
        g[5, 1] = np.nan
        dr.set_grad(o["local_means"], type(o["local_means"])(g))
        return original(o, step)

    def unchanged():
        for k in opt.keys():
            for a, b in zip(before[k], (np.array(dr.detach(opt[k])), *_moments(opt, k))):
                np.testing.assert_array_equal(a, b, err_msg=k)

    stage.regularizers = poisoned
    train_step(stage, opt, train, cfg, 1)
    unchanged()
    assert stage.skipped == [{"step": 2, "reason": "gradient of local_means not finite"}]
    stage.regularizers, stage.render = original, _nan_renderer(render)
    train_step(stage, opt, train, cfg, 2)
    unchanged()
    assert stage.skipped[-1] == {"step": 3, "reason": "render not finite"}
    stage.render = render
    train_step(stage, opt, train, cfg, 3)
    assert np.abs(np.array(dr.detach(opt["sh_dc"])) - before["sh_dc"][0]).max() > 1e-4
    assert len(stage.skipped) == 2


def _nan_renderer(render):
    """``render`` with the renderer's image replaced by NaN (the stage's own check must see it)."""
    import physhead_mi.gaussians.render as R

    def wrapped(o, view, spp, seed):
        real = R.render_gaussians

        def bad(*a, **kw):
            out = real(*a, **kw)
            out.image = out.image * float("nan")
            return out

        R.render_gaussians = bad
        try:
            return render(o, view, spp, seed)
        finally:
            R.render_gaussians = real
    return wrapped


@pytest.mark.slow
def test03_short_fit_lowers_loss_raises_psnr_and_writes_an_animatable_avatar(variant_llvm_ad_rgb,
                                                                             capture_dir, tmp_path):
    """60 steps at 32² from grey with the shipped 2-core schedule: the masked loss of the last 10
    steps is >= 1.4x below the first step's, val PSNR (sRGB, head mask) rises by >= 1 dB;
    AVATAR/head loads, its .ply is the canonical pose, and it animates one frame. Measured once
    (logging every 10 steps): loss 0.298 at step 10 -> 0.193 at step 60, loop val PSNR (linear)
    14.0 dB at the end. Slow: 14 minutes on the shared 2-core machine (load ~20)."""
    from physhead_mi.avatar.folder import load_avatar
    from physhead_mi.gaussians.ply import read_gaussians_ply
    from physhead_mi.optim.loop import fit_scene

    cfg, stage, train, held, opt = _setup(capture_dir)
    start = stage.evaluate(opt, "val", 4)
    av = tmp_path / "avatar"
    r = fit_scene(Path(__file__).parents[1] / "scenes/fit/head.xml", av, progress=False,
                  defines={"capture": str(capture_dir), "bald": "oracle", "iterations": "60",
                           "res": "32", "log_every": "1", "sh_every": "20", "densify_from": "20",
                           "densify_every": "20"})
    metrics = json.loads((av / "head" / "metrics.json").read_text())
    print("loss", r.first_loss, r.final_loss, "val", start, metrics["val"])
    assert r.first_loss / r.final_loss >= 1.4
    assert metrics["val"]["psnr"] >= start["psnr"] + 1.0
    assert set(metrics) >= {"val", "test", "train", "iterations", "gaussians", "seconds"}
    assert metrics["densify"] and metrics["skipped_steps"] == []
    avatar = load_avatar(av).require("head")
    assert avatar.head.count == metrics["gaussians"]
    assert json.loads((av / "avatar.json").read_text())["layers"]["head"]["iterations"] == 60
    ply = read_gaussians_ply(av / "head" / "point_cloud.ply")
    from physhead_mi.flame.lbs_reference import flame_vertices_numpy
    from physhead_mi.flame.params import FlameParams

    ref = avatar.head.gaussians_numpy(flame_vertices_numpy(avatar.model, FlameParams()))
    np.testing.assert_allclose(ply.means, ref.means, atol=1e-6)
    _animate_one_frame(av, avatar)


def _animate_one_frame(av, avatar):
    """Add a tiny rigid hair layer (the animator needs both) and render frame 0 of a shake."""
    from physhead_mi.avatar.animate import AvatarAnimator
    from physhead_mi.avatar.folder import HairLayer, load_avatar, update_avatar_json, write_hair_layer
    from physhead_mi.flame.sequence import ProceduralMotion, procedural_sequence
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.sim.colliders import groom_sdf
    from physhead_mi.io.output import OutputDir
    from test_animate import _camera

    rest = generate_groom(avatar.model, GroomConfig(count=8, points=4, length=0.08), 0,
                          sdf=groom_sdf(avatar.model))
    with OutputDir(av / "hair") as o:
        write_hair_layer(o.dir, HairLayer(np.asarray(rest, np.float64), np.zeros((8 * 3, 1, 3))))
    flame = json.loads((av / "avatar.json").read_text())["flame"]
    update_avatar_json(av, flame_model="bundled", n_shape=flame["n_shape"], n_expr=flame["n_expr"],
                       layer="hair", entry={})
    full = load_avatar(av)
    seq = procedural_sequence(ProceduralMotion(motion="shake"), 2, 24.0, full.model.n_expr,
                              full.model.n_shape)
    res = AvatarAnimator(full, seq, None).frame(0, _camera())
    assert np.isfinite(res.image).all() and res.image.max() > 0.05


def test04_tracking_noise_perturbs_pose_expression_translation():
    """``tracking_noise``: zero leaves the parameters untouched; otherwise pose and expression
    move by N(0, σ) (the sample σ of 3·3 + 100 draws within 25 %), translation by its own σ, the
    shape never, and the same timestep draws the same noise."""
    from physhead_mi.optim.head_stage import HeadConfig, perturbed_params

    p = {"rotation": np.zeros(3), "neck_pose": np.zeros(3), "jaw_pose": np.zeros(3),
         "expr": np.zeros(100), "translation": np.zeros(3), "shape": np.ones(20)}
    assert perturbed_params(p, HeadConfig(), 3) is p
    cfg = HeadConfig(tracking_noise=0.02, tracking_noise_translation=0.005)
    a, b = perturbed_params(p, cfg, 3), perturbed_params(p, cfg, 4)
    moved = np.concatenate([a[k] for k in ("rotation", "neck_pose", "jaw_pose", "expr")])
    assert abs(moved.std() / 0.02 - 1) < 0.25 and np.all(moved != 0)
    assert 0 < np.abs(a["translation"]).max() < 5 * 0.005
    np.testing.assert_array_equal(a["shape"], p["shape"])
    np.testing.assert_array_equal(perturbed_params(p, cfg, 3)["expr"], a["expr"])
    assert not np.array_equal(a["expr"], b["expr"])


def test05_avatar_folder_loads_and_animates(variant_llvm_ad_rgb, capture_dir, tmp_path):
    """A 3-step fit writes AVATAR/head (manifest, binding, canonical .ply, metrics with every
    split) and avatar.json; load_avatar reads it and the animator draws a frame of it."""
    from physhead_mi.avatar.folder import load_avatar
    from physhead_mi.flame.lbs_reference import flame_vertices_numpy
    from physhead_mi.flame.params import FlameParams
    from physhead_mi.gaussians.ply import read_gaussians_ply
    from physhead_mi.optim.loop import fit_scene

    av = tmp_path / "avatar"
    fit_scene(Path(__file__).parents[1] / "scenes/fit/head.xml", av, progress=False,
              defines={"capture": str(capture_dir), "bald": "oracle", "iterations": "3",
                       "res": "32", "densify_every": "0"})
    metrics = json.loads((av / "head" / "metrics.json").read_text())
    assert set(metrics) >= {"val", "test", "train", "iterations", "gaussians", "seconds"}
    assert metrics["val"]["views"] == 1 and metrics["test"]["views"] == 2
    info = json.loads((av / "avatar.json").read_text())
    assert info["layers"]["head"]["iterations"] == 3 and info["flame"]["model"] == "bundled"
    avatar = load_avatar(av).require("head")
    assert avatar.head.count == metrics["gaussians"] == 10800
    ply = read_gaussians_ply(av / "head" / "point_cloud.ply")
    ref = avatar.head.gaussians_numpy(flame_vertices_numpy(avatar.model, FlameParams()))
    np.testing.assert_allclose(ply.means, ref.means, atol=1e-6)
    _animate_one_frame(av, avatar)
