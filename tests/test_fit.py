"""The fitting loop (physhead_mi.optim.loop) on a known-answer capture: Gaussians with known
colours rendered by gaussian_splat, fitted from grey by scenes/fit/colors.xml."""

import json
import os
import signal

import drjit as dr
import numpy as np
import pytest

from physhead_mi.data.cameras import Camera, look_at
from physhead_mi.data.dataset import read_capture
from physhead_mi.gaussians.gaussian_set import GaussianSet
from physhead_mi.gaussians.ply import write_gaussians_ply
from physhead_mi.gaussians.sh import rgb_to_sh_dc
from physhead_mi.io.output import read_manifest
from physhead_mi.optim import checkpoint
from physhead_mi.optim.colors import write_gaussian_capture
from physhead_mi.optim.config import FitSceneError, load_fit_scene, parse_fit_string
from physhead_mi.optim.groups import lr_at
from physhead_mi.optim.loop import FitInterrupted, fit_scene
from physhead_mi.optim.views import FitDataError, load_view

SCENE = os.path.join(os.path.dirname(__file__), "..", "scenes", "fit", "colors.xml")
N = 16


def gaussians(rgb):
    """16 Gaussians on a 4 x 4 grid (4 cm apart, σ 1.4 cm, opacity 0.9) facing +z."""
    gx, gy = np.meshgrid(np.linspace(-0.06, 0.06, 4), np.linspace(-0.06, 0.06, 4))
    z = np.random.default_rng(5).uniform(-0.01, 0.01, N)
    return GaussianSet(means=np.stack([gx.ravel(), gy.ravel(), z], 1).astype(np.float32),
                       scales=np.full((N, 3), 0.014, np.float32),
                       quats=np.tile(np.array([1, 0, 0, 0], np.float32), (N, 1)),
                       opacities=np.full(N, 0.9, np.float32),
                       sh=rgb_to_sh_dc(rgb).astype(np.float32)[:, None, :])


def camera(az_deg, el_deg, res=32):
    a, e = np.radians(az_deg), np.radians(el_deg)
    eye = 0.5 * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    return Camera(1.25 * res, 1.25 * res, res / 2, res / 2, res, res, look_at(eye, [0, 0, 0]))


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    """A capture of known colours (2 training views, 1 val view, 32², 64 spp) and a grey start."""
    root = tmp_path_factory.mktemp("colors")
    rgb = np.random.default_rng(0).uniform(0.15, 0.85, (N, 3))
    write_gaussian_capture(root / "cap", gaussians(rgb),
                           {"train": [camera(-20, 5), camera(20, -5)], "val": [camera(0, 10)]},
                           spp=64)
    write_gaussians_ply(root / "start.ply", gaussians(np.full((N, 3), 0.5)))
    return {"rgb": rgb, "capture": str(root / "cap"), "gaussians": str(root / "start.ply")}


def defines(known, **kw):
    return {"capture": known["capture"], "gaussians": known["gaussians"], **kw}


def test01_scene_file_defaults_and_errors(known):
    cfg = load_fit_scene(SCENE, **defines(known))
    assert (cfg.stage, cfg.iterations, cfg.res, cfg.spp, cfg.seed) == ("colors", 150, 0, 2, 0)
    assert cfg.groups["features"].lr == 0.1 and cfg.groups["features"].lr_final == 0.01
    assert cfg.loss.l1 == 0.8 and cfg.loss.dssim == 0.2 and cfg.model.gaussians == known["gaussians"]
    quick = load_fit_scene(SCENE, **defines(known, iterations=50, res=16))
    assert (quick.iterations, quick.res) == (50, 16)
    text = open(SCENE).read()
    with pytest.raises(FitSceneError, match="declares <default>s.*missing: seed"):
        parse_fit_string(text.replace('<default name="seed" value="0"/>', ""), "x.xml")
    with pytest.raises(FitSceneError, match="unknown fitting stage type 'nosuchstage'; allowed: colors, hair, head"):
        parse_fit_string(text.replace('<fit type="colors">', '<fit type="nosuchstage">'), "x.xml")
    with pytest.raises(FitSceneError, match="unknown parameter group 'position'; this stage has features"):
        parse_fit_string(text.replace('<group name="features">', '<group name="position">'), "x.xml")
    with pytest.raises(FitSceneError, match=r"x.xml, line \d+, <integer>: unknown parameter 'itrations' of <fit type='colors'>; allowed: cameras"):
        parse_fit_string(text.replace('name="iterations" value="$iterations"',
                                      'name="itrations" value="1"'), "x.xml")
    with pytest.raises(FitSceneError, match=r"mask='hair'; choose one of"):
        parse_fit_string(text.replace('value="fg_mask_path"', 'value="hair"'), "x.xml")
    with pytest.raises(FitSceneError, match="iterations=0 is out of range"):
        parse_fit_string(text, "x.xml", iterations=0)


