"""Animation error vs guide count and simulator settings, without rendering (issue 19).

Simulates a held-out motion of the default capture scene with every strand (the ground truth:
the scene's own substeps x iterations), then with g guide strands at each setting, and prints
mean / p95 / max strand error (mm) and ms per frame. Usage:
    python scripts/bench_eval.py [--quick] [--strands 2000] [--motion turn_fast] [--frames 8]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="300 strands, 4 frames")
    ap.add_argument("--strands", type=int, default=2000)
    ap.add_argument("--motion", default="turn_fast")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--guides", default="100, 300, 1000, all")
    ap.add_argument("--sim", default="4x2, 16x8")
    ap.add_argument("--backend", default="numpy", help="simulator backend of the guided runs")
    a = ap.parse_args()
    if a.quick:
        a.strands, a.frames = 300, 4
    import physhead_mi
    from physhead_mi.data.capture_scene import load_capture_scene
    from physhead_mi.data.subject import load_head
    from physhead_mi.data.synthetic import heldout_hair, heldout_motion_params
    from physhead_mi.eval.animation import parse_settings, simulate_setting
    from physhead_mi.eval.strands import sequence_error
    from physhead_mi.machine import describe

    physhead_mi.set_variant("llvm_ad_rgb")
    scene = Path(__file__).resolve().parents[1] / "scenes" / "synthetic" / "default.xml"
    cfg = load_capture_scene(scene, strands=str(a.strands), motion_frames=str(a.frames))
    cfg.heldout.frames = a.frames
    head = load_head(cfg.head.filename or None)
    params = heldout_motion_params(a.motion, a.frames, cfg.heldout.fps, head)
    print(f"# bench_eval: {describe()}; motion {a.motion}, {a.strands} strands, {a.frames} frames")
    t0 = time.perf_counter()
    rest, truth, st = heldout_hair(cfg, head, a.motion, params)
    print(f"# ground truth: every strand, {st['substeps']} x {st['iterations']}, "
          f"{time.perf_counter() - t0:.1f} s (groom + settle + frames)")
    print("| guides | substeps x iterations | mean mm | p95 mm | max mm | ms / frame |")
    print("|---|---|---|---|---|---|")
    for s in parse_settings(a.guides, a.sim):
        pred, sec = simulate_setting(cfg, a.motion, rest, params, cfg.heldout.fps, s, a.backend)
        e = sequence_error(pred[1:], truth[1:])
        print(f"| {s.guides} | {s.substeps} x {s.iterations} | {e['mean_mm']:.3f} | {e['p95_mm']:.3f} | "
              f"{e['max_mm']:.3f} | {1e3 * sec / max(a.frames - 1, 1):.1f} |", flush=True)


if __name__ == "__main__":
    main()
