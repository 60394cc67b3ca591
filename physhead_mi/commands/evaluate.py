"""``physhead-mi evaluate SCENE -D capture=DIR -D avatar=DIR --out DIR``: the benchmark."""

from __future__ import annotations

HELP = "evaluate avatars against a capture: metrics.json, report.md, plots, grids, video"


def add_arguments(parser) -> None:
    from ..io.output import add_output_arguments

    parser.add_argument("scene", help="evaluation scene file, e.g. scenes/eval/default.xml")
    parser.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                        help="set a scene parameter $KEY (capture=DIR, avatar=DIR, bald=DIR, rows=full,...)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--ray", metavar="ADDRESS", default=None,
                        help="submit each row as a Ray task to this cluster (extra 'cluster')")
    add_output_arguments(parser)


def run(args) -> int:
    from ..eval.config import load_eval_scene
    from ..eval.pipeline import evaluate
    from ..io.output import OutputDir
    from ..mitsuba_scene import parse_defines

    defines = parse_defines(args.defines)
    cfg = load_eval_scene(args.scene, **defines)
    if not cfg.capture:
        from ..eval.config import EvalSceneError

        raise EvalSceneError(f"{args.scene}: no capture: pass -D capture=DIR")
    with OutputDir(args.out, overwrite=args.overwrite, command="evaluate") as o:
        m = evaluate(cfg, o.dir, ray_address=args.ray, scene=args.scene, defines=defines)
        o.manifest({"scene": args.scene, "defines": defines})
    ok = sum(r["status"] == "ok" for r in m["rows"])
    print(f"evaluate done in {m['minutes']:.1f} min: {ok}/{len(m['rows'])} rows; "
          f"report {args.out}/report.md, metrics {args.out}/metrics.json"
          + (f", video {args.out}/{m['files'][k]}" if (k := next((k for k in m['files'] if k.startswith('video')), None)) else ""))
    return 0
