"""The synthetic capture end to end: a tiny capture (2 views x 2 frames, 64², 4 spp) through the
CLI, read back with the reader; masks against the images, geometry against the cameras, hair
roots against the skull motion, determinism, scene-file errors."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from physhead_mi.cli import main as cli_main
from physhead_mi.data.dataset import read_capture
from physhead_mi.data.capture_scene import CaptureSceneError, load_capture_scene, parse_capture_string
from physhead_mi.io.output import MANIFEST

TINY = """<scene version="3.0.0">
    <default name="frames" value="2"/>
    <default name="strands" value="150"/>
    <default name="seed" value="0"/>
    <capture type="synthetic">
        <integer name="seed" value="$seed"/>
        <rig><float name="fov_x_deg" value="20"/><vector name="target" value="0, 0.02, 0"/>
             <float name="principal_jitter" value="0.05"/></rig>
        <static_rig><float name="fov_x_deg" value="20"/><vector name="target" value="0, 0.02, 0"/></static_rig>
        <render><integer name="mask_samples" value="4"/><integer name="max_depth" value="4"/>
                <boolean name="exr" value="true"/></render>
        <head><integer name="texture_resolution" value="128"/></head>
        <hair><float name="radius" value="6e-4"/></hair>
        <motion><integer name="frames" value="$frames"/><float name="turn_deg" value="20"/>
                <float name="fps" value="4"/><float name="period" value="1.0"/></motion>
        <envmap><integer name="width" value="64"/><integer name="height" value="32"/></envmap>
    </capture>
    <simulation type="xpbd">
        <float name="fps" value="4"/>
        <integer name="substeps" value="4"/>
        <integer name="iterations" value="4"/>
        <head type="flame"/>
        <groom type="procedural">
            <integer name="count" value="$strands"/>
            <integer name="points" value="8"/>
            <float name="length" value="0.12"/>
            <float name="settle" value="0.1"/>
            <integer name="seed" value="$seed"/>
        </groom>
        <guides type="all"><integer name="points" value="8"/></guides>
        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="bending"/>
        <effect type="collision"><collider type="sdf"/></effect>
    </simulation>
