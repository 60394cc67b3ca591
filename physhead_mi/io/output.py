"""Output folders that are either complete or absent: written in a staging folder, renamed at the end.

Every command that writes a folder (``capture``, ``simulate``, ``bald``, ``fit``, ``animate``,
``evaluate``) writes it through :class:`OutputDir`::

    with OutputDir(out, overwrite=args.overwrite, resume=args.resume, command="bald") as o:
        write_stuff(o.dir)                 # everything goes under o.dir ("<out>.partial")
        o.manifest({"provider": "texture"})

- A non-empty ``out`` is refused (:class:`OutputError`) unless ``overwrite`` (the old folder is
  replaced, only once the new one is complete) or ``resume`` (an interrupted run's
  ``<out>.partial`` — or a finished ``<out>`` — is continued).
- On success the manifest ``.physhead_output.json`` (command, extra keys, every file with its
  size) is written **last**, then the staging folder is renamed onto ``out``.
- On an exception or Ctrl-C nothing is renamed: ``out`` keeps what it held before, and the staging
  folder stays as ``<out>.partial`` for ``resume``. It never looks complete: it has no manifest.

:func:`read_manifest` is the reader's side: it refuses a folder whose manifest is missing or does
not match its files (a file listed but absent or of another size).
Single files are replaced atomically with :func:`atomic_write` / :func:`write_json_atomic`
(temporary file in the same folder + ``os.replace``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import PhysheadError

MANIFEST = ".physhead_output.json"
PARTIAL_SUFFIX = ".partial"


class OutputError(PhysheadError):
    """An output folder that cannot be written, or a folder whose manifest does not match."""


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


class OutputDir:
    """A staging folder ``<path>.partial`` renamed onto ``path`` when the ``with`` block succeeds.

    ``dir`` is the folder to write into. ``overwrite`` replaces a non-empty ``path`` (at the end,
    never before the new output is complete); ``resume`` continues ``<path>.partial`` if it
    exists, else a finished ``path`` (moved back into staging first).
    """

    def __init__(self, path, *, overwrite: bool = False, resume: bool = False, command: str = ""):
        self.path = Path(path)
        self.staging = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.overwrite, self.resume, self.command = bool(overwrite), bool(resume), command
        self.resumed = False
        self._extra: dict = {}
        if self.path.exists() and not self.path.is_dir():
            raise OutputError(f"output {self.path} exists and is not a folder")
        if _is_nonempty_dir(self.path) and not (self.overwrite or self.resume):
            raise OutputError(
                f"output folder {self.path} is not empty; pass --overwrite to replace it"
                + (" or --resume to continue it" if command else ""))

    @property
    def dir(self) -> Path:
        return self.staging

    def manifest(self, extra: dict) -> None:
        """Keys added to the manifest written at the end (JSON-serialisable)."""
        self._extra.update(extra)

    def __enter__(self) -> "OutputDir":
        self.staging.parent.mkdir(parents=True, exist_ok=True)
        if self.resume and self.staging.is_dir():
            self.resumed = True
        elif self.resume and _is_nonempty_dir(self.path):
            os.replace(self.path, self.staging)
            (self.staging / MANIFEST).unlink(missing_ok=True)
            self.resumed = True
        else:
            if self.staging.exists():  # a stale staging folder of an interrupted run: ours to clear
                shutil.rmtree(self.staging)
            self.staging.mkdir()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            return False  # keep the staging folder for --resume; the target is untouched
        _write_manifest(self.staging, self.command, self._extra)
        if self.path.exists():
            old = self.path.with_name(f"{self.path.name}.old-{os.getpid()}")
            os.replace(self.path, old)
            os.replace(self.staging, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.staging, self.path)
        return False


def _listing(folder: Path) -> dict[str, int]:
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink() and p.name != MANIFEST:
            files[p.relative_to(folder).as_posix()] = p.stat().st_size
    return files


def _write_manifest(folder: Path, command: str, extra: dict) -> None:
    # no time stamp: the same run gives the same bytes (captures and simulations repeat exactly)
    data = {"command": command, **extra, "files": _listing(folder)}
    write_json_atomic(folder / MANIFEST, data)


def read_manifest(path, *, require: bool = True) -> dict | None:
    """The manifest of a finished output folder, checked against the files it lists.

    Raises :class:`OutputError` naming the folder if the manifest is missing (``require``), is not
    JSON, or lists a file that is absent or has another size. Returns None when ``require=False``
    and there is no manifest.
    """
    folder = Path(path)
    mpath = folder / MANIFEST
    if not mpath.is_file():
        if not require:
            return None
        hint = (f" (an interrupted run left {folder.name}{PARTIAL_SUFFIX}?)"
                if folder.with_name(folder.name + PARTIAL_SUFFIX).exists() else "")
        raise OutputError(f"{folder}: no {MANIFEST}: not a finished output folder{hint}")
    try:
        data = json.loads(mpath.read_text())
        files = dict(data["files"])
    except (ValueError, KeyError, TypeError) as e:
        raise OutputError(f"{mpath}: unreadable manifest ({e})") from None
    for rel, size in files.items():
        p = folder / rel
        if not p.is_file():
            raise OutputError(f"{folder}: {rel} is listed in {MANIFEST} but missing")
        if p.stat().st_size != size:
            raise OutputError(f"{folder}: {rel} has {p.stat().st_size} bytes, "
                              f"{MANIFEST} says {size}: the folder was changed after it was written")
    return data


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file beside ``path``; on success it replaces ``path`` in one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json_atomic(path, data, *, indent: int = 2) -> Path:
    """``json.dump`` through :func:`atomic_write` (a reader never sees half a file)."""
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=indent)
        f.write("\n")
    return Path(path)


def add_output_arguments(parser, *, resume: bool = False) -> None:
    """The ``--overwrite`` (and, where a command can continue, ``--resume``) options."""
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a non-empty --out folder (only once the new one is complete)")
    if resume:
        parser.add_argument("--resume", action="store_true",
                            help="continue an interrupted run (its <out>.partial) or a finished one")
