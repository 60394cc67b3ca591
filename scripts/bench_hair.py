"""Benchmark of the hair stage (issue 17) on a synthetic capture.

    python scripts/bench_hair.py --capture CAP [--quick] [--iterations 100 300] [--res 128]
                                 [--out DIR] [--only fits|steps]

Prints the CPU (``physhead_mi.machine.describe()``) and, on the capture's clean held-out frames:

- ``fits``: hair-mask / full (fg mask) val and test PSNR and SSIM, minutes, hidden-strand colour
  error, for: the default (k = 2e-4, ½L, consistency on), without consistency, the paper's long
  axis L, the paper's thickness 1e-4, the DC colour in the consistency term; and the default
  at each ``--iterations`` (iterations → PSNR and minutes);
- ``steps``: the training step time (render forward + backward of head + hair, 256², 1 spp)
  for 1k / 10k / 60k strands × 16 points (synthetic strands on the bundled head).

The head layer is a **stand-in** when the capture has no avatar (``--avatar``): one Gaussian per
FLAME triangle (opacity 0.99, flat on the skin), its DC colours fitted to the capture's bald frames of timestep 0
by the ``colors`` stage (``scenes/fit/colors.xml``) — not the head stage of issue 16, so the
full-image numbers measure this stand-in too. Timings are noisy on a shared machine: compare
rows of the same run only.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import physhead_mi  # noqa: E402


def standin_head(capture_dir: Path, avatar: Path, res: int, iterations: int) -> Path:
    """AVATAR/head: per-triangle Gaussians with DC colours fitted to the bald frames (t = 0)."""
    from physhead_mi.avatar.folder import update_avatar_json
    from physhead_mi.data.dataset import FrameRecord, read_capture, write_capture_index
    from physhead_mi.flame.lbs_reference import flame_vertices_numpy
    from physhead_mi.flame.model import load_flame
    from physhead_mi.flame.params import FlameParams
    from physhead_mi.gaussians.ply import write_gaussians_ply
    from physhead_mi.io.output import OutputDir
    from physhead_mi.avatar.head import HeadLayer
    from physhead_mi.optim.loop import fit_scene

    cap = read_capture(capture_dir)
    t0 = min(f.timestep_index for f in cap.frames("train"))
    model = load_flame(None)
    head = HeadLayer(model, sh_degree=0, opacity=0.99, color=(0.6, 0.45, 0.35))
    # flat on the skin (σ 0.1 k along the normal, 0.6 k in the plane): a round Gaussian of the
    # triangle's size reaches 3k ≈ 1 cm out of the skin and hides the hair near the scalp
    head.binding.log_scales = np.log(np.array([[0.6, 0.1, 0.6]]) * np.ones((len(model.f), 1)))
    work = avatar.parent / (avatar.name + "_headfit")
    shutil.rmtree(work, ignore_errors=True)
    frames = [f for f in cap.frames("train") if f.timestep_index == t0 and f.bald_file_path]
    recs = []
    for i, f in enumerate(frames):
        img, mask = work / "cap" / "images" / f"{i:02d}.png", work / "cap" / "fg_masks" / f"{i:02d}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        mask.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(f.bald_file_path, img)
        shutil.copy(f.bald_fg_mask_path or f.fg_mask_path, mask)
        recs.append(FrameRecord(split="train", index=i, camera=f.camera, timestep_index=0,
                                camera_index=f.camera_index, image_path=img, fg_mask_path=mask))
    write_capture_index(work / "cap", {"train": recs}, {"generator": "bench_hair stand-in head"})
    params = FlameParams.from_npz(cap.flame_param_path(t0))
    write_gaussians_ply(work / "head.ply", head.gaussians_numpy(flame_vertices_numpy(model, params)))
    fit_scene(REPO / "scenes" / "fit" / "colors.xml", work / "fit",
              defines={"capture": str(work / "cap"), "gaussians": str(work / "head.ply"),
                       "iterations": str(iterations), "res": str(res), "views": "2"}, progress=False)
    dc = np.load(work / "fit" / "colors.npz")["sh_dc"]
    head.binding.sh = np.asarray(head.binding.sh).copy()
    head.binding.sh[:, 0] = dc
    with OutputDir(avatar / "head", overwrite=True) as o:
        head.save(o.dir / "binding.npz")
    update_avatar_json(avatar, flame_model="bundled", n_shape=model.n_shape, n_expr=model.n_expr,
                       layer="head", entry={"stand_in": "per-triangle DC fitted to bald t0 by bench_hair"})
    return avatar


def run_fit(capture: Path, avatar: Path, out: Path, res: int, iterations: int, **defines) -> dict:
    from physhead_mi.optim.loop import fit_scene

    shutil.rmtree(out, ignore_errors=True)
    d = {"capture": str(capture), "avatar": str(avatar), "iterations": str(iterations),
         "res": str(res), "consistency_start": str(max(1, iterations // 3)),
         "sh_degree_every": str(max(1, iterations // 4)), **{k: str(v) for k, v in defines.items()}}
    t = time.perf_counter()
    r = fit_scene(REPO / "scenes" / "fit" / "hair.xml", out, defines=d, progress=False)
    minutes = (time.perf_counter() - t) / 60
    s = r.summary
    row = {"minutes": minutes, "iterations": iterations, "final_loss": r.final_loss,
           "hidden": s["hidden_strands"], "hidden_rms": s["hidden_strand_error"]["rms"],
           "defines": defines}
    for split, v in s["heldout"].items():
        for key in ("hair_mask", "full"):
            row[f"{split}_{key}_psnr"] = v[key]["psnr"]
            row[f"{split}_{key}_ssim"] = v[key]["ssim"]
    recs = [json.loads(ln) for ln in open(out / "hair" / "metrics.jsonl") if '"loss"' in ln]
    row["curve"] = [[x["step"], x["loss"], x.get("consistency", 0.0)] for x in recs]
    return row


def print_fits(rows: dict) -> None:
    cols = ["val_hair_mask_psnr", "val_full_psnr", "test_hair_mask_psnr", "test_full_psnr",
            "val_hair_mask_ssim", "val_full_ssim", "hidden_rms", "minutes"]
    print(f"{'row':28s} {'iters':>5s} " + " ".join(f"{c.replace('_psnr', '').replace('_ssim', '·ssim'):>14s}" for c in cols))
    for name, r in rows.items():
        print(f"{name:28s} {r['iterations']:5d} " + " ".join(f"{r.get(c, float('nan')):14.4g}" for c in cols))


def step_times(counts, res: int = 256, repeats: int = 3) -> list:
    """Render forward + backward (head stand-in + hair, 1 spp) per strand count."""
    import drjit as dr
    import mitsuba as mi

    from physhead_mi.data.cameras import Camera, look_at
    from physhead_mi.flame.model import load_flame
    from physhead_mi.flame.params import FlameParams
    from physhead_mi.gaussians.render import gaussian_layer, render_gaussians
    from physhead_mi.gaussians.splat import ShapeView
    from physhead_mi.gaussians.strands import owned_float, strand_ellipsoid_data
    from physhead_mi.gaussians.tiles import TileListCache
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.avatar.head import HeadLayer
    from physhead_mi.sim.colliders import groom_sdf

    model = load_flame(None)
    head = gaussian_layer(HeadLayer(model, opacity=0.99, sh_degree=0).gaussians(FlameParams()))
    cam = Camera(res / (2 * np.tan(np.radians(9.5))), res / (2 * np.tan(np.radians(9.5))), res / 2,
                 res / 2, res, res, look_at([0.6, 0.3, 0.8], [0, 0.02, 0]))
    out = []
    for m in counts:
        t = time.perf_counter()
        strands = generate_groom(model, GroomConfig(count=m, points=16, length=0.14), 0, sdf=groom_sdf(model))
        t_groom = time.perf_counter() - t
        n = m * 15
        data = strand_ellipsoid_data(owned_float(np.asarray(strands, np.float32).ravel()), m, 16, "rmf", 0.5, 2e-4)
        opac = dr.full(mi.Float, 1.0, n)
        sh = dr.full(mi.Float, -1.0, n * 3)
        dr.enable_grad(sh)
        dr.eval(data, opac, sh)
        times = []
        cache = TileListCache()      # the geometry is fixed in a hair fit: lists built once
        for i in range(repeats + 1):
            t = time.perf_counter()
            hair = ShapeView(None, n, data, opac, sh, 0, 3.0, False, True, 0.29)
            img = render_gaussians([head, hair], cam, spp=1, jitter=False, cache=cache).image
            loss = dr.mean(dr.abs(img - 0.3), axis=None)
            dr.backward(loss)
            g = dr.grad(sh)
            dr.eval(g)
            dr.sync_thread()
            times.append(time.perf_counter() - t)
            dr.clear_grad(sh)
        out.append({"strands": m, "gaussians": n, "first_s": times[0], "lists_built": cache.built,
                    "step_s": float(np.median(times[1:])), "groom_s": t_groom})
        print(f"{m:8d} strands {n:9d} Gaussians: first {times[0]:.2f} s, step {np.median(times[1:]):.2f} s "
              f"(median of {repeats})", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", help="synthetic capture folder (physhead-mi capture)")
    ap.add_argument("--avatar", default="", help="avatar folder with a head layer (default: stand-in)")
    ap.add_argument("--out", default="out/bench_hair")
    ap.add_argument("--res", type=int, default=0, help="fitting width (0: the capture's)")
    ap.add_argument("--iterations", type=int, nargs="+", default=[300])
    ap.add_argument("--quick", action="store_true", help="small: 60 iterations, 1k/10k strands")
    ap.add_argument("--only", choices=("fits", "steps"), default=None)
    ap.add_argument("--counts", type=int, nargs="+", default=[1000, 10000, 60000])
    ap.add_argument("--head-iterations", type=int, default=150)
    ap.add_argument("--variants", type=int, default=0, help="only the first N rows (0: all)")
    a = ap.parse_args(argv)
    physhead_mi.set_variant()
    from physhead_mi.machine import describe

    print(describe())
    print("(shared machine: timings vary with the other jobs; compare rows of one run)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"machine": describe()}
    if a.quick:
        a.iterations, a.counts = [60], [1000, 10000]
    if a.only in (None, "fits"):
        from physhead_mi.data.dataset import read_capture

        cap = Path(a.capture)
        res = a.res or read_capture(cap).frames("train")[0].camera.width
        avatar = Path(a.avatar) if a.avatar else out / "avatar"
        if not a.avatar:
            t = time.perf_counter()
            standin_head(cap, avatar, res, 40 if a.quick else a.head_iterations)
            print(f"stand-in head layer: {(time.perf_counter() - t) / 60:.1f} min", flush=True)
        its = max(a.iterations)
        variants = {"default (k 2e-4, L/2, cons sh)": {},
                    "no consistency": {"consistency": 0},
                    "long axis L (paper)": {"long_axis": 1.0},
                    "thickness 1e-4 (paper)": {"thickness": 1e-4},
                    "consistency on DC": {"consistency_colour": "dc"}}
        if a.variants:
            variants = {k: v for i, (k, v) in enumerate(variants.items()) if i < a.variants}
        rows = {}
        for name, d in variants.items():
            rows[name] = run_fit(cap, avatar, out / f"fit_{len(rows)}", res, its, **d)
            print(f"  {name}: {rows[name]['minutes']:.1f} min", flush=True)
        for it in sorted(set(a.iterations) - {its}):
            rows[f"default, {it} iterations"] = run_fit(cap, avatar, out / f"fit_it{it}", res, it)
        print_fits(rows)
        report["fits"] = rows
        report["res"] = res
        _plot_curves(rows, out / "loss_curves.png")
    if a.only in (None, "steps"):
        report["steps"] = step_times(a.counts)
    (out / "bench_hair.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'bench_hair.json'}")


def _plot_curves(rows: dict, path: Path) -> None:
    """Training loss (image + consistency) with and without the consistency term."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name in ("default (k 2e-4, L/2, cons sh)", "no consistency"):
        if name in rows:
            c = np.asarray(rows[name]["curve"])
            ax.semilogy(c[:, 0], c[:, 1], lw=1, label=f"{name}: total")
            if c[:, 2].any():
                ax.semilogy(c[:, 0], np.maximum(c[:, 2], 1e-12), lw=1, ls="--", label=f"{name}: consistency")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(str(path))


if __name__ == "__main__":
    main()
