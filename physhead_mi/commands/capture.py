"""``physhead-mi capture SCENE --out DIR``: render a synthetic multi-view capture.

Limits and errors: every resolution and the samples per pixel are checked before anything is
rendered (:func:`physhead_mi.limits.check_render_size`); the capture is written through
:class:`physhead_mi.io.output.OutputDir` — into ``DIR.partial`` and renamed onto ``DIR`` only when
complete, with ``.physhead_output.json`` (every file and its size) written last. A non-empty
``DIR`` is refused unless ``--overwrite`` (the old capture is replaced only once the new one is
complete). Ctrl-C / SIGTERM leave ``DIR`` as it was and the partial one as ``DIR.partial``
(which :func:`physhead_mi.data.dataset.read_capture` refuses). Errors: exit code 2, one line.
"""

from __future__ import annotations

import dataclasses
import time

from ..io.output import OutputDir, add_output_arguments
from ..limits import check_render_size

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
    add_output_arguments(parser)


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


def check_limits(cfg, scene) -> None:
    """Every image size of the capture (and its samples per pixel) is renderable here."""
    rigs = [("rig", cfg.rig)] + ([("static rig", cfg.static_rig)] if cfg.static else [])
    for name, rig in rigs:
        # the masks trace mask_samples² rays per pixel, the colour image spp samples
        spp = max(cfg.render.spp, cfg.render.mask_samples ** 2)
        check_render_size(rig.width, rig.height, spp, what=f"{scene} ({name})")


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
    check_limits(cfg, args.scene)
    out = OutputDir(args.out, overwrite=args.overwrite, command="capture")  # refuses before rendering
    views = cfg.rig.n_views * cfg.motion.frames + (cfg.static_rig.n_views * len(cfg.static_elevations_deg)
                                                   if cfg.static else 0)
    print(f"capture {args.scene}: {cfg.rig.n_views} views x {cfg.motion.frames} frames"
          f"{f' + {views - cfg.rig.n_views * cfg.motion.frames} static' if cfg.static else ''}, "
          f"{cfg.rig.width}x{cfg.rig.height}, {cfg.render.spp} spp -> {args.out}", flush=True)
    t0 = time.perf_counter()
    with out:
        manifest = generate_capture(cfg, out.dir, progress=not args.quiet)
        out.manifest({"scene": str(args.scene), "views": cfg.rig.n_views, "frames": cfg.motion.frames,
                      "resolution": [cfg.rig.width, cfg.rig.height], "spp": cfg.render.spp})
    dt = time.perf_counter() - t0
    for note in manifest["fallbacks"]:
        print(f"note    {note}")
    print(f"capture done in {dt:.1f} s ({dt / max(views, 1):.2f} s per view); "
          f"read it with physhead_mi.data.dataset.read_capture({str(args.out)!r})")
    return 0
