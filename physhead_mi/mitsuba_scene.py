"""Loading Mitsuba scene files with errors that name the file, the element and what is allowed.

Mitsuba's parser already refuses unknown plugins, unread parameters and bad values; its messages
carry the position but not always what would have been allowed. :func:`load_scene` adds that.
Plugins of this project validate their own parameters with :func:`physhead_mi.props.read_props`.
"""

from __future__ import annotations

import difflib
import os
import re
from pathlib import Path

import mitsuba as mi

from .errors import PhysheadError
from .variant import registered_plugin_names


class SceneError(PhysheadError, ValueError):
    """A scene file that cannot be loaded; the message names file, line and element."""


def parse_defines(items: list[str] | None) -> dict[str, str]:
    """``["spp=16", "res=64"]`` (the CLI's ``-D key=value``) -> ``{"spp": "16", "res": "64"}``."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SceneError(f"-D expects key=value, got {item!r}")
        out[key.strip()] = value
    return out


def known_plugin_names() -> list[str]:
    """Built-in Mitsuba plugins (from the plugin folder) and Python-registered ones."""
    names = set()
    plugin_dir = Path(mi.__file__).parent / "plugins"
    for p in plugin_dir.glob("*.so"):
        names.add(p.stem)
    for p in plugin_dir.glob("*.dll"):
        names.add(p.stem)
    # Mitsuba's own Python integrators
    names.update({"prb", "prb_basic", "prb_projective", "direct_projective", "volprim_rf",
                  "volprim_rf_basic", "prbvolpath", "volprim_prb", "volprim_prb_basic"})
    names.update(registered_plugin_names())
    return sorted(names)


_POS = re.compile(r"(?:At|While loading|Error while loading) (?P<file>.+?) \(line (?P<line>\d+), col (?P<col>\d+)\)")
_UNKNOWN = re.compile(r'Plugin "(?P<name>[^"]+)" not found')
_KIND = re.compile(r'(?P<kind>\w+) plugin of type "(?P<type>[^"]+)"')


def explain_parser_error(path: str, message: str) -> str:
    """Turn Mitsuba's parser message into one that names file, element and the allowed values."""
    where = f"scene file {path}"
    m = _POS.search(message)
    if m:
        where = f"{m['file']}, line {m['line']}, column {m['col']}"
    element = ""
    k = _KIND.search(message)
    if k:
        element = f' in <{k["kind"]} type="{k["type"]}">'
    u = _UNKNOWN.search(message)
    if u:
        name = u["name"]
        known = known_plugin_names()
        close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        return (f"{where}{element}: unknown plugin type {name!r}.{hint}\n"
                f"Known plugin types: {', '.join(known)}")
    if "Traceback (most recent call last):" in message:
        # a Python plugin raised: keep Mitsuba's context and the exception line, not the traceback
        head, _, tb = message.partition("Traceback (most recent call last):")
        last = [ln for ln in tb.strip().splitlines() if ln.strip()][-1].strip()
        message = head.rstrip() + " " + last
    detail = message.split("): ", 1)[-1] if "): " in message else message
    detail = re.sub(r"^\[[\w.]+:\d+\]\s*", "", detail.strip())
    return f"{where}{element}: {detail}"


def load_scene(path: str | os.PathLike, **defines):
    """``mi.load_file`` with ``$key`` substitutions, raising :class:`SceneError` on any problem."""
    path = str(path)
    if not os.path.isfile(path):
        raise SceneError(f"scene file not found: {path}")
    if mi.variant() is None:
        raise SceneError("no Mitsuba variant set: call physhead_mi.set_variant() first")
    try:
        return mi.load_file(path, **{k: str(v) for k, v in defines.items()})
    except SceneError:
        raise
    except Exception as e:  # Mitsuba raises RuntimeError (C++) or the plugin's own error
        raise SceneError(explain_parser_error(path, str(e))) from None
