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
``<simulation>`` element beside it (see :mod:`physhead_mi.sim.scene_file`) makes the simulator groom,
settle and move the hair. Errors name the file, the line, the element and what is allowed.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

from ..mitsuba_scene import SceneError
from ..xmlsyntax import Node, Reader, read_scene_file, scene_element
from .cameras import RigConfig
from .lighting import EnvLightConfig
from .synthetic import (CaptureConfig, HairSpec, HeadSpec, HeldoutConfig, MotionConfig,
                        RenderConfig, SplitConfig)
from .texture import SkinTextureConfig

SECTIONS = {"rig": RigConfig, "static_rig": RigConfig, "render": RenderConfig, "head": HeadSpec,
            "hair": HairSpec, "motion": MotionConfig, "envmap": EnvLightConfig,
            "skin": SkinTextureConfig, "split": SplitConfig,
            "heldout": HeldoutConfig}  # heldout: issue 19's held-out motions


@dataclass
class AreaLightSpec:
    position: tuple = (0.6, 0.5, 1.0)
    target: tuple = (0.0, 0.0, 0.0)
    size: float = 0.3
    radiance: tuple = (5.0, 5.0, 5.0)


class CaptureSceneError(SceneError):
    """A capture scene that cannot be used; the message names file, line and element."""


def _top_level(reader: Reader, node: Node, cfg: dict) -> None:
    fields = {"seed": "int", "static": "bool", "static_elevations_deg": "vector"}
    name = node.attrs.get("name")
    if name not in fields:
        reader.fail(node, f"unknown parameter {name!r} of <capture>; allowed: {', '.join(sorted(fields))}")
    cfg[name] = reader.value(node, fields[name])


def parse_capture_string(text: str, path: str = "<string>", **defines) -> CaptureConfig:
    """A :class:`CaptureConfig` from scene text (``defines`` override ``<default>`` values)."""
    # <rgb> for colours; vectors of any length
    reader, root, cap = scene_element(text, path, CaptureSceneError, "capture", defines, rgb=True)
    if cap.attrs.get("type", "synthetic") != "synthetic":
        reader.fail(cap, f"unknown capture type {cap.attrs.get('type')!r}; allowed: 'synthetic'")
    kw: dict = {"area_lights": []}
    for child in cap.children:
        if child.tag in reader.value_tags():
            _top_level(reader, child, kw)
        elif child.tag == "area_light":
            spec = reader.build(child, AreaLightSpec, **reader.fill(child, AreaLightSpec))
            kw["area_lights"].append(dataclasses.asdict(spec))
        elif child.tag in SECTIONS:
            reader.section(child, SECTIONS, kw)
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
    return parse_capture_string(read_scene_file(path, CaptureSceneError), str(path), **defines)
