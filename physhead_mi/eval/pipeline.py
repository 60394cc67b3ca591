"""``evaluate``: rows → animation error → ``metrics.json`` → report, plots, grids, video."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from .config import EvalConfig


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        try:
            return _json_safe(x.item())
        except (TypeError, ValueError):
            pass
    return x


def _relative(path: str, root: Path) -> str:
    p = Path(path).resolve()
    try:
        return str(p.relative_to(root.resolve()))
    except ValueError:
        return str(p)


def animation_section(cfg: EvalConfig, sets: list[dict], progress=print) -> dict:
    from .animation import animation_error, parse_settings

    settings = parse_settings(cfg.guides, cfg.sim)
    rows, errors = [], {}
    for s in sets:
        if not s["motion"]:
            continue
        progress(f"evaluate: animation error on {s['motion']} ({len(settings)} settings) ...")
        try:
            rows += animation_error(cfg.capture, s["motion"], settings)
        except Exception as e:   # reported, the rest of the evaluation stands
            errors[s["motion"]] = f"{type(e).__name__}: {e}"
    return {"rows": rows, "errors": errors,
            "settings": [{"guides": x.guides, "substeps": x.substeps, "iterations": x.iterations}
                         for x in settings]}


def evaluate(cfg: EvalConfig, out, *, ray_address: str | None = None, progress=print,
             scene: str = "", defines: dict | None = None) -> dict:
    """Run the evaluation into the folder ``out`` (already created; the command stages it)."""
    import mitsuba as mi

    from ..data.dataset import read_capture
    from ..machine import describe
    from . import report
    from .metrics import flip_available, lpips_status
    from .rows import evaluation_sets, run_rows

    out = Path(out)
    t0 = time.perf_counter()
    sets = evaluation_sets(cfg)
    rows = run_rows(cfg, out, sets, ray_address, progress)
    for r in rows:
        r["images_dir"] = str(Path("rows") / r["name"] / "images")
        if r.get("avatar"):
            r["avatar"] = _relative(r["avatar"], out)
    anim = animation_section(cfg, sets, progress)
    cap = read_capture(cfg.capture)
    metrics = {
        "format": "physhead-mi evaluation 1", "scene": scene, "defines": dict(defines or {}),
        "capture": str(cfg.capture), "machine": describe(), "variant": mi.variant(),
        "flip": flip_available(), "lpips": lpips_status(),
        "noise_floor": (cap.manifest.get("ground_truth") or {}).get("noise_floor"),
        # absolute: the report resolves its paths against the output folder (a relative
        # -D capture=out/demo/capture would point inside it)
        "sets": {s["key"]: {"gt_images": [str(Path(r.image_path).resolve()) for r in s["records"]],
                            "views": [[r.timestep_index, r.camera_index] for r in s["records"]],
                            "fps": s["fps"]} for s in sets},
        "rows": rows, "animation": anim, "paper": report.PAPER, "files": {}}
    files = {}
    if (p := report.plot_motion_metrics(metrics, out / "motion_metrics.png")) is not None:
        files["plot: metric vs frame (novel motion)"] = p.name
    if (p := report.plot_animation_error(metrics, out / "animation_error.png")) is not None:
        files["plot: error vs guides and vs cost"] = p.name
    motion_keys = [k for k in metrics["sets"] if k.startswith("novel_motion/")]
    for key in ["novel_view"] + motion_keys[:1]:
        if key in metrics["sets"]:
            n = len(metrics["sets"][key]["gt_images"])
            g = report.write_grid(metrics, key, out / f"grid_{key.replace('/', '_')}.png",
                                  index=n // 2 if key != "novel_view" else 0, root=out)
            if g is not None:
                files[f"grid: {key}"] = g.name
    video_key = motion_keys[0] if motion_keys else ("self_reenactment" if "self_reenactment" in metrics["sets"] else None)
    if video_key is not None:
        fps = min(metrics["sets"][video_key]["fps"], 24.0)
        v = report.write_side_by_side_video(metrics, video_key, out / "side_by_side.mp4", fps, root=out)
        if v is not None:
            files[f"video: {video_key}"] = v.name
    files["metrics"] = "metrics.json"
    files["report"] = "report.md"
    metrics["files"] = files
    metrics["minutes"] = (time.perf_counter() - t0) / 60
    metrics = _json_safe(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    report.write_report_md(metrics, out / "report.md")
    return metrics
