"""Rows: make (or take) one avatar per row, render it where the ground truth is, score it.

A row's work is independent of the others' except for ``head_from`` (it copies a finished row's
head layer): :func:`run_rows` runs them one after another, or as Ray tasks on an existing cluster
(``ray_address``; the optional extra ``cluster``). A row that fails is recorded as failed — with
its error — and the others go on.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from .config import EvalConfig, RowConfig

SCENES = Path(__file__).resolve().parents[2] / "scenes"
HAIR_MASK_MIN = 4.0       # pixels of hair coverage below which an image has no hair-mask score


class RowError(PhysheadError):
    """A row that could not be made or scored (the message says which and why)."""


# ---------------------------------------------------------------- making the avatar

def _cli(args: list, log: Path) -> None:
    """One ``physhead-mi`` command in a child process (the stages import ``eval.metrics``; the
    evaluation runs them as commands rather than importing them back)."""
    with open(log, "a") as fh:
        fh.write("$ physhead-mi " + " ".join(map(str, args)) + "\n")
        fh.flush()
        import mitsuba as mi

        variant = ["--variant", mi.variant()] if mi.variant() else []
        proc = subprocess.run([sys.executable, "-m", "physhead_mi.cli", *variant, *map(str, args)],
                              stdout=fh, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        lines = log.read_text().strip().splitlines()
        raise RowError(f"`physhead-mi {args[0]} {args[1]}` exited with {proc.returncode}: "
                       f"{lines[-1] if lines else '(no output)'} (log: {log})")


def _defines(d: dict) -> list:
    return [x for k, v in d.items() for x in ("-D", f"{k}={v}")]


def _fit(scene: str, out: Path, defines: dict) -> None:
    _cli(["fit", SCENES / "fit" / scene, *_defines(defines), "--out", out, "--overwrite", "--quiet"],
         out.parent / "stages.log")


def run_bald_stage(cfg: EvalConfig, out: Path) -> Path:
    """The bald stage (texture remover) on the capture, into ``out`` (skipped when done)."""
    from ..io.output import read_manifest

    if out.is_dir() and read_manifest(out, require=False) is not None:
        return out
    _cli(["bald", SCENES / "bald" / "default.xml",
          *_defines({"capture": cfg.capture, "iterations": cfg.bald_iterations, "res": cfg.res,
                     "texres": cfg.bald_texres}), "--out", out, "--overwrite"],
         out.parent / "bald.log")
    return out


def make_avatar(row: RowConfig, cfg: EvalConfig, work: Path, done: dict) -> tuple[Path, dict]:
    """The row's avatar folder and what making it cost (``{"stages": {name: seconds}}``)."""
    from ..avatar.folder import load_avatar

    if row.avatar:
        load_avatar(row.avatar).require(*(("head", "hair") if row.hair else ("head",)))
        return Path(row.avatar), {"stages": {}, "given": True}
    av, stages, capture = work / "avatar", {}, cfg.capture
    if av.exists():
        shutil.rmtree(av)
    common = {"res": cfg.res}
    t = time.perf_counter()
    if row.head_from:
        src = done.get(row.head_from)
        if src is None:
            raise RowError(f"row {row.name}: head_from={row.head_from!r} did not produce an avatar")
        av.mkdir(parents=True)
        shutil.copytree(Path(src) / "head", av / "head")
        info = json.loads((Path(src) / "avatar.json").read_text())
        info["layers"] = {k: v for k, v in info.get("layers", {}).items() if k == "head"}
        (av / "avatar.json").write_text(json.dumps(info, indent=2))
        stages["head (copied)"] = time.perf_counter() - t
    else:
        if row.bald == "oracle":
            bald = "oracle"
        elif row.bald == "hairy":
            from .hairy import hairy_targets

            cap_view, bald_dir = hairy_targets(capture, work.parent / "_hairy")
            capture, bald = str(cap_view), str(bald_dir)
        else:
            bald = cfg.bald or str(run_bald_stage(cfg, work.parent / "_bald"))
            stages["bald"] = time.perf_counter() - t
        t = time.perf_counter()
        _fit("head.xml", av, dict(common, capture=capture, bald=bald, iterations=cfg.head_iterations))
        stages["head"] = time.perf_counter() - t
    if row.hair:
        t = time.perf_counter()
        _fit("hair.xml", av, dict(common, capture=cfg.capture, avatar=str(av),
                                  iterations=cfg.hair_iterations, consistency=row.consistency,
                                  consistency_start=min(cfg.consistency_start, cfg.hair_iterations // 2)))
        stages["hair"] = time.perf_counter() - t
    return av, {"stages": stages, "given": False}


# ---------------------------------------------------------------- scoring

def _srgb(linear: np.ndarray) -> np.ndarray:
    from ..io.video import to_uint8_srgb

    return to_uint8_srgb(linear).astype(np.float64) / 255.0


def _linear(srgb: np.ndarray) -> np.ndarray:
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)


def composite(pred_linear, gt_srgb, fg) -> np.ndarray:
    """The render (premultiplied over black) over the ground truth's background, outside the
    ground truth's foreground coverage ``fg``; sRGB ``[H, W, 3]`` in [0, 1]."""
    bg = _linear(gt_srgb) * (1.0 - fg[..., None])
    return _srgb(np.asarray(pred_linear, np.float64) + bg)


def score_image(pred_srgb, gt_srgb, hair_mask) -> dict:
    """PSNR / SSIM (/ ꟻLIP when installed) of the full image, PSNR / SSIM in the hair mask."""
    from . import metrics as M

    s = {"psnr": M.psnr(pred_srgb, gt_srgb), "ssim": M.ssim(pred_srgb, gt_srgb)}
    if M.flip_available():
        s["flip"] = M.flip(pred_srgb, gt_srgb)
    if hair_mask is not None and float(hair_mask.sum()) >= HAIR_MASK_MIN:
        s["psnr_hair"] = M.psnr(pred_srgb, gt_srgb, mask=hair_mask)
        s["ssim_hair"] = M.ssim(pred_srgb, gt_srgb, mask=hair_mask)
    return s


def mean_scores(per_image: list[dict]) -> dict:
    keys = sorted({k for s in per_image for k in s if k not in ("timestep", "camera")})
    return {k: float(np.mean([s[k] for s in per_image if k in s])) for k in keys
            if any(k in s for s in per_image)} | {"images": len(per_image)}


def _pick(records: list, max_views: int) -> list:
    if not max_views or len(records) <= max_views:
        return list(records)
    idx = np.linspace(0, len(records) - 1, max_views).round().astype(int)
    return [records[i] for i in sorted(set(idx))]


def evaluation_sets(cfg: EvalConfig) -> list[dict]:
    """``[{key, folder, fps, records, motion}]``: novel view (val), self-reenactment (test), and
    every held-out motion (``motions/<name>``, its test split)."""
    from ..data.dataset import read_capture

    cap_dir = Path(cfg.capture)
    cap = read_capture(cap_dir)
    fps = float((cap.manifest.get("config") or {}).get("motion", {}).get("fps", 24.0))
    sets = []
    for key, split in (("novel_view", "val"), ("self_reenactment", "test")):
        recs = _pick(cap.frames(split), cfg.max_views)
        if recs:
            sets.append({"key": key, "folder": cap_dir, "fps": fps, "records": recs, "motion": None})
    want = [m.strip() for m in cfg.motions.split(",") if m.strip()]
    for name in sorted((cap.manifest.get("heldout_motions") or {})):
        if want and name not in want:
            continue
        mcap = read_capture(cap_dir / "motions" / name)
        recs = mcap.frames("test")
        # the frames of one camera (the val camera where there is one): metric vs frame
        cams = sorted({r.camera_index for r in recs})
        cam = cams[-1]
        sets.append({"key": f"novel_motion/{name}", "folder": cap_dir / "motions" / name,
                     "fps": float(mcap.manifest["fps"]), "motion": name,
                     "records": [r for r in recs if r.camera_index == cam]})
    return sets


def _sim_scene(capture_cfg, motion):
    if capture_cfg is None or not capture_cfg.has_simulation:
        return None
    from ..data.synthetic import heldout_sim_scene

    return heldout_sim_scene(capture_cfg, motion or "")


def score_avatar(avatar_dir, cfg: EvalConfig, sets: list[dict], images_dir: Path) -> dict:
    """Per set: mean scores, per-image scores, seconds; writes each set's first and middle
    prediction to ``images_dir`` (PNG, for the grids and the video)."""
    from ..avatar.folder import load_avatar
    from ..io.images import write_image
    from .animation import capture_config
    from .render import render_records

    avatar = load_avatar(avatar_dir)
    try:
        ccfg = capture_config(cfg.capture)
    except PhysheadError:
        ccfg = None
    out = {}
    for s in sets:
        preds, seconds = render_records(avatar, Path(s["folder"]) / "flame_param", s["fps"], s["records"],
                                        _sim_scene(ccfg, s["motion"]), guides=cfg.render_guides,
                                        spp=cfg.spp, seed=cfg.seed)
        per = []
        folder = images_dir / s["key"].replace("/", "_")
        folder.mkdir(parents=True, exist_ok=True)
        for rec in s["records"]:
            gt = rec.load_image(linear=False).astype(np.float64)
            fg = rec.load_mask("fg_mask_path").astype(np.float64)
            hair = rec.load_mask("hair_mask_path").astype(np.float64) if rec.hair_mask_path else None
            pred = composite(preds[(rec.timestep_index, rec.camera_index)], gt, fg)
            per.append({"timestep": rec.timestep_index, "camera": rec.camera_index,
                        **score_image(pred, gt, hair)})
            write_image(folder / f"{rec.timestep_index:05d}_{rec.camera_index:02d}.png", _linear(pred))
        out[s["key"]] = {"mean": mean_scores(per), "images": per, "seconds": seconds}
    return out


# ---------------------------------------------------------------- running rows

def run_row(row: RowConfig, cfg: EvalConfig, out: Path, done: dict, sets: list[dict]) -> dict:
    """One row: ``{"name", "label", "status": "ok"|"failed", "avatar", "cost", "metrics" | "error"}``."""
    work = Path(out) / "rows" / row.name
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    entry = {"name": row.name, "label": row.label or row.name, "recipe": {
        "bald": row.bald, "hair": row.hair, "consistency": row.consistency,
        "head_from": row.head_from, "avatar": row.avatar}}
    try:
        av, made = make_avatar(row, cfg, work, done)
        t1 = time.perf_counter()
        entry["metrics"] = score_avatar(av, cfg, sets, work / "images")
        t2 = time.perf_counter()
        entry.update(status="ok", avatar=str(av), cost={
            "minutes": (t2 - t0) / 60, "fit_minutes": (t1 - t0) / 60, "eval_minutes": (t2 - t1) / 60,
            "stages_s": made["stages"], "given_avatar": made["given"]})
    except Exception as e:  # a failed row is reported, the others go on
        entry.update(status="failed", error=f"{type(e).__name__}: {e}",
                     traceback=traceback.format_exc(limit=4),
                     cost={"minutes": (time.perf_counter() - t0) / 60})
    return entry


def job_config(cfg) -> dict:
    return dataclasses.asdict(cfg)


def config_from_job(d: dict):
    from .config import EvalConfig, RowConfig

    d = dict(d)
    rows = [RowConfig(**r) for r in d.pop("row_list")]
    return EvalConfig(**d, row_list=rows)


def run_in_subprocess(row, cfg, out: Path, done: dict, variant: str) -> dict:
    """Run :func:`physhead_mi.eval.rows.run_row` for ``row`` in a child interpreter."""
    work = Path(out) / "rows" / row.name
    work.mkdir(parents=True, exist_ok=True)
    job, result = work / "job.json", work / "result.json"
    result.unlink(missing_ok=True)
    job.write_text(json.dumps({"config": job_config(cfg), "row": dataclasses.asdict(row),
                               "out": str(out), "done": done, "variant": variant}))
    t0 = time.perf_counter()
    with open(work / "log.txt", "w") as log:
        proc = subprocess.run([sys.executable, "-m", "physhead_mi.eval.rowjob", str(job), str(result)],
                              stdout=log, stderr=subprocess.STDOUT)
    if result.is_file():
        return json.loads(result.read_text())
    tail = (work / "log.txt").read_text()[-600:]
    return {"name": row.name, "label": row.label or row.name, "status": "failed",
            "error": f"the row's process exited with code {proc.returncode} and no result; "
                     f"end of its log: {tail.strip().splitlines()[-1] if tail.strip() else '(empty)'}",
            "cost": {"minutes": (time.perf_counter() - t0) / 60}}


def _ray_row(row, cfg, out, done, variant):
    return run_in_subprocess(row, cfg, out, done, variant)


def run_rows(cfg: EvalConfig, out, sets: list[dict], ray_address: str | None = None,
             progress=print) -> list[dict]:
    """Every selected row, in the scene's order, each in its own process
    (:mod:`physhead_mi.eval.rowjob`), or as Ray tasks at ``ray_address``."""
    import mitsuba as mi

    rows = cfg.selected_rows()
    done: dict = {}
    if ray_address is None:
        results = []
        for row in rows:
            progress(f"evaluate: row {row.name} ...")
            r = run_in_subprocess(row, cfg, Path(out), dict(done), mi.variant())
            if r["status"] == "ok":
                done[row.name] = r["avatar"]
            progress(f"evaluate: row {row.name} {r['status']} ({r['cost']['minutes']:.1f} min)"
                     + (f": {r['error']}" if r["status"] == "failed" else ""))
            results.append(r)
        return results
    try:
        import ray
    except ImportError:
        raise RowError("--ray needs Ray: pip install 'physhead-mi[cluster]'") from None

    ray.init(address=ray_address, ignore_reinit_error=True)
    task = ray.remote(_ray_row)
    by_name = {}
    # rows that copy another's head layer wait for it: two waves
    for wave in ([r for r in rows if not r.head_from], [r for r in rows if r.head_from]):
        refs = [(r, task.remote(r, cfg, Path(out), dict(done), mi.variant())) for r in wave]
        for r, ref in refs:
            res = ray.get(ref)
            by_name[r.name] = res
            if res["status"] == "ok":
                done[r.name] = res["avatar"]
    return [by_name[r.name] for r in rows]
