"""Simulation scene files: a ``<simulation type="xpbd">`` element in Mitsuba XML syntax.

A scene file is a Mitsuba-syntax document. Its ``<simulation>`` element (the root, or a child of
``<scene>``) declares the head, its motion, the groom, the guide strands and the physical
*effects* (:data:`~physhead_mi.sim.effects.EFFECTS`: each effect's parameters and ranges are
defined there, the solver's values in :class:`~physhead_mi.sim.solver.SolverConfig`); the
solver's step is assembled from the declared effects alone. Example::

    <scene version="3.0.0">
        <default name="frames" value="48"/>
        <simulation type="xpbd">
            <float name="fps" value="24"/>
            <integer name="substeps" value="4"/>
            <head type="flame"/>                          <!-- the bundled head -->
            <motion type="shake"><float name="amplitude" value="30"/></motion>
            <groom type="procedural"><integer name="count" value="2000"/></groom>
            <guides type="fps"><integer name="count" value="300"/></guides>
            <effect type="gravity"/>
            <effect type="stretch"/>
            <effect type="bending"><float name="compliance" value="1e-3"/></effect>
            <effect type="collision"><collider type="sdf"/></effect>
        </simulation>
    </scene>

Values are written as in Mitsuba (``<float>``, ``<integer>``, ``<boolean>``, ``<string>``,
``<vector>``/``<point>`` with ``value="x, y, z"`` or ``x= y= z=``); ``<default name value>``
and ``$name`` substitutions work as in Mitsuba, and :func:`load_sim_scene` takes overrides as
keyword arguments. Anything unknown, mistyped or out of range raises :class:`SimSceneError`
naming the file, the line, the element and what is allowed. :func:`strip_simulation` removes the
``<simulation>`` element so that the same file can be given to ``mi.load_string`` for rendering.
"""

from __future__ import annotations

import dataclasses
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from ..mitsuba_scene import SceneError
from ..xmlsyntax import VALUE_TAGS, Node, Reader, field_kind, meta, parse_xml
from .effects import COLLIDER_PARAMS, EFFECTS, ColliderSpec, Vec3
from .solver import SolverConfig

__all__ = [
    "SimSceneError", "SimScene", "HeadConfig", "MotionConfig", "GroomSpec", "GuidesConfig",
    "load_sim_scene", "parse_sim_string", "strip_simulation",
]


class SimSceneError(SceneError):
    """A simulation scene that cannot be used; the message names file, line and element."""


_p = meta  # field metadata: documentation, inclusive range, allowed values (checked on reading)


# ---------------------------------------------------------------- the other elements


@dataclass
class HeadConfig:
    type: str = "flame"  # flame | sphere
    filename: str = field(default="", metadata=_p("FLAME model file (.pkl/.npz); empty = the bundled head"))
    center: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_p("sphere head: centre, m"))
    radius: float = field(default=0.09, metadata=_p("sphere head: radius, m", 1e-3, 10.0))


HEAD_PARAMS = {"flame": ("filename",), "sphere": ("center", "radius")}


@dataclass
class MotionConfig:
    type: str = "still"  # still | shake | nod | turn | flame
    filename: str = field(default="", metadata=_p("flame: FLAME-parameter .npz with a time axis (one row per frame)"))
    amplitude: float = field(default=30.0, metadata=_p("degrees (shake/nod)", 0.0, 360.0))
    frequency: float = field(default=1.0, metadata=_p("Hz (shake/nod)", 0.0, 100.0))
    angular_speed: float = field(default=360.0, metadata=_p("degrees/s (turn)", -1e5, 1e5))
    stop: float = field(default=0.5, metadata=_p("s, when a turn stops dead", 0.0))
    axis: Vec3 = field(default=(0.0, 1.0, 0.0), metadata=_p("rotation axis (turn), head frame"))
    pivot: Vec3 = field(default=(0.0, -0.1, -0.02), metadata=_p("m, the neck pivot the head rotates about"))
    translation: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_p("m/s, constant velocity of the head"))


MOTION_PARAMS = {
    "still": ("translation",),
    "shake": ("amplitude", "frequency", "pivot", "translation"),
    "nod": ("amplitude", "frequency", "pivot", "translation"),
    "turn": ("angular_speed", "stop", "axis", "pivot", "translation"),
    "flame": ("filename",),
}


@dataclass
class GroomSpec:
    type: str = "procedural"  # procedural | file
    filename: str = ""
    params: dict = field(default_factory=dict)  # GroomConfig fields (procedural)
    seed: int = 0
    settle: float = field(default=0.0, metadata=_p("s of simulation under gravity to find the rest pose", 0.0, 60.0))


