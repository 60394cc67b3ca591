"""The evaluation end to end on a tiny capture (2 views × 2 timesteps, 32², 40 strands, one
held-out motion of 3 frames): a failing row is reported without losing the others, the report
prints metrics.json's numbers, held-out motion strands are simulated and scored."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from physhead_mi.cli import main as cli_main

N_SHAPE, N_EXPR = 20, 10     # the capture's bundled head (data.subject.load_head)

CAPTURE = """<scene version="3.0.0">
    <capture type="synthetic">
        <integer name="seed" value="0"/>
        <boolean name="static" value="false"/>
        <rig><float name="fov_x_deg" value="20"/><vector name="target" value="0, 0.02, 0"/></rig>
        <render><integer name="mask_samples" value="2"/><integer name="max_depth" value="3"/>
                <boolean name="measure_noise" value="false"/></render>
        <head><integer name="texture_resolution" value="64"/></head>
        <hair><float name="radius" value="8e-4"/></hair>
        <motion><integer name="frames" value="2"/><float name="fps" value="4"/></motion>
        <envmap><integer name="width" value="32"/><integer name="height" value="16"/></envmap>
        <heldout><string name="motions" value="turn_fast"/><integer name="frames" value="3"/>
                 <string name="cameras" value="0"/></heldout>
    </capture>
    <simulation type="xpbd">
        <float name="fps" value="4"/>
        <integer name="substeps" value="4"/>
        <integer name="iterations" value="2"/>
        <head type="flame"/>
        <groom type="procedural">
            <integer name="count" value="40"/>
            <integer name="points" value="6"/>
            <float name="length" value="0.1"/>
            <float name="settle" value="0.05"/>
        </groom>
        <guides type="all"><integer name="points" value="6"/></guides>
        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="collision"><collider type="sdf"/></effect>
    </simulation>
</scene>
"""

EVAL = """<scene version="3.0.0">
    <default name="capture" value=""/>
    <default name="avatar" value=""/>
    <evaluate>
        <string name="capture" value="$capture"/>
        <integer name="spp" value="1"/>
        <string name="guides" value="10, all"/>
        <string name="sim" value="4x2"/>
        <row name="full"><string name="avatar" value="$avatar"/></row>
        <row name="missing"><string name="label" value="missing avatar"/>
            <string name="avatar" value="$avatar/../no_such_avatar"/></row>
    </evaluate>
</scene>
"""


def make_avatar(folder, strands):
    """A tiny avatar on the capture's rest strands: one Gaussian per triangle, grey hair."""
    from physhead_mi.avatar.folder import HairLayer, update_avatar_json, write_hair_layer
    from physhead_mi.flame.model import load_flame
    from physhead_mi.io.output import OutputDir
    from physhead_mi.avatar.head import HeadLayer

    model = load_flame(None, n_shape=N_SHAPE, n_expr=N_EXPR)
    head = HeadLayer(model, sh_degree=0, opacity=0.6, color=(0.6, 0.4, 0.3))
    with OutputDir(folder / "head") as o:
        head.save(o.dir / "binding.npz")
    m, n = strands.shape[:2]
    with OutputDir(folder / "hair") as o:
        write_hair_layer(o.dir, HairLayer(strands, np.full((m * (n - 1), 1, 3), -0.5)))
    for layer in ("head", "hair"):
        update_avatar_json(folder, flame_model="bundled", n_shape=N_SHAPE, n_expr=N_EXPR,
                           layer=layer, entry={})
    return folder


pytestmark = pytest.mark.slow   # a capture, renders and simulations: minutes on 2 cores


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from physhead_mi.variant import set_variant

    set_variant("llvm_ad_rgb")
    tmp = tmp_path_factory.mktemp("eval")
    (tmp / "capture.xml").write_text(CAPTURE)
    cap = tmp / "cap"
    assert cli_main(["capture", str(tmp / "capture.xml"), "--out", str(cap), "--views", "2",
                     "--frames", "2", "--res", "32", "--spp", "4", "--quiet"]) == 0
    rest = np.load(cap / "motions" / "turn_fast" / "strands_rest.npz")["strands"].astype(np.float64)
    av = make_avatar(tmp / "avatar", rest)
    (tmp / "eval.xml").write_text(EVAL)
    out = tmp / "out"
    assert cli_main(["evaluate", str(tmp / "eval.xml"), "-D", f"capture={cap}", "-D", f"avatar={av}",
                     "--out", str(out)]) == 0
    return cap, out, json.loads((out / "metrics.json").read_text())


