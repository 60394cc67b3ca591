"""A restricted unpickler for FLAME model files (and landmark embeddings): data, never code.

The official FLAME files (``generic_model.pkl`` of FLAME 2020, ``flame2023.pkl``) are Python 2
pickles holding NumPy arrays, chumpy ``Ch`` objects and a scipy sparse ``J_regressor``. A pickle can
name any global and call it, so :func:`load_pickle` resolves only the few globals such a file
needs — NumPy's array/dtype reconstruction, ``copy_reg._reconstructor``, ``set`` — and stands in
for chumpy and scipy.sparse with inert placeholder classes that only store their state. After
loading, the placeholders are turned into plain NumPy / scipy arrays. Anything else
(``os.system``, ``builtins.eval``, ``subprocess.Popen`` …) is refused with
:class:`UnsafePickleError` before it is called. Neither chumpy nor any module named by the file
is imported.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import PhysheadError


MAX_FILE_BYTES = 1 << 31     # official FLAME pickles are ~50 MB
MAX_NODES = 100_000          # containers + arrays + placeholders after loading (FLAME: < 100)
MAX_DEPTH = 100              # nesting of containers (FLAME: 3)


class PickleFileError(PhysheadError, pickle.UnpicklingError):
    """A pickle that is corrupt or whose structure is refused (a cycle, too many nodes, an array
    whose declared size does not match its data); the message names the file and the element."""


class UnsafePickleError(PickleFileError):
    """The pickle names a global that a FLAME file has no need for; nothing was called."""


class _Placeholder:
    """Inert stand-in for a chumpy or scipy.sparse object: it keeps its pickled state only."""

    module = ""
    name = ""
    _state = None  # NEWOBJ creates instances without __init__

    def __init__(self, *args, **kwargs):  # chumpy's __new__ args are ignored: data is in the state
        self._state = None

    def __setstate__(self, state):
        self._state = state

    def __reduce__(self):  # never re-pickle a placeholder (would lose what it stands for)
        raise TypeError(f"placeholder for {self.module}.{self.name} cannot be pickled")


_placeholder_classes: dict[tuple[str, str], type] = {}


def _placeholder(module: str, name: str) -> type:
    key = (module, name)
    if key not in _placeholder_classes:
        _placeholder_classes[key] = type(f"Placeholder_{name}", (_Placeholder,),
                                         {"module": module, "name": name})
    return _placeholder_classes[key]


class _ArrayState:
    """What ``numpy…_reconstruct(ndarray, shape, dtype)`` + BUILD would make, kept as data: the
    array is allocated only in :func:`_convert`, after its size was checked against its bytes."""

    _state = None

    def __setstate__(self, state):
        self._state = state

    def __reduce__(self):
        raise TypeError("an array placeholder cannot be pickled")


def _safe_array_reconstruct(cls, shape, dtype):
    """``numpy._core.multiarray._reconstruct`` for plain ndarrays (whose pickles pass shape (0,)
    here and the real shape in the BUILD state): refuses other classes and any non-empty shape
    (which NumPy would allocate at once)."""
    if cls is not np.ndarray:
        raise UnsafePickleError(f"numpy _reconstruct called with {cls!r}; refused")
    try:
        n = int(np.prod([int(s) for s in shape], dtype=np.float64))
    except (TypeError, ValueError):
        raise PickleFileError(f"numpy _reconstruct with shape {shape!r}") from None
    if n != 0:
        raise PickleFileError(f"numpy _reconstruct with shape {tuple(shape)}: an array pickle "
                              "passes its shape in its state, not here (refused before allocating)")
    return _ArrayState()


def _safe_reconstructor(cls, base, state):
    """``copy_reg._reconstructor`` restricted to placeholders and NumPy arrays."""
    if isinstance(cls, type) and issubclass(cls, _Placeholder):
        return cls()
    if cls is np.ndarray and base is object:
        return _ArrayState()   # allocated after its state's size is checked
    raise UnsafePickleError(f"copy_reg._reconstructor called with {cls!r}; refused")


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as Python 3 pickles use it for bytes (protocol < 3): text codecs only."""
    import codecs

    if str(encoding).lower().replace("_", "-") not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise UnsafePickleError(f"_codecs.encode with codec {encoding!r} refused")
    return codecs.encode(obj, encoding, errors)


def _safe_bytes(*args):
    """``bytes()`` as pickles of empty NumPy buffers use it; ``bytes(n)`` (n zeros) is refused."""
    if args and not isinstance(args[0], (bytes, bytearray, str)):
        raise UnsafePickleError(f"bytes() of a {type(args[0]).__name__} refused (only bytes/str)")
    return bytes(*args)


def _numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar  # NumPy 2
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core.multiarray import _reconstruct, scalar
    return _reconstruct, scalar


_SPARSE_MODULES = ("scipy.sparse.csc", "scipy.sparse.csr", "scipy.sparse._csc", "scipy.sparse._csr",
                   "scipy.sparse.compressed", "scipy.sparse._compressed", "scipy.sparse")
_SPARSE_NAMES = ("csc_matrix", "csr_matrix", "csc_array", "csr_array")