@dataclass
class GuidesConfig:
    type: str = "fps"  # fps | all
    count: int = field(default=300, metadata=_p("number of guide strands", 1))
    points: int = field(default=16, metadata=_p("points per simulated strand", 2, 256))
    k: int = field(default=10, metadata=_p("guides per dense strand in the propagation", 1, 64))
    power: float = field(default=1.0, metadata=_p("inverse-distance weight power", 0.0, 8.0))


GUIDES_PARAMS = {"fps": ("count", "points", "k", "power"), "all": ("points",)}


@dataclass
class SimScene:
    """Everything a simulation scene declares (typed)."""
    path: str
    solver: SolverConfig
    head: HeadConfig
    motion: MotionConfig
    groom: GroomSpec
    guides: GuidesConfig
    effects: dict  # effect type -> config dataclass, in declaration order

    def effect_names(self) -> list[str]:
        return list(self.effects)


# ---------------------------------------------------------------- XML reading


_VALUE_TAGS = tuple(t for t in VALUE_TAGS if t != "rgb")  # no <rgb>: vectors here are positions


def _reader(path: str) -> Reader:
    """The shared reader with this file's rules: ``$`` + an identifier (``$1`` stays as written),
    ``Vec3`` fields exactly three numbers (or ``x= y= z=``)."""
    return Reader(path, SimSceneError, name_pattern=r"[A-Za-z_]\w*")


def _fill(reader: Reader, node: Node, cls, allowed: tuple | None = None, skip=()) -> dict:
    """Keyword arguments for ``cls`` from the value children of ``node`` (``<default>`` skipped;
    ``type``, ``colliders`` and ``params`` are not values)."""
    names = [f.name for f in dataclasses.fields(cls)
             if f.name not in ("type", "colliders", "params") and (allowed is None or f.name in allowed)]
    return reader.fill(node, cls, names, skip=("default", *skip))


def _find_simulation(reader: Reader, root: Node) -> Node:
    if root.tag == "simulation":
        return root
    if root.tag != "scene":
        reader.fail(root, "the document must be a <scene> or a <simulation>")
    sims = [c for c in root.children if c.tag == "simulation"]
    if len(sims) != 1:
        reader.fail(root, f"expected exactly one <simulation> element, found {len(sims)}")
    return sims[0]


def _read_defaults(reader: Reader, root: Node, overrides: dict):
    nodes = [c for c in root.children if c.tag == "default"]
    sim = [c for c in root.children if c.tag == "simulation"]
    if sim:
        nodes += [c for c in sim[0].children if c.tag == "default"]
    reader.read_defaults(nodes, overrides, first_wins=True)


def _typed(reader: Reader, node: Node, choices) -> str:
    t = reader.attr(node, "type")
    if t is None:
        reader.fail(node, f"<{node.tag}> needs type=\"...\"; one of {', '.join(map(repr, choices))}")
    if t not in choices:
        reader.fail(node, f"unknown {node.tag} type {t!r}; allowed: {', '.join(map(repr, choices))}")
    return t


def _read_effect(reader: Reader, node: Node):
    t = _typed(reader, node, list(EFFECTS))
    cls = EFFECTS[t]
    kw = _fill(reader, node, cls, skip=("collider",) if t == "collision" else ())
    cfg = cls(**kw)
    if t == "collision":
        for c in node.children:
            if c.tag != "collider":
                continue
            ct = _typed(reader, c, list(COLLIDER_PARAMS))
            spec_fields = {f.name: f for f in dataclasses.fields(ColliderSpec)}
            allowed = COLLIDER_PARAMS[ct]
            ckw = {}
            for v in c.children:
                name = v.attrs.get("name")
                if v.tag not in _VALUE_TAGS or name not in allowed:
                    reader.fail(v, f"unknown parameter {name!r} of <collider type={ct!r}>; allowed: "
                                   f"{', '.join(sorted(allowed))}")
                ckw[name] = reader.value(v, field_kind(spec_fields[name]), allowed[name])
            cfg.colliders.append(ColliderSpec(type=ct, **ckw))
        if not cfg.colliders:
            cfg.colliders.append(ColliderSpec(type="sdf"))
    return t, cfg


