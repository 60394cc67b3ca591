"""Animation scene files: an ``<animation>`` element (+ an optional ``<simulation>``) in Mitsuba XML.

::

    <scene version="3.0.0">
        <default name="avatar" value="out/avatar"/>
        <default name="frames" value="48"/>
        <animation>
            <string name="avatar" value="$avatar"/>
            <integer name="frames" value="$frames"/>
            <float name="fps" value="24"/>
            <integer name="res" value="256"/>
            <integer name="spp" value="1"/>
            <motion type="procedural">                    <!-- or type="sequence" + filename -->
                <string name="motion" value="shake"/>
                <float name="amplitude_deg" value="30"/>
            </motion>
            <camera type="orbit">                         <!-- or "lookat", or "capture" + index -->
                <float name="radius" value="1.0"/>
            </camera>
        </animation>
        <simulation type="xpbd"> ... effects ... </simulation>   <!-- absent: rigid hair -->
    </scene>

The ``<simulation>`` block is the simulator's own (docs/simulation.md): only its declared effects
are simulated. Its ``<groom>``, ``<head>`` and ``<motion>`` are replaced by the avatar's strands,
the avatar's FLAME head and the FLAME sequence's skull motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..flame.sequence import ProceduralMotion
from ..mitsuba_scene import SceneError
from ..xmlsyntax import Node, Reader, meta, read_scene_file, scene_element

_p = meta
CAMERA_TYPES = ("orbit", "lookat", "capture")
MOTION_TYPES = ("procedural", "sequence")


class AnimationSceneError(SceneError):
    """An animation scene that cannot be used; the message names file, line and element."""


@dataclass
class CameraSpec:
    """``orbit``: around ``target`` at ``radius``, ``elevation_deg``, starting at ``azimuth_deg``,
    ``turns`` full turns over the animation; ``lookat``: fixed at ``origin``; ``capture``: camera
    ``index`` of the capture folder ``capture`` (intrinsics scaled to ``res``)."""

    type: str = "orbit"
    radius: float = field(default=1.0, metadata=_p("m from the target", 0.05, 100.0))
    elevation_deg: float = field(default=5.0, metadata=_p("degrees above the horizon", -89.0, 89.0))
    azimuth_deg: float = field(default=0.0, metadata=_p("degrees, 0 = in front (+z)", -360.0, 360.0))
    turns: float = field(default=0.0, metadata=_p("orbit turns over the animation", -10.0, 10.0))
    target: tuple[float, float, float] = (0.0, 0.02, 0.0)
    origin: tuple[float, float, float] = (0.0, 0.05, 1.0)
    fov_x_deg: float = field(default=19.0, metadata=_p("horizontal field of view", 1.0, 170.0))
    capture: str = ""
    index: int = field(default=0, metadata=_p("camera index in the capture", 0))


@dataclass
class AnimationScene:
    path: str
    avatar: str = ""
    frames: int = field(default=48, metadata=_p("frames to render", 1, 100000))
    fps: float = field(default=24.0, metadata=_p("frames per second", 1.0, 1000.0))
    res: int = field(default=256, metadata=_p("image width = height, pixels", 8, 8192))
    spp: int = field(default=1, metadata=_p("samples per pixel", 1, 4096))
    seed: int = field(default=0, metadata=_p("random seed", 0))
    rigid_baseline: bool = False     # also render hair moved with the skull only (side by side)
    usd: bool = False                # export animated strands as USD BasisCurves
    ply: bool = False                # export per-frame 3DGS .ply of both layers
    exr: bool = False                # frames also as .exr
    motion: ProceduralMotion | None = None
    sequence: str = ""               # a FLAME sequence (.npz or folder) instead of a procedural one
    camera: CameraSpec = field(default_factory=CameraSpec)
    simulation: object = None        # sim SimScene, or None (rigid hair)


_VALUES = ("avatar", "frames", "fps", "res", "spp", "seed", "rigid_baseline", "usd", "ply", "exr")


def _typed(reader: Reader, node: Node, choices) -> str:
    t = reader.attr(node, "type")
    if t not in choices:
        reader.fail(node, f"<{node.tag}> needs type= one of {', '.join(map(repr, choices))}, got {t!r}")
    return t


def parse_animation_string(text: str, path: str = "<string>", **defines) -> AnimationScene:
    reader, root, node = scene_element(text, path, AnimationSceneError, "animation", defines,
                                       name_pattern=r"[A-Za-z_]\w*")
    kw = reader.fill(node, AnimationScene, _VALUES, skip=("motion", "camera", "default"))
    scene = AnimationScene(path=path, **kw)
    base = Path(path).parent
    for c in node.children:
        if c.tag == "motion":
            t = _typed(reader, c, MOTION_TYPES)
            if t == "procedural":
                scene.motion = reader.build(c, ProceduralMotion, **reader.fill(c, ProceduralMotion))
            else:
                fkw = reader.fill(c, _SequenceSpec)
                if not fkw.get("filename"):
                    reader.fail(c, '<motion type="sequence"> needs <string name="filename" value="..."/>')
                scene.sequence = str(_resolve(base, fkw["filename"], cwd=True))
        elif c.tag == "camera":
            t = _typed(reader, c, CAMERA_TYPES)
            scene.camera = reader.build(c, CameraSpec, type=t, **reader.fill(c, CameraSpec))
            if t == "capture":
                if not scene.camera.capture:
                    reader.fail(c, '<camera type="capture"> needs <string name="capture" value="DIR"/>')
                scene.camera.capture = str(_resolve(base, scene.camera.capture, cwd=True))
    if scene.motion is None and not scene.sequence:
        scene.motion = ProceduralMotion("still")
    if not scene.avatar:
        reader.fail(node, 'needs <string name="avatar" value="..."/> (or -D avatar=DIR)')
    scene.avatar = str(_resolve(base, scene.avatar, cwd=True))
    if any(c.tag == "simulation" for c in root.children):
        from ..sim.scene_file import parse_sim_string

        scene.simulation = parse_sim_string(text, path, **defines)
    return scene


@dataclass
class _SequenceSpec:
    filename: str = ""


def _resolve(base: Path, p: str, cwd: bool = False) -> Path:
    """Relative paths: against the working directory when it exists there (``-D avatar=out/av``),
    else against the scene file's folder."""
    q = Path(p)
    if q.is_absolute() or (cwd and q.exists()) or (cwd and not (base / q).exists()):
        return q
    return base / q


def load_animation_scene(path, **defines) -> AnimationScene:
    return parse_animation_string(read_scene_file(path, AnimationSceneError), str(path), **defines)
