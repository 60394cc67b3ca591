"""Simulation scene files: parsing, errors that name file/line/element/allowed, CLI output."""

import json
from pathlib import Path

import numpy as np
import pytest

from physhead_mi.sim.effects import EFFECTS
from physhead_mi.sim.scene_file import SimSceneError, load_sim_scene, parse_sim_string, strip_simulation

REPO = Path(__file__).resolve().parents[1]

SMALL = """<scene version="3.0.0">
    <default name="strands" value="40"/>
    <simulation type="xpbd">
        <float name="fps" value="24"/>
        <integer name="substeps" value="2"/>
        <integer name="iterations" value="2"/>
        <head type="sphere"><float name="radius" value="0.09"/></head>
        <motion type="shake"><float name="amplitude" value="20"/></motion>
        <groom type="procedural">
            <integer name="count" value="$strands"/>
            <integer name="points" value="8"/>
            <float name="length" value="0.1"/>
        </groom>
        <guides type="fps"><integer name="count" value="10"/><integer name="points" value="8"/></guides>
        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="wind">
            <vector name="direction" value="1, 0, 0"/>
            <float name="speed" value="3"/>
        </effect>
        <effect type="collision"><collider type="sdf"/></effect>
    </simulation>
    <shape type="sphere"><float name="radius" value="0.09"/></shape>
</scene>
"""


def test01_shipped_scenes_parse():
    for name in ("headshake", "nod", "wind"):
        sc = load_sim_scene(REPO / "scenes" / "sim" / f"{name}.xml")
        assert sc.head.type == "flame" and sc.groom.type == "procedural"
        assert {"gravity", "stretch", "collision"} <= set(sc.effects)
    wind = load_sim_scene(REPO / "scenes" / "sim" / "wind.xml", speed=7.5)
    assert wind.effects["wind"].speed == 7.5 and wind.effects["wind"].direction == (1.0, 0.0, 0.3)
    shake = load_sim_scene(REPO / "scenes" / "sim" / "headshake.xml")
    assert shake.motion.type == "shake" and shake.motion.amplitude == 30.0
    assert shake.effects["collision"].colliders[0].type == "sdf"


def test02_values_defaults_and_substitution():
    sc = parse_sim_string(SMALL, "small.xml")
    assert sc.solver.substeps == 2 and sc.groom.params["count"] == 40 and sc.groom.params["points"] == 8
    assert list(sc.effects) == ["gravity", "stretch", "wind", "collision"]
    assert parse_sim_string(SMALL, "small.xml", strands=12).groom.params["count"] == 12
    with pytest.raises(SimSceneError, match=r"\$nope is not defined"):
        parse_sim_string(SMALL.replace("$strands", "$nope"), "small.xml")


@pytest.mark.parametrize("edit, pattern", [
    ('<effect type="gravity"/>', r'small.xml, line 15, <effect type=\'magnet\'>: unknown effect type \'magnet\'; allowed: .*\'gravity\''),
    ('<effect type="stretch"/>', r"line 16.*unknown parameter 'stiffnes' of <effect type='stretch'>; allowed: compliance, direct, ftl, lra"),
    ('<float name="speed" value="3"/>', r"line 19.*speed=500.0 is out of range \[0.0, 200.0\]"),
    ('<integer name="substeps" value="2"/>', r"line 5.*parameter 'substeps' must be given as <integer>, not <float>"),
    ('<head type="sphere">', r"unknown head type 'cube'; allowed: 'flame', 'sphere'"),
])
def test03_errors_name_file_line_element_and_allowed(edit, pattern):
    bad = {
        '<effect type="gravity"/>': '<effect type="magnet"/>',
        '<effect type="stretch"/>': '<effect type="stretch"><float name="stiffnes" value="1"/></effect>',
        '<float name="speed" value="3"/>': '<float name="speed" value="500"/>',
        '<integer name="substeps" value="2"/>': '<float name="substeps" value="2"/>',
        '<head type="sphere">': '<head type="cube">',
    }[edit]
    with pytest.raises(SimSceneError, match=pattern):
        parse_sim_string(SMALL.replace(edit, bad), "small.xml")


