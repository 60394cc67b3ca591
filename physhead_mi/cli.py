"""``physhead-mi <subcommand> ...``: the entry point of every script.

Each subcommand lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``. The variant is set here, once, before a subcommand runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module; a module that is not there yet is left out of the CLI.
SUBCOMMANDS = {
    "doctor": "physhead_mi.commands.doctor",
    "render": "physhead_mi.commands.render",
    "simulate": "physhead_mi.sim.command",
    "capture": "physhead_mi.data.command",
    "bald": "physhead_mi.commands.bald",
}


def _available():
    for name, module in SUBCOMMANDS.items():
        try:
            yield name, importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:  # the module exists but one of its imports is missing
                raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="physhead-mi",
        description="Simulation-ready Gaussian head avatars on Mitsuba 3 / Dr.Jit.",
    )
    parser.add_argument(
        "--variant", default=None,
        help="Mitsuba variant: llvm_ad_rgb (CPU, default) or cuda_ad_rgb "
             "(also set by $PHYSHEAD_VARIANT)",
    )
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    for name, module in _available():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .llvm import LLVMNotFoundError

    try:
        # doctor checks the variant itself, so that it can report instead of fail
        if getattr(args._module, "NEEDS_VARIANT", True):
            from .variant import set_variant

            set_variant(args.variant)
        return int(args._module.run(args) or 0)
    except (LLVMNotFoundError,) as e:
        print(f"physhead-mi: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        from .scene import SceneError
        from .variant import VariantError
        from .props import PluginParameterError

        if isinstance(e, (SceneError, VariantError, PluginParameterError, FileNotFoundError)):
            print(f"physhead-mi {args.command}: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
