"""The evaluation scene: ``<evaluate>`` with its ``<row>`` elements (Mitsuba XML syntax).

Example (``scenes/eval/default.xml`` is the full one)::

    <scene version="3.0.0">
        <default name="capture" value=""/>
        <evaluate>
            <string name="capture" value="$capture"/>
            <row name="full"><string name="avatar" value="$avatar"/></row>
            <row name="no_consistency"><float name="consistency" value="0"/></row>
        </evaluate>
    </scene>

A row is the full recipe with what its children change (each row of the shipped scene changes
one key: one ``-D`` from the default). ``-D rows=full,single_layer`` picks rows by name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from ..mitsuba_scene import SceneError
from ..xmlsyntax import Reader, meta, parse_xml

BALD_SOURCES = ("texture", "oracle", "hairy")


class EvalSceneError(SceneError):
    """An evaluation scene that cannot be used; the message names file, line and element."""


@dataclass
class RowConfig:
    """How one row's avatar is made (or which existing avatar it is) and what it is called."""

    name: str = "full"
    label: str = field(default="", metadata=meta("the name in the report's tables"))
    avatar: str = field(default="", metadata=meta("an existing avatar folder ('' = fit it)"))
    bald: str = field(default="texture", metadata=meta(
        "head layer targets: the bald stage (texture remover), the ground-truth bald frames, or "
        "the hairy frames (no layering)", choices=BALD_SOURCES))
    hair: bool = field(default=True, metadata=meta("fit a hair layer (false: single layer)"))
    consistency: float = field(default=1.0, metadata=meta("hair colour-consistency weight", 0.0, 1e3))
    head_from: str = field(default="", metadata=meta("reuse the head layer of this row"))


@dataclass
class EvalConfig:
    """The ``<evaluate>`` element's values (see docs/evaluation.md)."""

    capture: str = field(default="", metadata=meta("the ground-truth capture folder"))
    bald: str = field(default="", metadata=meta("a `physhead-mi bald` folder ('' = run the bald stage)"))
    rows: str = field(default="", metadata=meta("rows to run, comma-separated ('' = all)"))
    res: int = field(default=0, metadata=meta("fitting resolution (0 = the capture's)", 0, 8192))
    head_iterations: int = field(default=300, metadata=meta("head-stage iterations of a fitted row", 1))
    hair_iterations: int = field(default=200, metadata=meta("hair-stage iterations of a fitted row", 1))
    consistency_start: int = field(default=50, metadata=meta("hair stage: consistency from this step", 0))
    bald_iterations: int = field(default=60, metadata=meta("bald-stage texture iterations", 1))
    bald_texres: int = field(default=256, metadata=meta("bald-stage texture resolution", 16, 8192))
    spp: int = field(default=4, metadata=meta("samples per pixel of the avatar renders", 1, 4096))
    render_guides: int = field(default=300, metadata=meta("guide strands animating the avatar's hair", 1))
    max_views: int = field(default=0, metadata=meta("at most this many images per split (0 = all)", 0))
    motions: str = field(default="", metadata=meta("held-out motions ('' = all the capture has)"))
    guides: str = field(default="100, 300, 1000, all", metadata=meta("animation error: guide counts"))
    sim: str = field(default="4x2, 16x8", metadata=meta("animation error: substeps x iterations"))
    fps: float = field(default=24.0, metadata=meta("frame rate of the side-by-side video", 0.1, 240))
    seed: int = field(default=0, metadata=meta("render seed", 0))
    row_list: list = field(default_factory=list)

    def selected_rows(self) -> list[RowConfig]:
        want = [r.strip() for r in self.rows.split(",") if r.strip()]
        names = [r.name for r in self.row_list]
        bad = [w for w in want if w not in names]
        if bad:
            raise EvalSceneError(f"unknown row(s) {', '.join(bad)}; the scene has {', '.join(names)}")
        return [r for r in self.row_list if not want or r.name in want]


def parse_eval_string(text: str, path: str = "<string>", **defines) -> EvalConfig:
    root = parse_xml(text, path, EvalSceneError)
    reader = Reader(path, EvalSceneError)
    if root.tag != "scene":
        reader.fail(root, "the document must be a <scene> holding an <evaluate> element")
    reader.read_defaults([d for d in root.children if d.tag == "default"], defines)
    evs = [c for c in root.children if c.tag == "evaluate"]
    if len(evs) != 1:
        reader.fail(root, f"expected exactly one <evaluate> element, found {len(evs)}")
    allowed = [f for f in EvalConfig.__dataclass_fields__ if f != "row_list"]
    kw = reader.fill(evs[0], EvalConfig, allowed=allowed, skip=("row",))
    rows = []
    for node in (c for c in evs[0].children if c.tag == "row"):
        name = reader.attr(node, "name")
        if not name:
            reader.fail(node, "<row> needs name=\"...\"")
        if any(r.name == name for r in rows):
            reader.fail(node, f"row {name!r} given twice")
        rk = reader.fill(node, RowConfig, allowed=[f for f in RowConfig.__dataclass_fields__ if f != "name"])
        rows.append(reader.build(node, RowConfig, name=name, **rk))
    for r in rows:
        if r.head_from and r.head_from not in [x.name for x in rows]:
            raise EvalSceneError(f"{path}: row {r.name!r}: head_from={r.head_from!r} is not a row")
    return reader.build(evs[0], EvalConfig, **kw, row_list=rows)


def load_eval_scene(path, **defines) -> EvalConfig:
    path = str(path)
    if not os.path.isfile(path):
        raise EvalSceneError(f"scene file not found: {path}")
    with open(path) as fh:
        return parse_eval_string(fh.read(), path, **defines)
