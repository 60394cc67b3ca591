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


class UnsafePickleError(pickle.UnpicklingError):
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


def _safe_reconstructor(cls, base, state):
    """``copy_reg._reconstructor`` restricted to placeholders and NumPy arrays."""
    if isinstance(cls, type) and issubclass(cls, _Placeholder):
        return cls()
    if cls is np.ndarray and base is object:
        return np.ndarray.__new__(cls, (0,))
    raise UnsafePickleError(f"copy_reg._reconstructor called with {cls!r}; refused")


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as Python 3 pickles use it for bytes (protocol < 3): text codecs only."""
    import codecs

    if str(encoding).lower().replace("_", "-") not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise UnsafePickleError(f"_codecs.encode with codec {encoding!r} refused")
    return codecs.encode(obj, encoding, errors)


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
        out[(mod, "_reconstruct")] = _reconstruct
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


def _convert(obj, source: str, path: str = "") -> Any:
    """Replace placeholders by arrays, recursively through dicts, lists and tuples."""
    if isinstance(obj, _Placeholder):
        return _convert_placeholder(obj, source, path)
    if isinstance(obj, dict):
        return {k: _convert(v, source, f"{path}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_convert(v, source, f"{path}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, np.ndarray) and obj.dtype == object:
        flat = [_convert(v, source, path) for v in obj.ravel()]
        if obj.ndim == 0:
            return flat[0]
        out = np.empty(len(flat), dtype=object)
        out[:] = flat
        return out.reshape(obj.shape)
    return obj


def _convert_placeholder(obj: _Placeholder, source: str, path: str):
    state = obj._state if isinstance(obj._state, dict) else {}
    if obj.module == "scipy.sparse":
        import scipy.sparse as sp

        try:
            shape = tuple(int(s) for s in state.get("_shape", state.get("shape")))
            parts = (np.asarray(state["data"]), np.asarray(state["indices"]), np.asarray(state["indptr"]))
        except (KeyError, TypeError) as e:
            raise pickle.UnpicklingError(f"{source}: sparse matrix {path} lacks {e}") from None
        cls = sp.csc_matrix if obj.name.startswith("csc") else sp.csr_matrix
        return cls(parts, shape=shape)
    # chumpy: a plain Ch keeps its value in 'x'; other Ch subclasses are expressions
    if "x" in state:
        return np.asarray(_convert(state["x"], source, path), dtype=np.float64)
    raise pickle.UnpicklingError(
        f"{source}: {path} is a chumpy expression ({obj.module}.{obj.name}) without a stored "
        f"value; re-save the model with plain arrays (e.g. as .npz)")


def load_pickle(path_or_bytes, source: str | None = None) -> Any:
    """Load a pickle of plain data through the restricted unpickler; chumpy → NumPy arrays.

    ``path_or_bytes`` is a path or the raw bytes. Raises :class:`UnsafePickleError` naming the
    refused global, or :class:`pickle.UnpicklingError` for a corrupt file.
    """
    if isinstance(path_or_bytes, (bytes, bytearray)):
        data, source = bytes(path_or_bytes), source or "<bytes>"
    else:
        source = source or str(path_or_bytes)
        data = Path(path_or_bytes).read_bytes()
    try:
        obj = _RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise pickle.UnpicklingError(f"{source}: not a readable model pickle ({type(e).__name__}: {e})") from None
    return _convert(obj, source)


def load_object_npy(path) -> Any:
    """Load a ``.npy`` file holding a pickled object (e.g. FLAME's ``landmark_embedding.npy``).

    Reads the ``.npy`` header with NumPy, then the object payload with the restricted unpickler
    (``np.load(allow_pickle=True)`` would execute whatever the file names).
    """
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        _, _, dtype = read_header(fh)
        if dtype != object:
            fh.seek(0)
            return np.load(fh, allow_pickle=False)
        payload = fh.read()
    arr = load_pickle(payload, source=str(path))
    if isinstance(arr, np.ndarray) and arr.dtype == object and arr.ndim == 0:
        return arr.item()
    return arr
