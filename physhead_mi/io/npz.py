"""Reading ``.npz`` archives from untrusted files: lazily, only the members asked for, sizes first.

``np.load(path)`` on an ``.npz`` reads a member when it is indexed, but a member's header may
declare any shape: NumPy allocates the whole array before reading a byte of it (a 1 kB file whose
header claims 10¹² values raises ``MemoryError`` after trying). :class:`NpzReader` reads the
member's header itself and checks, **before allocating**:

- the dtype holds no Python objects (those would need pickle: refused);
- ``shape × itemsize`` plus the header is exactly the member's size in the zip directory;
- that size is at most ``max_member_bytes`` (default :data:`MAX_MEMBER_BYTES`, 2 GiB) and at most
  :data:`MAX_DEFLATE_RATIO` times its compressed size (a zip bomb is refused unread).

Members never asked for are never decompressed. Every failure raises :class:`NpzError` naming
the file and the member; readers wrap it in their own domain error.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np

from ..errors import PhysheadError

MAX_MEMBER_BYTES = 1 << 31
MAX_DEFLATE_RATIO = 1100      # deflate cannot exceed ~1032:1
MAX_HEADER_BYTES = 1 << 16


class NpzError(PhysheadError, ValueError):
    """An ``.npz`` (or one of its members) that cannot be read safely; names file and member."""


def _checked_header(fh, where: str, data_bytes: int, limit: int):
    """``(shape, fortran, dtype, count)`` of the array whose header starts at ``fh``, refused
    unless its dtype holds no objects and ``count × itemsize`` is exactly the ``data_bytes`` that
    follow the header (and at most ``limit``): checked before anything is allocated."""
    shape, fortran, dtype = _read_header(fh, where)
    if dtype.hasobject:
        raise NpzError(f"{where} holds Python objects (a ragged list?), which would need pickle: "
                       "refused for untrusted files")
    count = math.prod(int(s) for s in shape)
    nbytes = count * dtype.itemsize
    have = data_bytes - fh.tell()
    if nbytes != have or nbytes > limit:
        raise NpzError(f"{where}: header declares shape {tuple(shape)} of {dtype} ({nbytes} bytes) "
                       f"but holds {have} bytes of data" + (f" (limit {limit})" if nbytes > limit else ""))
    return shape, fortran, dtype, count


def _read_header(fh, where: str):
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(fh, max_header_size=MAX_HEADER_BYTES)
        if version == (2, 0):
            return np.lib.format.read_array_header_2_0(fh, max_header_size=MAX_HEADER_BYTES)
        return np.lib.format._read_array_header(fh, version, max_header_size=MAX_HEADER_BYTES)
    except (ValueError, EOFError, OSError, zipfile.BadZipFile, SyntaxError) as e:
        raise NpzError(f"{where}: not a readable .npy header ({e})") from None


class NpzReader:
    """``with NpzReader(path) as z: z.files, "key" in z, z["key"]`` — like ``np.load`` of an
    ``.npz``, but bounded (see the module docstring) and lazy."""

    def __init__(self, path, *, max_member_bytes: int = MAX_MEMBER_BYTES):
        self.path = Path(path)
        self.max_member_bytes = int(max_member_bytes)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
            raise NpzError(f"{self.path}: not a readable .npz ({e})") from None
        self._members = {}
        for info in self._zip.infolist():
            name = info.filename
            self._members[name[:-4] if name.endswith(".npy") else name] = info
        self.files = list(self._members)

    def __enter__(self) -> "NpzReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()

    def __contains__(self, key) -> bool:
        return key in self._members

    def get(self, key, default=None):
        return self[key] if key in self else default

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._members:
            raise KeyError(key)
        info = self._members[key]
        where = f"{self.path}: member {key!r}"
        if info.file_size > self.max_member_bytes:
            raise NpzError(f"{where} is {info.file_size} bytes uncompressed, above the limit of "
                           f"{self.max_member_bytes} bytes")
        if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
            raise NpzError(f"{where}: stored member of {info.file_size} bytes has "
                           f"{info.compress_size} bytes in the archive")
        if info.file_size > MAX_DEFLATE_RATIO * max(info.compress_size, 1) + 4096:
            raise NpzError(f"{where}: {info.file_size} bytes from {info.compress_size} compressed "
                           f"is beyond any real compression ratio (a zip bomb?); refused unread")
        try:
            with self._zip.open(info) as fh:
                shape, fortran, dtype, n = _checked_header(fh, where, info.file_size,
                                                           self.max_member_bytes)
                nbytes = n * dtype.itemsize
                out = np.empty(n, dtype=dtype)
                view = memoryview(out).cast("B") if nbytes else None
                got = 0
                while got < nbytes:
                    k = fh.readinto(view[got:])
                    if not k:
                        raise NpzError(f"{where}: truncated ({got} of {nbytes} bytes)")
                    got += k
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
            if isinstance(e, NpzError):
                raise
            raise NpzError(f"{where}: not readable ({type(e).__name__}: {e})") from None
        return out.reshape(shape, order="F" if fortran else "C")


def read_npz_members(path, keys=None, *, max_member_bytes: int = MAX_MEMBER_BYTES) -> dict:
    """``{key: array}`` for ``keys`` present in the archive (all members when ``keys`` is None)."""
    with NpzReader(path, max_member_bytes=max_member_bytes) as z:
        return {k: z[k] for k in (z.files if keys is None else keys) if k in z}


def read_npy(path, *, max_bytes: int = MAX_MEMBER_BYTES) -> np.ndarray:
    """One ``.npy`` file, header checked against the file's size before allocating (no pickle)."""
    path = Path(path)
    where = str(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            shape, fortran, dtype, n = _checked_header(fh, where, size, max_bytes)
            out = np.fromfile(fh, dtype=dtype, count=n)
    except OSError as e:
        raise NpzError(f"{where}: cannot read ({e.strerror or e})") from None
    return out.reshape(shape, order="F" if fortran else "C")
