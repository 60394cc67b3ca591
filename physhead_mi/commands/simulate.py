"""``physhead-mi simulate SCENE [--frames N] [--out DIR] [-D key=value]``.

Writes ``DIR/frames/NNNN.npz`` (key ``positions``: dense strands ``[m, n, 3]`` float32, metres,
world frame; key ``time``: seconds) and ``DIR/stats.json`` (per frame: maximum relative stretch,
maximum penetration depth in metres, kinetic energy in joules, milliseconds).
"""

from __future__ import annotations

import json
from pathlib import Path

HELP = "simulate the hair of a scene file (XPBD strands) and write the frames"


def add_arguments(parser) -> None:
    parser.add_argument("scene", help="simulation scene file (scenes/sim/*.xml)")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (default: the scene's)")
    parser.add_argument("--out", default="out/sim", help="output folder (default: out/sim)")
    parser.add_argument("-D", dest="defines", action="append", default=[], metavar="KEY=VALUE",
                        help="override a <default> of the scene (repeatable)")
    parser.add_argument("--backend", choices=("drjit", "numpy"), default="drjit",
                        help="drjit (current variant, default) or numpy (float64 reference)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    import numpy as np

    from ..scene import parse_defines
    from ..sim.run import Simulation
    from ..sim.scene_file import load_sim_scene

    scene = load_sim_scene(args.scene, **parse_defines(args.defines))
    frames = args.frames if args.frames is not None else scene.solver.frames
    if frames < 1:
        raise ValueError(f"--frames must be ≥ 1, got {frames}")
    out = Path(args.out)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    sim = Simulation(scene, backend=args.backend)
    if len(sim.dropped_input):
        print(f"dropped {len(sim.dropped_input)} input strand(s) with fewer than 2 points: "
              f"{sim.dropped_input[:10].tolist()}{' ...' if len(sim.dropped_input) > 10 else ''}")
    print(sim.solver.to_string())
    stats = []
    for dense, st in sim.run(frames, progress=not args.no_progress):
        np.savez_compressed(out / "frames" / f"{st.frame:04d}.npz", positions=dense.astype(np.float32),
                            time=np.float64(st.time))
        stats.append(st.to_dict())
    summary = {
        "scene": str(args.scene), "frames": stats, "strands": int(sim.dense_rest.shape[0]),
        "points": int(sim.dense_rest.shape[1]), "guides": int(sim.model.strand_count),
        "terms": list(sim.solver.terms), "dropped_strands": sim.dropped_input.tolist(),
    }
    (out / "stats.json").write_text(json.dumps(summary, indent=1))
    worst = max(stats, key=lambda s: s["max_penetration"])
    print(f"wrote {frames} frames to {out / 'frames'}; max stretch "
          f"{max(s['max_stretch'] for s in stats):.2e}, max penetration {worst['max_penetration'] * 1e3:.3f} mm, "
          f"median {sorted(s['ms'] for s in stats)[len(stats) // 2]:.2f} ms/frame")
    return 0
