"""Animation: an avatar driven by a FLAME sequence and scene-declared physics (physhead_mi.avatar)."""

import numpy as np
import pytest

from physhead_mi.avatar.folder import AvatarError, HairLayer, load_avatar, update_avatar_json, write_hair_layer
from physhead_mi.flame.sequence import ProceduralMotion, procedural_sequence
from physhead_mi.io.output import OutputDir

N_SHAPE, N_EXPR = 10, 10


def make_avatar(folder, strands=24, points=6, seed=0):
    """A tiny avatar folder: one Gaussian per triangle, a procedural groom with random colours."""
    from physhead_mi.flame.model import load_flame
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.sim.colliders import groom_sdf
    from physhead_mi.avatar.head import HeadLayer

    model = load_flame(None, n_shape=N_SHAPE, n_expr=N_EXPR)
    head = HeadLayer(model, sh_degree=0, opacity=0.6, color=(0.6, 0.4, 0.3))
    with OutputDir(folder / "head") as o:
        head.save(o.dir / "binding.npz")
    rest = generate_groom(model, GroomConfig(count=strands, points=points, length=0.12), seed,
                          sdf=groom_sdf(model))
    rng = np.random.default_rng(seed)
    sh = rng.normal(scale=0.5, size=(strands * (points - 1), 1, 3))
    with OutputDir(folder / "hair") as o:
        write_hair_layer(o.dir, HairLayer(np.asarray(rest, np.float64), sh))
    for layer in ("head", "hair"):
        update_avatar_json(folder, flame_model="bundled", n_shape=N_SHAPE, n_expr=N_EXPR, layer=layer, entry={})
    return folder


@pytest.fixture(scope="module")
def avatar_dir(tmp_path_factory):
    return make_avatar(tmp_path_factory.mktemp("avatar"))


def test01_avatar_folder_round_trip_and_missing_layer(tmp_path, avatar_dir):
    av = load_avatar(avatar_dir).require("head", "hair")
    assert av.hair.strands.shape == (24, 6, 3) and av.hair.sh.shape == (120, 1, 3)
    assert av.head.count == len(av.model.f)
    partial = tmp_path / "partial"
    with OutputDir(partial / "head") as o:
        av.head.save(o.dir / "binding.npz")
    update_avatar_json(partial, flame_model="bundled", n_shape=N_SHAPE, n_expr=N_EXPR, layer="head", entry={})
    with pytest.raises(AvatarError, match=r"no hair layer .*fit scenes/fit/hair.xml"):
        load_avatar(partial).require("head", "hair")
    with pytest.raises(AvatarError, match="not an avatar folder"):
        load_avatar(tmp_path / "nothing")
    with pytest.raises(AvatarError, match="fitted with FLAME"):
        update_avatar_json(partial, flame_model="bundled", n_shape=300, n_expr=N_EXPR, layer="hair", entry={})


def _sequence(motion="shake", frames=3, fps=12.0, **kw):
    return procedural_sequence(ProceduralMotion(motion, **kw), frames, fps, n_expr=N_EXPR, n_shape=N_SHAPE)


def _camera(res=32):
    from physhead_mi.avatar.animate import animation_cameras
    from physhead_mi.avatar.scene_file import CameraSpec

    return animation_cameras(CameraSpec(type="orbit", radius=0.9), 1, res)[0]


def test02_rigid_frame_equals_numpy_references(variant_llvm_ad_rgb, avatar_dir):
    """Head Gaussians = bound_gaussians_numpy on the NumPy LBS; hair Gaussians = the NumPy strand
    Gaussians of the strands moved by the skull transform (float32 tolerance)."""
    import drjit as dr

    from physhead_mi.avatar.animate import AvatarAnimator
    from physhead_mi.flame.lbs_reference import flame_vertices_numpy, head_transform
    from physhead_mi.gaussians.gaussian_set import to_ellipsoid_data
    from physhead_mi.gaussians.strands import strand_geometry_numpy

    av = load_avatar(avatar_dir)
    seq = _sequence("turn", frames=4, amplitude_deg=30, period=0.5, expression="talk", jaw=0.2)
    anim = AvatarAnimator(av, seq, None)
    res = anim.frame(2, _camera())
    p = seq.params(2)
    head_ref = to_ellipsoid_data(av.head.gaussians_numpy(flame_vertices_numpy(av.model, p)))
    got = np.array(dr.detach(anim.params["head.data"]).numpy()).reshape(-1, 10)
    ref = np.asarray(head_ref).reshape(-1, 10)
    np.testing.assert_allclose(got[:, :6], ref[:, :6], atol=2e-6)
    np.testing.assert_allclose(np.abs(np.sum(got[:, 6:] * ref[:, 6:], axis=1)), 1.0, atol=1e-5)
    R, t = head_transform(av.model, p)
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) > 10  # the frame is really turned
    means, scales, quats = strand_geometry_numpy(av.hair.strands @ R.T + t, frame=av.hair.frame,
                                                 long_axis_factor=av.hair.long_axis_factor,
                                                 thickness=av.hair.thickness)
    hair = np.array(dr.detach(anim.params["hair.data"]).numpy()).reshape(-1, 10)
    np.testing.assert_allclose(hair[:, :3], means, atol=2e-6)
    np.testing.assert_allclose(hair[:, 3:6], scales, rtol=1e-4, atol=1e-9)
    assert res.image.shape == (32, 32, 3) and np.isfinite(res.image).all() and res.image.max() > 0.05
    assert set(res.ms) >= {"lbs", "bind", "propagate", "rebuild", "render"}