def _read_groom(reader: Reader, node: Node) -> GroomSpec:
    from ..hair.groom import GroomConfig

    t = _typed(reader, node, ["procedural", "file"])
    gfields = {f.name: f for f in dataclasses.fields(GroomConfig)}
    own = {"seed": _p("random seed", 0), "settle": dict(dataclasses.fields(GroomSpec)[4].metadata)}
    file_keys = {"filename", "to_world", "placement", "root_tolerance_mm"}  # placement: hair.placement
    allowed = (set(gfields) if t == "procedural" else file_keys) | set(own)
    spec = GroomSpec(type=t)
    for v in node.children:
        name = v.attrs.get("name")
        if v.tag not in _VALUE_TAGS or name not in allowed:
            reader.fail(v, f"unknown parameter {name!r} of <groom type={t!r}>; allowed: {', '.join(sorted(allowed))}")
        if name == "filename":
            spec.filename = reader.value(v, "str", {})
        elif name == "seed":
            spec.seed = reader.value(v, "int", own["seed"])
        elif name == "settle":
            spec.settle = reader.value(v, "float", own["settle"])
        elif name in ("to_world", "placement"):
            spec.params[name] = reader.value(v, "str", {})
        elif name == "root_tolerance_mm":
            spec.params[name] = reader.value(v, "float", {"low": 0.0})
        else:
            spec.params[name] = reader.value(v, field_kind(gfields[name]), dict(gfields[name].metadata))
    if t == "file":
        if not spec.filename:
            reader.fail(node, "<groom type=\"file\"> needs <string name=\"filename\" value=\"...\"/>")
        if spec.params.get("placement", "none") not in ("none", "auto"):
            reader.fail(node, f"<groom type=\"file\">: placement={spec.params['placement']!r}; "
                              f"choose none (the file's frame, checked) or auto (fitted onto the scalp)")
        fp = Path(spec.filename)
        if not fp.is_absolute():
            fp = Path(reader.path).parent / fp
        spec.filename = str(fp)
    return spec


def parse_sim_string(text: str, path: str = "<string>", **defines) -> SimScene:
    """Parse scene XML text (see the module docstring) into a :class:`SimScene`."""
    reader = _reader(path)
    root = parse_xml(text, path, SimSceneError)
    _read_defaults(reader, root, defines)
    sim = _find_simulation(reader, root)
    _typed(reader, sim, ["xpbd"])
    values_only = Node(sim.tag, sim.attrs, sim.line, [c for c in sim.children if c.tag in _VALUE_TAGS])
    solver = SolverConfig(**_fill(reader, values_only, SolverConfig))
    head, motion, groom, guides, effects = HeadConfig(), MotionConfig(), GroomSpec(), GuidesConfig(), {}
    seen = set()
    for c in sim.children:
        if c.tag in ("head", "motion", "groom", "guides"):
            if c.tag in seen:
                reader.fail(c, f"<{c.tag}> given twice")
            seen.add(c.tag)
        if c.tag == "head":
            t = _typed(reader, c, list(HEAD_PARAMS))
            head = HeadConfig(type=t, **_fill(reader, c, HeadConfig, HEAD_PARAMS[t]))
        elif c.tag == "motion":
            t = _typed(reader, c, list(MOTION_PARAMS))
            motion = MotionConfig(type=t, **_fill(reader, c, MotionConfig, MOTION_PARAMS[t]))
        elif c.tag == "guides":
            t = _typed(reader, c, list(GUIDES_PARAMS))
            guides = GuidesConfig(type=t, **_fill(reader, c, GuidesConfig, GUIDES_PARAMS[t]))
        elif c.tag == "groom":
            groom = _read_groom(reader, c)
        elif c.tag == "effect":
            t, cfg = _read_effect(reader, c)
            if t in effects:
                reader.fail(c, f"effect {t!r} declared twice")
            effects[t] = cfg
        elif c.tag not in _VALUE_TAGS and c.tag != "default":
            reader.fail(c, f"unknown element <{c.tag}> in <simulation>; allowed: <head>, <motion>, "
                           f"<groom>, <guides>, <effect type=...> ({', '.join(EFFECTS)}) and values")
    if head.filename and not Path(head.filename).is_absolute():
        head.filename = str(Path(path).parent / head.filename)
    if motion.type == "flame":
        if not motion.filename:
            raise SimSceneError(f"{path}: <motion type=\"flame\"> needs <string name=\"filename\" value=\"...npz\"/>")
        if not Path(motion.filename).is_absolute():
            motion.filename = str(Path(path).parent / motion.filename)
    return SimScene(path=path, solver=solver, head=head, motion=motion, groom=groom, guides=guides,
                    effects=effects)


def load_sim_scene(path: str | os.PathLike, **defines) -> SimScene:
    """Read a simulation scene file; ``defines`` override its ``<default>`` values."""
    path = str(path)
    if not os.path.isfile(path):
        raise SimSceneError(f"simulation scene file not found: {path}")
    with open(path, encoding="utf-8") as fh:
        return parse_sim_string(fh.read(), path, **defines)


def strip_simulation(text: str) -> str:
    """The scene XML without its ``<simulation>`` element, for ``mi.load_string`` (rendering)."""
    root = ET.fromstring(text)
    for child in list(root):
        if child.tag == "simulation":
            root.remove(child)
    return ET.tostring(root, encoding="unicode")