def test04_non_finite_and_malformed_are_rejected():
    with pytest.raises(SimSceneError, match="not a finite number"):
        parse_sim_string(SMALL.replace('value="3"/>', 'value="nan"/>'), "small.xml")
    with pytest.raises(SimSceneError, match="malformed XML"):
        parse_sim_string(SMALL.replace("</simulation>", ""), "small.xml")
    with pytest.raises(SimSceneError, match="unknown element <gravity>"):
        parse_sim_string(SMALL.replace('<effect type="gravity"/>', "<gravity/>"), "small.xml")
    with pytest.raises(SimSceneError, match="not found"):
        load_sim_scene("/nonexistent/scene.xml")


def test05_every_effect_has_documented_parameters():
    import dataclasses

    for name, cls in EFFECTS.items():
        for f in dataclasses.fields(cls):
            if f.name != "colliders":
                assert f.metadata.get("doc"), f"{name}.{f.name} has no doc"


def test06_strip_simulation_gives_a_renderable_scene():
    import mitsuba as mi

    text = strip_simulation(SMALL.replace("$strands", "40"))
    assert "<simulation" not in text
    scene = mi.load_string(text)
    assert len(scene.shapes()) == 1


def test07_cli_writes_frames_and_stats(tmp_path):
    from physhead_mi.cli import main

    path = tmp_path / "small.xml"
    path.write_text(SMALL)
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--frames", "3", "--out", str(out), "--no-progress"]) == 0
    frames = sorted((out / "frames").glob("*.npz"))
    assert [f.name for f in frames] == ["0000.npz", "0001.npz", "0002.npz"]
    x = np.load(frames[-1])["positions"]
    assert x.shape == (40, 8, 3) and np.isfinite(x).all()
    stats = json.loads((out / "stats.json").read_text())
    assert len(stats["frames"]) == 3 and stats["guides"] == 10
    for key in ("max_stretch", "max_penetration", "kinetic_energy", "ms"):
        assert all(np.isfinite(s[key]) for s in stats["frames"])
    assert stats["frames"][-1]["kinetic_energy"] > 0  # the hair moved
    assert stats["terms"] == ["gravity", "wind", "stretch", "collision"]


def test08_cli_reports_scene_errors(tmp_path, capsys):
    from physhead_mi.cli import main

    path = tmp_path / "bad.xml"
    path.write_text(SMALL.replace('<effect type="gravity"/>', '<effect type="magnet"/>'))
    assert main(["simulate", str(path), "--frames", "1", "--out", str(tmp_path / "o")]) == 2
    assert "unknown effect type 'magnet'" in capsys.readouterr().err


def test09_flame_parameter_motion_follows_head_transform(tmp_path):
    from scipy.spatial.transform import Rotation

    from physhead_mi.sim.head import head_motion, load_head
    from physhead_mi.sim.scene_file import HeadConfig, MotionConfig

    T = 4
    rot = np.zeros((T, 3))
    rot[:, 1] = np.linspace(0, 0.6, T)  # yaw, radians
    trans = np.zeros((T, 3))
    trans[:, 0] = np.linspace(0, 0.03, T)
    path = tmp_path / "params.npz"
    np.savez(path, rotation=rot, translation=trans)
    head = load_head(HeadConfig())
    motion = head_motion(MotionConfig(type="flame", filename=str(path)), head, fps=24.0)
    for f in range(T):
        R, t = motion(f / 24)
        assert np.allclose(R, Rotation.from_rotvec(rot[f]).as_matrix(), atol=1e-9)
    R, t = motion(1.5 / 24)  # between frames 1 and 2: halfway rotation (slerp) and translation
    assert np.allclose(R, Rotation.from_rotvec(0.5 * (rot[1] + rot[2])).as_matrix(), atol=1e-9)
    R1, t1 = motion(1 / 24)
    R2, t2 = motion(2 / 24)
    assert np.allclose(t, 0.5 * (t1 + t2))
    assert abs(t2[0] - t1[0]) > 1e-3  # the translation is carried


def test10_shipped_scene_on_the_bundled_head(tmp_path):
    from physhead_mi.sim.run import Simulation

    sc = load_sim_scene(REPO / "scenes" / "sim" / "headshake.xml", strands=80, guides=20)
    sim = Simulation(sc)
    assert sim.head.name == "bundled" and sim.colliders.grid is not None
    stats = [st for _, st in sim.run(4)]
    dense = next(iter(sim.run(1)))[0]
    assert dense.shape == (80, 16, 3) and np.isfinite(dense).all()
    assert max(s.max_stretch for s in stats) <= 0.01
    assert max(s.max_penetration for s in stats) <= 5e-4
    assert stats[-1].kinetic_energy > 0