def test03_head_gaussians_follow_jaw_opening(variant_llvm_ad_rgb, avatar_dir):
    import drjit as dr

    from physhead_mi.avatar.animate import AvatarAnimator

    av = load_avatar(avatar_dir)
    seq = _sequence("still", frames=4, fps=16.0, expression="talk", jaw=0.3)   # jaw open at t = 1/8 s
    anim = AvatarAnimator(av, seq, None)
    means = []
    for k in (0, 2):
        anim.frame(k, _camera(16))
        means.append(np.array(dr.detach(anim.params["head.data"]).numpy()).reshape(-1, 10)[:, :3])
    moved = np.linalg.norm(means[1] - means[0], axis=1)
    jaw_faces = av.model.weights[av.model.f].mean(axis=1)[:, 2] > 0.5
    assert jaw_faces.sum() > 50
    assert np.median(moved[jaw_faces]) > 5e-3          # the jaw region opens by millimetres
    assert np.median(moved[~jaw_faces]) < 0.2 * np.median(moved[jaw_faces])


SIM_XML = """<scene version="3.0.0">
  <default name="avatar" value="{avatar}"/>
  <animation>
    <string name="avatar" value="$avatar"/>
    <integer name="frames" value="4"/>
    <motion type="procedural"><string name="motion" value="still"/></motion>
  </animation>
  <simulation type="xpbd">
    <float name="fps" value="24"/>
    <guides type="fps"><integer name="count" value="8"/><integer name="k" value="4"/></guides>
    {effects}
  </simulation>
</scene>"""


def test04_still_head_without_forces_stays_at_rest(variant_llvm_ad_rgb, avatar_dir):
    """No gravity, no wind, still head: 100 frames later every strand point is within 0.1 mm (the
    hair's thickness) of where it started. (float32 round-off moves the particles: measured 37 µm
    after 100 frames with damping, bounded at ≈ 90 µm by 400; without damping it grows, 0.8 mm at
    400 frames — a simulator finding, not this test's.)"""
    from physhead_mi.avatar.animate import AvatarAnimator
    from physhead_mi.avatar.scene_file import parse_animation_string

    scene = parse_animation_string(SIM_XML.format(avatar=avatar_dir, effects=
                                   '<effect type="stretch"/><effect type="bending"/><effect type="damping"/>'))
    assert scene.simulation is not None and "wind" not in scene.simulation.effects
    av = load_avatar(avatar_dir)
    anim = AvatarAnimator(av, _sequence("still", frames=101, fps=24.0), scene.simulation)
    rest = av.hair.strands @ anim.transforms[0][0].T + anim.transforms[0][1]
    for k in range(1, 101):
        anim.state, anim.spare = anim.sim.solver.step(anim.state, anim.spare, anim.sim.control(k - 1), anim.dt), anim.state
    dense = anim.strands_numpy(anim._dense(*anim.transforms[100]))
    drift = np.abs(dense - rest).max()
    assert drift < 1e-4
    # with gravity the same strands sag: the test above has a signal to miss
    grav = parse_animation_string(SIM_XML.format(avatar=avatar_dir, effects=
                                  '<effect type="gravity"/><effect type="stretch"/><effect type="damping"/>'))
    anim2 = AvatarAnimator(av, _sequence("still", frames=10, fps=24.0), grav.simulation)
    for k in range(1, 10):
        anim2.state, anim2.spare = anim2.sim.solver.step(anim2.state, anim2.spare, anim2.sim.control(k - 1), anim2.dt), anim2.state
    assert np.abs(anim2.strands_numpy(anim2._dense(*anim2.transforms[9])) - rest).max() > 1e-3


