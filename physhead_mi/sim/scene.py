"""Simulation scene files: a ``<simulation type="xpbd">`` element in Mitsuba XML syntax.

A scene file is a Mitsuba-syntax document. Its ``<simulation>`` element (the root, or a child of
``<scene>``) declares the head, its motion, the groom, the guide strands and the physical
*effects*; the solver's step is assembled from the declared effects alone. Example::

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

from ..scene import SceneError
from ..xmlsyntax import VALUE_TAGS, Node, Reader, field_kind, meta, parse_xml

__all__ = [
    "SimSceneError", "SimScene", "SolverConfig", "HeadConfig", "MotionConfig", "GroomSpec",
    "GuidesConfig", "EFFECTS", "load_sim_scene", "parse_sim_string", "strip_simulation",
]


class SimSceneError(SceneError):
    """A simulation scene that cannot be used; the message names file, line and element."""


_p = meta  # field metadata: documentation, inclusive range, allowed values (checked on reading)


Vec3 = tuple[float, float, float]

# ---------------------------------------------------------------- effects (one per type)


@dataclass
class GravityConfig:
    """Uniform acceleration on every free particle."""
    acceleration: Vec3 = field(default=(0.0, -9.81, 0.0), metadata=_p("m/s², world frame"))


@dataclass
class StretchConfig:
    """Segment-length (inextensibility) constraints, Gauss-Seidel (even segments, then odd)."""
    compliance: float = field(default=0.0, metadata=_p(
        "mass-normalised XPBD compliance, s² (0 = inextensible; 1/√c is the natural angular frequency)", 0.0, 1.0))
    lra: bool = field(default=True, metadata=_p(
        "long-range attachment: no particle farther from its root than its rest arc length"))
    ftl: bool = field(default=True, metadata=_p(
        "final follow-the-leader pass root → tip: exact segment lengths (compliance 0 only)"))


@dataclass
class BendingConfig:
    """Rest-angle bending: XPBD constraint on the distance between particles j and j+2."""
    compliance: float = field(default=1e-3, metadata=_p("mass-normalised compliance, s²", 0.0, 1e3))


@dataclass
class ShapeConfig:
    """Global shape attraction near the root: particles pulled to their rest pose in the head frame."""
    compliance: float = field(default=1e-3, metadata=_p("compliance at the root, s²", 0.0, 1e3))
    extent: float = field(default=0.3, metadata=_p(
        "fraction of the strand (by arc length) over which the attraction fades to zero", 0.0, 1.0))


@dataclass
class DampingConfig:
    """Velocity damping relative to the moving head (rigid head motion is not damped)."""
    rate: float = field(default=2.0, metadata=_p("1/s: relative velocity decays as exp(-rate·t)", 0.0, 1e4))


@dataclass
class DragConfig:
    """Linear drag against still air (implicit, unconditionally stable)."""
    coefficient: float = field(default=0.5, metadata=_p("1/s: acceleration = -coefficient · v", 0.0, 1e4))


@dataclass
class WindConfig:
    """Air velocity field: mean wind × (1 + gusts in time) + turbulence in space; couples by drag."""
    direction: Vec3 = field(default=(1.0, 0.0, 0.0), metadata=_p("world frame, normalised on use"))
    speed: float = field(default=2.0, metadata=_p("mean wind speed, m/s", 0.0, 200.0))
    coupling: float = field(default=1.0, metadata=_p("1/s: acceleration = coupling · (v_air − v)", 0.0, 1e4))
    gust_amplitude: float = field(default=0.3, metadata=_p("relative gust strength", 0.0, 10.0))
    gust_frequency: float = field(default=0.5, metadata=_p("Hz, base frequency of the gusts", 0.0, 100.0))
    turbulence: float = field(default=0.3, metadata=_p("relative amplitude of the spatial turbulence", 0.0, 10.0))
    turbulence_scale: float = field(default=0.1, metadata=_p("m, wavelength of the turbulence", 1e-4, 100.0))
    seed: int = field(default=0, metadata=_p("seed of the gust phases and turbulence wave vectors", 0))


@dataclass
class ColliderSpec:
    """One collider of a ``collision`` effect (head frame)."""
    type: str = "sdf"
    center: Vec3 = (0.0, 0.0, 0.0)
    radius: float = 0.1
    a: Vec3 = (0.0, 0.0, 0.0)
    b: Vec3 = (0.0, 0.1, 0.0)
    resolution: int = 64
    count: int = 12
    margin: float = 0.03


COLLIDER_PARAMS = {
    "sphere": {"center": _p("m, head frame"), "radius": _p("m", 1e-6, 10.0)},
    "capsule": {"a": _p("m, head frame"), "b": _p("m, head frame"), "radius": _p("m", 1e-6, 10.0)},
    "sdf": {"resolution": _p("grid cells along the longest side of the head box", 8, 512),
            "margin": _p("m of empty space around the head in the grid", 0.0, 1.0)},
    "fitted": {"count": _p("number of spheres fitted inside the head mesh", 1, 256),
               "resolution": _p("resolution of the signed-distance grid the fit uses", 8, 512)},
}


@dataclass
class CollisionConfig:
    """Collisions with the head (head frame) and Coulomb friction."""
    thickness: float = field(default=1e-3, metadata=_p("m, particle radius kept outside the collider", 0.0, 0.05))
    friction: float = field(default=0.2, metadata=_p("Coulomb friction coefficient", 0.0, 10.0))
    every_iteration: bool = field(default=False, metadata=_p(
        "resolve contacts in every constraint sweep (default: in the final follow-the-leader pass, "
        "or the last sweep without it)"))
    rounds: int = field(default=2, metadata=_p(
        "contact rounds per particle in the follow-the-leader pass (each: SDF sample, projection onto the "
        "segment-length sphere inside the contact plane)", 1, 16))
    linear_rounds: bool = field(default=False, metadata=_p(
        "rounds after the first reuse its SDF sample, linearised (≈20 % faster frame, more penetration in concave spots)"))
    skip: bool = field(default=True, metadata=_p(
        "skip the contact rounds of the follow-the-leader pass for packets of strands (16 at the native width) "
        "none of which can touch (SDF cell lower bounds; exact: the results do not change)"))
    colliders: list = field(default_factory=list)


@dataclass
class BodyConfig:
    """A half-space the hair stays above (shoulders, body), world frame."""
    normal: Vec3 = field(default=(0.0, 1.0, 0.0), metadata=_p("outward normal, normalised on use"))
    point: Vec3 = field(default=(0.0, -0.25, 0.0), metadata=_p("a point on the plane, m"))
    friction: float = field(default=0.5, metadata=_p("Coulomb friction coefficient", 0.0, 10.0))


EFFECTS: dict[str, type] = {
    "gravity": GravityConfig, "stretch": StretchConfig, "bending": BendingConfig,
    "shape": ShapeConfig, "damping": DampingConfig, "drag": DragConfig, "wind": WindConfig,
    "collision": CollisionConfig, "body": BodyConfig,
}

# ---------------------------------------------------------------- the other elements


@dataclass
class SolverConfig:
    fps: float = field(default=24.0, metadata=_p("frames per second (the frame time step is 1/fps)", 1e-3, 1e5))
    substeps: int = field(default=4, metadata=_p("semi-implicit Euler substeps per frame", 1, 256))
    iterations: int = field(default=3, metadata=_p("constraint iterations per substep", 1, 256))
    relaxation: float = field(default=1.4, metadata=_p(
        "over-relaxation ω of the stretch and bending constraints in each sweep (1: plain Gauss-Seidel; "
        "above 1 the same fixed point, approached in fewer sweeps on long stiff strands)", 1.0, 1.9))
    max_speed: float = field(default=50.0, metadata=_p("m/s velocity clamp (0 = none)", 0.0, 1e5))
    frames: int = field(default=48, metadata=_p("default number of frames for `simulate`", 1, 10**7))
    packet_width: int = field(default=0, metadata=_p(
        "Dr.Jit LLVM: strands per kernel packet (0: automatic — 4 × the native SIMD width, 64 with "
        "AVX-512, from 4096 strands, else the native width; wider overlaps more strands' dependency "
        "chains and compiles longer)",
        choices=(0, 8, 16, 32, 64)))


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
    allowed = (set(gfields) if t == "procedural" else {"filename"}) | set(own)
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
        else:
            spec.params[name] = reader.value(v, field_kind(gfields[name]), dict(gfields[name].metadata))
    if t == "file":
        if not spec.filename:
            reader.fail(node, "<groom type=\"file\"> needs <string name=\"filename\" value=\"...\"/>")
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
