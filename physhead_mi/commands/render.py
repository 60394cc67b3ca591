"""``physhead-mi render SCENE``: render any Mitsuba scene file with this project's plugins."""

from __future__ import annotations

import os
import time

import mitsuba as mi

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


def run(args) -> int:
    import numpy as np

    from ..io.images import write_image
    from ..mitsuba_scene import load_scene, parse_defines

    if args.spp is not None and args.spp < 1:
        raise ValueError(f"--spp must be >= 1, got {args.spp}")
    t0 = time.perf_counter()
    scene = load_scene(args.scene, **parse_defines(args.defines))
    t1 = time.perf_counter()
    sensor = scene.sensors()[0]
    res = sensor.film().size()
    spp = args.spp or sensor.sampler().sample_count()
    print(f"render  {args.scene}: {res[0]}x{res[1]}, {spp} spp, variant {mi.variant()} "
          f"(loaded in {t1 - t0:.2f} s)", flush=True)
    image = mi.render(scene, spp=spp, seed=args.seed)
    arr = np.array(image)  # forces evaluation: the time below includes the render itself
    t2 = time.perf_counter()
    print(f"render  done in {t2 - t1:.2f} s ({res[0] * res[1] * spp / max(t2 - t1, 1e-9) / 1e6:.2f} "
          f"Msamples/s)")
    outs = args.out or [os.path.join("out", os.path.splitext(os.path.basename(args.scene))[0] + e)
                        for e in (".exr", ".png")]
    for path in outs:
        if os.path.splitext(path)[1].lower() == ".exr":
            # the film's bitmap keeps every channel (AOVs too) under its name
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            sensor.film().bitmap(raw=False).write(path)
        else:
            write_image(path, arr[..., :3])
        print(f"wrote   {path}")
    return 0
