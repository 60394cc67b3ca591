"""What the bald stage costs and how close it gets: PSNR against the capture's ground-truth bald
frames (``hidden``: the region the hair hid = bald fg ∧ hair coverage; ``full``: whole images),
8-bit sRGB values.

Table 1: texture resolution × Adam iterations → PSNR_hidden and seconds of the differentiable fit
(``prb``, ``mi.ad.Adam``), beside the closed-form peer (weighted mean per texel, one ray per pixel).
Table 2: the removers — ``texture`` (default), ``oracle`` (ground-truth bald views: the upper
bound of texture + blending), ``command`` (OpenCV inpainting run as an external program: its own
output per frame, and the same program's views through the texture + blend pipeline).

    .venv/bin/python scripts/bench_bald.py --quick                 # makes a small capture first
    .venv/bin/python scripts/bench_bald.py --capture out/capture   # the default capture
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cpu_header() -> str:
    from physhead_mi.machine import cpu_flags, cpu_model

    return f"CPU: {cpu_model()}, avx512f: {'yes' if 'avx512f' in cpu_flags() else 'no'}"


def small_capture(folder: Path) -> Path:
    from physhead_mi.data.command import apply_overrides
    from physhead_mi.data.capture_scene import load_capture_scene
    from physhead_mi.data.synthetic import generate_capture

    args = argparse.Namespace(views=4, frames=2, res=64, spp=16, static_views=4, strands=400, seed=None)
    cfg = apply_overrides(load_capture_scene(REPO / "scenes/synthetic/default.xml", frames="2",
                                             strands="400"), args)
    generate_capture(cfg, folder, progress=False)
    return folder


def run(capture: Path, work: Path, *, remover="texture", method="adam", texres=256, iterations=50,
        command=None):
    from physhead_mi.bald.config import CommandConfig, load_bald_scene
    from physhead_mi.bald.pipeline import run_bald

    cfg = load_bald_scene(REPO / "scenes/bald/default.xml", capture=str(capture),
                          texres=str(texres), iterations=str(iterations))
    cfg.remover = remover
    cfg.texture = dataclasses.replace(cfg.texture, method=method)
    if command is not None:
        cfg.command = CommandConfig(argv=tuple(command), cache_dir=str(work / "cache"))
    out = work / f"{remover}_{method}_{texres}_{iterations}"
    t = time.perf_counter()
    m = run_bald(cfg, out, log=lambda *_: None)
    m["wall"] = time.perf_counter() - t
    return m


def inpaint_only(capture: Path, work: Path) -> dict:
    """The command program's own output per frame, scored like the stage's."""
    import cv2

    from physhead_mi.bald.command import run_on_view
    from physhead_mi.bald.config import CommandConfig
    from physhead_mi.bald.pipeline import _name, evaluate
    from physhead_mi.data.dataset import read_capture, read_mask

    cfg = CommandConfig(argv=tuple(INPAINT), cache_dir=str(work / "cache"))
    frames = []
    for r in read_capture(capture).frames():
        img = run_on_view(cfg, _name(r), {"image": str(r.image_path), "hair_mask": str(r.hair_mask_path)},
                          (r.camera.width, r.camera.height))
        gt = cv2.imread(str(r.bald_file_path), cv2.IMREAD_COLOR)
        frames.append((_name(r), img, gt, read_mask(r.bald_fg_mask_path) * read_mask(r.hair_mask_path)))
    return evaluate(frames)


INPAINT = ["{python}", "-m", "physhead_mi.bald.examples.cv_inpaint", "{image}", "{hair_mask}", "{output}"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (makes a 64² capture if none given)")
    ap.add_argument("--capture", help="capture folder (default: a small one made first)")
    args = ap.parse_args(argv)
    import physhead_mi

    physhead_mi.set_variant()
    work = Path(tempfile.mkdtemp(prefix="bench_bald_"))
    capture = Path(args.capture) if args.capture else small_capture(work / "capture")
    print(cpu_header())
    print(f"capture: {capture}")
    grid = ([(64, 0), (64, 10)] if args.quick else
            [(128, 0), (128, 20), (256, 0), (256, 20), (512, 0), (512, 20), (1024, 0)])
    print("\ntable 1: texture remover, shared texture fit")
    print("(Adam rows start from the closed form and add the iterations; lr and smoothness from the scene)")
    print(f"{'method':>12} {'texres':>6} {'iters':>5} {'fit s':>7} {'total s':>8} {'PSNR_hid':>9} {'PSNR_full':>9}")
    for texres, iters in grid:
        method = "closed_form" if iters == 0 else "adam"
        m = run(capture, work, method=method, texres=texres, iterations=iters)
        print(f"{method:>12} {texres:>6} {iters:>5} {m['seconds']['fit']:>7.1f} {m['wall']:>8.1f} "
              f"{m['psnr_hidden']:>9.2f} {m['psnr_full']:>9.2f}", flush=True)
    texres = 64 if args.quick else 512
    print(f"\ntable 2: removers (closed-form texture {texres}², Poisson blend)")
    print(f"{'remover':>28} {'PSNR_hid':>9} {'PSNR_full':>9} {'SSIM':>6} {'s':>6}")
    rows = [("texture", dict(remover="texture")), ("oracle", dict(remover="oracle")),
            ("command (cv2.inpaint)", dict(remover="command", command=INPAINT))]
    for name, kw in rows:
        m = run(capture, work, method="closed_form", texres=texres, iterations=0, **kw)
        print(f"{name + ' + texture + blend':>28} {m['psnr_hidden']:>9.2f} {m['psnr_full']:>9.2f} "
              f"{m['ssim_full']:>6.3f} {m['wall']:>6.1f}", flush=True)
    t = time.perf_counter()
    m = inpaint_only(capture, work)
    print(f"{'cv2.inpaint alone':>28} {m['psnr_hidden']:>9.2f} {m['psnr_full']:>9.2f} "
          f"{m['ssim_full']:>6.3f} {time.perf_counter() - t:>6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
