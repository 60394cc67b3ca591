"""physhead-mi: simulation-ready Gaussian head avatars on Mitsuba 3 and Dr.Jit.

Importing this package picks a working libLLVM for Dr.Jit (before Dr.Jit's LLVM backend starts)
and, if a Mitsuba variant is already set, registers the project's plugins. It never picks a
variant itself: call :func:`physhead_mi.set_variant` (or ``mi.set_variant`` then
:func:`physhead_mi.register_plugins`).
"""

import warnings as _warnings

from .llvm import LLVMNotFoundError, configure_libllvm as _configure_libllvm

try:
    _configure_libllvm()
except LLVMNotFoundError as _e:  # set_variant() raises it again; the CLI reports it
    _warnings.warn(str(_e), RuntimeWarning, stacklevel=2)

from .variant import DEFAULT_VARIANT, current_variant, register_plugins, set_variant  # noqa: E402

__version__ = "0.1.0"
__all__ = ["DEFAULT_VARIANT", "LLVMNotFoundError", "current_variant", "register_plugins", "set_variant"]

if current_variant() is not None:
    register_plugins()
