"""The bald stage end to end: remover on the fit views -> (view selection) -> shared texture ->
proxy render + Poisson blend for every frame and camera -> metrics against the ground truth.

:func:`run_bald` writes into a folder (the command wraps it in an ``OutputDir``):
``bald/TTTTT_CC.png`` (every frame and camera, the capture's names), ``texture.png`` /
``texture.exr``, ``views.json``, ``metrics.json``, and ``hair_masks/`` when a ``masks`` command
made them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .config import BaldConfig, BaldError
from .poisson import poisson_blend
from .proxy import build_proxy, coverage, render
from .removers import ViewInput, dilate, linear_to_srgb, make_remover
from .texture import FitView, fit, view_sums


def _name(rec) -> str:
    return f"{rec.timestep_index:05d}_{rec.camera_index:02d}"


def hair_mask_file(cfg: BaldConfig, rec, out: Path, where: str) -> str:
    """The frame's hair mask file: the capture's, else made by the ``masks`` command."""
    if rec.hair_mask_path is not None:
        return str(rec.hair_mask_path)
    if cfg.masks is None:
        raise BaldError(f"{where}: the capture has no 'hair_mask_path' (frame {_name(rec)}); the "
                        f"bald stage needs hair masks: add a <masks type=\"command\"> element "
                        f"(a segmentation program writing {{output}}) to the bald scene")
    import cv2

    from .command import run_on_view

    path = out / "hair_masks" / where / f"{_name(rec)}.png"   # where: "" or "static/"
    if not path.is_file():
        inputs = {"image": str(rec.image_path)}
        if rec.fg_mask_path is not None:
            inputs["fg_mask"] = str(rec.fg_mask_path)
        m = run_on_view(cfg.masks, _name(rec), inputs, (rec.camera.width, rec.camera.height), "masks")
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), m)
    return str(path)


def _view_input(cfg, rec, out, where) -> ViewInput:
    from ..data.dataset import read_mask

    hf = hair_mask_file(cfg, rec, out, where)
    fg = rec.load_mask("fg_mask_path") if rec.fg_mask_path is not None else None
    if fg is None:
        raise BaldError(f"{where}: frame {_name(rec)} has no 'fg_mask_path'")
    return ViewInput(f"{where}{_name(rec)}", rec, rec.load_image(), read_mask(hf), fg, hf)


def _resize(cam, img, weight, res):
    import cv2

    if not res or res == cam.width:
        return cam, img, weight
    h = round(cam.height * res / cam.width)
    return (cam.scaled(res, h), cv2.resize(img, (res, h), interpolation=cv2.INTER_AREA),
            cv2.resize(weight, (res, h), interpolation=cv2.INTER_AREA))


def _erode(m, px):
    import cv2

    if px <= 0:
        return m
    return cv2.erode(m.astype(np.float32), np.ones((2 * px + 1, 2 * px + 1), np.uint8))


def _model(cfg: BaldConfig, cap) -> str:
    if cfg.model:
        return cfg.model
    head = ((cap.manifest or {}).get("config") or {}).get("head") or {}
    return head.get("filename") or "bundled"


def _background_colour(cap):
    cfg = ((cap.manifest or {}).get("config") or {}).get("render") or {}
    return 0.0 if cfg.get("background") == "black" else None


def fit_views(cfg: BaldConfig, cap, out: Path, remover, proxy, log):
    """The views the texture is fitted on, through the remover: ``(names, FitView list)``."""
    recs = []
    if cfg.texture.static_views and cap.static is not None:
        recs += [("static/", r, cap.static) for r in cap.static.frames("train")]
    if cfg.texture.first_frame and cap.timestep_indices:
        t0 = cap.timestep_indices[0]
        recs += [("", r, cap) for r in cap.frames("train") if r.timestep_index == t0]
    if not recs:
        raise BaldError(f"{cap.root}: no views to fit the texture on (no static capture and no "
                        f"training view of the first timestep)")
    views = []
    for where, rec, c in recs:
        v = _view_input(cfg, rec, out, where)
        removed = remover.remove(v)
        flame = c.flame_params(rec.timestep_index)
        proxy.pose(flame)
        cov = coverage(proxy, rec.camera, cfg.blend.mask_samples)
        weight = removed.known * (_erode(cov, cfg.texture.erode) >= 0.999)
        cam, img, wt = _resize(rec.camera, removed.image, weight.astype(np.float32), cfg.texture.res)
        views.append(FitView(v.name, cam, img, wt, flame, f"{where}{rec.timestep_index}"))
    log(f"bald: {len(views)} fit views ({remover.name} remover)")
    return views


def blend_frame(cfg: BaldConfig, proxy, rec, flame, hair, fg, image, bg_black) -> np.ndarray:
    """Proxy render at the frame's pose, Poisson-blended into the hair region (linear RGB)."""
    key = (str(rec.flame_param_path), rec.timestep_index)
    if proxy.pose_key != key:  # the cameras of one timestep share the pose (and the BVH)
        proxy.pose(flame)
        proxy.pose_key = key
    cam = rec.camera
    prox = render(proxy, cam, cfg.blend.spp, seed=rec.timestep_index * 1000 + rec.camera_index)
    cov = coverage(proxy, cam, cfg.blend.mask_samples)[..., None]
    region = dilate(hair, cfg.blend.dilate)
    if not region.any():
        return image
    if bg_black is not None:
        bg = np.zeros_like(image)
    else:  # what lies behind the head and hair: the background around them, inpainted inwards
        bg = background_fill(image, dilate(np.maximum(fg, cov[..., 0]), 1))
    guide = prox + (1.0 - cov) * bg
    return np.clip(poisson_blend(image, guide, region), 0.0, None)