CLI_XML = """<scene version="3.0.0">
  <default name="avatar" value="none"/>
  <default name="index" value="0"/>
  <animation>
    <string name="avatar" value="$avatar"/>
    <integer name="frames" value="3"/>
    <float name="fps" value="12"/>
    <integer name="res" value="24"/>
    <boolean name="usd" value="{usd}"/>
    <boolean name="rigid_baseline" value="true"/>
    <motion type="procedural"><string name="motion" value="shake"/></motion>
    {camera}
  </animation>
  <simulation type="xpbd">
    <guides type="fps"><integer name="count" value="8"/><integer name="k" value="4"/></guides>
    <effect type="gravity"/><effect type="stretch"/><effect type="damping"/>
  </simulation>
</scene>"""


def test05_command_writes_video_timing_and_usd(variant_llvm_ad_rgb, tmp_path, avatar_dir):
    from physhead_mi.cli import main
    from physhead_mi.io.output import read_manifest
    from physhead_mi.io.video import read_video_frames
    import json

    pytest.importorskip("imageio_ffmpeg")
    pytest.importorskip("pxr")
    scene = tmp_path / "anim.xml"
    scene.write_text(CLI_XML.format(usd="true", camera='<camera type="orbit"/>'))
    out = tmp_path / "anim"
    assert main(["animate", str(scene), "-D", f"avatar={avatar_dir}", "--out", str(out), "--quiet"]) == 0
    files = read_manifest(out)["files"]
    assert {"frames/0000.png", "frames/0002.png", "video.mp4", "timing.json", "stats.json"} <= set(files)
    frames, (w, h) = read_video_frames(out / "video.mp4")
    assert len(frames) == 3 and (w, h) == (48, 24)          # physics | rigid baseline side by side
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing["frames"]) == 3 and {"lbs", "simulate", "render", "write"} <= set(timing["median_ms"])
    stats = json.loads((out / "stats.json").read_text())
    assert stats["effects"] == ["gravity", "stretch", "damping"] and len(stats["frames"]) == 3
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(out / "hair.usda"))  # keep the stage alive while its prims are read
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Hair/strands"))
    assert curves.GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]
    assert len(curves.GetCurveVertexCountsAttr().Get()) == 24
    # a second run into the same folder is refused, not mixed
    assert main(["animate", str(scene), "-D", f"avatar={avatar_dir}", "--out", str(out), "--quiet"]) == 2


def test06_bad_inputs_give_clear_errors(variant_llvm_ad_rgb, tmp_path, avatar_dir, capsys):
    from physhead_mi.cli import main

    scene = tmp_path / "anim.xml"
    scene.write_text(CLI_XML.format(usd="false", camera='<camera type="orbit"/>'))
    hairless = tmp_path / "hairless"
    (hairless / "head").mkdir(parents=True)
    import shutil

    shutil.copytree(avatar_dir / "head", hairless / "head", dirs_exist_ok=True)
    shutil.copy(avatar_dir / "avatar.json", hairless / "avatar.json")
    assert main(["animate", str(scene), "-D", f"avatar={hairless}", "--out", str(tmp_path / "a")]) == 2
    assert "no hair layer" in capsys.readouterr().err
    seq = tmp_path / "seq.npz"
    np.savez(seq, rotation=np.zeros((3, 3)), expr=np.zeros((3, 50)))
    scene.write_text(CLI_XML.format(usd="false", camera='<camera type="orbit"/>').replace(
        '<motion type="procedural"><string name="motion" value="shake"/></motion>',
        f'<motion type="sequence"><string name="filename" value="{seq}"/></motion>'))
    assert main(["animate", str(scene), "-D", f"avatar={avatar_dir}", "--out", str(tmp_path / "b")]) == 2
    assert "key 'expr' has 50 components but the FLAME model has 10" in capsys.readouterr().err
    scene.write_text(CLI_XML.format(usd="false", camera='<camera type="spin"/>'))
    assert main(["animate", str(scene), "-D", f"avatar={avatar_dir}", "--out", str(tmp_path / "c")]) == 2
    assert "'orbit', 'lookat', 'capture'" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("name", ["shake", "nod", "wind", "talk"])
def test07_shipped_scenes_parse(name, avatar_dir):
    from pathlib import Path

    from physhead_mi.avatar.scene_file import load_animation_scene

    path = Path(__file__).resolve().parents[1] / "scenes" / "animate" / f"{name}.xml"
    scene = load_animation_scene(path, avatar=str(avatar_dir), frames=5)
    assert scene.frames == 5 and scene.simulation is not None
    assert ("wind" in scene.simulation.effects) == (name == "wind")  # only the wind scene has wind
    assert scene.motion.motion == {"shake": "shake", "nod": "nod", "wind": "still", "talk": "turn"}[name]
