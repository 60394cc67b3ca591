"""Fitting stage types: the ``type`` of a scene's ``<fit>`` element → the module that defines it.

A stage module exposes ``Stage``, a class following :class:`physhead_mi.optim.loop.FitStage`
(its ``Config`` dataclass is the ``<model>`` element's keys). Modules are imported when a scene
names them, so a stage whose module is not there yet is simply not offered. Later stages
(``head``, ``hair``, ``texture``) add one line here.
"""

from __future__ import annotations

import importlib

STAGE_MODULES = {
    "colors": "physhead_mi.optim.colors",
    "head": "physhead_mi.optim.head_stage",
    "hair": "physhead_mi.optim.hair",
}


def stage_names() -> list[str]:
    return sorted(STAGE_MODULES)


def stage_class(name: str):
    """The ``Stage`` class of stage type ``name``; ``KeyError`` listing the known types."""
    if name not in STAGE_MODULES:
        raise KeyError(f"unknown fitting stage type {name!r}; allowed: {', '.join(stage_names())}")
    return importlib.import_module(STAGE_MODULES[name]).Stage
