"""The one place that chooses the Mitsuba/Dr.Jit variant.

``llvm_ad_rgb`` (CPU) by default; ``cuda_ad_rgb`` through ``--variant`` on the CLI or the
``PHYSHEAD_VARIANT`` environment variable. Entry points (CLI, scripts, the test fixture) call
:func:`set_variant`; library code never does.
"""

from __future__ import annotations

import os

from .errors import PhysheadError

DEFAULT_VARIANT = "llvm_ad_rgb"
ENV_VAR = "PHYSHEAD_VARIANT"
SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")


class VariantError(PhysheadError, RuntimeError):
    """The requested variant does not exist or cannot run on this machine."""


def current_variant() -> str | None:
    import mitsuba as mi

    return mi.variant()


def requested_variant(name: str | None = None) -> str:
    """The variant an entry point should use: the argument, else $PHYSHEAD_VARIANT, else default."""
    return name or os.environ.get(ENV_VAR) or DEFAULT_VARIANT


def set_variant(name: str | None = None) -> str:
    """Set the Mitsuba variant (argument > $PHYSHEAD_VARIANT > llvm_ad_rgb) and register plugins.

    Raises :class:`VariantError` naming the allowed variants, or saying why one cannot run.
    """
    name = requested_variant(name)
    if name.startswith("llvm"):
        from .llvm import configure_libllvm

        configure_libllvm()  # raises LLVMNotFoundError with what it tried and how to fix it

    import drjit as dr
    import mitsuba as mi

    if name not in SUPPORTED_VARIANTS:
        raise VariantError(
            f"unknown variant {name!r}; physhead-mi supports {', '.join(SUPPORTED_VARIANTS)}"
        )
    if name not in mi.variants():
        raise VariantError(f"variant {name!r} is not compiled into this Mitsuba build")
    backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM
    if not dr.has_backend(backend):
        why = (
            "no CUDA device or driver found (use llvm_ad_rgb on a CPU)"
            if backend == dr.JitBackend.CUDA
            else "Dr.Jit's LLVM backend failed to start (run `physhead-mi doctor`)"
        )
        raise VariantError(f"variant {name!r} cannot run here: {why}")
    mi.set_variant(name)
    register_plugins()
    return name


_plugin_names: list[str] = []  # what the last registration registered (plugin type names)


def register_plugins() -> list[str]:
    """Register every plugin under ``physhead_mi.plugins`` for the current variant (idempotent).

    The only place in the core that imports the plugins: entry points reach it through
    :func:`set_variant`; the rest of the core asks :func:`registered_plugin_names`.
    """
    from .plugins import register_all, registered_plugin_names as _names

    modules = register_all()
    _plugin_names[:] = _names()
    return modules


def registered_plugin_names() -> list[str]:
    """Plugin type names registered by :func:`register_plugins` (empty before it ran)."""
    return list(_plugin_names)
