"""Evaluation metrics (physhead_mi.eval): PSNR / SSIM against scikit-image, ꟻLIP against
flip-evaluator, the strand error on analytic cases, the eval scene's rows."""

import math

import numpy as np
import pytest

from physhead_mi.eval import metrics as M
from physhead_mi.eval.strands import StrandErrorInputError, sequence_error, strand_error


def _images(seed=0, shape=(32, 32, 3)):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.1, 0.9, shape)
    b = np.clip(a + rng.normal(scale=0.05, size=shape), 0, 1)
    return a, b


def test01_psnr_ssim_match_scikit_image_and_an_analytic_offset():
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    a, b = _images()
    assert M.psnr(a, b) == pytest.approx(peak_signal_noise_ratio(b, a, data_range=1.0), abs=1e-12)
    ref = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                data_range=1.0, channel_axis=-1)
    assert M.ssim(a, b) == pytest.approx(ref, abs=1e-12)
    # an offset of 0.1 inside a mask and garbage outside: masked PSNR is exactly 20 dB
    c = np.full((16, 16, 3), 0.5)
    d = c + 0.1
    mask = np.zeros((16, 16))
    mask[4:12, 4:12] = 1.0
    d[mask == 0] = 0.0
    assert M.psnr(d, c, mask=mask) == pytest.approx(20.0, abs=1e-9)
    assert M.psnr(d, c) < 10.0


@pytest.mark.skipif(not M.flip_available(), reason="flip-evaluator (extra 'flip') not installed")
def test02_flip_matches_flip_evaluator_and_masks_its_map():
    import flip_evaluator

    a, b = _images(1)
    emap, mean, _ = flip_evaluator.evaluate(b.astype(np.float32), a.astype(np.float32), "LDR",
                                            applyMagma=False)
    assert M.flip(a, b) == pytest.approx(float(mean), abs=1e-7)
    assert M.flip(a, a) == pytest.approx(0.0, abs=1e-7)
    mask = np.zeros(a.shape[:2])
    mask[:, :8] = 1.0
    emap = np.asarray(emap, np.float64).reshape(a.shape[:2])
    assert M.flip(a, b, mask=mask) == pytest.approx(emap[:, :8].mean(), rel=1e-9)
    assert M.flip(a, b, mask=mask) != pytest.approx(emap.mean(), rel=1e-3)


def test03_lpips_is_reported_not_downloaded():
    s = M.lpips_status()
    assert s == "available" or s.startswith("not computed")


def _strands(m=6, n=5, seed=0):
    return np.random.default_rng(seed).normal(scale=0.05, size=(m, n, 3))


def test04_strand_error_zero_on_itself_and_exact_for_a_known_offset():
    gt = _strands()
    e = strand_error(gt, gt)
    assert e == {"mean_mm": 0.0, "p95_mm": 0.0, "max_mm": 0.0}
    moved = gt + np.array([3e-3, 4e-3, 0.0])       # 5 mm everywhere
    e = strand_error(moved, gt)
    for k in ("mean_mm", "p95_mm", "max_mm"):
        assert e[k] == pytest.approx(5.0, abs=1e-9)
    half = gt.copy()
    half[:3, 1:] += np.array([0.0, 2e-3, 0.0])      # half the strands 2 mm off, roots left out
    e = strand_error(half, gt)
    assert e["mean_mm"] == pytest.approx(1.0, abs=1e-9) and e["max_mm"] == pytest.approx(2.0, abs=1e-9)
    assert e["p95_mm"] == pytest.approx(2.0, abs=1e-9)
    assert strand_error(half, gt, skip_roots=False)["mean_mm"] == pytest.approx(0.8, abs=1e-9)
    seq = sequence_error([gt, moved], [gt, gt])
    assert seq["mean_mm"] == pytest.approx(2.5, abs=1e-9) and len(seq["frames"]) == 2
    with pytest.raises(StrandErrorInputError):
        strand_error(gt[:, :3], gt)
    bad = gt.copy()
    bad[0, 0, 0] = math.nan
    with pytest.raises(StrandErrorInputError):
        strand_error(bad, gt)


def test05_eval_scene_rows_differ_from_full_by_one_key(repo_root):
    from physhead_mi.eval.config import EvalSceneError, RowConfig, load_eval_scene

    cfg = load_eval_scene(repo_root / "scenes/eval/default.xml", capture="CAP", avatar="AV")
    rows = {r.name: r for r in cfg.row_list}
    assert list(rows) == ["full", "no_consistency", "oracle_bald", "no_layering", "single_layer"]
    full = rows["full"]
    assert full.avatar == "AV" and full.bald == "texture" and full.hair and full.consistency == 1.0
    base = RowConfig()
    changed = {n: {k for k in ("bald", "hair", "consistency") if getattr(r, k) != getattr(base, k)}
               for n, r in rows.items()}
    assert changed == {"full": set(), "no_consistency": {"consistency"}, "oracle_bald": {"bald"},
                       "no_layering": {"bald"}, "single_layer": {"bald", "hair"}}
    picked = load_eval_scene(repo_root / "scenes/eval/default.xml", rows="full, single_layer")
    assert [r.name for r in picked.selected_rows()] == ["full", "single_layer"]
    with pytest.raises(EvalSceneError, match="unknown row"):
        load_eval_scene(repo_root / "scenes/eval/default.xml", rows="nope").selected_rows()
