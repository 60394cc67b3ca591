"""Reading our own elements of a Mitsuba-syntax XML scene file (``<capture>``, ``<simulation>``).

Mitsuba's parser does not know these elements, so they are read here with Mitsuba's rules:

- :func:`parse_xml` turns the text into a tree of :class:`Node` with line numbers (expat);
- :class:`Reader` keeps the ``<default name value>`` table (:meth:`Reader.read_defaults`),
  substitutes ``$name`` in attributes (:meth:`Reader.attr`), reads typed value elements
  (:meth:`Reader.value`) and maps the value children of an element onto a dataclass
  (:meth:`Reader.fill`).

Value kinds (:func:`field_kind` derives one from a dataclass field's type):

=========  ================================  =====================================================
kind       elements                          ``value="..."``
=========  ================================  =====================================================
``int``    ``<integer>``                     an integer
``float``  ``<float>``, ``<integer>``        a finite number
``bool``   ``<boolean>``                     ``true``/``false``/``1``/``0`` (any case)
``str``    ``<string>``                      any text
``vector`` ``<vector>``, ``<point>``         one or more finite numbers, ``"a, b, c"``
``vec3``   ``<vector>``, ``<point>``         three finite numbers, one number (repeated), or
                                             ``x= y= z=`` attributes (missing ones are 0)
=========  ================================  =====================================================

``Reader(..., rgb=True)`` also accepts ``<rgb>`` for the vector kinds. A field's metadata
(:func:`meta`) may give an inclusive range (``low``, ``high``), allowed values (``choices``) and
``doc`` (quoted in the range error). Every error is raised as the caller's exception class (a subclass of
:class:`physhead_mi.mitsuba_scene.SceneError`) and names the file, the line, the element and what is
allowed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import xml.parsers.expat
from dataclasses import dataclass, field

__all__ = ["Node", "parse_xml", "Reader", "field_kind", "meta", "VALUE_TAGS"]

#: Value elements understood by :class:`Reader` (``<rgb>`` only with ``rgb=True``).
VALUE_TAGS = ("boolean", "float", "integer", "point", "rgb", "string", "vector")

_TAGS = {"int": ("integer",), "float": ("float", "integer"), "bool": ("boolean",),
         "str": ("string",), "vector": ("vector", "point"), "vec3": ("vector", "point")}
_WHAT = {"int": "an integer", "float": "a number", "bool": "true/false",
         "vector": "a list of numbers", "vec3": "3 numbers"}
_SCALARS = {"int": "int", "float": "float", "bool": "bool", "str": "str"}


@dataclass
class Node:
    """One XML element: tag, attributes (raw, before ``$name`` substitution), 1-based line."""
    tag: str
    attrs: dict
    line: int
    children: list = field(default_factory=list)


def parse_xml(text: str, path: str, error: type[Exception]) -> Node:
    """The root :class:`Node` of ``text``; malformed XML raises ``error`` naming file and line."""
    parser = xml.parsers.expat.ParserCreate()
    stack: list[Node] = []
    root: list[Node] = []

    def start(tag, attrs):
        node = Node(tag, dict(attrs), parser.CurrentLineNumber)
        (stack[-1].children if stack else root).append(node)
        stack.append(node)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        parser.Parse(text, True)
    except xml.parsers.expat.ExpatError as e:
        raise error(f"{path}, line {e.lineno}, column {e.offset}: not valid XML "
                    f"(malformed XML: {xml.parsers.expat.ErrorString(e.code)})") from None
    return root[0]


def meta(doc: str, low: float | None = None, high: float | None = None, choices=None) -> dict:
    """Field metadata :meth:`Reader.value` checks: documentation, inclusive range, allowed values.
    Use as ``x: float = field(default=1.0, metadata=meta("metres", 0.0, 2.0))``."""
    return {"doc": doc, "low": low, "high": high, "choices": choices}


def field_kind(f: dataclasses.Field) -> str:
    """The value kind of a dataclass field: ``int``/``float``/``bool``/``str`` by name, ``vec3``
    for ``Vec3`` / ``tuple[float, float, float]``, ``vector`` (any length) for anything else."""
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if t in _SCALARS:
        return _SCALARS[t]
    if t == "Vec3" or re.fullmatch(r"tuple\[float, float, float\]", str(f.type)):
        return "vec3"
    return "vector"


def _parse(kind: str, parts: list):
    """The value of ``parts`` (strings) as ``kind``, or None where they cannot be read."""
    try:
        if kind == "int":
            return int(parts[0])
        if kind == "bool":
            return {"true": True, "1": True, "false": False, "0": False}.get(parts[0].lower())
        if kind == "float":
            return float(parts[0])
        vals = [float(s) for s in parts]
    except ValueError:
        return None
    if kind == "vec3" and len(vals) == 1:
        vals = vals * 3  # Mitsuba: value="0.5" is (0.5, 0.5, 0.5)
    if not vals or (kind == "vec3" and len(vals) != 3):
        return None
    return tuple(vals)


class Reader:
    """Reads one document with Mitsuba's ``<default>`` / ``$name`` rules.

    ``error``: exception class to raise. ``rgb``: accept ``<rgb>`` for vectors. ``name_pattern``:
    what may follow ``$`` (a ``$`` not followed by a match is left as it is).
    """

    def __init__(self, path: str, error: type[Exception], defines: dict | None = None, *,
                 rgb: bool = False, name_pattern: str = r"\w+"):
        self.path, self.error, self.rgb = path, error, rgb
        self.defines = {k: str(v) for k, v in (defines or {}).items()}
        self._sub = re.compile(r"\$(" + name_pattern + ")")

    # -- messages
    def element(self, node: Node) -> str:
        """``<tag>``, or ``<tag type='t'>`` where the element has a type."""
        t = f" type={node.attrs['type']!r}" if "type" in node.attrs else ""
        return f"<{node.tag}{t}>"

    def fail(self, node: Node, msg: str):
        raise self.error(f"{self.path}, line {node.line}, {self.element(node)}: {msg}")

    def value_tags(self) -> tuple:
        return tuple(t for t in VALUE_TAGS if self.rgb or t != "rgb")

    # -- defaults and substitution
    def read_defaults(self, nodes: list, overrides: dict, first_wins: bool = False) -> None:
        """Add ``<default>`` elements (``nodes``) to the table, then ``overrides`` (which win).
        A name given twice keeps its first value with ``first_wins``, else its last."""
        for d in nodes:
            name = d.attrs.get("name")
            if not name or "value" not in d.attrs:
                self.fail(d, "<default> needs name=\"...\" and value=\"...\"")
            if not (first_wins and name in self.defines):
                self.defines[name] = d.attrs["value"]
        self.defines.update({k: str(v) for k, v in overrides.items()})

    def attr(self, node: Node, key: str, default: str | None = None) -> str | None:
        """Attribute ``key`` with ``$name`` substituted (``default`` where absent)."""
        raw = node.attrs.get(key, default)
        if raw is None:
            return None

        def sub(m):
            name = m.group(1)
            if name not in self.defines:
                self.fail(node, f"${name} is not defined (add <default name=\"{name}\" value=\"...\"/> "
                                f"or pass it as -D {name}=...)")
            return self.defines[name]

        return self._sub.sub(sub, raw)

    # -- values
    def value(self, node: Node, kind: str, meta: dict | None = None):
        """The typed value of a value element; ``meta`` may hold ``low``/``high``/``choices``/``doc``."""
        name = node.attrs.get("name", "?")
        tags = _TAGS[kind] + (("rgb",) if self.rgb and kind in ("vector", "vec3") else ())
        if node.tag not in tags:
            self.fail(node, f"parameter {name!r} must be given as {'/'.join(f'<{t}>' for t in tags)}, "
                            f"not <{node.tag}>")
        if kind == "vec3" and "value" not in node.attrs:
            parts = [self.attr(node, c, "0") for c in "xyz"]
            raw = " ".join(f"{c}={v!r}" for c, v in zip("xyz", parts))
        else:
            raw = self.attr(node, "value")
            if raw is None:
                self.fail(node, f"parameter {name!r} needs value=\"...\"")
            parts = [raw] if kind in ("int", "float", "bool", "str") else raw.replace(",", " ").split()
        out = self._convert(node, kind, name, raw, parts)
        self._check(node, name, out, meta or {})
        return out

    def _convert(self, node: Node, kind: str, name: str, raw: str, parts: list):
        """``parts``: the one value string of a scalar, the number strings of a vector."""
        if kind == "str":
            return raw
        out = _parse(kind, parts)
        if out is None:
            self.fail(node, f"parameter {name!r}: cannot read {raw!r} as {_WHAT[kind]}")
        if kind in ("float", "vector", "vec3"):
            vals = out if isinstance(out, tuple) else (out,)
            if not all(math.isfinite(v) for v in vals):
                self.fail(node, f"parameter {name!r}: cannot read {raw!r}: not a finite number")
        return out

    def _check(self, node: Node, name: str, out, meta: dict) -> None:
        low, high = meta.get("low"), meta.get("high")
        if isinstance(out, (int, float)) and not isinstance(out, bool):
            if (low is not None and out < low) or (high is not None and out > high):
                self.fail(node, f"{name}={out!r} is out of range [{'-inf' if low is None else low}, "
                                f"{'inf' if high is None else high}] ({meta.get('doc', '')})")
        if meta.get("choices") and out not in meta["choices"]:
            self.fail(node, f"{name}={out!r}; choose one of {', '.join(map(repr, meta['choices']))}")

    def fill(self, node: Node, cls, allowed=None, skip=()) -> dict:
        """Keyword arguments for dataclass ``cls`` from the value children of ``node``.

        ``allowed``: the field names that may be given (default: all fields); children whose tag
        is in ``skip`` are left to the caller; any other non-value child is an error.
        """
        fields = {f.name: f for f in dataclasses.fields(cls)}
        names = [n for n in fields if allowed is None or n in allowed]
        kw = {}
        for child in node.children:
            if child.tag in skip:
                continue
            if child.tag not in self.value_tags():
                self.fail(child, f"unexpected element <{child.tag}> inside <{node.tag}>; allowed: value "
                                 f"elements (<{'>, <'.join(self.value_tags())}>)")
            name = child.attrs.get("name")
            if name not in names:
                self.fail(child, f"unknown parameter {name!r} of {self.element(node)}; allowed: "
                                 f"{', '.join(sorted(names)) or '(none)'}")
            if name in kw:
                self.fail(child, f"parameter {name!r} given twice")
            kw[name] = self.value(child, field_kind(fields[name]), dict(fields[name].metadata))
        return kw

    def section(self, node: Node, sections: dict, kw: dict) -> None:
        """``kw[node.tag]``: the dataclass ``sections[node.tag]`` filled from ``node``'s values
        (a section given twice is an error)."""
        if node.tag in kw:
            self.fail(node, f"<{node.tag}> given twice")
        cls = sections[node.tag]
        kw[node.tag] = self.build(node, cls, **self.fill(node, cls))

    def build(self, node: Node, cls, **kw):
        """``cls(**kw)``; a ``ValueError``/``TypeError`` it raises is reported at ``node``."""
        try:
            return cls(**kw)
        except (ValueError, TypeError) as e:
            self.fail(node, str(e))


def read_scene_file(path, error: type[Exception]) -> str:
    """The text of a scene file, or ``error`` naming it when there is no such file."""
    import os

    path = str(path)
    if not os.path.isfile(path):
        raise error(f"scene file not found: {path}")
    with open(path, encoding="utf-8") as fh:
        return fh.read()


def scene_element(text: str, path: str, error: type[Exception], tag: str, defines: dict,
                  **reader_options) -> tuple["Reader", Node, Node]:
    """Parse a stage's scene text: a ``<scene>`` root holding exactly one ``<tag>`` element; its
    ``<default>``s are read (``defines`` win). Returns ``(reader, root, element)``."""
    root = parse_xml(text, path, error)
    reader = Reader(path, error, **reader_options)
    if root.tag != "scene":
        reader.fail(root, f"the document must be a <scene> holding a <{tag}> element")
    reader.read_defaults([d for d in root.children if d.tag == "default"], defines)
    nodes = [c for c in root.children if c.tag == tag]
    if len(nodes) != 1:
        reader.fail(root, f"expected exactly one <{tag}> element, found {len(nodes)}")
    return reader, root, nodes[0]