</scene>
"""
ARGS = ["--views", "2", "--frames", "2", "--res", "64", "--spp", "4", "--static-views", "2",
        "--strands", "150", "--quiet"]


def _capture(tmp: Path, name: str) -> Path:
    scene = tmp / "tiny.xml"
    scene.write_text(TINY)
    out = tmp / name
    assert cli_main(["capture", str(scene), "--out", str(out), *ARGS]) == 0
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("capture")
    return tmp, _capture(tmp, "a")


def _u8(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test01_tiny_capture_has_every_file_and_key(tiny):
    _, out = tiny
    cap = read_capture(out)  # also checks every file exists and has the JSON's size
    assert len(cap.frames("train")) == 2 and len(cap.frames("test")) == 2 and cap.frames("val") == []
    assert cap.timestep_indices == [0, 1] and cap.camera_indices == [0, 1]
    for f in cap.frames():
        assert (f.camera.width, f.camera.height) == (64, 64)
        for key in ("fg_mask_path", "hair_mask_path", "face_mask_path", "bald_file_path",
                    "strands_path", "flame_param_path"):
            assert getattr(f, key) is not None and getattr(f, key).is_file(), key
    assert cap.static is not None and len(cap.static.frames()) == 2
    assert cap.manifest["seed"] == 0 and cap.manifest["config"]["render"]["spp"] == 4
    assert cap.manifest["config"]["render"]["sampler"] == "ldsampler"
    assert cap.manifest["config"]["rig"]["n_views"] == 2
    p = cap.flame_params(1)
    assert p["eyes_pose"].shape == (6,) and p["rotation"][1] != 0  # the head turned
    assert (out / "assets" / "skin_albedo.png").is_file()
    # the JSON cameras are the rig the manifest describes (OpenGL on disk, OpenCV in memory)
    from physhead_mi.data.cameras import RigConfig, sphere_cap_rig

    rig = sphere_cap_rig(RigConfig(**cap.manifest["config"]["rig"]))
    for c, cam in cap.cameras().items():
        assert np.allclose(cam.c2w, rig[c].c2w, atol=1e-12) and cam.cx == rig[c].cx
    sim = cap.manifest["simulation"]
    assert sim["guides"]["type"] == "all" and sim["groom"]["params"]["count"] == 150
    # the optional EXR is the linear image the PNG encodes (sRGB 8-bit of the clipped value)
    from physhead_mi.io.images import read_image

    f = cap.frames("test")[1]
    exr = read_image(out / "images_exr" / f.image_path.with_suffix(".exr").name)
    png = f.load_image()  # linearised
    assert exr.shape[:2] == (64, 64) and np.abs(np.clip(exr[..., :3], 0, 1) - png).max() < 0.02


def test02_masks_are_consistent_and_cover_where_the_bald_image_differs(tiny):
    _, out = tiny
    cap = read_capture(out)
    signal = 0
    for f in cap.frames() + cap.static.frames():
        fg, hair, face = (f.load_mask(k) for k in ("fg_mask_path", "hair_mask_path", "face_mask_path"))
        # disjoint first-hit classes inside the foreground (8-bit rounding: 1.5/255)
        assert np.all(hair + face <= fg + 1.5 / 255)
        rgb, bald = _u8(f.image_path).astype(int), _u8(f.bald_file_path).astype(int)
        diff = np.abs(rgb - bald).max(-1)
        # away from any geometry the two renders see the same environment with the same
        # samples: bit-identical
        near_fg = cv2.dilate((fg > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert np.all(diff[~near_fg] == 0)
        # where the bald image differs strongly, there is hair (or its 1-px neighbourhood);
        # hair shadows on the skin are the rest, and stay a small part
        near_hair = cv2.dilate((hair > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        big = diff > 40
        if big.sum() >= 5:
            assert (big & near_hair).sum() >= 0.85 * big.sum()
        # where a pixel is mostly hair, the bald image shows skin or background instead; where
        # there is no hair at all, only hair shadows / interreflections differ (small)
        mostly = hair > 0.5
        assert mostly.sum() >= 20  # the view really shows hair: the comparison means something
        assert np.mean(diff[mostly]) > 20
        assert np.mean(diff[(hair == 0) & (fg > 0)]) < 0.15 * np.mean(diff[mostly])
        signal += 1
    assert signal == 6


def test03_geometry_projects_into_the_foreground(tiny):
    """Posed FLAME vertices projected with the JSON cameras land inside the rendered fg mask, and
    the fg mask is covered by the projected head vertices and strand points (no offset/scale)."""
    from physhead_mi.data.subject import load_head
    from physhead_mi.hair.io import read_strands

    _, out = tiny
    cap = read_capture(out)
    head = load_head()
    for f in cap.frames():
        params = cap.flame_params(f.timestep_index)
        v = head.posed_vertices(params)
        uv, z = f.camera.project(v)
        assert np.all(z > 0)
        fg = f.load_mask("fg_mask_path")
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 64)
        px = np.floor(uv[inside]).astype(int)
        hit = fg[px[:, 1], px[:, 0]] > 0.25
        assert hit.mean() > 0.97, f"{f.image_path.name}: {hit.mean():.3f}"
        pts = np.concatenate([v, read_strands(f.strands_path).dense().reshape(-1, 3)])
        uv, _ = f.camera.project(pts)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 64)
        drawn = np.zeros((64, 64), np.uint8)
        px = np.floor(uv[ok]).astype(int)
        drawn[px[:, 1], px[:, 0]] = 1
        drawn = cv2.dilate(drawn, np.ones((3, 3), np.uint8)) > 0
        solid = fg > 0.9
        assert solid.sum() > 300 and (solid & drawn).sum() > 0.97 * solid.sum()


def test04_hair_roots_follow_the_skull(tiny):
    """The simulated strands' roots sit exactly where the FLAME skull motion puts them."""
    from physhead_mi.data.subject import load_head
    from physhead_mi.data.synthetic import head_transform
    from physhead_mi.hair.io import read_strands

    _, out = tiny
    cap = read_capture(out)
    head = load_head()
    s0 = read_strands(cap.frames("train")[0].strands_path).dense()
    s1 = read_strands(cap.frames("test")[0].strands_path).dense()
    rest = read_strands(cap.static.frames()[0].strands_path).dense()
    assert s0.shape == s1.shape == rest.shape == (150, 8, 3)
    for s, t in ((s0, 0), (s1, 1)):
        R, tr = head_transform(head, cap.flame_params(t))
        assert np.abs(s[:, 0] - (rest[:, 0] @ R.T + tr)).max() < 1e-5
    # the hair moved between the timesteps (the head turned), tips more than nothing
    assert np.abs(s1[:, -1] - s0[:, -1]).max() > 5e-3
    seg = np.linalg.norm(np.diff(s1, axis=1), axis=-1)
    rest_seg = np.linalg.norm(np.diff(rest, axis=1), axis=-1)
    assert np.abs(seg / rest_seg - 1).max() < 0.05  # inextensible within the solver's accuracy


