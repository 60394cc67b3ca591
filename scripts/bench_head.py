"""Benchmark of the head stage: iterations → val / test PSNR, SSIM and minutes for a few schedules,
and the step time against the Gaussian count.

    python scripts/bench_head.py --capture CAP [--quick] [--rows 2core,cheap,dear] [--iterations N]
        [--ablate background,criterion] [--sizes] [--out DIR]

Each row is ``physhead-mi fit scenes/fit/head.xml -D capture=CAP -D bald=oracle`` with its own
``-D`` values (printed), run one after the other in this process, so the rows of one table share
the machine's load. Metrics: the stage's own (sRGB PSNR / SSIM in the head mask of the bald
frame against the ground-truth bald frames; docs/head.md). ``--quick``: 40 iterations at 32 px,
for a smoke run. The header prints the CPU (``physhead_mi.machine.describe()``) and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

ROWS = {  # name -> -D values on top of the scene's defaults
    "2core": {},
    "cheap": {"res": "32"},
    "dear": {"res": "128"},
}


def run_row(capture: str, defines: dict, out: Path) -> dict:
    from physhead_mi.optim.loop import fit_scene

    t0 = time.perf_counter()
    fit_scene(ROOT / "scenes/fit/head.xml", out, defines={"capture": capture, "bald": "oracle",
                                                          **defines}, progress=False)
    m = json.loads((out / "head" / "metrics.json").read_text())
    m["minutes"] = (time.perf_counter() - t0) / 60
    recs = [json.loads(ln) for ln in (out / "head" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["s_per_step"] for r in recs if "s_per_step" in r]
    m["s_per_step_median"] = sorted(steps)[len(steps) // 2] if steps else float("nan")
    return m


def fmt(name: str, d: dict, m: dict) -> str:
    def g(split, key):
        return m.get(split, {}).get(key, float("nan"))
    return (f"| {name} | {' '.join(f'{k}={v}' for k, v in d.items()) or '(defaults)'} | "
            f"{m['iterations']} | {m['gaussians']} | {g('val', 'psnr'):.2f} | {g('val', 'ssim'):.4f} | "
            f"{g('test', 'psnr'):.2f} | {g('test', 'ssim'):.4f} | {g('train', 'psnr'):.2f} | "
            f"{m['s_per_step_median']:.2f} | {m['minutes']:.1f} |")


HEADER = ("| row | -D | iterations | Gaussians | val PSNR | val SSIM | test PSNR | test SSIM | "
          "train PSNR | s/step | minutes |\n|---|---|---|---|---|---|---|---|---|---|---|")


def step_time_vs_count(capture: str, res: int, counts: list[int]) -> list[tuple]:
    """Seconds per training step (median of 3 after 2 warm-ups) with the bound Gaussians cloned
    up to each count (clones of random Gaussians, same triangles)."""
    import drjit as dr
    import numpy as np

    from physhead_mi.optim import loop
    from physhead_mi.optim.config import load_fit_scene

    out = []
    for n in counts:
        cfg = load_fit_scene(ROOT / "scenes/fit/head.xml", capture=capture, bald="oracle",
                             res=str(res), densify_every="0")
        stage, train, _, opt = loop._setup(cfg)
        n0 = len(stage.face_index)
        if n > n0:
            from physhead_mi.gaussians.binding import densify_clone

            b = stage.binding(opt).to_numpy()
            b.face_index = stage.face_index
            source, rng = np.arange(n0), np.random.default_rng(n)
            while len(source) < n:                # clone in rounds (a round at most doubles)
                mask = np.zeros(len(source), bool)
                mask[rng.choice(len(source), min(n - len(source), len(source)), replace=False)] = True
                b, src = densify_clone(b, mask)
                source = source[src]
            stage.set_binding(opt, b, source)
        times = []
        for s in range(5):
            t0 = time.perf_counter()
            loop.train_step(stage, opt, train, cfg, s)
            dr.sync_thread()
            times.append(time.perf_counter() - t0)
        out.append((len(stage.face_index), float(np.median(times[2:]))))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capture", required=True, help="capture folder (physhead-mi capture)")
    ap.add_argument("--quick", action="store_true", help="40 iterations at 32 px (smoke run)")
    ap.add_argument("--rows", default="2core,cheap,dear", help=f"rows of {sorted(ROWS)}")
    ap.add_argument("--iterations", type=int, default=0, help="iterations of every row (0: the scene's)")
    ap.add_argument("--ablate", default="", help="comma list of background, criterion: each "
                                                 "alternative as an extra row of the 2core setting")
    ap.add_argument("-D", dest="defines", action="append", default=[], metavar="KEY=VALUE",
                    help="extra -D for every row")
    ap.add_argument("--sizes", action="store_true", help="also the step time against the count")
    ap.add_argument("--out", default="", help="keep the avatar folders here")
    args = ap.parse_args(argv)

    import physhead_mi
    from physhead_mi.machine import describe

    physhead_mi.set_variant("llvm_ad_rgb")
    print(f"# bench_head — {describe()}; load average {os.getloadavg()[0]:.1f} at start")
    common = dict(d.split("=", 1) for d in args.defines)
    if args.quick:
        common.update(iterations="40", res="32", densify_every="20", sh_every="10")
    elif args.iterations:
        common["iterations"] = str(args.iterations)
    rows = [(r, {**common, **ROWS[r]}) for r in args.rows.split(",") if r]
    for a in filter(None, args.ablate.split(",")):
        alt = {"background": [{"background": "black"}],
               "criterion": [{"criterion": "world", "grad_threshold": "5.5e-3"}]}[a]
        rows += [(f"{a}={d[a]}", {**common, **d}) for d in alt]
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_head_"))
    print(HEADER, flush=True)
    for name, d in rows:
        m = run_row(args.capture, d, base / name.replace("=", "_"))
        print(fmt(name, d, m), flush=True)
    if args.sizes:
        res = 32 if args.quick else int(common.get("res", 0) or 0)
        print("\n| Gaussians | s per step |\n|---|---|")
        for n, s in step_time_vs_count(args.capture, res, [0, 20_000, 40_000]):
            print(f"| {n} | {s:.2f} |", flush=True)
    print(f"# load average {os.getloadavg()[0]:.1f} at the end; folders in {base}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
