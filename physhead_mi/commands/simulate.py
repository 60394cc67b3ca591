"""``physhead-mi simulate SCENE [--frames N] [--out DIR] [-D key=value]``.

Writes ``DIR/frames/NNNN.npz`` (key ``positions``: dense strands ``[m, n, 3]`` float32, metres,
world frame; key ``time``: seconds) and ``DIR/stats.json`` (per frame: maximum relative stretch,
maximum penetration depth in metres, kinetic energy in joules, milliseconds). The folder is
complete or absent (``physhead_mi.io.output``): a non-empty ``--out`` needs ``--overwrite``; a run
that stops (Ctrl-C, a non-finite state) leaves its frames in ``DIR.partial``.
"""

from __future__ import annotations

from pathlib import Path

HELP = "simulate the hair of a scene file (XPBD strands) and write the frames"


def add_arguments(parser) -> None:
    from ..io.output import add_output_arguments

    parser.add_argument("scene", help="simulation scene file (scenes/sim/*.xml)")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (default: the scene's)")
    parser.add_argument("--out", default="out/sim", help="output folder (default: out/sim)")
    parser.add_argument("-D", dest="defines", action="append", default=[], metavar="KEY=VALUE",
                        help="override a <default> of the scene (repeatable)")
    parser.add_argument("--backend", choices=("drjit", "numpy"), default="drjit",
                        help="drjit (current variant, default) or numpy (float64 reference)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_output_arguments(parser)


#: frames per period of the head motion below which it is not sampled (a 1 Hz shake at 1 fps is
#: no motion at all: every frame sees the same pose)
MIN_FRAMES_PER_PERIOD = 8


def check_sampling(scene) -> None:
    """Refuse a frame rate too coarse for the declared periodic head motion."""
    from ..sim.scene_file import SimSceneError

    m, fps = scene.motion, scene.solver.fps
    if m.type in ("shake", "nod") and m.frequency > 0 and fps < MIN_FRAMES_PER_PERIOD * m.frequency:
        raise SimSceneError(
            f"{scene.path}: fps={fps:g} samples the {m.frequency:g} Hz {m.type} with "
            f"{fps / m.frequency:.2g} frames per period; at least {MIN_FRAMES_PER_PERIOD} are needed "
            f"(fps >= {MIN_FRAMES_PER_PERIOD * m.frequency:g})")


def run(args) -> int:
    import numpy as np

    from ..errors import PhysheadError
    from ..io.output import OutputDir, write_json_atomic
    from ..mitsuba_scene import parse_defines
    from ..sim.run import Simulation
    from ..sim.scene_file import SimSceneError, load_sim_scene

    scene = load_sim_scene(args.scene, **parse_defines(args.defines))
    frames = args.frames if args.frames is not None else scene.solver.frames
    if frames < 1:
        raise SimSceneError(f"--frames must be >= 1, got {frames}")
    check_sampling(scene)
    sim = Simulation(scene, backend=args.backend)
    if len(sim.dropped_input):
        print(f"dropped {len(sim.dropped_input)} input strand(s) with fewer than 2 points: "
              f"{sim.dropped_input[:10].tolist()}{' ...' if len(sim.dropped_input) > 10 else ''}")
    print(sim.solver.to_string())
    stats = []
    with OutputDir(args.out, overwrite=args.overwrite, command="simulate") as out:
        (out.dir / "frames").mkdir()
        try:
            for dense, st in sim.run(frames, progress=not args.no_progress):
                np.savez_compressed(out.dir / "frames" / f"{st.frame:04d}.npz",
                                    positions=dense.astype(np.float32), time=np.float64(st.time))
                stats.append(st.to_dict())
        except FloatingPointError as e:
            raise PhysheadError(f"{args.scene}: {e}; the {len(stats)} frames before it are in "
                                f"{out.dir} (not a finished output)") from None
        summary = {
            "scene": str(args.scene), "frames": stats, "strands": int(sim.dense_rest.shape[0]),
            "points": int(sim.dense_rest.shape[1]), "guides": int(sim.model.strand_count),
            "terms": list(sim.solver.terms), "dropped_strands": sim.dropped_input.tolist(),
        }
        write_json_atomic(out.dir / "stats.json", summary, indent=1)
        out.manifest({"scene": str(args.scene), "frames": frames})
    worst = max(stats, key=lambda s: s["max_penetration"])
    print(f"wrote {frames} frames to {Path(args.out) / 'frames'}; max stretch "
          f"{max(s['max_stretch'] for s in stats):.2e}, max penetration {worst['max_penetration'] * 1e3:.3f} mm, "
          f"median {sorted(s['ms'] for s in stats)[len(stats) // 2]:.2f} ms/frame")
    return 0
