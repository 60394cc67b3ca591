"""Fitting scene files: one ``<fit type="STAGE">`` element in Mitsuba XML syntax.

Example (``scenes/fit/colors.xml``)::

    <scene version="3.0.0">
        <default name="iterations" value="150"/>   <!-- every fitting scene declares these four -->
        <default name="res" value="32"/>
        <default name="spp" value="2"/>
        <default name="seed" value="0"/>
        <default name="capture" value=""/>
        <fit type="colors">
            <string name="capture" value="$capture"/>
            <integer name="iterations" value="$iterations"/>
            <integer name="res" value="$res"/>
            <integer name="spp" value="$spp"/>
            <integer name="seed" value="$seed"/>
            <loss><float name="l1" value="0.8"/><float name="dssim" value="0.2"/></loss>
            <group name="features"><float name="lr" value="0.05"/></group>
            <model><string name="gaussians" value="$gaussians"/></model>
        </fit>
    </scene>

Value children of ``<fit>`` fill :class:`FitConfig`; ``<loss>`` fills :class:`LossConfig`;
each ``<group name="G">`` overrides fields of the stage's default :class:`~.groups.Schedule`
for group G (an unknown group is an error listing the stage's groups); ``<model>`` fills the
stage's own config dataclass (``Stage.Config``). The top element's ``type`` names the stage
(:mod:`physhead_mi.optim.registry`). Errors name the file, the line, the element and what is
allowed (:class:`FitSceneError`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

from ..errors import PhysheadError
from ..mitsuba_scene import SceneError
from ..xmlsyntax import Node, Reader, meta, read_scene_file, scene_element
from .groups import Schedule

REQUIRED_DEFAULTS = ("iterations", "res", "spp", "seed")
MASK_KEYS = ("none", "fg_mask_path", "hair_mask_path", "face_mask_path")
IMAGE_KEYS = ("file_path", "bald_file_path")


class FitSceneError(SceneError, PhysheadError):
    """A fitting scene that cannot be used; the message names file, line and element."""


@dataclass
class LossConfig:
    """``<loss>``: weights of the image terms (masked means, :mod:`.losses`) and the mask."""
    l1: float = field(default=0.8, metadata=meta("weight of masked L1", 0.0))
    dssim: float = field(default=0.2, metadata=meta("weight of masked D-SSIM = 1 - SSIM", 0.0))
    l2: float = field(default=0.0, metadata=meta("weight of masked L2", 0.0))
    mask: str = field(default="fg_mask_path", metadata=meta("capture mask weighting the loss",
                                                             choices=MASK_KEYS))
    space: str = field(default="linear", metadata=meta("colour space the loss compares in",
                                                       choices=("linear", "srgb")))

    def __post_init__(self):
        if self.l1 + self.dssim + self.l2 <= 0:
            raise ValueError("<loss>: at least one of l1, dssim, l2 must have a weight > 0")


@dataclass
class FitConfig:
    """``<fit type="...">``: what to fit, at which resolution, for how long, what to log."""
    capture: str = field(default="", metadata=meta("capture folder (read_capture)"))
    split: str = field(default="train", metadata=meta("split fitted", choices=("train", "val", "test")))
    image: str = field(default="file_path", metadata=meta("image of a frame fitted",
                                                           choices=IMAGE_KEYS))
    cameras: str = field(default="", metadata=meta("camera indices fitted, '0, 2' (empty: all)"))
    timesteps: str = field(default="", metadata=meta("timestep indices fitted (empty: all)"))
    iterations: int = field(default=100, metadata=meta("optimiser steps", 1))
    res: int = field(default=0, metadata=meta("image width fitted at, px (0: the capture's)", 0))
    spp: int = field(default=1, metadata=meta("samples per pixel of a training render", 1))
    seed: int = field(default=0, metadata=meta("seed of view choice and render samples", 0))
    views_per_step: int = field(default=1, metadata=meta("views rendered per step", 1))
    log_every: int = field(default=1, metadata=meta("steps between metrics.jsonl records", 1))
    checkpoint_every: int = field(default=100, metadata=meta("steps between checkpoints (0: end only)", 0))
    checkpoint_keep: int = field(default=3, metadata=meta("latest checkpoints kept", 1))
    val_every: int = field(default=0, metadata=meta("steps between validations (0: end only)", 0))
    val_splits: str = field(default="val, test", metadata=meta("held-out splits validated"))
    val_spp: int = field(default=0, metadata=meta("spp of validation renders (0: spp)", 0))
    threads: int = field(default=0, metadata=meta("Dr.Jit threads (0: default; 1: bit-exact)", 0))
    # filled by the parser
    stage: str = ""
    loss: LossConfig = field(default_factory=LossConfig)
    groups: dict = field(default_factory=dict)       # group name -> Schedule
    model: Any = None                                # the stage's Config
    scene_file: str = ""
    defines: dict = field(default_factory=dict)

    def index_list(self, name: str) -> list[int]:
        """``cameras`` / ``timesteps`` as a list of ints (empty: all)."""
        text = getattr(self, name).replace(",", " ").split()
        return [int(t) for t in text]

    def val_split_list(self) -> list[str]:
        return [s for s in self.val_splits.replace(",", " ").split()]

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["model"] = dataclasses.asdict(self.model) if dataclasses.is_dataclass(self.model) else None
        return d


def _check_values(reader: Reader, node: Node, cfg: FitConfig) -> None:
    for name in ("cameras", "timesteps"):
        try:
            cfg.index_list(name)
        except ValueError:
            reader.fail(node, f"{name}={getattr(cfg, name)!r}: expected integers, e.g. '0, 2'")
    bad = [s for s in cfg.val_split_list() if s not in ("train", "val", "test")]
    if bad:
        reader.fail(node, f"val_splits: unknown split(s) {bad}; allowed: train, val, test")


def _groups(reader: Reader, nodes: list[Node], defaults: dict[str, Schedule]) -> dict[str, Schedule]:
    out = {k: dataclasses.replace(v) for k, v in defaults.items()}
    seen = set()
    for g in nodes:
        name = reader.attr(g, "name")
        if name not in out:
            reader.fail(g, f"unknown parameter group {name!r}; this stage has "
                           f"{', '.join(sorted(out)) or '(none)'}")
        if name in seen:
            reader.fail(g, f"group {name!r} given twice")
        seen.add(name)
        out[name] = reader.build(g, Schedule, **{**dataclasses.asdict(out[name]),
                                                 **reader.fill(g, Schedule)})
    return out


def parse_fit_string(text: str, path: str = "<string>", **defines) -> FitConfig:
    """A :class:`FitConfig` from scene text (``defines`` override ``<default>`` values)."""
    from .registry import stage_class

    reader, root, node = scene_element(text, path, FitSceneError, "fit", defines)
    declared = {d.attrs.get("name") for d in root.children if d.tag == "default"}
    missing = [k for k in REQUIRED_DEFAULTS if k not in declared]
    if missing:
        reader.fail(root, f"a fitting scene declares <default>s for {', '.join(REQUIRED_DEFAULTS)} "
                          f"(so that -D iterations=50 -D res=64 makes a quick run); missing: "
                          f"{', '.join(missing)}")
    try:
        stage = stage_class(node.attrs.get("type", ""))
    except KeyError as e:
        reader.fail(node, str(e.args[0]))
    kw = reader.fill(node, FitConfig, allowed=[f.name for f in dataclasses.fields(FitConfig)
                                               if f.name not in _PARSER_FILLED],
                     skip=("loss", "group", "model"))
    for tag in ("loss", "model"):
        if len([c for c in node.children if c.tag == tag]) > 1:
            reader.fail(node, f"<{tag}> given twice")
    loss_nodes = [c for c in node.children if c.tag == "loss"]
    model_nodes = [c for c in node.children if c.tag == "model"]
    loss = reader.build(loss_nodes[0], LossConfig, **reader.fill(loss_nodes[0], LossConfig)) \
        if loss_nodes else LossConfig()
    model_kw = reader.fill(model_nodes[0], stage.Config) if model_nodes else {}
    model = reader.build(model_nodes[0] if model_nodes else node, stage.Config, **model_kw)
    groups = _groups(reader, [c for c in node.children if c.tag == "group"], stage.default_groups())
    cfg = reader.build(node, FitConfig, **kw, stage=node.attrs["type"], loss=loss, groups=groups,
                       model=model, scene_file=path if os.path.isfile(path) else "",
                       defines=dict(defines))
    _check_values(reader, node, cfg)
    return cfg


_PARSER_FILLED = ("stage", "loss", "groups", "model", "scene_file", "defines")


def load_fit_scene(path, **defines) -> FitConfig:
    """Read a fitting scene file; raises :class:`FitSceneError` naming file, line, element."""
    return parse_fit_string(read_scene_file(path, FitSceneError), str(path), **defines)
