"""Fitting stage ``hair``: the colours (SH) of strand-bound Gaussians over the frozen head layer.

The strands are the geometry and stay fixed (:mod:`physhead_mi.hair.fit_input`: the capture's
own, a placed strand file, or perturbed ones): one Gaussian per segment (``strand_geometry``:
mean at the midpoint, rotation from the RMF or TNB frame, scales ``(max(c·L, k), k, k)``),
opacity 1. Only the SH are fitted — ``sh_dc [N, 3]`` (group ``features``) and the higher bands
``sh_rest [N, K−1, 3]`` (group ``features_rest``), the active degree raised by one every
``sh_degree_every`` steps up to ``sh_degree`` (PhysHead: every 1000 up to 3). Each training view
draws the head layer of the avatar folder (posed by the timestep's FLAME parameters, frozen) and
the hair of its timestep as two layers of one splatting pass (``render_gaussians``, the core of
``gaussian_splat``), compared inside the hair mask by the loop (``<loss>``: 0.8 L1 + 0.2
D-SSIM, ``mask="hair_mask_path"``).

After ``consistency_start`` steps the colour-consistency term of :mod:`physhead_mi.optim.hair_consistency`
over the k-NN strand graph (``consistency_k``) is added with weight ``consistency``
(``consistency_colour``: the SH along the step's view directions, or the DC term); weight 0 is
the ablation (``-D consistency=0``).

Strands that the images never constrain are found on the way: a Gaussian is *seen* once the
image loss has given it a non-zero gradient; a strand none of whose Gaussians was seen is
*hidden*. ``write_result`` scores the hidden strands against their seen neighbours, and the
held-out frames in the hair mask and on the whole head (fg mask).

The result lands in the avatar folder: ``AVATAR/hair/`` (``strands.npz``, ``appearance.npz``,
``point_cloud.ply``, ``metrics.json``, the loop's loss curve and checkpoints) and the ``hair``
entry of ``avatar.json`` (:meth:`Stage.record_layer`, called by ``fit_scene`` after the layer
folder is complete).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from ..flame.params import FlameParams
from ..gaussians.sh import SH_C0
from . import hair_consistency as cons
from ..xmlsyntax import meta
from .config import FitConfig, FitSceneError
from .groups import Schedule


@dataclass
class HairFitConfig:
    """``<model>`` keys of ``<fit type="hair">``."""
    avatar: str = field(default="", metadata=meta("avatar folder holding the head layer (frozen)"))
    # input strands
    strands: str = field(default="", metadata=meta("strand file (empty: the capture's strands)"))
    up: str = field(default="y", metadata=meta("the strand file's up axis", choices=("y", "z")))
    units: str = field(default="m", metadata=meta("the strand file's unit", choices=("m", "cm", "mm")))
    points: int = field(default=16, metadata=meta("points per strand a file is resampled to", 2, 1024))
    to_world: str = field(default="", metadata=meta("file placement: 16 numbers (4x4), 's' or 's tx ty tz'"))
    placement: str = field(default="none", metadata=meta("fit the file's roots onto the scalp",
                                                         choices=("none", "auto")))
    root_tolerance_mm: float = field(default=5.0, metadata=meta("root-scalp distance refused above, mm", 0.0))
    root_allowed_fraction: float = field(default=0.0, metadata=meta("fraction of strands that may miss the scalp", 0.0, 1.0))
    noise_mm: float = field(default=0.0, metadata=meta("perturbation: positional noise per point, mm", 0.0))
    keep_fraction: float = field(default=1.0, metadata=meta("perturbation: fraction of strands kept", 0.0, 1.0))
    perturb_seed: int = field(default=0, metadata=meta("seed of the perturbation", 0))
    # strand Gaussians
    thickness: float = field(default=1e-4, metadata=meta("thin axes k, m", 1e-7, 0.01))
    long_axis_factor: float = field(default=0.5, metadata=meta("long axis = factor x segment length", 0.01, 2.0))
    frame: str = field(default="rmf", metadata=meta("segment frames", choices=("rmf", "tnb")))
    sh_degree: int = field(default=3, metadata=meta("final SH degree", 0, 3))
    sh_degree_every: int = field(default=1000, metadata=meta("steps per SH degree raise", 1))
    init_rgb: float = field(default=0.2, metadata=meta("initial grey of every segment (linear)", 0.0, 1.0))
    extent: float = field(default=3.0, metadata=meta("truncation radius, standard deviations", 1.0, 10.0))
    footprint_filter: bool = field(default=True, metadata=meta("hair: pixel-footprint filter"))
    footprint_scale: float = field(default=0.29, metadata=meta("hair footprint sigma, px", 0.0, 4.0))
    head_footprint_filter: bool = field(default=False, metadata=meta("head layer: footprint filter"))
    background: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0),
                                                   metadata=meta("linear RGB behind the Gaussians"))
    background_plate: str = field(default="auto", metadata=meta(
        "what lies behind both layers: the capture's background (its bald frame outside the bald "
        "fg mask) where the frame has one ('auto'), or 'none' (the background colour)",
        choices=("auto", "none")))
    # colour consistency
    consistency: float = field(default=1.0, metadata=meta("weight of the consistency term (0: off)", 0.0))
    consistency_k: int = field(default=8, metadata=meta("neighbours per strand", 1, 64))
    consistency_start: int = field(default=3000, metadata=meta("first step with the term (warm-up)", 0))
    consistency_colour: str = field(default="sh", metadata=meta("colour compared", choices=cons.MODES))
    consistency_shape_weight: float = field(default=1.0, metadata=meta("k-NN: shape vs root weight", 0.0))
    metrics_spp: int = field(default=4, metadata=meta("spp of the final held-out metrics", 1))


class Stage:
    """The ``hair`` stage (see the module docstring and :mod:`physhead_mi.optim.loop`)."""

    Config = HairFitConfig
    avatar_layer = "hair"       # fit_scene writes into OUT/hair and calls record_layer

    @classmethod
    def default_groups(cls) -> dict[str, Schedule]:
        return {"features": Schedule(lr=0.05, lr_final=0.005),
                "features_rest": Schedule(lr=0.0025, lr_final=0.00025)}

    def __init__(self, cfg: FitConfig, capture):
        from ..hair.fit_input import fit_strands
        from ..hair.neighbours import knn_edges, strand_knn

        m_cfg: HairFitConfig = cfg.model
        if not m_cfg.avatar:
            raise FitSceneError(f"{cfg.scene_file or 'scene'}: <fit type='hair'> needs the avatar "
                                f"folder with the head layer: -D avatar=AVATAR")
        self.fit_cfg, self.cfg, self.capture = cfg, m_cfg, capture
        self.head, self.model, self.avatar_info = read_head_layer(m_cfg.avatar)
        self._transforms: dict[int, tuple] = {}
        self.strands = fit_strands(m_cfg, capture, self.model, self.transform)
        self.m, self.n = self.strands.shape
        self.s = self.n - 1
        self.count = self.m * self.s
        self.k = (m_cfg.sh_degree + 1) ** 2
        k_nn = min(m_cfg.consistency_k, self.m - 1)
        self.neighbours = strand_knn(self.strands.rest, k_nn,
                                     shape_weight=m_cfg.consistency_shape_weight)[0]
        self.edges = knn_edges(self.neighbours, "directed")
        self.seen = np.zeros(self.count, bool)
        self._geometry: dict[int, dict] = {}
        self._caches: dict[str, object] = {}
        self._sh_index: dict[int, tuple] = {}
        self._last_view = None
        self._plates: dict = {}

    # ---- per timestep: the frozen head and the hair geometry --------------------------------
    def params(self, timestep: int) -> FlameParams:
        return FlameParams.from_npz(self.capture.flame_param_path(timestep))

    def transform(self, timestep: int):
        """The skull transform ``(R [3, 3], t [3])`` of a timestep (head frame → world)."""
        if timestep not in self._transforms:
            from ..flame.lbs_reference import head_transform

            self._transforms[timestep] = head_transform(self.model, self.params(timestep))
        return self._transforms[timestep]

    def hair_points(self, frame) -> np.ndarray:
        """World strands ``[m, n, 3]`` of a capture frame's timestep."""
        R, t = self.transform(frame.timestep_index)
        own = None
        if self.strands.from_capture and frame.strands_path is not None:
            from ..hair.io import read_strands

            own = read_strands(frame.strands_path).dense()
        return self.strands.posed(R, t, own)

    def geometry(self, frame) -> dict:
        """Layers of a timestep: the head's ShapeView, the hair's data / opacities / means."""
        ti = frame.timestep_index
        if ti in self._geometry:
            return self._geometry[ti]
        from ..gaussians.render import gaussian_layer
        from ..gaussians.strands import owned_float, strand_ellipsoid_data, strand_geometry

        c = self.cfg
        with dr.suspend_grad():
            head_g = self.head.gaussians(self.params(ti))
            head = gaussian_layer(head_g, extent=c.extent, footprint_filter=c.head_footprint_filter)
            pts = self.hair_points(frame)
            flat = owned_float(np.ascontiguousarray(pts, np.float32).reshape(-1))
            data = strand_ellipsoid_data(flat, self.m, self.n, c.frame, c.long_axis_factor, c.thickness)
            means = strand_geometry(flat, self.m, self.n, c.frame, c.long_axis_factor, c.thickness)[0]
            opac = dr.full(mi.Float, 1.0, self.count)
            dr.eval(head.data, head.opacities, head.sh_coeffs, data, opac)
        geo = {"head": head, "data": data, "opacities": opac, "means": np.asarray(means)}
        self._geometry[ti] = geo
        return geo

    # ---- parameters --------------------------------------------------------------------------
    def variables(self):
        dc = np.full((self.count, 3), (self.cfg.init_rgb - 0.5) / SH_C0, np.float32)
        rest = np.zeros((self.count, max(self.k - 1, 1), 3), np.float32)
        values = {"sh_dc": mi.TensorXf(dc)}
        groups = {"sh_dc": "features"}
        if self.k > 1:
            values["sh_rest"], groups["sh_rest"] = mi.TensorXf(rest), "features_rest"
        return values, groups

    def degree(self, step: int) -> int:
        return min(self.cfg.sh_degree, int(step) // self.cfg.sh_degree_every)

    def sh_flat(self, opt, degree: int):
        """``mi.Float [N·K_d·3]`` (coefficient-major per Gaussian) of the active degree."""
        kd = (degree + 1) ** 2
        if kd == 1:
            return opt["sh_dc"].array
        if degree not in self._sh_index:
            pos = np.arange(self.count * kd * 3)
            g, k, ch = pos // (kd * 3), (pos // 3) % kd, pos % 3
            dc_idx = (g * 3 + ch).astype(np.uint32)
            rest_idx = ((g * (self.k - 1) + np.maximum(k - 1, 0)) * 3 + ch).astype(np.uint32)
            self._sh_index[degree] = (mi.Bool(k == 0), mi.UInt32(dc_idx), mi.UInt32(rest_idx))
        is_dc, dc_idx, rest_idx = self._sh_index[degree]
        return dr.select(is_dc, dr.gather(mi.Float, opt["sh_dc"].array, dc_idx),
                         dr.gather(mi.Float, opt["sh_rest"].array, rest_idx))

    # ---- the render ----------------------------------------------------------------------------
    def layers(self, opt, frame, degree: int):
        from ..gaussians.splat import ShapeView

        geo, c = self.geometry(frame), self.cfg
        hair = ShapeView(None, self.count, geo["data"], geo["opacities"], self.sh_flat(opt, degree),
                         degree, c.extent, False, c.footprint_filter, c.footprint_scale)
        return [geo["head"], hair]

    def render(self, opt, view, spp: int, seed: int):
        """The image ``[H, W, 3]`` of ``view``: frozen head + hair of its timestep, one pass."""
        from ..gaussians.tiles import TileListCache

        if view.frame.split == self.fit_cfg.split:
            self._last_view = view
        cache = self._caches.setdefault(view.name, TileListCache())
        return self.image(opt, view, spp, seed, self.degree(opt.step_index), cache)

    def image(self, opt, view, spp: int, seed: int, degree: int, cache=None):
        """Head + hair of ``view``'s timestep over the background plate (if any)."""
        from ..gaussians.render import render_gaussians

        plate = self.plate(view)
        # one ray through each pixel centre at 1 spp (the footprint filter does the pixel's
        # area): the renderer's sampler takes its seed as a literal, so jittered rays with a
        # new seed every step would compile a new kernel every step
        out = render_gaussians(self.layers(opt, view.frame, degree), view.camera, spp=spp,
                               seed=seed, jitter=spp > 1, background=self.cfg.background,
                               cache=cache, aovs=plate is not None)
        if plate is None:
            return out.image
        h, w = out.alpha.shape
        a3 = dr.gather(mi.Float, out.alpha.array, dr.arange(mi.UInt32, h * w * 3) // 3)
        return mi.TensorXf(out.image.array + (1.0 - a3) * plate, (h, w, 3))

    def plate(self, view):
        """``mi.Float [H·W·3]``: the capture's background behind the layers — its bald frame
        where the bald fg mask is empty (the environment the camera sees; no head, no hair) —
        or None (``background_plate="none"``, or a frame without a bald image)."""
        f = view.frame
        if self.cfg.background_plate == "none" or f.bald_file_path is None:
            return None
        key = (view.name, view.camera.width)
        if key not in self._plates:
            from ..data.dataset import read_mask, read_rgb
            from .views import _resize

            size = (view.camera.width, view.camera.height)
            img = _resize(read_rgb(f.bald_file_path, linear=True).astype(np.float32), size)
            fg = f.bald_fg_mask_path or f.fg_mask_path
            cov = _resize(read_mask(fg).astype(np.float32), size) if fg is not None else 0.0
            bg = img * (1.0 - np.clip(cov, 0, 1))[..., None]
            self._plates[key] = mi.Float(np.ascontiguousarray(bg, np.float32).ravel())
        return self._plates[key]

    # ---- consistency ---------------------------------------------------------------------------
    def _view_dirs(self, view):
        means = self.geometry(view.frame)["means"].reshape(-1, 3)
        d = means - np.asarray(view.camera.c2w, np.float64)[:3, 3]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        return mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, j], np.float32)) for j in range(3)])

    def colours(self, opt, view=None, degree: int | None = None):
        """Per-Gaussian colours ``mi.Float [N·3]`` the consistency term compares."""
        degree = self.degree(opt.step_index) if degree is None else degree
        mode = self.cfg.consistency_colour if degree > 0 and view is not None else "dc"
        rest = opt["sh_rest"].array if self.k > 1 else mi.Float(0.0)
        dirs = self._view_dirs(view) if mode == "sh" else None
        return cons.colours_drjit(opt["sh_dc"].array, rest, degree, dirs, mode)

    def regularizers(self, opt, step: int) -> dict:
        grad = np.asarray(dr.grad(opt["sh_dc"])).reshape(-1, 3)
        self.seen |= np.any(grad != 0, axis=1)
        c = self.cfg
        if c.consistency <= 0 or step < c.consistency_start or not len(self.edges):
            return {}
        loss = cons.consistency_drjit(self.colours(opt, self._last_view), self.edges, self.m, self.s)
        return {"consistency": mi.TensorXf(loss * c.consistency, (1,))}

    # ---- resume --------------------------------------------------------------------------------
    def state(self):
        return {"seen": self.seen.astype(np.uint8)}, {}

    def load_state(self, arrays: dict, info: dict) -> None:
        if "seen" in arrays:
            self.seen = np.asarray(arrays["seen"]).astype(bool)

    # ---- results -------------------------------------------------------------------------------
    def sh_numpy(self, opt) -> np.ndarray:
        """The fitted SH ``[N, K, 3]`` (every band, the inactive ones as trained: zero)."""
        sh = np.zeros((self.count, self.k, 3), np.float32)
        sh[:, 0] = np.asarray(dr.detach(opt["sh_dc"].array)).reshape(-1, 3)
        if self.k > 1:
            sh[:, 1:] = np.asarray(dr.detach(opt["sh_rest"].array)).reshape(self.count, self.k - 1, 3)
        return sh

    def strand_seen(self) -> np.ndarray:
        """``[m]``: strands at least one of whose Gaussians the image loss reached."""
        return self.seen.reshape(self.m, self.s).any(axis=1)

    def hidden_error(self, opt) -> dict:
        dc = np.asarray(dr.detach(opt["sh_dc"].array)).reshape(-1, 3)
        return cons.hidden_strand_error(0.5 + SH_C0 * dc, self.seen.reshape(self.m, self.s),
                                        self.neighbours, self.m, self.s)

    def heldout_metrics(self, opt) -> dict:
        """PSNR / SSIM of the val and test frames in the hair mask and in the fg mask (head +
        hair), rendered at ``metrics_spp``, against the capture's (clean held-out) images."""
        from ..eval.metrics import psnr, ssim
        from .views import load_views

        out = {}
        degree = self.degree(opt.step_index)
        with dr.suspend_grad():
            for split in ("val", "test"):
                hv = load_views(self.capture, split, self.fit_cfg.res, "hair_mask_path")
                if not hv:
                    continue
                fv = load_views(self.capture, split, self.fit_cfg.res, "fg_mask_path")
                rows = {"hair_mask": ([], []), "full": ([], [])}
                for i, (h, f) in enumerate(zip(hv, fv)):
                    img = self.image(opt, h, self.cfg.metrics_spp, 10_000, degree)
                    img = np.clip(np.asarray(img), 0, 1)
                    for key, v in (("hair_mask", h), ("full", f)):
                        gt = np.clip(v.image_np, 0, 1)
                        rows[key][0].append(psnr(img, gt, mask=v.mask_np))
                        rows[key][1].append(ssim(img, gt, mask=v.mask_np))
                out[split] = {k: {"psnr": float(np.mean(p)), "ssim": float(np.mean(s)), "views": len(p)}
                              for k, (p, s) in rows.items()}
        return out

    def rest_gaussians(self, opt):
        """The fitted hair Gaussians at the rest pose (head frame), NumPy ``GaussianSet``."""
        from ..gaussians.gaussian_set import GaussianSet
        from ..gaussians.strands import strand_geometry_numpy

        means, scales, quats = strand_geometry_numpy(self.strands.rest, self.cfg.frame,
                                                     self.cfg.long_axis_factor, self.cfg.thickness)
        return GaussianSet(np.asarray(means, np.float32), np.asarray(scales, np.float32),
                           np.asarray(quats, np.float32), np.ones(self.count, np.float32),
                           self.sh_numpy(opt))

    def write_result(self, opt, out_dir: Path) -> dict:
        from ..gaussians.ply import write_gaussians_ply

        c = self.cfg
        # the avatar folder's hair files (avatar.folder.write_hair_layer's layout, read back by
        # load_avatar in tests/test_hair_fit.py)
        np.savez(Path(out_dir) / "strands.npz", strands=np.asarray(self.strands.rest, np.float32))
        np.savez(Path(out_dir) / "appearance.npz", sh=self.sh_numpy(opt), thickness=np.float64(c.thickness),
                 long_axis_factor=np.float64(c.long_axis_factor), frame=np.array(c.frame))
        write_gaussians_ply(Path(out_dir) / "point_cloud.ply", self.rest_gaussians(opt))
        seen = self.strand_seen()
        return {"strands": self.strands.info, "gaussians": self.count,
                "sh_degree_final": self.degree(opt.step_index),
                "seen_strands": int(seen.sum()), "hidden_strands": int((~seen).sum()),
                "hidden_strand_error": self.hidden_error(opt),
                "consistency": {"weight": c.consistency, "k": int(self.neighbours.shape[1]),
                                "start": c.consistency_start, "colour": c.consistency_colour},
                "heldout": self.heldout_metrics(opt)}

    # ---- the avatar folder ---------------------------------------------------------------------
    @classmethod
    def record_layer(cls, cfg: FitConfig, out: Path, result) -> None:
        """After ``OUT/hair`` is complete: the ``hair`` entry of ``OUT/avatar.json`` (an output
        folder other than the avatar gets a copy of its head layer, so that it is an avatar)."""
        import shutil

        avatar, out = Path(cfg.model.avatar), Path(out)
        info = _read_json(avatar / "avatar.json")
        if out.resolve() != avatar.resolve():
            if not (out / "head").exists():
                shutil.copytree(avatar / "head", out / "head")
            if "head" in info.get("layers", {}):
                _update_avatar_json(out, info, "head", info["layers"]["head"])
        v = result.summary.get("heldout", {})
        _update_avatar_json(out, info, "hair", {
            "scene": cfg.scene_file, "defines": dict(cfg.defines), "iterations": cfg.iterations,
            "model": dataclasses.asdict(cfg.model), "heldout": v,
            "strands": result.summary.get("strands", {})})


