"""The bald stage's parts: Poisson blending, seam-aware UV diffusion, the texture fit against a
known texture, the command remover's failures, the scene file."""

import sys

import numpy as np
import pytest

from physhead_mi.bald.config import BaldSceneError, load_bald_scene, parse_bald_string
from physhead_mi.bald.poisson import poisson_blend
from physhead_mi.bald.uvfill import fill_unseen, seam_pairs


def _smooth(H, W, C=3, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W] / max(H, W)
    return np.stack([0.4 + 0.2 * np.sin(3 * x + rng.uniform(0, 6)) * np.cos(2 * y + rng.uniform(0, 6))
                     for _ in range(C)], -1)


# ---- Poisson ---------------------------------------------------------------------------------

def test01_poisson_reproduces_the_guide_plus_a_constant():
    g = _smooth(24, 20)
    image = g + np.array([0.1, -0.05, 0.2])
    region = np.zeros((24, 20), bool)
    region[5:15, 4:12] = True
    region[9:18, 10:16] = True
    out = poisson_blend(image, g, region)
    assert np.abs(out - image).max() < 1e-9
    # and with a guide that is not the image, only the region changes
    checker = (np.indices((24, 20)).sum(0) % 2 * 0.5)[..., None] * np.ones(3)
    out2 = poisson_blend(image, checker, region)
    assert np.array_equal(out2[~region], image[~region])
    assert np.abs(out2[region] - image[region]).max() > 0.05


def test02_poisson_border_touching_and_two_pieces_keep_their_own_offsets():
    """Two pieces, one touching two image borders, in halves of the image offset by different
    constants from the guide: each piece is the guide plus its own half's constant, exactly
    (a border handled by zero-padding or a bounding box centred elsewhere would bend it)."""
    g = _smooth(20, 30, seed=1)
    image = g.copy()
    image[:, :15] += 0.3
    image[:, 15:] -= 0.1
    region = np.zeros((20, 30), bool)
    region[0:8, 0:6] = True          # the top-left corner: touches two borders
    region[10:16, 20:30] = True      # the right border
    out = poisson_blend(image, g, region)
    assert np.abs(out[0:8, 0:6] - (g[0:8, 0:6] + 0.3)).max() < 1e-9
    assert np.abs(out[10:16, 20:30] - (g[10:16, 20:30] - 0.1)).max() < 1e-9
    # a region that is the whole image has no border: it keeps the mean offset
    whole = poisson_blend(g + 0.25, g, np.ones((20, 30), bool))
    assert np.abs(whole - (g + 0.25)).max() < 1e-6


# ---- UV diffusion ----------------------------------------------------------------------------

def test03_uv_fill_is_harmonic_affine_values_are_reproduced():
    R = 24
    r, c = np.mgrid[0:R, 0:R].astype(float)
    T = np.stack([0.2 + 0.01 * r, 0.5 - 0.005 * r, 0.3 + 0.0 * r], -1)
    seen = np.ones((R, R), bool)
    seen[6:18, 3:15] = False
    hole = T.copy()
    hole[~seen] = 0.0
    out = fill_unseen(hole, seen)
    assert np.abs(out - T).max() < 1e-7
    assert np.array_equal(out[seen], hole[seen])


