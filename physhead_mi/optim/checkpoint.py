"""Fitting checkpoints: data files (``.npz`` + ``.json``), written atomically, the latest N kept.

A checkpoint after ``s`` completed steps is two files in ``<out>/checkpoints/``:

- ``step_SSSSSSS.npz`` — NumPy arrays only (loaded with ``allow_pickle=False``): the optimiser's
  ``value/<key>``, ``m/<key>``, ``v/<key>`` per variable and the stage's own arrays
  ``stage/<name>``;
- ``step_SSSSSSS.json`` — ``format``, ``version``, ``step``, ``stage`` (type), ``optimizer``
  (per key: Adam's step count ``t`` and the shape; the step index), ``stage_state`` (the stage's
  JSON-able state), ``config`` (the :class:`~.config.FitConfig` it was written under), and
  ``npz_bytes`` (the size of its ``.npz``).

Both are written with :func:`physhead_mi.io.output.atomic_write` (temporary file + rename), the
``.npz`` first: a ``.json`` exists only beside a complete ``.npz``, and a checkpoint is its
``.json``. :func:`latest` returns the newest checkpoint whose ``.npz`` has the recorded size.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..io.output import atomic_write, write_json_atomic

FORMAT = "physhead-mi-fit-checkpoint"
VERSION = 1
_NAME = re.compile(r"step_(\d{7})\.json$")


class CheckpointError(PhysheadError, ValueError):
    """A checkpoint that cannot be read or does not belong to this fit."""


def checkpoint_dir(out_dir) -> Path:
    return Path(out_dir) / "checkpoints"


def save(out_dir, step: int, arrays: dict[str, np.ndarray], info: dict, keep: int) -> Path:
    """Write checkpoint ``step`` (``info``: the JSON part, without ``step``); keep the newest
    ``keep``. Returns the ``.json`` path."""
    folder = checkpoint_dir(out_dir)
    stem = folder / f"step_{step:07d}"
    with atomic_write(stem.with_suffix(".npz"), "wb") as f:
        np.savez(f, **{k: np.ascontiguousarray(v) for k, v in arrays.items()})
    meta = {"format": FORMAT, "version": VERSION, "step": int(step), **info,
            "npz_bytes": stem.with_suffix(".npz").stat().st_size}
    write_json_atomic(stem.with_suffix(".json"), meta)
    for old in listed(out_dir)[:-keep]:
        old.with_suffix(".npz").unlink(missing_ok=True)
        old.unlink(missing_ok=True)
    return stem.with_suffix(".json")


def listed(out_dir) -> list[Path]:
    """Checkpoint ``.json`` files, oldest first."""
    folder = checkpoint_dir(out_dir)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def _complete(path: Path) -> bool:
    try:
        meta = json.loads(path.read_text())
        npz = path.with_suffix(".npz")
        return meta.get("format") == FORMAT and npz.is_file() and npz.stat().st_size == meta["npz_bytes"]
    except (OSError, ValueError, KeyError):
        return False


def latest(out_dir) -> Path | None:
    """The newest complete checkpoint's ``.json``, or None."""
    for path in reversed(listed(out_dir)):
        if _complete(path):
            return path
    return None


def load(path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(info, arrays)`` of the checkpoint whose ``.json`` is ``path``."""
    path = Path(path)
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable checkpoint ({e})") from None
    if info.get("format") != FORMAT or info.get("version") != VERSION:
        raise CheckpointError(f"{path}: not a {FORMAT} version {VERSION} file")
    try:
        with np.load(path.with_suffix(".npz"), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{path.with_suffix('.npz')}: unreadable ({e})") from None
    return info, arrays