def test05_same_seed_gives_identical_files(tiny):
    """Every file (PNG, EXR, masks, JSON, .npz) of a second capture is bit-identical."""
    tmp, out = tiny
    again = _capture(tmp, "b")

    def digests(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    a, b = digests(out), digests(again)
    # the output manifest records when the run finished: the same except for that time
    ma, mb = (json.loads((r / MANIFEST).read_text()) for r in (out, again))
    assert {**ma, "finished": None} == {**mb, "finished": None} and MANIFEST in a
    del a[MANIFEST], b[MANIFEST]
    assert len(a) > 40 and a.keys() == b.keys()
    assert sum(k.endswith(".exr") for k in a) == 13  # 6 views x (image, bald) + the envmap
    assert [k for k in a if a[k] != b[k]] == []


@pytest.mark.parametrize("text, match", [
    ("<scene><capture><rig><integer name='views' value='3'/></rig></capture></scene>",
     r"line 1, <integer>: unknown parameter 'views' of <rig>; allowed: .*n_views"),
    ("<scene><capture><rig><float name='n_views' value='3'/></rig></capture></scene>",
     r"parameter 'n_views' must be given as <integer>, not <float>"),
    ("<scene><capture><render><integer name='spp' value='$spp'/></render></capture></scene>",
     r"\$spp is not defined"),
    ("<scene><capture><cameras/></capture></scene>", r"unknown element in <capture>; allowed: .*<rig>"),
    ("<scene><capture/><capture/></scene>", r"expected exactly one <capture> element, found 2"),
    ("<scene><capture><rig><integer name='n_views' value='0'/></rig></capture></scene>",
     r"<rig>: rig: n_views must be >= 1"),
    ("<scene><capture><rig><vector name='target' value='0, nan, 0'/></rig></capture></scene>",
     r"parameter 'target': cannot read"),
    ("<scene><capture", r"not valid XML"),
])
def test06_scene_file_errors_name_line_element_and_allowed(text, match):
    with pytest.raises(CaptureSceneError, match=match):
        parse_capture_string(text, "x.xml")


def test07_default_scene_parses_and_cli_overrides_win(repo_root):
    from argparse import Namespace

    from physhead_mi.commands.capture import apply_overrides

    cfg = load_capture_scene(repo_root / "scenes" / "synthetic" / "default.xml")
    assert cfg.rig.n_views == 16 and cfg.has_simulation and cfg.hair.source == "auto"
    args = Namespace(views=3, frames=2, res=48, spp=4, static_views=0, strands=10, seed=5)
    cfg = apply_overrides(cfg, args)
    assert (cfg.rig.n_views, cfg.motion.frames, cfg.rig.width, cfg.static_rig.height, cfg.render.spp,
            cfg.static, cfg.hair.count, cfg.seed) == (3, 2, 48, 48, 4, False, 10, 5)
    with pytest.raises(ValueError, match="--spp must be >= 1"):
        apply_overrides(cfg, Namespace(**{**vars(args), "spp": 0}))
    with pytest.raises(ValueError, match="ldsampler needs spp = 4"):
        apply_overrides(cfg, Namespace(**{**vars(args), "spp": 8}))


def test09_cli_reports_bad_input_without_a_traceback(tmp_path, capsys, repo_root):
    scene = str(repo_root / "scenes" / "synthetic" / "default.xml")
    assert cli_main(["capture", scene, "--out", str(tmp_path / "o"), "--spp", "8"]) == 2
    assert "--spp 8: render: the ldsampler needs spp = 4^k" in capsys.readouterr().err
    assert cli_main(["capture", str(tmp_path / "none.xml"), "--out", str(tmp_path / "o")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene><capture><hair><string name='source' value='wig'/></hair></capture></scene>")
    assert cli_main(["capture", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "line 1, <hair>: hair: source 'wig'; choose one of auto" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written before the input is known good


def test08_hair_from_a_strand_file_moves_rigidly_without_a_simulation(tmp_path):
    """No <simulation>: strands from any file the hair reader knows, moved with the skull."""
    from physhead_mi.data.subject import load_head
    from physhead_mi.data.synthetic import generate_capture, head_transform
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.hair.io import read_strands, write_strands
    from physhead_mi.hair.strands import Strands

    head = load_head()
    from physhead_mi.sim.colliders import groom_sdf

    strands = generate_groom(head.model, GroomConfig(count=80, points=6, length=0.1), 3, sdf=groom_sdf(head.model))
    write_strands(tmp_path / "groom.npz", Strands.from_dense(strands))
    text = TINY.split("<simulation")[0] + "</scene>\n"
    text = text.replace('<hair><float name="radius" value="6e-4"/></hair>',
                        f'<hair><string name="source" value="file"/><string name="filename" '
                        f'value="{tmp_path / "groom.npz"}"/><integer name="points" value="6"/>'
                        f'<float name="radius" value="6e-4"/></hair>')
    cfg = parse_capture_string(text, "file.xml")
    assert not cfg.has_simulation
    from argparse import Namespace

    from physhead_mi.commands.capture import apply_overrides

    cfg = apply_overrides(cfg, Namespace(views=1, frames=2, res=32, spp=1, static_views=0,
                                         strands=None, seed=None))
    manifest = generate_capture(cfg, tmp_path / "cap", progress=False)
    assert any("rigidly" in n for n in manifest["fallbacks"])
    cap = read_capture(tmp_path / "cap")
    assert cap.static is None
    from physhead_mi.hair.resample import resample_arclength

    strands = resample_arclength(strands, 6)  # the capture resamples a file to `points`
    for f in cap.frames():
        s = read_strands(f.strands_path).dense()
        R, t = head_transform(head, cap.flame_params(f.timestep_index))
        assert np.abs(s - (strands @ R.T + t)).max() < 1e-5  # every point rigid, not just roots
        assert f.load_mask("hair_mask_path").sum() > 3