def test11_strand_file_groom_drops_and_reports_one_point_strands(tmp_path):
    from physhead_mi.cli import main
    from physhead_mi.hair.io import write_strands
    from physhead_mi.hair.strands import Strands

    rng = np.random.default_rng(0)
    strands = []
    for i in range(30):
        d = rng.normal(size=3)
        d[1] = abs(d[1])
        d /= np.linalg.norm(d)
        strands.append(d * (0.09 + np.linspace(0, 0.08, 6 + i % 3))[:, None])
    strands.insert(7, np.array([[0.0, 0.09, 0.0]]))  # a one-point strand
    write_strands(tmp_path / "hair.hair", Strands.from_list(strands))
    scene = SMALL.replace('<groom type="procedural">', '<groom type="file"><string name="filename" value="hair.hair"/>'
                          ).replace('<integer name="count" value="$strands"/>\n            <integer name="points" value="8"/>\n'
                                    '            <float name="length" value="0.1"/>\n', '')
    path = tmp_path / "file.xml"
    path.write_text(scene)
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--frames", "2", "--out", str(out), "--no-progress"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["dropped_strands"] == [7] and stats["strands"] == 30
    assert np.load(out / "frames" / "0001.npz")["positions"].shape == (30, 8, 3)


CAPTURE_LIKE = """<simulation type="xpbd">
    <float name="fps" value="6"/>
    <integer name="substeps" value="16"/>
    <integer name="iterations" value="8"/>
    <head type="flame"/>
    <groom type="procedural">
        <integer name="count" value="40"/>
        <integer name="points" value="16"/>
        <float name="length" value="0.14"/>
    </groom>
    <guides type="all"><integer name="points" value="16"/></guides>
    <effect type="gravity"/>
    <effect type="stretch"/>
    <effect type="bending"/>
    <effect type="damping"/>
    <effect type="collision"><collider type="sdf"/></effect>
</simulation>
"""


def test12_motion_and_dt_arguments_and_capture_settings_match_numpy():
    """The synthetic capture's settings (every strand simulated, 16 substeps × 8 iterations, SDF
    head) with the motion and dt given to the constructor: Dr.Jit agrees with NumPy float64."""
    from scipy.spatial.transform import Rotation

    from physhead_mi.sim.run import Simulation

    def motion(t):  # a head turning about y at 1.5 rad/s, rising 0.1 m/s
        return Rotation.from_rotvec([0.0, 1.5 * t, 0.0]).as_matrix(), np.array([0.0, 0.1 * t, 0.0])

    sc = parse_sim_string(CAPTURE_LIKE, "capture_like.xml")
    sims = {b: Simulation(sc, backend=b, motion=motion, dt=0.125) for b in ("drjit", "numpy")}
    sim = sims["drjit"]
    assert sim.dt == 0.125 and sim.motion is motion
    c = sim.control(2)
    assert c.time == 0.25 and np.allclose(c.rotation_end, motion(0.375)[0]) and np.allclose(c.translation_end[1], 0.0375)
    out = {b: [d for d, _ in s.run(3)] for b, s in sims.items()}
    rest = sim.rest() @ motion(0.375)[0].T + motion(0.375)[1]  # rigidly carried rest pose
    assert np.abs(out["numpy"][-1] - rest).max() > 0.01  # the hair swung (relative to the head)
    diff = np.linalg.norm(out["drjit"][-1] - out["numpy"][-1], axis=2)
    assert np.median(diff) < 2e-6 and diff.max() < 1e-4  # float32 vs float64 (measured 1.8e-7, 6e-6)
    with pytest.raises(ValueError, match="dt must be"):
        Simulation(sc, backend="numpy", dt=0.0)


@pytest.mark.parametrize("name", ["headshake", "nod", "wind"])
def test13_shipped_scenes_do_not_penetrate_the_head(name):
    """48 frames of each shipped scene at its default size: penetration ≤ 0.5 mm (measured 0;
    the previous 3-round push-out scheme left 1.5 mm in nod, 0.9 mm in wind), stretch ≤ 1e-4."""
    from physhead_mi.sim.run import Simulation

    sim = Simulation(load_sim_scene(REPO / "scenes" / "sim" / f"{name}.xml"))
    stats = [st for _, st in sim.run(48)]
    assert max(s.max_penetration for s in stats) <= 5e-4
    assert max(s.max_stretch for s in stats) <= 1e-4
    assert max(s.kinetic_energy for s in stats) > 0  # it moved