def test02_views_downsampled_by_area(known):
    cap = read_capture(known["capture"])
    f = cap.frames("train")[0]
    v = load_view(f, 16, "fg_mask_path")
    full = f.load_image()
    want = full.reshape(16, 2, 16, 2, 3).mean((1, 3))
    assert np.abs(v.image_np - want).max() < 1e-6
    assert np.abs(v.mask_np - f.load_mask().reshape(16, 2, 16, 2).mean((1, 3))).max() < 1e-6
    assert v.camera.fx == f.camera.fx / 2 and v.camera.width == 16
    with pytest.raises(FitDataError, match="larger than the capture"):
        load_view(f, 64, "fg_mask_path")
    with pytest.raises(FitDataError, match="has no 'hair_mask_path'; the loss needs it"):
        load_view(f, 16, "hair_mask_path")
    with pytest.raises(FitDataError, match="has no 'bald_file_path'"):
        load_view(f, 16, "none", image_key="bald_file_path")
    # a stage's own target replaces the capture's image and mask
    own = load_view(f, 16, "fg_mask_path", target=lambda fr: (np.ones((32, 32, 3)), None))
    assert own.mask is None and np.array_equal(own.image_np, np.ones((16, 16, 3), np.float32))


def test03_colors_fit_recovers_known_colours(known, tmp_path):
    """Loss falls >= 10x; every colour within 0.01 of the truth (measured: 14x, max error
    0.005, mean 0.002 at 16 spp, 80 steps; colours seen by two 32² views)."""
    out = tmp_path / "fit"
    r = fit_scene(SCENE, out, defines=defines(known, iterations=80, spp=16), progress=False)
    assert r.first_loss / r.final_loss >= 10.0
    rgb = np.load(out / "colors.npz")["rgb"]
    assert np.abs(rgb - known["rgb"]).max() < 0.01
    assert r.validation["val"]["psnr"] > 30 and r.validation["val"]["views"] == 1
    files = read_manifest(out)["files"]
    for name in ("metrics.jsonl", "metrics.json", "loss.png", "config.json", "gaussians.ply",
                 "checkpoints/step_0000080.json", "checkpoints/step_0000080.npz",
                 "checkpoints/step_0000050.json"):
        assert name in files, name
    assert not any(k.startswith("checkpoints/step_0000000") for k in files)
    records = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r_["step"] for r_ in records if "loss" in r_] == list(range(1, 81))
    assert [r_["step"] for r_ in records if "validation" in r_] == [50, 80]
    # the logged rate of step s (1-based) is the group's schedule at index s - 1
    sched = load_fit_scene(SCENE, **defines(known, iterations=80)).groups["features"]
    lrs = [r_["lr"]["features"] for r_ in records if "lr" in r_]
    assert lrs[0] == lr_at(sched, 0, 80) == pytest.approx(0.1, rel=1e-12)
    assert lrs[-1] == lr_at(sched, 79, 80) and abs(lrs[-1] - 0.01) < 5e-4
    assert open(out / "loss.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def _params(out):
    info, arrays = checkpoint.load(checkpoint.latest(out))
    return info, arrays


def test04_resume_continues_bit_for_bit(known, tmp_path):
    """20 steps straight == 10 steps, SIGINT, resume, 10 steps: parameters and Adam moments
    exactly equal, and the same losses logged (threads=1: see the loop's docstring)."""
    d = defines(known, iterations=20, spp=1, threads=1, views=1)
    fit_scene(SCENE, tmp_path / "straight", defines=d, progress=False)

    def interrupt(step, terms):
        if step == 10:
            os.kill(os.getpid(), signal.SIGINT)

    out = tmp_path / "resumed"
    with pytest.raises(FitInterrupted, match="after step 10"):
        fit_scene(SCENE, out, defines=d, progress=False, on_step=interrupt)
    partial = tmp_path / "resumed.partial"
    assert not out.exists() and checkpoint.latest(partial).name == "step_0000010.json"
    r = fit_scene(SCENE, out, defines=d, resume=True, progress=False)
    assert r.resumed_from == 10
    (ia, a), (ib, b) = _params(tmp_path / "straight"), _params(out)
    assert ia["step"] == ib["step"] == 20 and sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert ia["optimizer"] == ib["optimizer"]

    def losses(p):
        return [json.loads(ln)["loss"] for ln in (p / "metrics.jsonl").read_text().splitlines()
                if "loss" in json.loads(ln)]
    assert losses(tmp_path / "straight") == losses(out) and len(losses(out)) == 20
    # the same scene with another seed is refused by the checkpoint
    with pytest.raises(FitInterrupted):
        fit_scene(SCENE, tmp_path / "other", defines=d, progress=False, on_step=interrupt)
    with pytest.raises(checkpoint.CheckpointError, match=r"other settings \(seed\)"):
        fit_scene(SCENE, tmp_path / "other", defines={**d, "seed": 3}, resume=True, progress=False)


def test05_checkpoints_keep_latest_and_skip_incomplete(tmp_path):
    arrays = {"value/x": np.arange(4.0)}
    for step in (5, 10, 15, 20):
        checkpoint.save(tmp_path, step, arrays, {"stage": "t"}, keep=2)
    assert [p.name for p in checkpoint.listed(tmp_path)] == ["step_0000015.json", "step_0000020.json"]
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "step_0000015.json", "step_0000015.npz", "step_0000020.json", "step_0000020.npz"]
    # a truncated .npz (a crash mid-write cannot leave one, a damaged disk can) is skipped
    npz = tmp_path / "checkpoints" / "step_0000020.npz"
    npz.write_bytes(npz.read_bytes()[:-7])
    assert checkpoint.latest(tmp_path).name == "step_0000015.json"
    info, got = checkpoint.load(checkpoint.latest(tmp_path))
    assert info["step"] == 15 and np.array_equal(got["value/x"], arrays["value/x"])
    # data only: an .npz holding an object array is refused, not unpickled
    np.savez(tmp_path / "checkpoints" / "step_0000015.npz", obj=np.array([{}], dtype=object))
    with pytest.raises(checkpoint.CheckpointError, match="unreadable"):
        checkpoint.load(tmp_path / "checkpoints" / "step_0000015.json")


def test06_eval_ssim_matches_the_loss(rng):
    from skimage.metrics import structural_similarity

    from physhead_mi.eval.metrics import ssim
    from physhead_mi.optim import losses

    a = rng.random((24, 20, 3))
    b = np.clip(a + 0.1 * rng.standard_normal(a.shape), 0, 1)
    want = structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=1, channel_axis=-1)
    assert ssim(a, b) == want
    w = rng.random((24, 20))
    T64 = dr.llvm.ad.TensorXf64
    assert abs(ssim(a, b, mask=w) - float(np.asarray(losses.ssim(T64(a), T64(b), T64(w)))[0])) < 1e-12
    with pytest.raises(ValueError, match="empty"):
        ssim(a, b, mask=np.zeros((24, 20)))


def test07_second_ctrl_c_stops_at_once(known, tmp_path):
    def twice(step, terms):
        if step == 3:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        fit_scene(SCENE, tmp_path / "run", defines=defines(known, iterations=8, spp=1, res=16),
                  progress=False, on_step=twice)
    assert checkpoint.latest(tmp_path / "run.partial") is None  # no checkpoint was written
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