def _allowed_globals() -> dict[tuple[str, str], Any]:
    """The globals a model file may name. Python callables are fresh wrappers per load, so a
    file that BUILDs attributes onto one (legal pickle opcodes) cannot affect later loads."""
    _reconstruct, scalar = _numpy_reconstruct()
    out = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(mod, "_reconstruct")] = lambda *args: _safe_array_reconstruct(*args)
        out[(mod, "scalar")] = scalar
    for mod in ("numpy", "numpy.core.numeric"):
        out[(mod, "ndarray")] = np.ndarray
        out[(mod, "dtype")] = np.dtype
    out[("_codecs", "encode")] = lambda *args: _codecs_encode(*args)
    reconstructor = lambda *args: _safe_reconstructor(*args)  # noqa: E731
    for mod in ("copy_reg", "copyreg"):
        out[(mod, "_reconstructor")] = reconstructor
    for mod in ("__builtin__", "builtins"):
        out[(mod, "object")] = object
        out[(mod, "set")] = set
        out[(mod, "frozenset")] = frozenset
        out[(mod, "bytes")] = lambda *args: _safe_bytes(*args)
    return out


ALLOWED_DESCRIPTION = ("numpy array/dtype/scalar reconstruction, copy_reg._reconstructor, set, "
                       "chumpy.* objects (as plain arrays), scipy.sparse csc/csr matrices")


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file, encoding="latin1")
        self._source = source
        self._allowed = _allowed_globals()

    def find_class(self, module, name):
        if (module, name) in self._allowed:
            return self._allowed[(module, name)]
        if module == "chumpy" or module.startswith("chumpy."):
            return _placeholder(module, name)
        if module in _SPARSE_MODULES and name in _SPARSE_NAMES:
            return _placeholder("scipy.sparse", name)
        raise UnsafePickleError(
            f"{self._source}: refusing to load global '{module}.{name}' — a FLAME model file "
            f"only needs {ALLOWED_DESCRIPTION}. The file may be corrupt or malicious; nothing "
            f"it names was executed.")

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self._source}: persistent ids are not allowed in a model file")


class _Converter:
    """Turns the loaded object graph into plain data, each object **once** (memo by identity):
    a pickle that references one list twice at each of 40 levels stays 40 lists, not 2⁴⁰.
    Cycles, more than :data:`MAX_NODES` objects and nesting deeper than :data:`MAX_DEPTH` are
    refused, naming the element."""

    def __init__(self, source: str):
        self.source = source
        self.done: dict[int, Any] = {}
        self.active: set[int] = set()
        self.keep: list = []          # keeps converted inputs alive, so ids stay unique
        self.nodes = 0

    def __call__(self, obj, path=(), depth: int = 0) -> Any:
        """``path``: the element's keys from the top, as a nested tuple (a string only when an
        error names it: building it for every element would cost more than the conversion)."""
        if not isinstance(obj, _CONTAINERS):
            return obj
        key = id(obj)
        if key in self.done:
            return self.done[key]
        if key in self.active:
            raise PickleFileError(f"{self.source}: {_where(path)} contains itself (a reference "
                                  "cycle); a model file holds plain data")
        if depth > MAX_DEPTH:
            raise PickleFileError(f"{self.source}: {_where(path)} is nested deeper than {MAX_DEPTH} levels")
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise PickleFileError(f"{self.source}: more than {MAX_NODES} objects (at {_where(path)}); "
                                  "refused as no model file holds that many")
        self.active.add(key)
        try:
            out = self._convert(obj, path, depth + 1)
        finally:
            self.active.discard(key)
        self.done[key] = out
        self.keep.append(obj)
        return out

    def _convert(self, obj, path, depth):
        if isinstance(obj, _ArrayState):
            return self._array(obj, path, depth)
        if isinstance(obj, _Placeholder):
            return _convert_placeholder(obj, self.source, _where(path), self, depth)
        if isinstance(obj, dict):
            return {k: self(v, (path, k), depth) for k, v in obj.items()}
        if isinstance(obj, (list, tuple, set, frozenset)):
            return type(obj)(self(v, (path, i), depth) for i, v in enumerate(obj))
        if obj.dtype == object:
            flat = [self(v, path, depth) for v in obj.ravel()]
            if obj.ndim == 0:
                return flat[0]
            out = np.empty(len(flat), dtype=object)
            out[:] = flat
            return out.reshape(obj.shape)
        return obj

    def _array(self, obj: _ArrayState, path, depth):
        where = f"{self.source}: array {_where(path)}"
        try:
            _version, shape, dtype, fortran, raw = obj._state
            shape = tuple(int(s) for s in shape)
            dtype = np.dtype(dtype)
        except (TypeError, ValueError):
            raise PickleFileError(f"{where}: unreadable array state") from None
        if any(s < 0 for s in shape):
            raise PickleFileError(f"{where}: negative shape {shape}")
        n = int(np.prod(shape, dtype=np.float64)) if shape else 1
        order = "F" if fortran else "C"
        if dtype.hasobject:
            if not isinstance(raw, list) or len(raw) != n:
                raise PickleFileError(f"{where}: shape {shape} needs {n} objects, the file holds "
                                      f"{len(raw) if isinstance(raw, list) else 'none'}")
            out = np.empty(n, dtype=object)
            out[:] = [self(v, path, depth) for v in raw]
            return out.reshape(shape, order=order)
        if isinstance(raw, str):      # Python 2 pickles read with encoding="latin1"
            raw = raw.encode("latin1")
        if not isinstance(raw, (bytes, bytearray)):
            raise PickleFileError(f"{where}: array data of type {type(raw).__name__}")
        if n * dtype.itemsize != len(raw):   # checked before anything is allocated
            raise PickleFileError(f"{where}: shape {shape} of {dtype} needs {n * dtype.itemsize} "
                                  f"bytes, the file holds {len(raw)}")
        return np.frombuffer(bytearray(raw), dtype=dtype).reshape(shape, order=order)


