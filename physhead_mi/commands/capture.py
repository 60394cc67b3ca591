"""``physhead-mi capture SCENE --out DIR``: render a synthetic multi-view capture."""

from __future__ import annotations

import dataclasses
import time

HELP = "render a synthetic multi-view capture (GaussianAvatars/NeRSemble layout) from a scene file"


def add_arguments(parser) -> None:
    parser.add_argument("scene", help="capture scene file, e.g. scenes/synthetic/default.xml")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--views", type=int, default=None, help="cameras on the sphere cap")
    parser.add_argument("--frames", type=int, default=None, help="timesteps of the motion")
    parser.add_argument("--res", type=int, default=None, help="image width = height, pixels")
    parser.add_argument("--spp", type=int, default=None,
                        help="path-tracer samples per pixel (4^k with the default ldsampler)")
    parser.add_argument("--static-views", type=int, default=None,
                        help="cameras of the 360 degree static ring (0: no static capture)")
    parser.add_argument("--strands", type=int, default=None, help="number of hair strands")
    parser.add_argument("--seed", type=int, default=None, help="seed of everything random")
    parser.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                        help="set a scene parameter $KEY")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _positive(name: str, v):
    from ..data.capture_scene import CaptureSceneError

    if v is not None and v < 1:
        raise CaptureSceneError(f"--{name} must be >= 1, got {v}")
    return v


def apply_overrides(cfg, args):
    """The CLI options win over the scene file (and over its ``$views`` etc. defaults)."""
    for name in ("views", "frames", "res", "spp", "strands"):
        _positive(name, getattr(args, name))
    rig = cfg.rig
    if args.views is not None:
        rig = dataclasses.replace(rig, n_views=args.views)
    if args.res is not None:
        rig = dataclasses.replace(rig, width=args.res, height=args.res)
        cfg.static_rig = dataclasses.replace(cfg.static_rig, width=args.res, height=args.res)
    cfg.rig = rig
    if args.frames is not None:
        cfg.motion = dataclasses.replace(cfg.motion, frames=args.frames)
    if args.spp is not None:
        try:
            cfg.render = dataclasses.replace(cfg.render, spp=args.spp)
        except ValueError as e:
            from ..data.capture_scene import CaptureSceneError

            raise CaptureSceneError(f"--spp {args.spp}: {e}") from None
    if args.static_views is not None:
        if args.static_views < 0:
            from ..data.capture_scene import CaptureSceneError

            raise CaptureSceneError(f"--static-views must be >= 0, got {args.static_views}")
        cfg.static = args.static_views > 0
        if cfg.static:
            cfg.static_rig = dataclasses.replace(cfg.static_rig, n_views=args.static_views)
    if args.strands is not None:
        cfg.hair = dataclasses.replace(cfg.hair, count=args.strands)
    if args.seed is not None:
        cfg.seed = args.seed
    return cfg


def _defines(args) -> dict:
    from ..mitsuba_scene import parse_defines

    d = parse_defines(args.defines)
    # the simulation part of the scene reads the same $views/$frames/... substitutions
    for key, name in (("frames", "frames"), ("strands", "strands"), ("seed", "seed")):
        if getattr(args, name) is not None:
            d.setdefault(key, str(getattr(args, name)))
    return d


def run(args) -> int:
    from ..data.capture_scene import load_capture_scene
    from ..data.synthetic import generate_capture

    cfg = apply_overrides(load_capture_scene(args.scene, **_defines(args)), args)
    views = cfg.rig.n_views * cfg.motion.frames + (cfg.static_rig.n_views * len(cfg.static_elevations_deg)
                                                   if cfg.static else 0)
    print(f"capture {args.scene}: {cfg.rig.n_views} views x {cfg.motion.frames} frames"
          f"{f' + {views - cfg.rig.n_views * cfg.motion.frames} static' if cfg.static else ''}, "
          f"{cfg.rig.width}x{cfg.rig.height}, {cfg.render.spp} spp -> {args.out}", flush=True)
    t0 = time.perf_counter()
    manifest = generate_capture(cfg, args.out, progress=not args.quiet)
    dt = time.perf_counter() - t0
    for note in manifest["fallbacks"]:
        print(f"note    {note}")
    print(f"capture done in {dt:.1f} s ({dt / max(views, 1):.2f} s per view); "
          f"read it with physhead_mi.data.dataset.read_capture({str(args.out)!r})")
    return 0
