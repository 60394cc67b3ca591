"""The bald stage's scene file: a ``<bald>`` element in Mitsuba XML syntax, read into typed configs.

::

    <scene version="3.0.0">
        <default name="capture" value=""/>
        <default name="iterations" value="100"/>
        <bald>
            <string name="capture" value="$capture"/>
            <remover type="texture"/>                         <!-- | oracle | command -->
            <texture> <integer name="resolution" value="512"/> ... </texture>
            <selection> <float name="threshold" value="3.5"/> </selection>
            <blend> <integer name="dilate" value="2"/> </blend>
            <masks type="command"> <string name="arg" value="..."/> ... </masks>   <!-- optional -->
        </bald>
    </scene>

Each child fills the dataclass of the same name (:class:`TextureConfig`, :class:`SelectionConfig`,
:class:`BlendConfig`); ``<remover type="command">`` and ``<masks type="command">`` hold a
:class:`CommandConfig` whose ``arg`` values (repeatable, in order) are the program's argument
list. Errors (:class:`BaldSceneError`) name the file, the line, the element and what is allowed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from ..errors import PhysheadError
from ..mitsuba_scene import SceneError
from ..xmlsyntax import Node, Reader, meta, read_scene_file, scene_element

REMOVERS = ("texture", "oracle", "command")


class BaldError(PhysheadError):
    """The bald stage cannot run on its input; the message names the file, frame or key."""


class BaldSceneError(SceneError, PhysheadError):
    """A bald scene file that cannot be used; the message names file, line and element."""


@dataclass
class TextureConfig:
    """The shared FLAME UV radiance texture and how it is fitted."""

    resolution: int = field(default=512, metadata=meta("texels per side", 4, 8192))
    method: str = field(default="adam", metadata=meta("fit", choices=("adam", "closed_form")))
    iterations: int = field(default=100, metadata=meta("Adam steps", 0, 1_000_000))
    lr: float = field(default=0.01, metadata=meta("Adam learning rate", 0.0, 10.0))
    loss: str = field(default="l2", metadata=meta("data term", choices=("l1", "l2")))
    smoothness: float = field(default=1e-3, metadata=meta("weight of the texel-gradient term", 0.0, 1e6))
    sigma: float = field(default=2.0, metadata=meta("closed form: Gaussian (texels) of the normalised convolution of the splat sums (0: none)", 0.0, 64.0))
    init: str = field(default="closed_form", metadata=meta("start", choices=("closed_form", "grey")))
    views_per_step: int = field(default=4, metadata=meta("views rendered per Adam step (0: all)", 0, 10_000))
    res: int = field(default=0, metadata=meta("fit render width in pixels (0: the capture's)", 0, 16384))
    spp: int = field(default=1, metadata=meta("samples per pixel of each fit render", 1, 4096))
    seed: int = 0
    skin_dilate: int = field(default=0, metadata=meta("px the hair mask grows before skin is taken", 0, 64))
    erode: int = field(default=1, metadata=meta("px the mesh coverage shrinks (silhouette pixels)", 0, 64))
    static_views: bool = True        # fit on the 360 degree static capture (if any) ...
    first_frame: bool = True         # ... and on the first timestep's training views


@dataclass
class SelectionConfig:
    """View selection for removers that edit views independently (``oracle``, ``command``)."""

    threshold: float = field(default=3.5, metadata=meta("robust z-score above which a view is dropped", 0.0, 1e6))
    min_views: int = field(default=2, metadata=meta("views always kept", 1, 10_000))


@dataclass
class BlendConfig:
    """Proxy render + Poisson blend per frame and camera."""

    dilate: int = field(default=0, metadata=meta("px the hair mask grows into the solved region", 0, 64))
    spp: int = field(default=16, metadata=meta("samples per pixel of the proxy render", 1, 4096))
    mask_samples: int = field(default=4, metadata=meta("coverage rays per pixel and axis", 1, 16))


@dataclass
class CommandConfig:
    """An external program: ``argv`` is a list (never a shell string); ``{image}``, ``{hair_mask}``,
    ``{fg_mask}``, ``{output}`` and ``{python}`` inside an argument are replaced by paths."""

    argv: tuple = ()
    timeout: float = field(default=600.0, metadata=meta("seconds per call", 0.0, 1e7))
    cache_dir: str = ".cache/bald"   # outputs cached by a hash of argv and the input files ("" = off)


@dataclass
class BaldConfig:
    capture: str = ""
    model: str = ""                  # FLAME file of the capture's head; "" = the capture's, else bundled
    remover: str = "texture"
    command: CommandConfig | None = None    # the remover's program (remover "command")
    masks: CommandConfig | None = None      # a program writing hair masks (captures without them)
    texture: TextureConfig = field(default_factory=TextureConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    blend: BlendConfig = field(default_factory=BlendConfig)
    scene_file: str = ""
    defines: dict = field(default_factory=dict)


SECTIONS = {"texture": TextureConfig, "selection": SelectionConfig, "blend": BlendConfig}
_TOP = {"capture": "str", "model": "str"}


def _command(reader: Reader, node: Node) -> CommandConfig:
    argv, kw = [], {}
    kinds = {"timeout": "float", "cache_dir": "str"}
    for child in node.children:
        name = child.attrs.get("name")
        if child.tag not in reader.value_tags():
            reader.fail(child, f"unexpected element <{child.tag}> inside <{node.tag}>")
        if name == "arg":
            argv.append(reader.value(child, "str"))
        elif name in kinds:
            kw[name] = reader.value(child, kinds[name], {"low": 0.0} if name == "timeout" else None)
        else:
            reader.fail(child, f"unknown parameter {name!r} of {reader.element(node)}; allowed: "
                               f"arg (repeatable, the argument list in order), cache_dir, timeout")
    if not argv:
        reader.fail(node, "needs the program as <string name=\"arg\" value=\"...\"/> elements, "
                          "one per argument (the first is the program)")
    return CommandConfig(argv=tuple(argv), **kw)


def parse_bald_string(text: str, path: str = "<string>", **defines) -> BaldConfig:
    """A :class:`BaldConfig` from scene text (``defines`` override ``<default>`` values)."""
    reader, _, node = scene_element(text, path, BaldSceneError, "bald", defines)
    kw: dict = {}
    for child in node.children:
        if child.tag in reader.value_tags():
            name = child.attrs.get("name")
            if name not in _TOP:
                reader.fail(child, f"unknown parameter {name!r} of <bald>; allowed: {', '.join(_TOP)}")
            kw[name] = reader.value(child, _TOP[name])
        elif child.tag == "remover":
            kind = reader.attr(child, "type", "texture")
            if kind not in REMOVERS:
                reader.fail(child, f"unknown remover {kind!r}; allowed: {', '.join(REMOVERS)}")
            kw["remover"] = kind
            if kind == "command":
                kw["command"] = _command(reader, child)
            elif child.children:
                reader.fail(child, f"the {kind!r} remover takes no parameters")
        elif child.tag == "masks":
            if reader.attr(child, "type", "command") != "command":
                reader.fail(child, "unknown masks type; allowed: 'command'")
            kw["masks"] = _command(reader, child)
        elif child.tag in SECTIONS:
            reader.section(child, SECTIONS, kw)
        else:
            reader.fail(child, f"unknown element in <bald>; allowed: <remover>, <masks>, "
                               f"<{'>, <'.join(SECTIONS)}> and <string name=capture|model>")
    return BaldConfig(**kw, scene_file=path if os.path.isfile(path) else "", defines=dict(defines))


def load_bald_scene(path, **defines) -> BaldConfig:
    """Read a bald scene file; raises :class:`BaldSceneError` naming file, line, element."""
    return parse_bald_string(read_scene_file(path, BaldSceneError), str(path), **defines)
