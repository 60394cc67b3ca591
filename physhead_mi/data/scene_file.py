"""Capture scene files: a ``<capture type="synthetic">`` element in Mitsuba XML syntax.

Example (``scenes/synthetic/default.xml`` is the full one)::

    <scene version="3.0.0">
        <default name="views" value="16"/>
        <capture type="synthetic">
            <integer name="seed" value="0"/>
            <rig><integer name="n_views" value="$views"/><float name="radius" value="1.0"/></rig>
            <render><integer name="width" value="256"/><integer name="spp" value="32"/></render>
            <motion><integer name="frames" value="8"/><float name="turn_deg" value="25"/></motion>
            <area_light><point name="position" value="0.6, 0.4, 1.0"/></area_light>
        </capture>
        <simulation type="xpbd"> ... </simulation>   <!-- optional: the hair dynamics -->
    </scene>

Child elements of ``<capture>`` fill the dataclasses of :mod:`physhead_mi.data.synthetic`
(``rig``/``static_rig``: :class:`~physhead_mi.data.cameras.RigConfig`, ``render``, ``head``,
``hair``, ``motion``, ``envmap``, ``skin``, ``split``; ``area_light`` may repeat). Values are
``<integer>``, ``<float>``, ``<boolean>``, ``<string>`` and ``<vector>``/``<point>``/``<rgb>``
(``value="a, b, c"``); ``<default name value>`` and ``$name`` work as in Mitsuba. A
``<simulation>`` element beside it (see :mod:`physhead_mi.sim.scene`) makes the simulator groom,
settle and move the hair. Errors name the file, the line, the element and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import xml.parsers.expat
from dataclasses import dataclass, field

from ..scene import SceneError
from .cameras import RigConfig
from .lighting import EnvLightConfig
from .synthetic import (CaptureConfig, HairSpec, HeadSpec, MotionConfig, RenderConfig,
                        SplitConfig)
from .texture import SkinTextureConfig

SECTIONS = {"rig": RigConfig, "static_rig": RigConfig, "render": RenderConfig, "head": HeadSpec,
            "hair": HairSpec, "motion": MotionConfig, "envmap": EnvLightConfig,
            "skin": SkinTextureConfig, "split": SplitConfig}
_VALUE_TAGS = {"integer", "float", "boolean", "string", "vector", "point", "rgb"}
_KIND_TAGS = {"int": {"integer"}, "float": {"float", "integer"}, "bool": {"boolean"},
              "str": {"string"}, "tuple": {"vector", "point", "rgb"}}


@dataclass
class AreaLightSpec:
    position: tuple = (0.6, 0.5, 1.0)
    target: tuple = (0.0, 0.0, 0.0)
    size: float = 0.3
    radiance: tuple = (5.0, 5.0, 5.0)


class CaptureSceneError(SceneError):
    """A capture scene that cannot be used; the message names file, line and element."""


@dataclass
class _Node:
    tag: str
    attrs: dict
    line: int
    children: list = field(default_factory=list)


def _parse_xml(text: str, path: str) -> _Node:
    stack: list[_Node] = []
    root: list[_Node] = []
    p = xml.parsers.expat.ParserCreate()

    def start(tag, attrs):
        node = _Node(tag, dict(attrs), p.CurrentLineNumber)
        (stack[-1].children if stack else root).append(node)
        stack.append(node)

    p.StartElementHandler = start
    p.EndElementHandler = lambda tag: stack.pop()
    try:
        p.Parse(text, True)
    except xml.parsers.expat.ExpatError as e:
        raise CaptureSceneError(f"{path}: not valid XML ({e})") from None
    return root[0]


class _Reader:
    def __init__(self, path: str, defines: dict):
        self.path, self.defines = path, defines

    def fail(self, node: _Node, msg: str):
        raise CaptureSceneError(f"{self.path}, line {node.line}, <{node.tag}>: {msg}")

    def sub(self, node: _Node, raw: str) -> str:
        def rep(m):
            if m.group(1) not in self.defines:
                self.fail(node, f"${m.group(1)} is not defined (add <default name=\"{m.group(1)}\" .../>)")
            return str(self.defines[m.group(1)])
        return re.sub(r"\$(\w+)", rep, raw)

    def value(self, node: _Node, kind: str, name: str):
        tag, raw = node.tag, node.attrs.get("value")
        if raw is None:
            self.fail(node, f"parameter {name!r} needs value=\"...\"")
        raw = self.sub(node, raw)
        if tag not in _KIND_TAGS[kind]:
            want = "/".join(f"<{t}>" for t in sorted(_KIND_TAGS[kind]))
            self.fail(node, f"parameter {name!r} must be given as {want}, not <{tag}>")
        try:
            if kind == "int":
                return int(raw)
            if kind == "float":
                v = float(raw)
                if not math.isfinite(v):
                    self.fail(node, f"{name}={raw!r} is not a finite number")
                return v
            if kind == "bool":
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                return raw.lower() in ("true", "1")
            if kind == "tuple":
                vals = tuple(float(x) for x in raw.replace(",", " ").split())
                if not vals or not all(math.isfinite(x) for x in vals):
                    raise ValueError
                return vals
            return raw
        except ValueError:
            self.fail(node, f"parameter {name!r}: cannot read {raw!r} as {kind}")

    def fill(self, node: _Node, cls):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kw = {}
        for child in node.children:
            if child.tag not in _VALUE_TAGS:
                self.fail(child, f"unexpected element inside <{node.tag}>; allowed: value elements "
                                 f"(<{'>, <'.join(sorted(_VALUE_TAGS))}>)")
            name = child.attrs.get("name")
            if name not in fields:
                self.fail(child, f"unknown parameter {name!r} of <{node.tag}>; allowed: "
                                 f"{', '.join(sorted(fields))}")
            if name in kw:
                self.fail(child, f"parameter {name!r} given twice")
            kw[name] = self.value(child, _kind(fields[name]), name)
        try:
            return cls(**kw)
        except (ValueError, TypeError) as e:
            self.fail(node, str(e))


def _kind(f: dataclasses.Field) -> str:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return {"int": "int", "float": "float", "bool": "bool", "str": "str"}.get(t, "tuple")


def _top_level(reader: _Reader, node: _Node, cfg: dict) -> None:
    fields = {"seed": "int", "static": "bool", "static_elevations_deg": "tuple"}
    name = node.attrs.get("name")
    if name not in fields:
        reader.fail(node, f"unknown parameter {name!r} of <capture>; allowed: {', '.join(sorted(fields))}")
    cfg[name] = reader.value(node, fields[name], name)


def parse_capture_string(text: str, path: str = "<string>", **defines) -> CaptureConfig:
    """A :class:`CaptureConfig` from scene text (``defines`` override ``<default>`` values)."""
    root = _parse_xml(text, path)
    reader = _Reader(path, {})
    if root.tag != "scene":
        reader.fail(root, "the document must be a <scene> holding a <capture> element")
    for d in root.children:
        if d.tag == "default":
            if "name" not in d.attrs or "value" not in d.attrs:
                reader.fail(d, "<default> needs name=\"...\" and value=\"...\"")
            reader.defines[d.attrs["name"]] = d.attrs["value"]
    reader.defines.update({k: str(v) for k, v in defines.items()})
    caps = [c for c in root.children if c.tag == "capture"]
    if len(caps) != 1:
        reader.fail(root, f"expected exactly one <capture> element, found {len(caps)}")
    cap = caps[0]
    if cap.attrs.get("type", "synthetic") != "synthetic":
        reader.fail(cap, f"unknown capture type {cap.attrs.get('type')!r}; allowed: 'synthetic'")
    kw: dict = {"area_lights": []}
    for child in cap.children:
        if child.tag in _VALUE_TAGS:
            _top_level(reader, child, kw)
        elif child.tag == "area_light":
            kw["area_lights"].append(dataclasses.asdict(reader.fill(child, AreaLightSpec)))
        elif child.tag in SECTIONS:
            if child.tag in kw:
                reader.fail(child, f"<{child.tag}> given twice")
            kw[child.tag] = reader.fill(child, SECTIONS[child.tag])
        else:
            reader.fail(child, f"unknown element in <capture>; allowed: "
                               f"<{'>, <'.join(sorted(SECTIONS) + ['area_light'])}> and value elements")
    if "static_elevations_deg" in kw:
        kw["static_elevations_deg"] = tuple(kw["static_elevations_deg"])
    return CaptureConfig(**kw, scene_file=path if os.path.isfile(path) else "",
                         defines=dict(defines),
                         has_simulation=any(c.tag == "simulation" for c in root.children))


def load_capture_scene(path, **defines) -> CaptureConfig:
    """Read a capture scene file; raises :class:`CaptureSceneError` naming file, line, element."""
    path = str(path)
    if not os.path.isfile(path):
        raise CaptureSceneError(f"scene file not found: {path}")
    with open(path) as fh:
        return parse_capture_string(fh.read(), path, **defines)
