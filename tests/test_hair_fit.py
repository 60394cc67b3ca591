"""The hair stage (physhead_mi.optim.hair, issue 17): the consistency term against a NumPy
reference, a hidden strand taking its neighbours' colour only with the term, the head layer frozen,
the avatar folder written, loaded and animated."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

SCENE = os.path.join(os.path.dirname(__file__), "..", "scenes", "fit", "hair.xml")
N_SHAPE, N_EXPR = 10, 10
ITERATIONS, START = 40, 10


# ---- a tiny known-answer capture ----------------------------------------------------------

def tiny_model():
    from physhead_mi.flame.model import load_flame

    return load_flame(None, n_shape=N_SHAPE, n_expr=N_EXPR)


def tiny_groom(model, count=40, points=5, seed=2):
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.sim.colliders import groom_sdf

    return np.asarray(generate_groom(model, GroomConfig(count=count, points=points, length=0.08), seed,
                                     sdf=groom_sdf(model)), np.float64)


def write_avatar_head(folder: Path, model, opacity=0.99):
    """AVATAR/head (one Gaussian per triangle, nearly opaque) and avatar.json."""
    from physhead_mi.avatar.folder import update_avatar_json
    from physhead_mi.io.output import OutputDir
    from physhead_mi.avatar.head import HeadLayer

    head = HeadLayer(model, sh_degree=0, opacity=opacity, color=(0.6, 0.45, 0.35))
    with OutputDir(folder / "head") as o:
        head.save(o.dir / "binding.npz")
    update_avatar_json(folder, flame_model="bundled", n_shape=N_SHAPE, n_expr=N_EXPR, layer="head",
                       entry={"scene": "test"})
    return head


def camera(eye, target=(0.0, 0.12, -0.01), res=32, focal=2.2):
    from physhead_mi.data.cameras import Camera, look_at

    return Camera(focal * res, focal * res, res / 2, res / 2, res, res, look_at(eye, target))


def write_hair_capture(root: Path, head, strands, colors, splits, *, thickness=2e-4, spp=16):
    """Render head + hair (``colors [m, 3]`` linear, per strand) through ``splits``
    ({split: [Camera]}), one timestep at the rest pose, in the capture layout (hair mask = the
    hair layer's coverage, fg mask = alpha)."""
    from physhead_mi.data.dataset import FrameRecord, write_capture_index, write_flame_npz
    from physhead_mi.flame.params import FlameParams
    from physhead_mi.gaussians.render import gaussian_layer, render_gaussians
    from physhead_mi.gaussians.strands import strand_gaussians
    from physhead_mi.io.images import write_image
    from physhead_mi.optim.colors import _write_mask

    zeros = {"rotation": np.zeros(3), "neck_pose": np.zeros(3), "jaw_pose": np.zeros(3),
             "eyes_pose": np.zeros(6), "translation": np.zeros(3), "expr": np.zeros(N_EXPR),
             "shape": np.zeros(N_SHAPE)}
    fp = Path(write_flame_npz(root / "flame_param" / "00000.npz", zeros))
    sp = root / "strands" / "00000.npz"
    sp.parent.mkdir(parents=True, exist_ok=True)
    np.savez(sp, strands=np.asarray(strands, np.float32))
    layers = [gaussian_layer(head.gaussians(FlameParams())),
              gaussian_layer(strand_gaussians(strands, thickness, colors=colors),
                             footprint_filter=True, footprint_scale=0.29)]
    records, index = {}, 0
    for split, cams in splits.items():
        records[split] = []
        for cam in cams:
            out = render_gaussians(layers, cam, spp=spp, seed=index, aovs=True)
            name = f"00000_{index:02d}"
            write_image(root / "images" / f"{name}.png", np.asarray(out.image))
            _write_mask(root / "fg_masks" / f"{name}.png", np.asarray(out.alpha))
            _write_mask(root / "hair_masks" / f"{name}.png", np.asarray(out.coverage[1]))
            records[split].append(FrameRecord(
                split=split, index=len(records[split]), camera=cam, timestep_index=0,
                camera_index=index, image_path=root / "images" / f"{name}.png",
                fg_mask_path=root / "fg_masks" / f"{name}.png", flame_param_path=fp,
                hair_mask_path=root / "hair_masks" / f"{name}.png", strands_path=sp))
            index += 1
    write_capture_index(root, records, {"generator": "tests/test_hair_fit.py", "spp": spp})
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """2 training views (from the subject's left: the right side of the head is hidden), 1 val
    view, 32², 40 strands × 4 segments, red on the left, blue on the right."""
    root = tmp_path_factory.mktemp("hairfit")
    model = tiny_model()
    head = write_avatar_head(root / "avatar", model)
    strands = tiny_groom(model)
    colors = np.where(strands[:, 0, :1] > 0, [0.7, 0.2, 0.1], [0.1, 0.3, 0.7])
    write_hair_capture(root / "cap", head, strands, colors,
                       {"train": [camera([0.35, 0.3, 0.3]), camera([0.45, 0.2, -0.1])],
                        "val": [camera([0.4, 0.35, 0.1])]})
    return {"root": root, "model": model, "strands": strands, "colors": colors,
            "capture": str(root / "cap"), "avatar": str(root / "avatar")}


def fit_into(tiny, out, **kw):
    from physhead_mi.optim.loop import fit_scene

    d = {"capture": tiny["capture"], "avatar": tiny["avatar"], "iterations": ITERATIONS, "res": 32,
         "consistency_start": START, "sh_degree_every": 10, "init_rgb": 0.9, "lr": 0.2, **kw}
    result = fit_scene(SCENE, out, defines={k: str(v) for k, v in d.items()}, progress=False)
    return result


@pytest.fixture(scope="module")
def fits(tiny):
    """The same fit with and without the consistency term (the second into another folder,
    which gets a copy of the head layer)."""
    before = dict(np.load(Path(tiny["avatar"]) / "head" / "binding.npz"))
    with_loss = fit_into(tiny, tiny["avatar"], consistency_colour="dc")
    without = fit_into(tiny, tiny["root"] / "ablation", consistency=0)
    return {"with": with_loss, "without": without, "head_before": before}


# ---- the consistency term ------------------------------------------------------------------

def test01_consistency_value_and_gradient_match_numpy(variant_llvm_ad_rgb):
    """Value against consistency_numpy; gradient in the DC mode against the analytic one and in
    the SH mode (degree 2, per-Gaussian directions) against central differences of the NumPy
    reference."""
    import drjit as dr
    import mitsuba as mi

    from physhead_mi.gaussians.sh import SH_C0
    from physhead_mi.optim.hair_consistency import colours_drjit, colours_numpy, consistency_drjit, consistency_numpy
    from physhead_mi.hair.neighbours import knn_edges

    rng = np.random.default_rng(0)
    m, s, k = 6, 3, 9
    nb = np.array([[1, 2], [0, 2], [1, 3], [4, 5], [3, 5], [0, 4]])
    edges = knn_edges(nb, "directed")
    sh = rng.normal(scale=0.3, size=(m * s, k, 3))
    dirs = rng.normal(size=(m * s, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for mode in ("dc", "sh"):
        dc = mi.Float(sh[:, 0].ravel().astype(np.float32))
        rest = mi.Float(sh[:, 1:].ravel().astype(np.float32))
        dr.enable_grad(dc, rest)
        d = mi.Vector3f(*[mi.Float(dirs[:, j].astype(np.float32)) for j in range(3)])
        loss = consistency_drjit(colours_drjit(dc, rest, 2, d, mode), edges, m, s)
        ref = consistency_numpy(colours_numpy(sh, dirs, mode), edges, m, s)
        assert ref > 0.01
        assert loss[0] == pytest.approx(ref, rel=1e-5)
        dr.backward(loss)
        g_dc = np.asarray(dr.grad(dc)).reshape(m * s, 3)
        g_rest = np.asarray(dr.grad(rest)).reshape(m * s, k - 1, 3)
        if mode == "dc":
            c = (0.5 + SH_C0 * sh[:, 0]).reshape(m, s, 3)
            g = np.zeros_like(c)
            for i, j in edges:
                g[i] += 2 * (c[i] - c[j])
                g[j] -= 2 * (c[i] - c[j])
            np.testing.assert_allclose(g_dc, (g * SH_C0 / (len(edges) * s * 3)).reshape(-1, 3), rtol=1e-4, atol=1e-7)
            assert not g_rest.any()
        else:
            eps = 1e-4
            for (gi, ki, ci) in [(0, 0, 0), (4, 0, 2), (7, 1, 1), (11, 3, 0), (16, 8, 2)]:
                p, q = sh.copy(), sh.copy()
                p[gi, ki, ci] += eps
                q[gi, ki, ci] -= eps
                fd = (consistency_numpy(colours_numpy(p, dirs, mode), edges, m, s)
                      - consistency_numpy(colours_numpy(q, dirs, mode), edges, m, s)) / (2 * eps)
                got = g_dc[gi, ci] if ki == 0 else g_rest[gi, ki - 1, ci]
                assert got == pytest.approx(fd, rel=2e-3, abs=1e-6)


def test02_hidden_strands_take_their_neighbours_colour_only_with_the_term(tiny, fits):
    from physhead_mi.gaussians.sh import SH_C0

    w, wo = fits["with"].summary, fits["without"].summary
    assert w["hidden_strands"] == wo["hidden_strands"] >= 5 and w["seen_strands"] >= 10
    e_w, e_wo = w["hidden_strand_error"], wo["hidden_strand_error"]
    assert e_w["scored"] >= 5
    # without the term a hidden strand keeps its initial grey 0.9 exactly (no gradient reaches
    # it); its seen neighbours learned blue/red: far. With it: close to them.
    assert e_wo["rms"] > 0.2 and e_w["rms"] < 0.2 * e_wo["rms"]
    sh = np.load(Path(tiny["root"]) / "ablation" / "hair" / "appearance.npz")["sh"]
    colour = 0.5 + SH_C0 * sh[:, 0].reshape(40, 4, 3)
    hidden_grey = np.isclose(colour, 0.9, atol=1e-6).all(axis=(1, 2))
    assert hidden_grey.sum() == wo["hidden_strands"]
    # the term only after the warm-up
    recs = [json.loads(ln) for ln in open(Path(tiny["avatar"]) / "hair" / "metrics.jsonl") if '"loss"' in ln]
    assert [("consistency" in r) for r in recs] == [r["step"] > START for r in recs]
    recs_wo = [json.loads(ln) for ln in open(Path(tiny["root"]) / "ablation" / "hair" / "metrics.jsonl")]
    assert not any("consistency" in r for r in recs_wo)


def test03_the_head_layer_stays_frozen(tiny, fits):
    after = dict(np.load(Path(tiny["avatar"]) / "head" / "binding.npz"))
    assert set(after) == set(fits["head_before"])
    for key, value in fits["head_before"].items():
        np.testing.assert_array_equal(after[key], value)
    copy = dict(np.load(Path(tiny["root"]) / "ablation" / "head" / "binding.npz"))
    for key, value in fits["head_before"].items():
        np.testing.assert_array_equal(copy[key], value)
    from physhead_mi.optim import checkpoint

    info, arrays = checkpoint.load(checkpoint.latest(Path(tiny["avatar"]) / "hair"))
    assert sorted(info["optimizer"]["keys"]) == ["sh_dc", "sh_rest"]      # nothing of the head
    assert arrays["value/sh_dc"].shape == (160, 3) and arrays["value/sh_rest"].shape == (160, 15, 3)


def test04_fit_improves_and_scores_the_held_out_view(tiny, fits):
    r = fits["with"]
    assert r.final_loss < 0.8 * r.first_loss
    v = r.summary["heldout"]["val"]
    assert v["hair_mask"]["psnr"] > 28 and v["full"]["psnr"] > 28
    m = json.loads((Path(tiny["avatar"]) / "hair" / "metrics.json").read_text())
    assert m["heldout"]["val"]["hair_mask"]["psnr"] == pytest.approx(v["hair_mask"]["psnr"])
    assert m["val"]["psnr"] > 28          # the loop's validation, in the loss mask (hair)


def test05_avatar_folder_loads_and_animates_one_frame(variant_llvm_ad_rgb, tiny, fits):
    from physhead_mi.avatar.animate import AvatarAnimator
    from physhead_mi.avatar.folder import load_avatar
    from physhead_mi.flame.sequence import ProceduralMotion, procedural_sequence
    from physhead_mi.gaussians.ply import read_gaussians_ply

    av = load_avatar(tiny["avatar"]).require("head", "hair")
    info = json.loads((Path(tiny["avatar"]) / "avatar.json").read_text())
    assert set(info["layers"]) == {"head", "hair"} and info["layers"]["hair"]["iterations"] == ITERATIONS
    assert av.hair.strands.shape == (40, 5, 3) and av.hair.sh.shape == (160, 16, 3)
    np.testing.assert_allclose(av.hair.strands, tiny["strands"], atol=1e-6)
    assert (av.hair.thickness, av.hair.long_axis_factor, av.hair.frame) == (2e-4, 0.5, "rmf")
    ply = read_gaussians_ply(Path(tiny["avatar"]) / "hair" / "point_cloud.ply").to_numpy()
    assert ply.count == 160
    np.testing.assert_allclose(np.asarray(ply.sh), av.hair.sh, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ply.means),
                               0.5 * (tiny["strands"][:, 1:] + tiny["strands"][:, :-1]).reshape(-1, 3), atol=1e-6)
    seq = procedural_sequence(ProceduralMotion("still"), 1, 12.0, n_expr=N_EXPR, n_shape=N_SHAPE)
    frame = AvatarAnimator(av, seq, None).frame(0, camera([0.35, 0.3, 0.3]))
    assert frame.image.shape == (32, 32, 3) and np.isfinite(frame.image).all()
    ablation = load_avatar(tiny["root"] / "ablation").require("head", "hair")
    assert not np.array_equal(ablation.hair.sh, av.hair.sh)


def test06_scene_keys_and_ablation_one_define_away(tiny):
    from physhead_mi.optim.config import FitSceneError, load_fit_scene

    cfg = load_fit_scene(SCENE, capture="c", avatar="a")
    assert (cfg.stage, cfg.loss.mask, cfg.loss.l1, cfg.loss.dssim) == ("hair", "hair_mask_path", 0.8, 0.2)
    m = cfg.model
    assert (m.consistency, m.consistency_k, m.consistency_colour, m.frame) == (1.0, 8, "sh", "rmf")
    assert load_fit_scene(SCENE, capture="c", avatar="a", consistency="0").model.consistency == 0
    assert load_fit_scene(SCENE, capture="c", avatar="a", long_axis="1.0").model.long_axis_factor == 1.0
    with pytest.raises(FitSceneError, match="consistency_colour.*choose one of"):
        load_fit_scene(SCENE, capture="c", avatar="a", consistency_colour="mean")
