"""``physhead-mi animate SCENE -D avatar=AVATAR --out DIR``: the avatar driven by FLAME + physics.

Writes ``frames/NNNN.png`` (``.exr`` with ``<boolean name="exr" value="true"/>``), ``video.mp4``
(H.264, yuv420p), ``timing.json`` (ms per frame and stage: lbs, bind, simulate, propagate,
rebuild, render, write), ``stats.json`` (the simulator's stretch, penetration, kinetic energy per
frame); ``hair.usda`` (animated BasisCurves) with ``usd``, ``ply/NNNN_{head,hair}.ply`` with
``ply``. The folder is complete or absent (``physhead_mi.io.output``).
"""

from __future__ import annotations

import time

HELP = "animate an avatar (FLAME sequence + simulated hair) into frames, a video and exports"
PREVIEW_RES = 96


def add_arguments(parser) -> None:
    from ..io.output import add_output_arguments

    parser.add_argument("scene", help="animation scene file (scenes/animate/*.xml)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("-D", dest="defines", action="append", default=[], metavar="KEY=VALUE",
                        help="override a <default> of the scene (repeatable), e.g. -D avatar=DIR")
    parser.add_argument("--preview", action="store_true",
                        help=f"quick look: {PREVIEW_RES}² pixels, 1 spp, no exports")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_output_arguments(parser)


def load_sequence(scene, model):
    from ..flame.sequence import procedural_sequence, read_sequence

    if scene.sequence:
        seq = read_sequence(scene.sequence, fps=scene.fps, n_shape=model.n_shape, n_expr=model.n_expr)
        if seq.frames < scene.frames:
            from ..flame.sequence import FlameSequenceError

            raise FlameSequenceError(f"{scene.sequence}: {seq.frames} frames, the scene asks for "
                                     f"{scene.frames} (-D frames={seq.frames})")
        return seq
    return procedural_sequence(scene.motion, scene.frames, scene.fps, model.n_expr, model.n_shape)


def run(args) -> int:
    import dataclasses

    import numpy as np
    from tqdm import tqdm

    from ..avatar.animate import STAGES, AvatarAnimator, animation_cameras
    from ..avatar.folder import load_avatar
    from ..avatar.scene_file import load_animation_scene
    from ..io.images import write_image
    from ..io.output import OutputDir, write_json_atomic
    from ..io.video import VideoWriter
    from ..mitsuba_scene import parse_defines

    scene = load_animation_scene(args.scene, **parse_defines(args.defines))
    if args.preview:
        scene = dataclasses.replace(scene, res=min(scene.res, PREVIEW_RES), spp=1, usd=False,
                                    ply=False, exr=False)
    avatar = load_avatar(scene.avatar).require("head", "hair")
    seq = load_sequence(scene, avatar.model)
    cams = animation_cameras(scene.camera, scene.frames, scene.res)
    with OutputDir(args.out, overwrite=args.overwrite, command="animate") as out:
        anim = AvatarAnimator(avatar, seq, scene.simulation, spp=scene.spp, seed=scene.seed,
                              rigid_baseline=scene.rigid_baseline)
        (out.dir / "frames").mkdir()
        timing, stats, usd_frames = [], [], []
        with VideoWriter(out.dir / "video.mp4", scene.fps) as video:
            for k in tqdm(range(scene.frames), desc="animate", unit="frame", disable=args.quiet):
                r = anim.frame(k, cams[k])
                t = time.perf_counter()
                write_image(out.dir / "frames" / f"{k:04d}.png", r.image)
                if scene.exr:
                    write_image(out.dir / "frames" / f"{k:04d}.exr", r.image)
                video.append(r.image)
                if scene.usd:
                    usd_frames.append(anim.strands_numpy(r.strands).astype(np.float32))
                if scene.ply:
                    _write_ply(out.dir / "ply", k, anim, r)
                r.ms["write"] = (time.perf_counter() - t) * 1e3
                timing.append({"frame": k, **r.ms})
                stats.append({"frame": k, "time": k / scene.fps, **r.stats})
        if scene.usd:
            from ..io.usd import write_strands_usd

            write_strands_usd(out.dir / "hair.usda", usd_frames, scene.fps, width=2 * avatar.hair.thickness)
        summary = _timing_summary(timing, STAGES + ("write",))
        write_json_atomic(out.dir / "timing.json", {"frames": timing, "median_ms": summary})
        write_json_atomic(out.dir / "stats.json", {"frames": stats, "physics": scene.simulation is not None,
                                                   "effects": list(scene.simulation.effects) if scene.simulation else []})
        out.manifest({"scene": str(args.scene), "avatar": str(scene.avatar), "frames": scene.frames,
                      "res": scene.res, "spp": scene.spp, "fps": scene.fps})
    total = sum(summary.values())
    print(f"animate: {scene.frames} frames → {args.out}/video.mp4; median {total:.0f} ms/frame ("
          + ", ".join(f"{k} {v:.0f}" for k, v in summary.items()) + ")")
    return 0


def _timing_summary(timing: list, stages) -> dict:
    import numpy as np

    rows = timing[1:] or timing          # frame 0 compiles the kernels: not typical
    return {s: float(np.median([r.get(s, 0.0) for r in rows])) for s in stages if any(s in r for r in rows)}


def _write_ply(folder, k: int, anim, r) -> None:
    import numpy as np

    from ..gaussians.gaussian_set import GaussianSet
    from ..gaussians.ply import write_gaussians_ply
    from ..gaussians.strands import strand_geometry_numpy

    folder.mkdir(exist_ok=True)
    head = anim.head.gaussians(anim.sequence.params(k)).to_numpy()
    write_gaussians_ply(folder / f"{k:04d}_head.ply", head)
    strands = anim.strands_numpy(r.strands)
    means, scales, quats = strand_geometry_numpy(strands, frame=anim.hair.frame,
                                                 long_axis_factor=anim.hair.long_axis_factor,
                                                 thickness=anim.hair.thickness)
    hair = GaussianSet(means=means, scales=scales, quats=quats,
                       opacities=np.ones(len(means)), sh=np.asarray(anim.hair.sh, np.float64))
    write_gaussians_ply(folder / f"{k:04d}_hair.ply", hair)
