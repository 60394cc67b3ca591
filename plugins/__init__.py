"""Mitsuba plugins of physhead-mi, installed as ``physhead_mi.plugins``.

Each module in ``integrators/`` and ``shapes/`` defines one plugin on the classes of the current
Mitsuba variant and registers it in its last line (``mi.register_integrator(...)`` /
``mi.register_shape(...)``). A new plugin needs nothing but its file: :func:`register_all`
discovers the modules. Plugin classes derive from variant-specific Mitsuba classes, so when the
variant changes the modules are re-imported.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import mitsuba as mi

_SUBPACKAGES = ("integrators", "shapes")
_registered: dict[str, str] = {}  # module name -> variant it was registered for


def plugin_modules() -> list[str]:
    names = []
    for sub in _SUBPACKAGES:
        pkg = importlib.import_module(f"{__name__}.{sub}")
        for info in pkgutil.iter_modules(pkg.__path__):
            if not info.name.startswith("_"):
                names.append(f"{pkg.__name__}.{info.name}")
    return sorted(names)


def register_all() -> list[str]:
    """Import (or re-import for a new variant) every plugin module; returns their names."""
    variant = mi.variant()
    if variant is None:
        raise RuntimeError("set a Mitsuba variant before registering plugins "
                           "(physhead_mi.set_variant())")
    names = plugin_modules()
    for name in names:
        if _registered.get(name) == variant:
            continue
        if name in sys.modules:
            importlib.reload(sys.modules[name])
        else:
            importlib.import_module(name)
        _registered[name] = variant
    return names


def registered_plugin_names() -> list[str]:
    """Names of the plugins these modules register (their ``PLUGIN_NAME`` attributes)."""
    out = []
    for name in _registered:
        mod = sys.modules.get(name)
        if mod is not None and hasattr(mod, "PLUGIN_NAME"):
            out.append(mod.PLUGIN_NAME)
    return sorted(out)
