"""Find a libLLVM that Dr.Jit 1.5 can use, before Dr.Jit's LLVM backend starts.

Dr.Jit 1.5 aborts the whole interpreter ("LLVM ERROR: Cannot select ... fmaximum") with
LLVM 15 (Debian 12's default); LLVM 16 and newer work. Dr.Jit reads the library path from
``DRJIT_LIBLLVM_PATH`` when its LLVM backend first initialises, so this module must run before
any Dr.Jit array is made: ``import physhead_mi`` calls :func:`configure_libllvm` first thing.

The version of a candidate is read from its file name, or, where the name says nothing, by
loading it in a child process (loading a bad LLVM in this process could abort it).
"""

from __future__ import annotations

import glob
import os
import re
import subprocess
import sys
from dataclasses import dataclass

MIN_LLVM_MAJOR = 16
ENV_VAR = "DRJIT_LIBLLVM_PATH"
INSTALL_COMMAND = "apt-get install -y libllvm19"

# Newest first: Dr.Jit takes the first one that works.
_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)


class LLVMNotFoundError(RuntimeError):
    """No libLLVM that Dr.Jit can use was found (or the user's choice is too old)."""


@dataclass(frozen=True)
class LLVMChoice:
    path: str  # the library handed to Dr.Jit
    version: tuple[int, int, int] | None  # (major, minor, patch) where known
    source: str  # "DRJIT_LIBLLVM_PATH" (the user's), "search" or "unchecked"
    tried: tuple[str, ...]  # every candidate looked at, with why it was refused

    def describe(self) -> str:
        v = ".".join(map(str, self.version)) if self.version else "unknown version"
        return f"{self.path} (LLVM {v}, chosen by {self.source})"


def version_from_name(path: str) -> tuple[int, int, int] | None:
    """LLVM version from names like libLLVM-15.so.1, libLLVM.so.19.1, libLLVM-17.0.6.so."""
    name = os.path.basename(path)
    m = re.search(r"libLLVM-(\d+)(?:\.(\d+))?(?:\.(\d+))?", name) or re.search(
        r"libLLVM\.so\.(\d+)(?:\.(\d+))?(?:\.(\d+))?", name
    )
    if m is None:
        m = re.search(r"llvm-(\d+)/", path)
        if m is None:
            return None
    parts = [int(g) if g else 0 for g in m.groups()] + [0, 0]
    return tuple(parts[:3])  # type: ignore[return-value]


def version_by_loading(path: str, timeout: float = 20.0) -> tuple[int, int, int] | None:
    """Ask the library itself (``LLVMGetVersion``, LLVM >= 16) from a child process."""
    code = (
        "import ctypes,sys\n"
        "l=ctypes.CDLL(sys.argv[1])\n"
        "f=getattr(l,'LLVMGetVersion',None)\n"
        "if f is None: print('old'); sys.exit(0)\n"
        "a,b,c=(ctypes.c_uint() for _ in range(3))\n"
        "f(ctypes.byref(a),ctypes.byref(b),ctypes.byref(c)); print(a.value,b.value,c.value)\n"
    )
    try:
        out = subprocess.run(
            [sys.executable, "-c", code, path], capture_output=True, text=True, timeout=timeout
        )
    except (OSError, subprocess.SubprocessError):
        return None
    words = out.stdout.split()
    if out.returncode != 0 or not words:
        return None
    if words == ["old"]:
        return (MIN_LLVM_MAJOR - 1, 0, 0)  # no LLVMGetVersion: older than 16
    return tuple(int(w) for w in words[:3])  # type: ignore[return-value]


def library_version(path: str) -> tuple[int, int, int] | None:
    """Version from the (resolved) file name, else by loading it in a child process."""
    return (version_from_name(os.path.realpath(path)) or version_from_name(path)
            or version_by_loading(path))


def candidates() -> list[str]:
    """Every libLLVM shared library on the usual paths, newest version first."""
    found = {}
    for pattern in _SEARCH_GLOBS:
        for p in glob.glob(pattern):
            if os.path.isfile(p) and not p.endswith((".a", ".la")):
                found.setdefault(os.path.realpath(p), os.path.realpath(p))
    paths = list(found.values())
    paths.sort(key=lambda p: library_version(p) or (0, 0, 0), reverse=True)
    return paths


def install_hint() -> str:
    prefix = "" if hasattr(os, "geteuid") and os.geteuid() == 0 else "sudo "
    return (
        f"install one with:  {prefix}apt-get update && {prefix}{INSTALL_COMMAND}\n"
        f"or point {ENV_VAR} at a libLLVM {MIN_LLVM_MAJOR}+ shared library "
        "(e.g. /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1)"
    )


def choose_libllvm(environ: dict | None = None) -> LLVMChoice:
    """Pick the libLLVM for Dr.Jit; raise :class:`LLVMNotFoundError` rather than abort later."""
    env = os.environ if environ is None else environ
    user = env.get(ENV_VAR)
    if user:
        if not os.path.isfile(user):
            raise LLVMNotFoundError(f"{ENV_VAR}={user!r} is not a file.\n" + install_hint())
        v = library_version(user)
        if v is not None and v[0] < MIN_LLVM_MAJOR:
            raise LLVMNotFoundError(
                f"{ENV_VAR}={user!r} is LLVM {v[0]}: Dr.Jit 1.5 aborts the interpreter with "
                f"LLVM < {MIN_LLVM_MAJOR} ('Cannot select ... fmaximum').\n"
                "Unset it to let physhead-mi search, or " + install_hint()
            )
        return LLVMChoice(user, v, ENV_VAR, (user,))
    tried = []
    for p in candidates():
        v = library_version(p)
        if v is None:
            tried.append(f"{p} (version unknown)")
            continue
        if v[0] < MIN_LLVM_MAJOR:
            tried.append(f"{p} (LLVM {v[0]}, too old)")
            continue
        return LLVMChoice(p, v, "search", tuple(tried + [p]))
    listed = "\n  ".join(tried) if tried else "(no libLLVM found on the usual paths)"
    raise LLVMNotFoundError(
        f"No libLLVM >= {MIN_LLVM_MAJOR} found for Dr.Jit's LLVM (CPU) backend. Tried:\n  "
        f"{listed}\n" + install_hint()
    )