def test04_uv_fill_runs_across_a_seam():
    """A hole straddling the u = 0 / u = 1 seam of a periodic texture: with the seam edges the
    fill equals the fill of the same texture rolled so the hole is interior; without them it
    does not (the two halves of the hole would only see their own side)."""
    R = 32
    r, c = np.mgrid[0:R, 0:R].astype(float)
    T = np.stack([0.5 + 0.3 * np.cos(2 * np.pi * (c + 0.5) / R) + 0.01 * r] * 3, -1)
    T[..., 1] = 0.4 + 0.2 * np.sin(2 * np.pi * (c + 0.5) / R)
    seen = np.ones((R, R), bool)
    seen[8:24, :5] = False
    seen[8:24, -5:] = False
    pairs = np.stack([np.arange(R) * R, np.arange(R) * R + R - 1], 1)  # column 0 <-> column R-1
    out = fill_unseen(np.where(seen[..., None], T, 0.0), seen, pairs)
    rolled = fill_unseen(np.roll(np.where(seen[..., None], T, 0.0), R // 2, 1), np.roll(seen, R // 2, 1))
    ref = np.roll(rolled, -(R // 2), 1)
    assert np.abs(out - ref).max() < 1e-8
    no_seam = fill_unseen(np.where(seen[..., None], T, 0.0), seen)
    assert np.abs(no_seam - ref)[~seen].max() > 0.02
    # smooth across the seam: the step between column R-1 and 0 is like its neighbours'
    step = np.abs(out[8:24, 0] - out[8:24, -1]).max()
    assert step < 2 * np.abs(out[8:24, 1] - out[8:24, 0]).max() + 1e-3


def test05_seam_pairs_of_the_head_join_the_back_seam():
    from physhead_mi.flame import load_flame

    m = load_flame()
    R = 64
    tc = np.stack([m.uv[:, 0], 1.0 - m.uv[:, 1]], 1)
    pairs = seam_pairs(np.asarray(m.f), np.asarray(m.f_uv), tc, R)
    cols = pairs % R
    across = ((cols[:, 0] <= 1) & (cols[:, 1] >= R - 2)) | ((cols[:, 1] <= 1) & (cols[:, 0] >= R - 2))
    assert across.sum() >= 10     # the cylindrical map's seam at the back of the head
    assert len(np.unique(pairs, axis=0)) == len(pairs)


# ---- texture fit on a synthetic mesh ---------------------------------------------------------

def _sphere_proxy(R):
    import mitsuba as mi

    from physhead_mi.bald.proxy import HeadProxy

    tex = np.full((R, R, 3), 0.5, np.float32)
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "prb", "max_depth": 1},
                          "head": {"type": "sphere", "id": "head", "radius": 0.1,
                                   "bsdf": {"type": "diffuse", "reflectance": 0.0},
                                   "emitter": {"type": "area", "radiance": {
                                       "type": "bitmap", "bitmap": mi.Bitmap(tex), "raw": True}}}})
    return HeadProxy(scene, mi.traverse(scene), R)


def test06_texture_fit_recovers_a_known_texture():
    """Views of a sphere carrying a known smooth texture: the closed form and the Adam fit (from
    grey) both recover it on the texels the views see well, to a stated RMSE."""
    from physhead_mi.bald.config import TextureConfig
    from physhead_mi.bald.proxy import render
    from physhead_mi.bald.texture import FitView, fit
    from physhead_mi.data.cameras import RigConfig, ring_rig

    R = 16
    truth = _smooth(R, R, seed=3).astype(np.float32)
    proxy = _sphere_proxy(R)
    proxy.set_texture(truth)
    cams = ring_rig(RigConfig(n_views=4, radius=0.6, width=32, height=32, fov_x_deg=25,
                              target=(0.0, 0.0, 0.0)), (0.0,))
    views = [FitView(f"v{i}", c, render(proxy, c, 16), np.ones((32, 32), np.float32), {}, "rest")
             for i, c in enumerate(cams)]
    cfg_cf = TextureConfig(resolution=R, method="closed_form", iterations=0, sigma=0.0)
    cf = fit(proxy, views, cfg_cf, lambda T, s: T)
    cfg = TextureConfig(resolution=R, method="adam", iterations=30, lr=0.05, init="grey",
                        smoothness=0.0, views_per_step=0, spp=4)
    ad = fit(proxy, views, cfg, lambda T, s: T)
    from physhead_mi.bald.texture import view_sums

    W = sum(view_sums(proxy, v, R)[1] for v in views).reshape(R, R)
    good = W > np.percentile(W[W > 0], 25)   # texels many rays reach (not the poles' rims)
    assert good.sum() > 40
    rmse_cf = np.sqrt(np.mean((cf.texture - truth)[good] ** 2))
    rmse_ad = np.sqrt(np.mean((ad.texture - truth)[good] ** 2))
    grey = np.sqrt(np.mean((truth[good] - truth[good].mean()) ** 2))
    print("rmse", rmse_cf, rmse_ad, grey)
    assert rmse_cf < 0.02 and rmse_ad < 0.02, (rmse_cf, rmse_ad)
    assert grey > 0.05  # the known texture is far from its start


# ---- command remover -------------------------------------------------------------------------

@pytest.fixture()
def view(tmp_path):
    import cv2

    from physhead_mi.bald.removers import ViewInput
    from physhead_mi.data.cameras import Camera
    from physhead_mi.data.dataset import FrameRecord

    img = (np.ones((16, 12, 3)) * 128).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "im.png"), img)
    cv2.imwrite(str(tmp_path / "fg.png"), np.full((16, 12), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "hair.png"), np.zeros((16, 12), np.uint8))
    cam = Camera(10.0, 10.0, 6.0, 8.0, 12, 16, np.eye(4))
    rec = FrameRecord("train", 0, cam, 3, 1, tmp_path / "im.png", fg_mask_path=tmp_path / "fg.png")
    return ViewInput("00003_01", rec, np.full((16, 12, 3), 0.2, np.float32), np.zeros((16, 12)),
                     np.ones((16, 12)), str(tmp_path / "hair.png"))


