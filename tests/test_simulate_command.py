"""``physhead-mi simulate``: complete-or-absent output, plausibility refusals with the numbers."""

import json


from physhead_mi.cli import main
from physhead_mi.io.output import read_manifest
from test_sim_scene import SMALL


def _run(tmp_path, text, *extra):
    path = tmp_path / "scene.xml"
    path.write_text(text)
    return main(["simulate", str(path), "--no-progress", *extra])


def test01_rerun_refused_overwrite_replaces_whole_folder(tmp_path):
    out = tmp_path / "out"
    assert _run(tmp_path, SMALL, "--frames", "4", "--out", str(out)) == 0
    assert len(read_manifest(out)["files"]) == 5            # 4 frames + stats.json
    assert _run(tmp_path, SMALL, "--frames", "2", "--out", str(out)) == 2   # not mixed
    assert _run(tmp_path, SMALL, "--frames", "2", "--out", str(out), "--overwrite") == 0
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["0000.npz", "0001.npz"]
    assert len(json.loads((out / "stats.json").read_text())["frames"]) == 2
    read_manifest(out)


def test02_frame_rate_too_coarse_for_the_motion(tmp_path, capsys):
    text = SMALL.replace('<float name="fps" value="24"/>', '<float name="fps" value="0.5"/>')
    assert _run(tmp_path, text, "--frames", "2", "--out", str(tmp_path / "o")) == 2
    err = capsys.readouterr().err
    assert "fps=0.5 samples the 1 Hz shake with 0.5 frames per period" in err and "fps >= 8" in err
    assert not (tmp_path / "o").exists()


def test03_frames_zero_refused(tmp_path, capsys):
    assert _run(tmp_path, SMALL, "--frames", "0", "--out", str(tmp_path / "o")) == 2
    assert "--frames must be >= 1, got 0" in capsys.readouterr().err


def test04_non_finite_state_names_the_frame_and_keeps_frames_apart(tmp_path, capsys):
    text = SMALL.replace('<effect type="gravity"/>',
                         '<effect type="gravity"><vector name="acceleration" value="0, -1e30, 0"/></effect>')
    out = tmp_path / "o"
    assert _run(tmp_path, text, "--frames", "3", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert "became non-finite at frame 0" in err and "simulated strands, the first" in err
    assert not out.exists() and (tmp_path / "o.partial").is_dir()   # nothing that looks complete
