"""What ground-truth accuracy costs: time per view and noise of the synthetic capture's renders.

For each strand count, one frontal view of the capture scene (head + simulated-groom hair, sky
envmap, area light) is rendered by Mitsuba's path tracer at several spp; noise is the RMSE (linear
RGB) against a high-spp reference of the same scene. The peer is Mitsuba's low-discrepancy
``ldsampler`` against the ``independent`` sampler at equal spp (ratio of RMSEs; spp are powers of 4,
which ``ldsampler`` needs), and the
bald render (no hair) and the coverage masks are timed beside it.

    .venv/bin/python scripts/bench_capture.py --quick
    .venv/bin/python scripts/bench_capture.py --plot out/bench_capture.png
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np


def _render(scene, sensor, spp, seed=0):
    import mitsuba as mi

    t = time.perf_counter()
    img = np.array(mi.render(scene, sensor=sensor, spp=spp, seed=seed))[..., :3]  # waits for the result
    return img, time.perf_counter() - t


def _setup(strands: int, res: int, tmp: Path):
    from physhead_mi.data import synthetic as S
    from physhead_mi.data.cameras import RigConfig, sphere_cap_rig
    from physhead_mi.data.capture_scene import load_capture_scene
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.sim.colliders import groom_sdf

    repo = Path(__file__).resolve().parents[1]
    cfg = load_capture_scene(repo / "scenes" / "synthetic" / "default.xml")
    head = S.load_head()
    skin = dataclasses.replace(cfg.skin, resolution=cfg.head.texture_resolution)
    tex = S.paint_skin_albedo(head.tex_uv, head.f_uv, head.faces, head.texture_regions(), skin)
    env = S.sky_envmap(cfg.envmap)
    rest = generate_groom(head.model, GroomConfig(count=strands, length=0.14, backwards=1.2), 0, sdf=groom_sdf(head.model))
    scenes, _ = S.build_scenes(cfg, head, head.v_rest, rest, tex, env, tmp)
    rig = dataclasses.replace(cfg.rig, n_views=1, width=res, height=res)
    cam = sphere_cap_rig(rig)[0]
    return cfg, head, scenes, cam


def bench(strand_counts, spps, ref_spp, res, samplers=("independent", "ldsampler")):
    import tempfile

    from physhead_mi.data import synthetic as S
    from physhead_mi.data.cameras import camera_to_sensor
    from physhead_mi.eval.metrics import psnr, rmse

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for m in strand_counts:
            cfg, head, scenes, cam = _setup(m, res, Path(tmp))
            ref_sensor = camera_to_sensor(cam, spp=ref_spp)
            _, first = _render(scenes[0], camera_to_sensor(cam, spp=1), 1, seed=99)
            ref, t_ref = _render(scenes[0], ref_sensor, ref_spp, seed=12345)
            _, t_bald = _render(scenes[1], camera_to_sensor(cam, spp=spps[-1]), spps[-1])
            t = time.perf_counter()
            S.render_masks(scenes[0], ref_sensor, head.face_triangles(), cfg.render.mask_samples)
            t_mask = time.perf_counter() - t
            for sampler in samplers:
                for spp in spps:
                    sensor = camera_to_sensor(cam, spp=spp, sampler=sampler)
                    _render(scenes[0], sensor, spp, seed=2)  # warm: each sampler/spp compiles once
                    img, dt = _render(scenes[0], sensor, spp, seed=1)
                    rows.append(dict(strands=m, sampler=sampler, spp=spp, time=dt, rmse=rmse(img, ref),
                                     psnr=psnr(img, ref, data_range=float(ref.max())),
                                     first=first, ref_time=t_ref, bald_time=t_bald,
                                     mask_time=t_mask, ref_spp=ref_spp))
    return rows


def print_table(rows, res):
    print(f"\nper view, {res}x{res}; RMSE (linear RGB) against the same scene at {rows[0]['ref_spp']} spp "
          f"(independent sampler); PSNR with the reference's maximum as peak")
    print(f"{'strands':>8} {'sampler':>12} {'spp':>5} {'time s':>8} {'RMSE':>9} {'PSNR dB':>8}")
    for r in rows:
        print(f"{r['strands']:>8} {r['sampler']:>12} {r['spp']:>5} {r['time']:>8.3f} {r['rmse']:>9.5f} {r['psnr']:>8.2f}")
    print(f"\n{'strands':>8} {'first call s':>13} {'ref s':>8} {'bald s':>8} {'masks s':>8}  (bald at the largest spp)")
    seen = set()
    for r in rows:
        if r["strands"] in seen:
            continue
        seen.add(r["strands"])
        print(f"{r['strands']:>8} {r['first']:>13.3f} {r['ref_time']:>8.2f} {r['bald_time']:>8.3f} {r['mask_time']:>8.3f}")
    print("\npeer ratio: RMSE(ldsampler) / RMSE(independent) at equal spp")
    for m in sorted(seen):
        for spp in sorted({r["spp"] for r in rows}):
            a = [r for r in rows if r["strands"] == m and r["spp"] == spp and r["sampler"] == "independent"]
            b = [r for r in rows if r["strands"] == m and r["spp"] == spp and r["sampler"] == "ldsampler"]
            if a and b:
                print(f"{m:>8} strands {spp:>5} spp: {b[0]['rmse'] / a[0]['rmse']:.3f}")


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in sorted({r["strands"] for r in rows}):
        for sampler, style in (("independent", "-o"), ("ldsampler", "--s")):
            rs = [r for r in rows if r["strands"] == m and r["sampler"] == sampler]
            if rs:
                ax.loglog([r["time"] for r in rs], [r["rmse"] for r in rs], style, label=f"{m} strands, {sampler}")
    ax.set_xlabel("time per view (s)")
    ax.set_ylabel("RMSE vs reference (linear)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (well under a minute)")
    ap.add_argument("--plot", default=None, help="save RMSE-vs-time plot (PNG)")
    ap.add_argument("--res", type=int, default=None)
    args = ap.parse_args(argv)
    import physhead_mi

    physhead_mi.set_variant()
    if args.quick:
        res, counts, spps, ref = args.res or 64, (300, 1200), (4, 16, 64), 1024
    else:
        res, counts, spps, ref = args.res or 128, (500, 2000, 8000), (4, 16, 64, 256), 4096
    rows = bench(counts, spps, ref, res)
    print_table(rows, res)
    if args.plot:
        plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