def _read_json(path: Path) -> dict:
    import json

    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise FitSceneError(f"{path}: unreadable avatar.json ({e})") from None


def _update_avatar_json(folder: Path, source: dict, layer: str, entry: dict) -> None:
    """``avatar.json`` of ``folder`` with ``layer`` recorded under the FLAME entry of ``source``."""
    from ..avatar.folder import update_avatar_json

    f = source["flame"]
    update_avatar_json(folder, flame_model=f["model"], n_shape=f["n_shape"], n_expr=f["n_expr"],
                       layer=layer, entry=entry)


def read_head_layer(avatar) -> tuple:
    """``(HeadLayer, FlameModel, avatar.json)`` of an avatar folder's complete head layer."""
    from ..flame.model import load_flame
    from ..io.output import read_manifest
    from ..avatar.head import HeadLayer

    folder = Path(avatar)
    path = folder / "avatar.json"
    if not path.is_file():
        raise FitSceneError(f"{folder}: not an avatar folder (no avatar.json); fit its head layer "
                            f"first: physhead-mi fit scenes/fit/head.xml ... --out {folder}")
    info = _read_json(path)
    if not (folder / "head").is_dir() or read_manifest(folder / "head", require=False) is None:
        raise FitSceneError(f"avatar {folder}: no head layer ({folder / 'head'} missing or incomplete); "
                            f"make it with: physhead-mi fit scenes/fit/head.xml -D capture=CAP "
                            f"-D bald=BALD --out {folder}")
    try:
        f = info["flame"]
        model = load_flame(None if f["model"] == "bundled" else f["model"], n_shape=int(f["n_shape"]),
                           n_expr=int(f["n_expr"]))
    except (KeyError, TypeError, ValueError) as e:
        raise FitSceneError(f"{path}: bad 'flame' entry ({e})") from None
    binding = HeadLayer.load_binding(folder / "head" / "binding.npz", len(model.f))
    return HeadLayer(model, binding), model, info
