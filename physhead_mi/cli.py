"""``physhead-mi <subcommand> ...``: the entry point of every script.

Each subcommand lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``. The variant is set here, once, before a subcommand runs.

One error path: every refusal the project raises on purpose derives from
:class:`physhead_mi.errors.PhysheadError` (plus the few standard ones listed in
:data:`USER_ERRORS`); each is printed as one line ``physhead-mi <subcommand>: <message>`` with exit
code 2. Any other exception is a bug and keeps its traceback. ``--debug`` shows the traceback of
a refusal too. SIGINT and SIGTERM stop a subcommand (exit 130 / 143); the output helpers leave an
interrupted output folder as ``<out>.partial``, never as a folder that looks complete.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import traceback

from .errors import PhysheadError
from .llvm import LLVMNotFoundError

# subcommand -> module; a module that is not there yet is left out of the CLI.
SUBCOMMANDS = {
    "doctor": "physhead_mi.commands.doctor",
    "render": "physhead_mi.commands.render",
    "simulate": "physhead_mi.commands.simulate",
    "capture": "physhead_mi.commands.capture",
    "bald": "physhead_mi.commands.bald",
    "fit": "physhead_mi.commands.fit",
    "animate": "physhead_mi.commands.animate",
    "evaluate": "physhead_mi.commands.evaluate",
}

EXIT_REFUSED = 2      # a bad file, scene, option or output folder (one line on stderr)
EXIT_INTERRUPTED = 130

# standard exceptions that mean "the input is bad", not "the code is wrong"
USER_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError,
               LLVMNotFoundError)  # llvm.py runs as a plain script in setup: stdlib only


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
    debug_help = "show the traceback of a refused input too (errors are one line otherwise)"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    for name, module in _available():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        # accepted after the subcommand too; SUPPRESS keeps the main parser's value otherwise
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        p.set_defaults(_module=module)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is (the same clean-up path as Ctrl-C)."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _interrupt_in_chain(e: BaseException) -> KeyboardInterrupt | None:
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _report_interrupt(where: str, e: KeyboardInterrupt, debug: bool) -> int:
    term = isinstance(e, _Terminated)
    if debug:
        traceback.print_exc()
    print(f"{where}: {'terminated' if term else 'interrupted'}; nothing complete was left "
          "behind (an output folder being written stays as <out>.partial)", file=sys.stderr)
    return 128 + signal.SIGTERM if term else EXIT_INTERRUPTED


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    where = f"physhead-mi {args.command}"
    on_main = threading.current_thread() is threading.main_thread()   # signals: main thread only
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if on_main else None
    try:
        # doctor checks the variant itself, so that it can report instead of fail
        if getattr(args._module, "NEEDS_VARIANT", True):
            from .variant import set_variant

            set_variant(args.variant)
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt as e:
        return _report_interrupt(where, e, args.debug)
    except Exception as e:
        stop = _interrupt_in_chain(e)   # Dr.Jit re-raises a Ctrl-C in a render as RuntimeError
        if stop is not None:
            return _report_interrupt(where, stop, args.debug)
        if not isinstance(e, (PhysheadError, *USER_ERRORS)):
            raise
        if args.debug:
            traceback.print_exc()
        message = "; ".join(ln.strip() for ln in str(e).splitlines() if ln.strip()) or type(e).__name__
        if isinstance(e, USER_ERRORS) and getattr(e, "filename", None):
            message = f"{e.strerror or type(e).__name__}: {e.filename}"
        print(f"{where}: {message}", file=sys.stderr)
        return EXIT_REFUSED
    finally:
        if on_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
