"""The report prints metrics.json's numbers, failed rows included (no rendering: fast)."""

import json

import pytest

from physhead_mi.eval.report import DIGITS, PAPER, fmt, write_report_md

COLS = ("psnr", "ssim", "flip", "psnr_hair", "ssim_hair")


def _metrics():
    ok = lambda base: {"mean": {"psnr": base + 0.123456, "ssim": 0.912345, "flip": 0.0871234,
                                "psnr_hair": base - 3.3333, "ssim_hair": 0.71111, "images": 2},
                       "images": [], "seconds": 1.0}
    return {"capture": "CAP", "machine": "CPU", "variant": "llvm_ad_rgb", "minutes": 1.5,
            "lpips": "not computed: the lpips package is not installed", "flip": True,
            "noise_floor": {"heldout": {"spp": 256, "noise_floor_db": 41.234}},
            "sets": {"novel_view": {}, "novel_motion/wind_gust": {}},
            "rows": [{"name": "full", "label": "full", "status": "ok",
                      "metrics": {"novel_view": ok(31.0), "novel_motion/wind_gust": ok(27.0)},
                      "cost": {"minutes": 2.5, "fit_minutes": 2.0, "eval_minutes": 0.5}},
                     {"name": "single_layer", "label": "single layer", "status": "failed",
                      "error": "AvatarError: AV: not an avatar folder", "cost": {"minutes": 0.01}},
                     {"name": "no_consistency", "label": "w/o consistency", "status": "ok",
                      "metrics": {"novel_view": ok(29.0)}, "cost": {"minutes": 1.0}}],
            "animation": {"rows": [{"motion": "wind_gust", "guides": "300", "substeps": 16,
                                    "iterations": 8, "mean_mm": 1.23456, "p95_mm": 4.5678,
                                    "max_mm": 9.87, "ms_per_frame": 12.34}]},
            "files": {"report": "report.md"}}


def test01_report_numbers_equal_metrics_and_failed_rows_stay(tmp_path):
    m = json.loads(json.dumps(_metrics()))      # what metrics.json holds
    text = write_report_md(m, tmp_path / "report.md").read_text()
    for key in m["sets"]:
        section = text.split(f"[`{key}`]", 1)[1].split("\n## ", 1)[0]
        for row in m["rows"]:
            line = next(ln for ln in section.splitlines() if ln.startswith(f"| {row['label']} |"))
            cells = [c.strip() for c in line.strip("|").split("|")]
            if row["status"] != "ok":
                assert cells[1].startswith("failed: AvatarError")
                continue
            mean = row["metrics"].get(key, {}).get("mean", {})
            assert cells[1:6] == [fmt(mean.get(c), DIGITS[c]) for c in COLS]
    # the paper's numbers beside ours, in the novel-view table only
    nv = text.split("[`novel_view`]", 1)[1].split("\n## ", 1)[0]
    assert "PhysHead: 30.28 / 0.946 / 0.061" in nv and "PhysHead w/o consistency: 28.24 / 0.893 / 0.078" in nv
    assert "30.28" not in text.split("[`novel_motion/wind_gust`]", 1)[1].split("\n## ", 1)[0]
    assert "| wind_gust | 300 | 16 × 8 | 1.235 | 4.568 | 9.870 | 12.3 |" in text
    assert "41.23 dB" in text and "lpips package is not installed" in text
    assert "below 40 dB" not in text
    m["noise_floor"]["heldout"]["noise_floor_db"] = 29.6
    assert "below 40 dB" in write_report_md(m, tmp_path / "r2.md").read_text()
    assert "| single layer | failed | 0.01 |" in text
    assert PAPER["GaussianHaircut"] == (30.55, 0.915, 0.071)


def test02_fmt_missing_and_infinite():
    assert fmt(None, 2) == "—" and fmt(float("inf"), 2) == "inf" and fmt(1.23456, 3) == "1.235"