_CONTAINERS = (_Placeholder, _ArrayState, dict, list, tuple, set, frozenset, np.ndarray)


def _where(path) -> str:
    """``((((), 'a'), 3), 'b')`` → ``['a'][3]['b']``."""
    keys = []
    while path:
        path, k = path
        keys.append(k)
    return "".join(f"[{k!r}]" for k in reversed(keys)) or "the top-level object"


def _convert(obj, source: str) -> Any:
    """Replace placeholders by arrays through dicts, lists and tuples (see :class:`_Converter`)."""
    return _Converter(source)(obj)


def _convert_placeholder(obj: _Placeholder, source: str, path: str, convert: _Converter, depth: int):
    state = obj._state if isinstance(obj._state, dict) else {}
    if obj.module == "scipy.sparse":
        import scipy.sparse as sp

        try:
            shape = tuple(int(s) for s in state.get("_shape", state.get("shape")))
            parts = tuple(np.asarray(convert(state[k], ((), f"{path}.{k}"), depth))
                          for k in ("data", "indices", "indptr"))
        except (KeyError, TypeError, ValueError) as e:
            raise PickleFileError(f"{source}: sparse matrix {path} lacks {e}") from None
        cls = sp.csc_matrix if obj.name.startswith("csc") else sp.csr_matrix
        try:
            return cls(parts, shape=shape)   # sparse: its shape costs nothing until densified
        except (ValueError, TypeError, OverflowError) as e:
            raise PickleFileError(f"{source}: sparse matrix {path}: {e}") from None
    # chumpy: a plain Ch keeps its value in 'x'; other Ch subclasses are expressions
    if "x" in state:
        return np.asarray(convert(state["x"], ((), path), depth), dtype=np.float64)
    raise PickleFileError(
        f"{source}: {path} is a chumpy expression ({obj.module}.{obj.name}) without a stored "
        f"value; re-save the model with plain arrays (e.g. as .npz)")


def load_pickle(path_or_bytes, source: str | None = None) -> Any:
    """Load a pickle of plain data through the restricted unpickler; chumpy → NumPy arrays.

    ``path_or_bytes`` is a path or the raw bytes. Raises :class:`UnsafePickleError` naming the
    refused global, or :class:`PickleFileError` (a ``pickle.UnpicklingError``) for a corrupt
    file or a refused structure (cycle, more than :data:`MAX_NODES` objects, an array whose
    shape does not match its bytes). Every array's size is checked before it is allocated.
    """
    if isinstance(path_or_bytes, (bytes, bytearray)):
        data, source = bytes(path_or_bytes), source or "<bytes>"
    else:
        source = source or str(path_or_bytes)
        size = Path(path_or_bytes).stat().st_size
        if size > MAX_FILE_BYTES:
            raise PickleFileError(f"{source}: {size} bytes, above the limit of {MAX_FILE_BYTES} "
                                  "for a model pickle")
        data = Path(path_or_bytes).read_bytes()
    try:
        obj = _RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
            KeyError, RecursionError, MemoryError, OverflowError) as e:
        raise PickleFileError(f"{source}: not a readable model pickle ({type(e).__name__}: {e})") from None
    return _convert(obj, source)


def load_object_npy(path) -> Any:
    """Load a ``.npy`` file holding a pickled object (e.g. FLAME's ``landmark_embedding.npy``).

    Reads the ``.npy`` header with NumPy, then the object payload with the restricted unpickler
    (``np.load(allow_pickle=True)`` would execute whatever the file names).
    """
    from ..io.npz import NpzError, read_npy

    try:
        size = Path(path).stat().st_size
        if size > MAX_FILE_BYTES:
            raise PickleFileError(f"{path}: {size} bytes, above the limit of {MAX_FILE_BYTES}")
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            _, _, dtype = read_header(fh)
            payload = fh.read() if dtype == object else None
    except (ValueError, OSError, EOFError) as e:
        raise PickleFileError(f"{path}: not a readable .npy ({e})") from None
    if payload is None:   # plain numbers: the size-checked reader
        try:
            return read_npy(path)
        except NpzError as e:
            raise PickleFileError(str(e)) from None
    arr = load_pickle(payload, source=str(path))
    if isinstance(arr, np.ndarray) and arr.dtype == object and arr.ndim == 0:
        return arr.item()
    return arr
