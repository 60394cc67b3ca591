"""``physhead-mi render SCENE``: render any Mitsuba scene file with this project's plugins.

Limits and errors: the film size and samples per pixel are checked before rendering
(:func:`physhead_mi.limits.check_render_size`: ≥ 1, below 2³², within memory); the images are
written to temporary files beside their targets and renamed only once all of them are written,
so an interrupted or failed render leaves the previous outputs, never a mix.
"""

from __future__ import annotations

import contextlib
import os
import time

import mitsuba as mi

from ..limits import RenderLimitError, check_render_size

HELP = "render a Mitsuba scene file (with physhead-mi plugins) to EXR and/or PNG"


def add_arguments(parser) -> None:
    parser.add_argument("scene", help="Mitsuba XML scene file")
    parser.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the scene's)")
    parser.add_argument("--out", action="append", default=None,
                        help="output image, .exr (linear float) or .png (8-bit sRGB); repeatable "
                             "(default: out/<scene>.exr and .png)")
    parser.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                        help="set a scene parameter $KEY, as in Mitsuba's own CLI")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed")


def _temporary(path: str) -> str:
    head, tail = os.path.split(os.path.abspath(path))
    stem, ext = os.path.splitext(tail)
    return os.path.join(head, f".{stem}.partial-{os.getpid()}{ext}")


def run(args) -> int:
    import numpy as np

    from ..io.images import write_image
    from ..mitsuba_scene import load_scene, parse_defines

    if args.spp is not None and args.spp < 1:
        raise RenderLimitError(f"--spp {args.spp}: samples per pixel must be >= 1")
    t0 = time.perf_counter()
    scene = load_scene(args.scene, **parse_defines(args.defines))
    t1 = time.perf_counter()
    sensor = scene.sensors()[0]
    res = sensor.film().size()
    spp = args.spp or sensor.sampler().sample_count()
    check_render_size(int(res[0]), int(res[1]), int(spp), what=f"{args.scene}")
    print(f"render  {args.scene}: {res[0]}x{res[1]}, {spp} spp, variant {mi.variant()} "
          f"(loaded in {t1 - t0:.2f} s)", flush=True)
    image = mi.render(scene, spp=spp, seed=args.seed)
    arr = np.array(image)  # forces evaluation: the time below includes the render itself
    t2 = time.perf_counter()
    print(f"render  done in {t2 - t1:.2f} s ({res[0] * res[1] * spp / max(t2 - t1, 1e-9) / 1e6:.2f} "
          f"Msamples/s)")
    outs = args.out or [os.path.join("out", os.path.splitext(os.path.basename(args.scene))[0] + e)
                        for e in (".exr", ".png")]
    temps = {}
    try:
        for path in outs:
            tmp = temps[path] = _temporary(path)
            os.makedirs(os.path.dirname(tmp), exist_ok=True)
            if os.path.splitext(path)[1].lower() == ".exr":
                # the film's bitmap keeps every channel (AOVs too) under its name
                sensor.film().bitmap(raw=False).write(tmp)
            else:
                write_image(tmp, arr[..., :3])
        for path, tmp in temps.items():   # all written: now replace the targets
            os.replace(tmp, path)
            print(f"wrote   {path}")
    finally:
        for tmp in temps.values():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
    return 0
