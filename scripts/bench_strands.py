"""Benchmark: strand file → clean → resample → strand Gaussians, and the per-frame rebuild.

For each size (default 10 000 and 60 000 strands) a synthetic USC-HairSalon ``.data`` file with
100 points per strand (plus a few 0/1-point and repeated-point strands) is written, then timed:
read, clean, resample to ``--points`` points, the first (tracing + compiling) Gaussian build,
and the warm per-frame rebuild from moved strands (``dr.freeze``-replayed Dr.Jit kernel) against
its peer, the float64 NumPy rebuild (:func:`strand_geometry_numpy`). The error columns compare
the Dr.Jit float32 result with the NumPy one (means in metres, rotations as max |ΔR| entry).

    python scripts/bench_strands.py [--quick] [--sizes 10000 60000] [--frame rmf] [--plot out.png]
                                    [--cold-cache] [--sweep-points [4 8 16 32 64]]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_usc(path: Path, m: int, n: int = 100, seed: int = 0) -> None:
    """Curly strands on a sphere cap (y up, metres), with some degenerate strands to clean."""
    from physhead_mi.hair.io import write_strands
    from physhead_mi.hair.strands import Strands

    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, m), rng.uniform(0, 0.45 * np.pi, m)
    root = 0.09 * np.stack([np.sin(v) * np.cos(u), np.cos(v), np.sin(v) * np.sin(u)], 1)
    t = np.linspace(0, 1, n)[None, :, None]
    outward = root / np.linalg.norm(root, axis=1, keepdims=True)
    phase = 25 * t[..., 0] + u[:, None]                                   # [m, n]
    curl = 0.005 * np.stack([np.cos(phase), np.zeros_like(phase), np.sin(phase)], -1)
    pts = root[:, None] + 0.02 * t * outward[:, None] + 0.25 * t * np.array([0, -1.0, 0]) + curl
    strands = [p.astype(np.float32) for p in pts]
    for i in range(0, m, 997):                       # degenerate strands the cleaner removes
        strands[i] = strands[i][:1] if i % 2 else strands[i][:0]
    for i in range(5, m, 1009):                      # repeated points it merges
        strands[i] = np.insert(strands[i], 10, strands[i][10], axis=0)
    write_strands(path, Strands.from_list(strands))


def timed(f, *a, **kw):
    t0 = time.perf_counter()
    out = f(*a, **kw)
    return out, (time.perf_counter() - t0) * 1e3


def run_size(m: int, points: int, frame: str, frames: int, folder: Path) -> dict:
    import drjit as dr

    from physhead_mi.gaussians.quaternion import quat_to_matrix_numpy
    from physhead_mi.gaussians.strands import (owned_float, strand_gaussians, strand_geometry,
                                               strand_geometry_numpy)
    from physhead_mi.hair.clean import clean_strands
    from physhead_mi.hair.io import read_strands

    path = folder / f"bench_{m}.data"
    synthetic_usc(path, m)
    raw, t_read = timed(read_strands, path)
    (clean, report), t_clean = timed(clean_strands, raw)
    resampled, t_res = timed(clean.resampled, points)
    dense = resampled.dense()
    k = len(dense)

    def build():
        g = strand_gaussians(dense, frame=frame)
        dr.eval(g.means, g.scales, g.quats)
        dr.sync_thread()
        return g
    _, t_first = timed(build)

    rng = np.random.default_rng(1)
    warm, peer, err_mean, err_rot = [], [], 0.0, 0.0
    for f in range(frames):
        moved = dense + (0.002 * np.sin(0.3 * f + np.arange(points))[None, :, None]
                         * rng.normal(size=(k, 1, 3))).astype(np.float32)
        flat = owned_float(moved.reshape(-1))        # as the simulator hands them over
        dr.sync_thread()
        t0 = time.perf_counter()
        means, scales, quats = strand_geometry(flat, k, points, frame)
        dr.sync_thread()
        warm.append((time.perf_counter() - t0) * 1e3)
        if f < 3:                                      # the NumPy peer is slow: a few frames
            (ref_m, _, ref_q), t_np = timed(strand_geometry_numpy, moved, frame)
            peer.append(t_np)
            err_mean = max(err_mean, float(np.abs(means.numpy() - ref_m).max()))
            err_rot = max(err_rot, float(np.abs(quat_to_matrix_numpy(quats.numpy())
                                                - quat_to_matrix_numpy(ref_q)).max()))
    return {"strands": k, "segments": k * (points - 1), "read": t_read, "clean": t_clean,
            "resample": t_res, "first": t_first, "warm": float(np.median(warm)),
            "warm_min": float(np.min(warm)), "numpy": float(np.median(peer)),
            "err_mean": err_mean, "err_rot": err_rot, "dropped": report.strands_in - report.strands_out}


COLUMNS = [("strands", "{:>8d}"), ("segments", "{:>9d}"), ("read", "{:>8.1f}"),
           ("clean", "{:>8.1f}"), ("resample", "{:>9.1f}"), ("first", "{:>8.1f}"),
           ("warm", "{:>8.2f}"), ("warm_min", "{:>9.2f}"), ("numpy", "{:>9.1f}"),
           ("ratio", "{:>7.1f}"), ("err_mean", "{:>9.1e}"), ("err_rot", "{:>8.1e}")]


def print_table(rows: list[dict]) -> None:
    head = " ".join(f"{name:>{len(fmt.format(0 if 'd' in fmt else 0.0))}}" for name, fmt in COLUMNS)
    print("times in ms (first = trace + compile + run; warm = median frozen rebuild per frame; "
          "ratio = numpy / warm; err = |Dr.Jit f32 − NumPy f64|, means in m, rotations as |ΔR|)")
    print(head)
    for r in rows:
        r = dict(r, ratio=r["numpy"] / max(r["warm"], 1e-9))
        print(" ".join(fmt.format(r[name]) for name, fmt in COLUMNS))


def points_sweep(m: int, counts, frame: str, frames: int, folder: Path) -> list[dict]:
    """Accuracy knob: points per strand. Shape error = distance between the strand rebuilt from n
    points and the strand itself (both sampled at 200 equal arc lengths), against rebuild time."""
    import drjit as dr

    from physhead_mi.gaussians.strands import owned_float, strand_geometry
    from physhead_mi.hair.clean import clean_strands
    from physhead_mi.hair.io import read_strands
    from physhead_mi.hair.resample import resample_arclength

    path = folder / f"sweep_{m}.data"
    synthetic_usc(path, m)
    clean, _ = clean_strands(read_strands(path))
    truth = clean.resampled(200).dense().astype(np.float64)
    rows = []
    for n in counts:
        coarse = resample_arclength(truth, n)
        err = np.linalg.norm(resample_arclength(coarse, 200) - truth, axis=2)
        flat = owned_float(coarse.astype(np.float32).reshape(-1))
        strand_geometry(flat, len(coarse), n, frame)
        dr.sync_thread()
        times = []
        for _ in range(frames):
            t0 = time.perf_counter()
            strand_geometry(flat, len(coarse), n, frame)
            dr.sync_thread()
            times.append((time.perf_counter() - t0) * 1e3)
        rows.append({"points": n, "strands": len(coarse), "gaussians": len(coarse) * (n - 1),
                     "err_max_mm": 1e3 * err.max(), "err_mean_mm": 1e3 * err.mean(),
                     "warm": float(np.median(times))})
    return rows


def print_sweep(rows: list[dict]) -> None:
    print(f"\npoints per strand ({rows[0]['strands']} strands): shape error of the resampled "
          "strand vs rebuild time")
    print(f"{'points':>7} {'gaussians':>10} {'err_max_mm':>11} {'err_mean_mm':>12} {'warm_ms':>8}")
    for r in rows:
        print(f"{r['points']:>7d} {r['gaussians']:>10d} {r['err_max_mm']:>11.3f} "
              f"{r['err_mean_mm']:>12.4f} {r['warm']:>8.2f}")


def plot(rows: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    seg = [r["segments"] for r in rows]
    ax.loglog(seg, [r["warm"] for r in rows], "o-", label="Dr.Jit frozen rebuild (warm)")
    ax.loglog(seg, [r["first"] for r in rows], "s--", label="Dr.Jit first build")
    ax.loglog(seg, [r["numpy"] for r in rows], "^-", label="NumPy float64 rebuild")
    ax.axhline(20.0, color="grey", lw=0.8, ls=":", label="20 ms target")
    ax.set_xlabel("segments (Gaussians)")
    ax.set_ylabel("time per frame [ms]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot written to {path}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 60_000])
    p.add_argument("--points", type=int, default=16, help="points per strand after resampling")
    p.add_argument("--frame", choices=("rmf", "tnb"), default="rmf")
    p.add_argument("--frames", type=int, default=20, help="rebuilds timed per size")
    p.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    p.add_argument("--variant", default=None, help="llvm_ad_rgb (default) or cuda_ad_rgb")
    p.add_argument("--plot", default=None, help="save a plot (PNG)")
    p.add_argument("--sweep-points", type=int, nargs="*", default=None,
                   help="also sweep points per strand (default 4 8 16 32 64) on the first size")
    p.add_argument("--cold-cache", action="store_true",
                   help="use an empty Dr.Jit kernel cache, so 'first' includes compiling")
    args = p.parse_args(argv)
    if args.cold_cache:
        import os
        if "drjit" in sys.modules:
            raise SystemExit("--cold-cache must be given before Dr.Jit is imported")
        os.environ["HOME"] = tempfile.mkdtemp(prefix="bench_strands_home_")  # Dr.Jit's cache dir
    import physhead_mi

    physhead_mi.set_variant(args.variant)
    sizes = [1000, 5000] if args.quick else args.sizes
    frames = min(args.frames, 8) if args.quick else args.frames
    import drjit as dr
    import mitsuba as mi
    print(f"variant {mi.variant()}, {dr.thread_count()} threads, {args.points} points/strand, "
          f"frame={args.frame}")
    rows, sweep = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for m in sizes:
            rows.append(run_size(m, args.points, args.frame, frames, Path(tmp)))
        if args.sweep_points is not None:
            counts = args.sweep_points or [4, 8, 16, 32, 64]
            sweep = points_sweep(sizes[0], counts, args.frame, frames, Path(tmp))
    print_table(rows)
    if sweep is not None:
        print_sweep(sweep)
    if args.plot:
        plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
