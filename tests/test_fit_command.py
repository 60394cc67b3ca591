"""``physhead-mi fit``: the command line over the fitting loop (output folder rules, resume,
errors as one line)."""

from test_fit import SCENE, known  # noqa: F401  (the module-scoped known-answer capture)


def test01_command_line(known, tmp_path, capsys):
    from physhead_mi.cli import main

    out = str(tmp_path / "cli")
    base = ["fit", SCENE, "-D", f"capture={known['capture']}", "-D", f"gaussians={known['gaussians']}",
            "-D", "res=16", "--out", out, "--quiet"]
    args = base + ["-D", "iterations=3"]
    assert main(args) == 0
    assert "fit done: 3 steps" in capsys.readouterr().out
    assert main(args) == 2
    assert "not empty; pass --overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0
    assert main(base + ["-D", "iterations=5", "--resume"]) == 0
    assert "resumed at 3" in capsys.readouterr().out
    assert main(["fit", SCENE, "-D", "capture=/nonexistent", "-D", "gaussians=x.ply",
                 "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    assert "capture folder not found" in capsys.readouterr().err