def _remover(code, tmp_path, timeout=30.0):
    from physhead_mi.bald.config import CommandConfig
    from physhead_mi.bald.removers import CommandRemover

    return CommandRemover(CommandConfig(argv=(sys.executable, "-c", code, "{image}", "{hair_mask}",
                                              "{output}"), timeout=timeout,
                                        cache_dir=str(tmp_path / "cache")))


WRITE = ("import sys, cv2, numpy as np; im = cv2.imread(sys.argv[1]); "
         "cv2.imwrite(sys.argv[3], {img})")


def test07_command_remover_runs_a_program_and_caches_its_output(view, tmp_path):
    r = _remover(WRITE.format(img="np.full_like(im, 200)"), tmp_path)
    out = r.remove(view)
    srgb = 200 / 255
    assert np.allclose(out.image, ((srgb + 0.055) / 1.055) ** 2.4, atol=1e-6)
    assert len(list((tmp_path / "cache").rglob("*.png"))) == 1
    # same inputs, same argv: served from the cache even though the program would now fail
    r.cfg.argv = r.cfg.argv  # unchanged
    again = r.remove(view)
    assert np.array_equal(again.image, out.image)


@pytest.mark.parametrize("code, timeout, match", [
    ("import sys; sys.stderr.write('model weights missing\\n'); sys.exit(3)", 30.0,
     r"view 00003_01: .* exited with code 3; stderr: model weights missing"),
    ("import time; time.sleep(30)", 1.0, r"view 00003_01: timed out after 1 s"),
    (WRITE.format(img="np.zeros((8, 8, 3), np.uint8)"), 30.0,
     r"view 00003_01: output is 8x8, the view is 12x16"),
    ("pass", 30.0, r"view 00003_01: exited 0 but wrote no \{output\} file"),
])
def test08_command_remover_failures_name_the_view(view, tmp_path, code, timeout, match):
    from physhead_mi.bald.command import CommandError
    from physhead_mi.errors import PhysheadError

    with pytest.raises(CommandError, match=match) as e:
        _remover(code, tmp_path, timeout).remove(view)
    assert isinstance(e.value, PhysheadError)
    assert not list((tmp_path / "cache").rglob("*.png"))  # failures are not cached


def test09_placeholders_are_substituted_inside_one_argument_never_through_a_shell():
    from physhead_mi.bald.command import substitute

    argv = substitute(["prog", "--in={image}", "{output}", "$(rm -rf x); {unknown}"],
                      {"image": "a b.png", "output": "o.png"})
    assert argv == ["prog", "--in=a b.png", "o.png", "$(rm -rf x); {unknown}"]


# ---- scene file ------------------------------------------------------------------------------

def test10_default_scene_and_quick_overrides(repo_root):
    cfg = load_bald_scene(repo_root / "scenes/bald/default.xml", capture="CAP", iterations="50",
                          texres="256")
    assert cfg.capture == "CAP" and cfg.texture.iterations == 50 and cfg.texture.resolution == 256
    assert cfg.remover == "texture" and cfg.texture.method == "adam"