def background_fill(image: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """The background behind ``covered [H, W]`` bool: the harmonic (membrane) fill of the pixels
    around it (a Poisson solve with zero guide gradients); outside ``covered`` the image itself."""
    return poisson_blend(image, np.zeros_like(image), covered)


def _srgb8(x):
    return np.round(linear_to_srgb(x) * 255).astype(np.uint8)


def evaluate(frames: list) -> dict:
    """``psnr_hidden`` / ``psnr_full`` pooled over frames (8-bit sRGB in [0, 1]), SSIM mean."""
    from skimage.metrics import structural_similarity

    eh = wh = ef = nf = 0.0
    per, ss = [], []
    for name, out8, gt8, hidden in frames:
        a, b = out8.astype(np.float64) / 255, gt8.astype(np.float64) / 255
        err = ((a - b) ** 2).mean(-1)
        s = float(structural_similarity(a, b, channel_axis=2, data_range=1.0))
        e_h, w_h = float((err * hidden).sum()), float(hidden.sum())
        eh, wh, ef, nf = eh + e_h, wh + w_h, ef + float(err.sum()), nf + err.size
        ss.append(s)
        per.append({"frame": name, "psnr_hidden": _db(e_h / w_h) if w_h > 0 else None,
                    "hidden_pixels": round(w_h, 2), "psnr_full": _db(err.mean()), "ssim_full": s})
    return {"psnr_hidden": _db(eh / wh) if wh > 0 else None, "psnr_full": _db(ef / max(nf, 1)),
            "ssim_full": float(np.mean(ss)) if ss else None, "per_frame": per}


def _db(m: float):
    return None if m is None else (float("inf") if m <= 0 else round(float(10 * np.log10(1 / m)), 3))


def run_bald(cfg: BaldConfig, out, log=print) -> dict:
    """Run the stage on ``cfg.capture`` and write the results into ``out``; returns metrics."""
    import cv2

    from ..data.dataset import CaptureError, read_capture, read_mask
    from ..io.images import write_image
    from .selection import select_views
    from .uvfill import fill_unseen, seam_pairs

    t_start = time.perf_counter()
    out = Path(out)
    if not cfg.capture:
        raise BaldError("no capture: pass -D capture=DIR (or <string name=\"capture\">)")
    try:
        cap = read_capture(cfg.capture)
    except CaptureError as e:
        raise BaldError(str(e)) from None
    remover = make_remover(cfg)
    first = cap.frames()[0]
    flame0 = cap.flame_params(first.timestep_index)
    n_shape = int(np.size(flame0.get("shape", np.zeros(0)))) or -1
    n_expr = int(np.size(flame0.get("expr", np.zeros(0)))) or -1
    R = cfg.texture.resolution
    proxy = build_proxy(R, model=_model(cfg, cap), n_shape=n_shape, n_expr=n_expr,
                        flame_file=str(first.flame_param_path))
    model = proxy.scene.shapes()[0].model
    pairs = seam_pairs(np.asarray(model.f), np.asarray(model.f_uv),
                       np.stack([model.uv[:, 0], 1.0 - model.uv[:, 1]], 1), R)

    def fill(T, seen):
        return fill_unseen(T, seen, pairs)

    views = fit_views(cfg, cap, out, remover, proxy, log)
    selection = [{"view": v.name, "kept": True, "score": None, "z": None,
                  "reason": "texture remover: the views are not edited, only their skin pixels "
                            "are fitted"} for v in views]
    if remover.edits_views:
        sums = [view_sums(proxy, v, R) for v in views]
        selection = select_views([v.name for v in views], sums, cfg.selection.threshold,
                                 cfg.selection.min_views)
        kept = {s["view"] for s in selection if s["kept"]}
        for s in selection:
            log(f"bald: view {s['view']}: {'kept' if s['kept'] else 'dropped'} ({s['reason']})")
        views = [v for v in views if v.name in kept]
    t_fit = time.perf_counter()
    result = fit(proxy, views, cfg.texture, fill, log)
    log(f"bald: texture {R}² fitted in {result.seconds:.1f} s ({cfg.texture.method}, "
        f"{cfg.texture.iterations} iterations), {result.seen.mean():.1%} of texels seen")
    proxy.set_texture(result.texture)
    t_blend = time.perf_counter()
    bg_black = _background_colour(cap)
    scored, where_missing = [], []
    proxy.pose_key = None
    for rec in sorted(cap.frames(), key=lambda r: (r.timestep_index, r.camera_index)):
        name = _name(rec)
        hf = hair_mask_file(cfg, rec, out, "")
        image = rec.load_image()
        hair = read_mask(hf)
        fg = rec.load_mask("fg_mask_path")
        bald = blend_frame(cfg, proxy, rec, cap.flame_params(rec.timestep_index), hair, fg, image,
                           bg_black)
        out8 = _srgb8(bald)
        region = dilate(hair, cfg.blend.dilate)
        orig8 = cv2.cvtColor(cv2.imread(str(rec.image_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        out8[~region] = orig8[~region]  # hair-free pixels: the input's own bytes
        path = out / "bald" / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(out8, cv2.COLOR_RGB2BGR))
        if rec.bald_file_path is not None:
            gt8 = cv2.cvtColor(cv2.imread(str(rec.bald_file_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            if rec.bald_fg_mask_path is not None:
                bfg = read_mask(rec.bald_fg_mask_path)
            else:
                bfg = coverage(proxy, rec.camera, cfg.blend.mask_samples)
                where_missing.append(name)
            scored.append((f"{rec.split}/{name}", out8, gt8, bfg * hair))
    scored.sort(key=lambda f: f[0])
    metrics = {"provider": remover.name}
    metrics.update(evaluate(scored) if scored else {"psnr_hidden": None, "psnr_full": None,
                                                    "ssim_full": None, "per_frame": []})
    metrics["seconds"] = {"fit": round(result.seconds, 2), "blend": round(time.perf_counter() - t_blend, 2),
                          "views": round(t_fit - t_start, 2), "total": round(time.perf_counter() - t_start, 2)}
    metrics["texture"] = {"resolution": R, "method": cfg.texture.method,
                          "iterations": cfg.texture.iterations, "seen_fraction": float(result.seen.mean())}
    if not scored:
        metrics["note"] = "the capture has no ground-truth bald frames ('bald_file_path'): no metrics"
    if where_missing:
        metrics["note"] = ("no 'bald_fg_mask_path' in the capture: the hidden region uses the proxy's "
                           "coverage instead of the bald render's fg mask")
    write_image(out / "texture.exr", result.texture)
    write_image(out / "texture.png", result.texture)
    (out / "views.json").write_text(json.dumps({"remover": remover.name, "views": selection,
                                                "threshold": cfg.selection.threshold}, indent=2))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