def test01_heldout_motion_has_strands_per_frame_and_rest(evaluated):
    cap, _, _ = evaluated
    d = cap / "motions" / "turn_fast"
    man = json.loads((d / "manifest.json").read_text())
    assert man["frames"] == 3 and man["simulation"]["guides"] == "all"
    rest = np.load(d / "strands_rest.npz")["strands"]
    frames = [np.load(d / "strands" / f"{t:05d}.npz")["strands"] for t in range(3)]
    assert rest.shape == frames[0].shape == (40, 6, 3)
    # the fast turn moves the hair: frame 2 is far from frame 0 (tens of mm at the tips)
    assert np.linalg.norm(frames[2] - frames[0], axis=-1).max() > 0.01


def test02_failing_row_is_reported_and_the_others_kept(evaluated):
    _, out, m = evaluated
    rows = {r["name"]: r for r in m["rows"]}
    assert rows["missing"]["status"] == "failed" and "not an avatar folder" in rows["missing"]["error"]
    full = rows["full"]
    assert full["status"] == "ok"
    assert set(full["metrics"]) == {"self_reenactment", "novel_motion/turn_fast"}
    for key, s in full["metrics"].items():
        assert 5.0 < s["mean"]["psnr"] < 60.0 and 0.0 < s["mean"]["ssim"] <= 1.0
    report = (out / "report.md").read_text()
    assert re.search(r"\| missing avatar \| failed: AvatarError", report)


def test03_report_numbers_equal_metrics_json(evaluated):
    from physhead_mi.eval.report import DIGITS, fmt

    _, out, m = evaluated
    report = (out / "report.md").read_text()
    full = next(r for r in m["rows"] if r["name"] == "full")
    checked = 0
    for key, s in full["metrics"].items():
        section = report.split(f"[`{key}`]", 1)[1]
        line = next(ln for ln in section.splitlines() if ln.startswith("| full |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        for col, name in zip(cells[1:6], ("psnr", "ssim", "flip", "psnr_hair", "ssim_hair")):
            assert col == fmt(s["mean"].get(name), DIGITS[name]), (key, name)
            checked += col != "—"
    assert checked >= 4
    for a in m["animation"]["rows"]:
        assert f"| {a['motion']} | {a['guides']} | {a['substeps']} × {a['iterations']} | {fmt(a['mean_mm'], 3)} |" in report


def test04_animation_error_all_strands_at_ground_truth_settings_is_zero(evaluated):
    from physhead_mi.eval.animation import SimSetting, animation_error

    cap, _, m = evaluated
    rows = {(a["guides"], a["substeps"]): a for a in m["animation"]["rows"]}
    assert rows[("10", 4)]["mean_mm"] > 0.01            # 10 guides for 40 strands: an error
    same = animation_error(cap, "turn_fast", [SimSetting("all", 4, 2)])[0]
    assert same["mean_mm"] < 1e-4 and same["max_mm"] < 1e-3


def test05_rows_as_ray_tasks_on_a_local_instance(evaluated, tmp_path):
    ray = pytest.importorskip("ray")
    from physhead_mi.eval.config import parse_eval_string
    from physhead_mi.eval.rows import evaluation_sets, run_rows

    cap, out, m = evaluated
    av = Path(m["rows"][0]["avatar"])
    av = av if av.is_absolute() else out / av
    cfg = parse_eval_string(EVAL, "eval.xml", capture=str(cap), avatar=str(av))
    try:
        rows = run_rows(cfg, tmp_path, evaluation_sets(cfg), ray_address="local")
    finally:
        ray.shutdown()
    by = {r["name"]: r for r in rows}
    assert by["missing"]["status"] == "failed" and by["full"]["status"] == "ok"
    ref = next(r for r in m["rows"] if r["name"] == "full")
    key = "novel_motion/turn_fast"
    assert by["full"]["metrics"][key]["mean"]["psnr"] == pytest.approx(ref["metrics"][key]["mean"]["psnr"], abs=1e-9)