@pytest.mark.parametrize("text, match", [
    ("<scene><bald><texture><integer name='resolutoin' value='4'/></texture></bald></scene>",
     r"line 1, <integer>: unknown parameter 'resolutoin' of <texture>; allowed: .*resolution"),
    ("<scene><bald><remover type='vlm'/></bald></scene>", r"unknown remover 'vlm'; allowed: texture"),
    ("<scene><bald><remover type='command'/></bald></scene>", r"needs the program as <string name=\"arg\""),
    ("<scene><bald><texture><string name='loss' value='l3'/></texture></bald></scene>",
     r"loss='l3'; choose one of 'l1', 'l2'"),
])
def test11_scene_errors_name_the_element(text, match):
    with pytest.raises(BaldSceneError, match=match):
        parse_bald_string(text)


def test12_cli_reports_a_missing_capture_and_a_full_output_folder(tmp_path, capsys, repo_root):
    from physhead_mi.cli import main as cli_main

    scene = str(repo_root / "scenes/bald/default.xml")
    assert cli_main(["bald", scene, "-D", f"capture={tmp_path / 'nope'}", "--out", str(tmp_path / "o")]) == 2
    assert f"capture folder not found: {tmp_path / 'nope'}" in capsys.readouterr().err
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("x")
    assert cli_main(["bald", scene, "-D", "capture=C", "--out", str(full)]) == 2
    assert "is not empty; pass --overwrite" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and (full / "x").read_text() == "x"


def test13_background_behind_the_head_is_the_harmonic_fill_of_its_surroundings():
    from physhead_mi.bald.pipeline import background_fill

    y, x = np.mgrid[0:20, 0:24].astype(float)
    ramp = np.stack([0.2 + 0.01 * x, 0.6 - 0.02 * y, 0.3 + 0.005 * (x + y)], -1)
    image = ramp.copy()
    covered = np.zeros((20, 24), bool)
    covered[4:15, 6:20] = True
    covered[0:3, 0:5] = True          # touching the border
    image[covered] = 0.9              # a "head" in front of the background
    out = background_fill(image, covered)
    assert np.array_equal(out[~covered], image[~covered])
    # interior: an affine background is harmonic, so it comes back exactly (not the 0.9 "head")
    assert np.abs(out[4:15, 6:20] - ramp[4:15, 6:20]).max() < 1e-9
    # at the border (Neumann there) the fill stays within what surrounds it
    ring = ramp[0:4, 0:6]
    assert np.all(out[0:3, 0:5] >= ring.min(axis=(0, 1)) - 1e-9)
    assert np.all(out[0:3, 0:5] <= ring.max(axis=(0, 1)) + 1e-9)


def test14_view_selection_drops_the_inconsistent_view():
    """Five views see overlapping texels of one texture (with small noise); a sixth was edited
    into another colour: it alone gets a robust z above the threshold."""
    from physhead_mi.bald.selection import select_views

    rng = np.random.default_rng(4)
    truth = rng.uniform(0.2, 0.8, (100, 3))
    sums = []
    for i in range(6):
        w = np.zeros(100)
        w[i * 4:i * 4 + 80] = 1.0
        vals = truth + rng.normal(0, 0.01, truth.shape) + (0.3 if i == 4 else 0.0)
        sums.append((vals * w[:, None], w))
    sel = select_views([f"v{i}" for i in range(6)], sums, threshold=3.5)
    assert [s["kept"] for s in sel] == [True, True, True, True, False, True]
    assert sel[4]["z"] > 3.5 and "inconsistent" in sel[4]["reason"]
    assert all(abs(s["z"]) < 3.5 for i, s in enumerate(sel) if i != 4)
    # min_views keeps the best ones even with a threshold nothing passes
    strict = select_views([f"v{i}" for i in range(6)], sums, threshold=-100.0, min_views=2)
    assert sum(s["kept"] for s in strict) == 2 and not strict[4]["kept"]
