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
    assert main(["fit", SCENE, "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    assert "names no capture; pass -D capture=DIR" in capsys.readouterr().err


def test02_ctrl_c_writes_a_checkpoint_and_exits_cleanly(known, tmp_path):
    """A real SIGINT to a running ``physhead-mi fit``: exit code 130, one line on stderr (no
    traceback), ``<out>.partial`` holding the checkpoint of the last completed step."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from physhead_mi.optim import checkpoint

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "physhead_mi", "fit", SCENE, "-D", f"capture={known['capture']}",
           "-D", f"gaussians={known['gaussians']}", "-D", "res=16", "-D", "spp=1",
           "-D", "iterations=100000", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "run.partial" / "metrics.jsonl"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if log.is_file() and len(log.read_text().splitlines()) >= 3:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted after step" in err and "--resume" in err
    ck = checkpoint.latest(tmp_path / "run.partial")
    steps = [ln for ln in log.read_text().splitlines() if '"loss"' in ln]
    assert ck is not None and checkpoint.load(ck)[0]["step"] == len(steps) >= 3
    assert not out.exists()
