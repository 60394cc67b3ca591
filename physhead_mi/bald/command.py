"""Running an external program per view (a hair remover, a mask segmenter) safely.

The program is an argument **list** (``subprocess.run(argv)``, never a shell); placeholders
``{image}``, ``{hair_mask}``, ``{fg_mask}``, ``{output}`` and ``{python}`` (this interpreter)
inside an argument are replaced by paths. Each call has a timeout; a non-zero exit, a timeout, a
missing or unreadable output, or an output of the wrong size is a :class:`CommandError` naming
the view, the exit code and the end of stderr. Outputs are cached by the SHA-256 of the argument
template and the input files' bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .config import BaldError, CommandConfig

PLACEHOLDERS = ("image", "hair_mask", "fg_mask", "output", "python")


class CommandError(BaldError):
    """An external program failed on a view; the message names the view and what happened."""


def substitute(argv, paths: dict) -> list[str]:
    """Each argument with ``{name}`` replaced by ``paths[name]`` (plain text replacement; no
    shell, no format-string evaluation). An unknown ``{name}`` stays as written."""
    out = []
    for arg in argv:
        for key, value in paths.items():
            arg = arg.replace("{" + key + "}", str(value))
        out.append(arg)
    return out


def _digest(cfg: CommandConfig, inputs: dict) -> str:
    h = hashlib.sha256(json.dumps(list(cfg.argv)).encode())
    for key in sorted(inputs):
        h.update(key.encode())
        h.update(Path(inputs[key]).read_bytes())
    return h.hexdigest()


def run_on_view(cfg: CommandConfig, view: str, inputs: dict, size: tuple, what: str = "remover",
                read=None):
    """Run the program for ``view`` on ``inputs`` (placeholder -> file path); returns
    ``read(output_path)`` (default: the image as float32), checked to be ``size`` = (W, H)."""
    import cv2

    read = read or (lambda p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
    cache = None
    if cfg.cache_dir:
        cache = Path(cfg.cache_dir) / what / f"{_digest(cfg, inputs)}.png"
        if cache.is_file():
            return _checked(read(cache), view, size, what, cfg, cache)
    with tempfile.TemporaryDirectory(prefix="physhead_cmd_") as tmp:
        output = Path(tmp) / "output.png"
        argv = substitute(cfg.argv, dict(inputs, output=output, python=sys.executable))
        try:
            proc = subprocess.run(argv, capture_output=True, text=True, timeout=cfg.timeout,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise CommandError(f"{what} command on view {view}: timed out after {cfg.timeout:g} s "
                               f"({argv[0]})") from None
        except OSError as e:
            raise CommandError(f"{what} command on view {view}: cannot run {argv[0]!r} ({e})") from None
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            raise CommandError(f"{what} command on view {view}: {argv[0]} exited with code "
                               f"{proc.returncode}; stderr: {tail or '(empty)'}")
        if not output.is_file():
            raise CommandError(f"{what} command on view {view}: exited 0 but wrote no {{output}} "
                               f"file (argv {argv})")
        img = _checked(read(output), view, size, what, cfg, output)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmpc = cache.with_suffix(f".{os.getpid()}.tmp")
            shutil.copyfile(output, tmpc)
            os.replace(tmpc, cache)
        return img


def _checked(img, view, size, what, cfg, path):
    if img is None:
        raise CommandError(f"{what} command on view {view}: output {path} is not a readable image")
    got = (img.shape[1], img.shape[0])
    if got != tuple(size):
        raise CommandError(f"{what} command on view {view}: output is {got[0]}x{got[1]}, the view "
                           f"is {size[0]}x{size[1]} ({cfg.argv[0]})")
    return img
