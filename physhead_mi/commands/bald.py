"""``physhead-mi bald SCENE -D capture=DIR --out DIR``: bald copies of every frame of a capture."""

from __future__ import annotations

import time

HELP = "remove the hair from every frame of a capture (shared FLAME texture + Poisson blending)"


def add_arguments(parser) -> None:
    from ..io.output import add_output_arguments

    parser.add_argument("scene", help="bald scene file, e.g. scenes/bald/default.xml")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                        help="set a scene parameter $KEY (capture=DIR, iterations=50, texres=256 ...)")
    add_output_arguments(parser)


def run(args) -> int:
    import sys

    from ..bald.config import BaldError, load_bald_scene
    from ..bald.pipeline import run_bald
    from ..io.output import OutputDir, OutputError
    from ..mitsuba_scene import parse_defines

    t0 = time.perf_counter()
    try:
        cfg = load_bald_scene(args.scene, **parse_defines(args.defines))
        with OutputDir(args.out, overwrite=args.overwrite, command="bald") as o:
            metrics = run_bald(cfg, o.dir)
            o.manifest({"scene": args.scene, "defines": parse_defines(args.defines),
                        "capture": cfg.capture, "provider": metrics["provider"]})
    except (BaldError, OutputError) as e:
        print(f"physhead-mi bald: {e}", file=sys.stderr)
        return 2
    ph, pf = metrics["psnr_hidden"], metrics["psnr_full"]
    print(f"bald done in {time.perf_counter() - t0:.1f} s: {metrics['provider']} remover, "
          f"PSNR hidden {ph} dB, full {pf} dB, SSIM {metrics['ssim_full']} -> {args.out}")
    return 0
