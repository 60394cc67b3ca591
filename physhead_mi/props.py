"""Typed, validated reading of Mitsuba plugin properties (one helper for every plugin).

A plugin declares its parameters once as a tuple of :class:`Param`; :func:`read_props` reads
each through ``props.get`` (so the same keys work from XML and ``mi.load_dict``), checks ranges
and choices, and refuses any key it does not know, listing the allowed ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

from .errors import PhysheadError


class PluginParameterError(PhysheadError, ValueError):
    """A bad plugin parameter; the message names the plugin, the key and what is allowed."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    doc: str = ""
    choices: Sequence[Any] | None = None
    low: float | None = None  # inclusive bounds
    high: float | None = None
    convert: Callable[[Any], Any] | None = None


# keys Mitsuba itself puts on (or reads from) every plugin
_ALWAYS_ALLOWED = {"id", "type"}


def read_props(props, plugin: str, params: Sequence[Param], extra_ok: Callable[[str], bool] | None = None) -> dict:
    """Read ``params`` from ``props`` (an ``mi.Properties``); return ``{name: value}``.

    ``extra_ok(key)`` may accept further keys (e.g. nested objects) the plugin reads itself.
    """
    allowed = {p.name for p in params}
    unknown = [k for k in props.keys() if k not in allowed and k not in _ALWAYS_ALLOWED
               and not (extra_ok and extra_ok(k))]
    if unknown:
        raise PluginParameterError(
            f"{plugin}: unknown parameter(s) {', '.join(map(repr, unknown))}; "
            f"allowed: {', '.join(sorted(allowed))}"
        )
    out = {}
    for p in params:
        value = props.get(p.name, p.default) if p.name in props else p.default
        if p.convert is not None and value is not None:
            value = p.convert(value)
        if p.choices is not None and value not in p.choices:
            raise PluginParameterError(
                f"{plugin}: {p.name}={value!r} is not allowed; choose one of "
                f"{', '.join(map(repr, p.choices))}"
            )
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if (p.low is not None and value < p.low) or (p.high is not None and value > p.high):
                lo = "-inf" if p.low is None else p.low
                hi = "inf" if p.high is None else p.high
                raise PluginParameterError(
                    f"{plugin}: {p.name}={value!r} is out of range [{lo}, {hi}]"
                )
        out[p.name] = value
    return out