_choice: LLVMChoice | None = None
_error: LLVMNotFoundError | None = None
# Handed to Dr.Jit when no good libLLVM exists: its LLVM backend then stays off and raises a
# Python error, instead of loading a bad LLVM that would abort the interpreter.
DISABLED_PATH = "/nonexistent/physhead-mi-found-no-usable-libLLVM.so"


def configure_libllvm() -> LLVMChoice:
    """Set ``DRJIT_LIBLLVM_PATH`` for this process (once) and return what was chosen.

    Raises :class:`LLVMNotFoundError` (now and on every later call) if nothing usable exists;
    the LLVM backend is then disabled so that nothing can abort the process.
    """
    global _choice, _error
    if _error is not None:
        raise _error
    if _choice is None:
        if sys.platform == "win32":  # Dr.Jit finds LLVM-C.dll itself
            _choice = LLVMChoice(os.environ.get(ENV_VAR, "LLVM-C.dll"), None, "unchecked", ())
        else:
            try:
                _choice = choose_libllvm()
            except LLVMNotFoundError as e:
                _error = e
                os.environ[ENV_VAR] = DISABLED_PATH
                raise
            os.environ[ENV_VAR] = _choice.path
    return _choice


# ---------------------------------------------------------------- the LLVM backend's packet width

#: drjit-core 1.5 entry points (C++ linkage: no Python binding sets the width)
_WIDTH_SYMBOLS = {"set": "_Z19jit_llvm_set_targetPKcS0_j", "cpu": "_Z19jit_llvm_target_cpuv",
                  "features": "_Z24jit_llvm_target_featuresv", "width": "_Z21jit_llvm_vector_widthv"}
_width_api = None


def _width_functions():
    """ctypes handles on drjit-core's target getters and setter, or None where missing."""
    global _width_api
    if _width_api is None:
        import ctypes

        import drjit

        try:
            lib = ctypes.CDLL(os.path.join(os.path.dirname(drjit.__file__), "libdrjit-core.so"))
            f = {k: getattr(lib, name) for k, name in _WIDTH_SYMBOLS.items()}
        except (OSError, AttributeError):
            _width_api = False
            return None
        f["cpu"].restype = f["features"].restype = ctypes.c_char_p
        f["width"].restype = ctypes.c_uint32
        f["set"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
        f["set"].restype = None
        _width_api = f
    return _width_api or None


_native_width = None


def packet_width() -> int | None:
    """The LLVM backend's current packet width (floats per kernel lane group), None if unknown."""
    f = _width_functions()
    return int(f["width"]()) if f else None


def native_packet_width() -> int | None:
    """The packet width Dr.Jit chose for this CPU (the width outside any :class:`packet_width_set`)."""
    global _native_width
    if _native_width is None:
        _native_width = packet_width()
    return _native_width


class packet_width_set:
    """Context: Dr.Jit's LLVM kernels traced, compiled and launched inside it work on packets of
    ``width`` lanes (a power of two; the native width is 16 with AVX-512, a multiple of it unrolls
    each operation over several registers), then the previous width is restored.

    A packet of 4 × 16 lanes runs every instruction on 4 registers: 4 independent dependency
    chains, which the CPU overlaps where one chain alone leaves it waiting on latencies (the strand
    simulator's follow-the-leader pass). Register pressure grows with the width. The setting is
    Dr.Jit's process-wide target (``jit_llvm_set_target``, through ``ctypes``): hold the context
    only around a call, from one thread. ``width`` None or where the entry points are missing
    (``supported`` False): nothing changes.
    """

    def __init__(self, width: int | None):
        if width is not None and (width < 1 or width & (width - 1)):
            raise ValueError(f"packet width must be a power of two, got {width}")
        self.width = width
        self.supported = _width_functions() is not None
        self._saved = None

    def __enter__(self):
        native_packet_width()  # noted before the first change
        f = _width_functions()
        if self.width is not None and f is not None:
            old = (f["cpu"](), f["features"](), int(f["width"]()))
            if old[2] != self.width:
                self._saved = old
                f["set"](old[0], old[1], self.width)
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            _width_functions()["set"](*self._saved)
            self._saved = None
        return False


def main() -> int:
    """``python -m physhead_mi.llvm [--install]``: report the choice; install libllvm19 if asked."""
    install = "--install" in sys.argv[1:]
    try:
        choice = choose_libllvm()
    except LLVMNotFoundError as e:
        if not install:
            print(f"physhead-mi: {e}", file=sys.stderr)
            return 1
        is_debian = os.path.exists("/etc/debian_version")
        if not (is_debian and hasattr(os, "geteuid") and os.geteuid() == 0):
            print(f"physhead-mi: {e}\n(not root on Debian: run the command above yourself)",
                  file=sys.stderr)
            return 1
        print(f"physhead-mi: no usable libLLVM; running: apt-get update && {INSTALL_COMMAND}")
        for cmd in (["apt-get", "update", "-qq"], INSTALL_COMMAND.split()):
            if subprocess.run(cmd).returncode != 0:
                print(f"physhead-mi: '{' '.join(cmd)}' failed", file=sys.stderr)
                return 1
        choice = choose_libllvm()
    print(f"physhead-mi: Dr.Jit will use libLLVM {choice.describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
