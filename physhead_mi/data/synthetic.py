"""The synthetic multi-view capture: path-traced ground truth with known geometry, bald
appearance and hair motion, written in the GaussianAvatars / NeRSemble layout.

:func:`generate_capture` is the one call: subject (head + texture + hair) -> motion (FLAME
parameters per timestep, hair moved per frame) -> for every timestep and camera an RGB image
(Mitsuba ``path``), the bald image (the same scene without hair), and fg / hair / face coverage
masks from the first surface each camera ray hits (the same pixel footprint as the image's box
filter) -> ``transforms_*.json``, FLAME ``.npz`` per timestep, strands per timestep, manifest.
A 360 degree static capture of the rest pose goes to ``static/`` in the same layout.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PhysheadError
from ..flame.sequence import interpolated_motion
from .cameras import RigConfig, camera_to_sensor, ring_rig, sphere_cap_rig
from .dataset import FrameRecord, write_capture_index, write_flame_npz
from .lighting import EnvLightConfig, area_light, envmap_emitter, sky_envmap
from .subject import (HeadAsset, head_mesh, hair_curves, load_head, update_hair_curves,
                      update_head_mesh)
from .texture import SkinTextureConfig, paint_skin_albedo

FORMAT_VERSION = 1


@dataclass
class RenderConfig:
    """How each view is rendered (the image size is the cameras': ``<rig>`` width/height)."""

    spp: int = 16
    sampler: str = "ldsampler"     # "ldsampler" (spp = 4^k) | "independent" | any Mitsuba sampler
    max_depth: int = 6
    mask_samples: int = 4          # per axis: mask_samples² stratified rays per pixel
    exr: bool = False              # also write linear EXR images
    background: str = "envmap"     # what the camera sees behind the head: "envmap" | "black"
    # what metrics compare against is rendered cleaner than what is fitted: the bald ground truth
    # of every frame at bald_spp, the held-out frames (val camera, test timesteps) at heldout_spp;
    # 0 = the training spp (as before). Their noise floors are measured and written in the manifest.
    bald_spp: int = 0
    heldout_spp: int = 0
    measure_noise: bool = True     # measure each spp's noise floor (one extra render per spp)

    def __post_init__(self):
        if self.spp < 1 or self.mask_samples < 1:
            raise ValueError(f"render: spp and mask_samples must be >= 1, got {self.spp}, "
                             f"{self.mask_samples}")
        if self.bald_spp < 0 or self.heldout_spp < 0:
            raise ValueError(f"render: bald_spp and heldout_spp must be >= 0 (0: the training spp), "
                             f"got {self.bald_spp}, {self.heldout_spp}")
        for key in ("spp", "bald_spp", "heldout_spp"):
            v = getattr(self, key)
            if v and self.sampler == "ldsampler" and 4 ** round(math.log(v, 4)) != v:
                raise ValueError(f"render: the ldsampler needs {key} = 4^k (1, 4, 16, 64, 256, ...), "
                                 f"got {v}; choose one of those or sampler 'independent'")

    def spp_of(self, kind: str) -> int:
        """Samples per pixel of ``kind``: ``train`` (training RGB), ``bald`` (bald ground truth of
        every frame), ``heldout`` (val / test RGB)."""
        return {"train": self.spp, "bald": self.bald_spp or self.spp,
                "heldout": self.heldout_spp or self.spp}[kind]


@dataclass
class HeadSpec:
    filename: str = ""             # FLAME .pkl/.npz; "" = the bundled head
    masks: str = ""                # FLAME's FLAME_masks.pkl (official topology); "" = geometric guess
    texture_resolution: int = 512
    roughness: float = 0.5
    specular: float = 0.4


HAIR_SOURCES = ("auto", "simulation", "groom", "file", "none")


@dataclass
class HairSpec:
    source: str = "auto"           # "auto" (simulation if the scene has one, else groom) |
    #                                "simulation" | "groom" | "file" | "none"
    filename: str = ""             # strand file for source="file"
    count: int = 1500
    points: int = 16
    length: float = 0.12           # m
    radius: float = 2.5e-4         # m (thicker than real hair: visible at capture resolution)
    eumelanin: float = 1.3
    pheomelanin: float = 0.2
    waviness: float = 0.0
    clumping: float = 0.3

    def __post_init__(self):
        if self.source not in HAIR_SOURCES:
            raise ValueError(f"hair: source {self.source!r}; choose one of {', '.join(HAIR_SOURCES)}")
        if self.source == "file" and not self.filename:
            raise ValueError("hair: source 'file' needs a filename")
        if self.count < 1 or self.points < 2 or not (self.length > 0 and self.radius > 0):
            raise ValueError(f"hair: need count >= 1, points >= 2, length > 0, radius > 0; got "
                             f"{self.count}, {self.points}, {self.length}, {self.radius}")


@dataclass
class MotionConfig:
    """Timestep k is at time k / fps; the motion is periodic in time (not in frame count), so a
    short sequence samples part of a natural-speed movement instead of squeezing a whole one."""

    frames: int = 4
    fps: float = 6.0
    period: float = 2.0            # s, one head turn back and forth
    turn_deg: float = 25.0         # head turn (yaw) amplitude
    nod_deg: float = 10.0          # nod (pitch) amplitude
    jaw: float = 0.15              # rad, jaw opening amplitude
    expression: str = "smile"      # expression component name (or its index as a string)
    expression_amount: float = 1.0
    sim_backend: str = "numpy"     # simulator backend for the hair ("numpy" | "drjit")

    def __post_init__(self):
        if self.frames < 1 or self.fps <= 0 or self.period <= 0:
            raise ValueError(f"motion: need frames >= 1, fps > 0, period > 0; got {self.frames}, "
                             f"{self.fps}, {self.period}")


@dataclass
class SplitConfig:
    test_frames: int = -1          # last timesteps held out for "test"; -1: auto (T // 4, >= 1)
    val_camera: int = -1           # camera held out for "val"; -1: auto (middle camera if >= 4)


@dataclass
class CaptureConfig:
    seed: int = 0
    rig: RigConfig = field(default_factory=RigConfig)
    static_rig: RigConfig = field(default_factory=lambda: RigConfig(n_views=8))
    static_elevations_deg: tuple = (5.0,)
    static: bool = True
    render: RenderConfig = field(default_factory=RenderConfig)
    head: HeadSpec = field(default_factory=HeadSpec)
    hair: HairSpec = field(default_factory=HairSpec)
    motion: MotionConfig = field(default_factory=MotionConfig)
    envmap: EnvLightConfig = field(default_factory=EnvLightConfig)
    skin: SkinTextureConfig = field(default_factory=SkinTextureConfig)
    area_lights: list = field(default_factory=list)    # dicts: position, target, size, radiance
    split: SplitConfig = field(default_factory=SplitConfig)
    scene_file: str = ""           # the scene file (its <simulation> element moves the hair)
    defines: dict = field(default_factory=dict)
    has_simulation: bool = False
    heldout: "HeldoutConfig" = field(default_factory=lambda: HeldoutConfig())  # issue 19


# ---- motion ----------------------------------------------------------------------------------

def _expression_index(head: HeadAsset, name: str) -> int | None:
    names = list(getattr(head.model, "expr_names", None) or [])
    if name.isdigit():
        return int(name)
    return names.index(name) if name in names else None


def motion_params(cfg: MotionConfig, head: HeadAsset) -> list[dict]:
    """FLAME parameters per timestep: a head turn, a nod, the jaw and one expression."""
    n_expr = max(head.n_expr, 0)
    k = _expression_index(head, cfg.expression) if n_expr else None
    out = []
    for t in range(cfg.frames):
        ph = t / cfg.fps / cfg.period            # fraction of the period at timestep t
        p = {"translation": np.zeros(3), "rotation": np.zeros(3), "neck_pose": np.zeros(3),
             "jaw_pose": np.zeros(3), "eyes_pose": np.zeros(6), "shape": np.zeros(head.n_shape),
             "expr": np.zeros(n_expr), "static_offset": np.zeros((len(head.v_rest), 3))}
        p["rotation"][1] = math.radians(cfg.turn_deg) * math.sin(2 * math.pi * ph)
        p["neck_pose"][0] = math.radians(cfg.nod_deg) * math.sin(4 * math.pi * ph)
        p["jaw_pose"][0] = cfg.jaw * 0.5 * (1 - math.cos(2 * math.pi * ph))
        if k is not None and k < n_expr:
            p["expr"][k] = cfg.expression_amount * math.sin(math.pi * ph) ** 2
        out.append(p)
    return out


def head_transform(head: HeadAsset, params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Rigid skull motion (R [3,3], t [3]) the hair roots follow (``flame.head_transform``)."""
    return head.head_transform(params)


# ---- hair ------------------------------------------------------------------------------------

def _hair_source(cfg: CaptureConfig) -> str:
    src = cfg.hair.source
    if src == "auto":
        src = "simulation" if cfg.has_simulation else "groom"
    if src == "simulation" and not (cfg.has_simulation and cfg.scene_file):
        raise ValueError("hair source 'simulation' needs a <simulation> element in the scene file")
    return src


def _file_strands(spec: HairSpec) -> np.ndarray:
    from ..hair.io import read_strands
    from ..hair.resample import resample_arclength

    s = read_strands(spec.filename)
    pts = s.dense() if s.is_dense else s.to_list()
    return resample_arclength(pts, spec.points).astype(np.float64)


def _groom_strands(cfg: CaptureConfig, head: HeadAsset) -> np.ndarray:
    from ..hair.groom import GroomConfig, generate_groom
    from ..sim.colliders import groom_sdf

    spec = cfg.hair
    gcfg = GroomConfig(count=spec.count, points=spec.points, length=spec.length,
                       waviness=spec.waviness, clumping=spec.clumping,
                       clumps=max(1, spec.count // 25) if spec.clumping > 0 else 0)
    return np.asarray(generate_groom(head.model, gcfg, cfg.seed, sdf=groom_sdf(head.model)), np.float64)


class CaptureHeadError(PhysheadError, ValueError):
    """A capture scene whose capture and simulation name different heads."""


def one_head(cfg: CaptureConfig, scene) -> None:
    """The simulation's head is the capture's: a FLAME ``<head>`` without a file in the
    ``<simulation>`` takes the capture's model (a scene names its head once); a different file,
    or a sphere, would groom and simulate the hair on another head than the one drawn: refused."""
    h, mine = scene.head, cfg.head.filename
    where = cfg.scene_file or "capture scene"
    if h.type != "flame":
        raise CaptureHeadError(f"{where}: the <simulation> head is a {h.type}, the capture draws "
                               f"{mine or 'the bundled FLAME head'}; use <head type=\"flame\"/> in "
                               f"<simulation> (it takes the capture's head)")
    if h.filename and (not mine or Path(h.filename).resolve() != Path(mine).resolve()):
        raise CaptureHeadError(f"{where}: two heads — <capture><head> draws {mine or 'the bundled head'}, "
                               f"<simulation><head> grooms and simulates on {h.filename}; name the "
                               f"head once, in <capture><head>, and leave <head type=\"flame\"/> "
                               f"in <simulation> without a filename")
    if mine and not h.filename:
        h.filename = str(Path(mine).resolve())


def official_regions(head: HeadAsset, path: str) -> None:
    """Replace the head's region masks by FLAME's official ``FLAME_masks.pkl`` (vertex index
    arrays per region, read through the restricted unpickler)."""
    from ..flame.safe_pickle import load_pickle

    d = load_pickle(path)
    if not isinstance(d, dict) or "scalp" not in d:
        raise CaptureHeadError(f"{path}: not FLAME_masks.pkl (a dict of vertex index arrays with "
                               f"'scalp'); keys: {sorted(d) if isinstance(d, dict) else type(d).__name__}")
    n = len(head.v_rest)
    names = {"scalp": ("scalp",), "face": ("face",), "neck": ("neck",), "nose": ("nose",),
             "lips": ("lips",), "forehead": ("forehead",), "ears": ("left_ear", "right_ear"),
             "eye_left": ("left_eyeball",), "eye_right": ("right_eyeball",)}
    regions = {}
    for ours, theirs in names.items():
        idx = [np.asarray(d[k], np.int64).ravel() for k in theirs if k in d]
        if not idx:
            continue
        idx = np.concatenate(idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise CaptureHeadError(f"{path}: region {ours!r} indexes vertex {idx.max()}, the head "
                                   f"has {n} vertices (the masks are for FLAME's 5023-vertex topology)")
        m = np.zeros(n, bool)
        m[idx] = True
        regions[ours] = m
    head.regions.update(regions)


def hair_motion(cfg: CaptureConfig, head: HeadAsset, params: list[dict], notes: list, info: dict):
    """``(rest strands [m, n, 3] head frame, strands per timestep)``; ``(None, [None]*T)`` bald.
    ``info["simulation"]`` receives the simulation scene's settings when the simulator runs.

    With a ``<simulation>`` in the scene, the simulator grooms (or takes the file's strands),
    settles and moves the hair, driven by the FLAME skull motion of ``params``; else the hair
    moves rigidly with the skull.
    """
    src = _hair_source(cfg)
    transforms = [head_transform(head, p) for p in params]
    if src == "none":
        return None, [None] * len(params)
    if src == "simulation":
        from ..sim.run import Simulation
        from ..sim import load_sim_scene

        scene = load_sim_scene(cfg.scene_file, **cfg.defines)
        one_head(cfg, scene)
        info["simulation"] = _jsonable(dataclasses.asdict(scene))
        dense = _file_strands(cfg.hair) if cfg.hair.filename else None
        sim = Simulation(scene, backend=cfg.motion.sim_backend, dense=dense)
        sim.dt = 1.0 / cfg.motion.fps       # one simulator frame per capture timestep
        sim.motion = interpolated_motion(transforms, sim.dt)
        rest = sim.rest()
        out = [rest @ transforms[0][0].T + transforms[0][1]]
        for dense_t, _ in sim.run(len(params) - 1):
            out.append(np.asarray(dense_t, np.float64))
        return np.asarray(rest, np.float64), out
    rest = _file_strands(cfg.hair) if src == "file" else _groom_strands(cfg, head)
    notes.append(f"hair source {src!r}: the hair moves rigidly with the skull (no simulation)")
    return rest, [rest @ R.T + t for R, t in transforms]  # x -> R x + t, every point


# ---- scene -----------------------------------------------------------------------------------

def _bsdfs(cfg: CaptureConfig, texture: np.ndarray) -> tuple[dict, dict]:
    import mitsuba as mi

    skin = {"type": "principled", "roughness": cfg.head.roughness, "specular": cfg.head.specular,
            "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(texture), "raw": True}}
    hair = {"type": "hair", "eumelanin": cfg.hair.eumelanin, "pheomelanin": cfg.hair.pheomelanin}
    return skin, hair


def build_scenes(cfg: CaptureConfig, head: HeadAsset, verts: np.ndarray, strands, texture,
                 env: np.ndarray, work: Path):
    """The full scene (head + hair) and the bald scene (head only), and their parameters."""
    import mitsuba as mi

    skin, hair_bsdf = _bsdfs(cfg, texture)
    base = {"type": "scene",
            "integrator": {"type": "path", "max_depth": cfg.render.max_depth,
                           "hide_emitters": cfg.render.background == "black"},
            "env": envmap_emitter(env)}
    for i, light in enumerate(cfg.area_lights):
        base[f"area_{i}"] = area_light(**light)
    full = dict(base, head=head_mesh(head, verts, skin, "head"))
    bald = dict(base, head=head_mesh(head, verts, skin, "head"))
    if strands is not None:
        full["hair"] = hair_curves(strands, cfg.hair.radius, hair_bsdf, str(work / "hair_rest.txt"))
    scenes = mi.load_dict(full), mi.load_dict(bald)
    return scenes, tuple(mi.traverse(s) for s in scenes)


def _shape(scene, shape_id: str):
    for s in scene.shapes():
        if s.id() == shape_id:
            return s
    return None


def render_masks(scene, sensor, face_triangles: np.ndarray, k: int = 4) -> dict[str, np.ndarray]:
    """Coverage masks ``[H, W]`` in [0, 1]: fraction of k x k stratified pixel rays whose first
    hit is anything (``fg``), the hair (``hair``), or a face-region triangle of the head (``face``)."""
    import drjit as dr
    import mitsuba as mi

    W, H = sensor.film().size()
    n = W * H * k * k
    idx = dr.arange(mi.UInt32, n)
    pix, sub = idx // (k * k), idx % (k * k)
    pos = mi.Point2f((mi.Float(pix % W) + (mi.Float(sub % k) + 0.5) / k) / W,
                     (mi.Float(pix // W) + (mi.Float(sub // k) + 0.5) / k) / H)
    ray, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5), pos, mi.Point2f(0.5, 0.5))
    pi = scene.ray_intersect_preliminary(ray)
    hit = pi.is_valid()
    head, hair = _shape(scene, "head"), _shape(scene, "hair")
    on_head = hit & (pi.shape == mi.ShapePtr(head))
    face = on_head & dr.gather(mi.Bool, mi.Bool(face_triangles.astype(bool)), pi.prim_index, on_head)
    on_hair = hit & (pi.shape == mi.ShapePtr(hair)) if hair is not None else dr.zeros(mi.Bool, n)
    res = {}
    for key, m in (("fg", hit), ("face", face), ("hair", on_hair)):
        a = np.array(dr.select(m, mi.Float(1.0), mi.Float(0.0)), dtype=np.float32)
        res[key] = a.reshape(H, W, k * k).mean(-1)
    return res


# ---- writing ---------------------------------------------------------------------------------

def _write_mask(path: Path, m: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(np.clip(m, 0, 1) * 255).astype(np.uint8))


def _png(path: Path, img: np.ndarray) -> None:
    from ..io.images import write_image

    write_image(path, np.clip(img, 0, None))


def _render_seed(seed: int, *keys) -> int:
    h = hashlib.sha256(repr((seed,) + keys).encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


@dataclass
class _Sequence:
    """What one capture folder shows: cameras, timesteps with parameters, vertices, strands."""

    cameras: list
    params: list
    verts: list
    strands: list
    timestep_offset: int = 0
    tag: str = "main"              # enters the render seeds (not the folder name: same seed, same files)


def _render_view(cfg, scenes, sensor, face_tri, keys, heldout: bool = False):
    """RGB (training or held-out spp), bald (bald spp), masks of the full and of the bald scene."""
    import mitsuba as mi

    seed = _render_seed(cfg.seed, "rgb", *keys)
    spp = cfg.render.spp_of("heldout" if heldout else "train")
    rgb = np.array(mi.render(scenes[0], sensor=sensor, spp=spp, seed=seed))
    bald = np.array(mi.render(scenes[1], sensor=sensor, spp=cfg.render.spp_of("bald"), seed=seed))
    masks = render_masks(scenes[0], sensor, face_tri, cfg.render.mask_samples)
    bald_masks = render_masks(scenes[1], sensor, face_tri, cfg.render.mask_samples)
    masks.update({f"bald_{k}": bald_masks[k] for k in ("fg", "face")})
    return rgb[..., :3], bald[..., :3], masks


def _pose_timestep(cfg, root: Path, ti: int, p: dict, v, s, scene_params, corners, head):
    """Move the head (both scenes) and the hair; write the timestep's FLAME and strand files."""
    for prm in scene_params:
        update_head_mesh(prm, "head", corners, v, head.faces)
    if s is not None:
        update_hair_curves(scene_params[0], "hair", s, cfg.hair.radius)
    for prm in scene_params:
        prm.update()  # Mitsuba rebuilds the BVH and the vertex normals
    fp = Path(write_flame_npz(root / "flame_param" / f"{ti:05d}.npz", p))
    sp = None
    if s is not None:
        sp = root / "strands" / f"{ti:05d}.npz"
        sp.parent.mkdir(parents=True, exist_ok=True)
        np.savez(sp, strands=np.asarray(s, np.float32))  # hair.io.read_strands reads "strands"
    return fp, sp


def _write_view(cfg, root: Path, name: str, rgb, bald, masks) -> dict:
    """Write one view's images and masks; returns the FrameRecord path fields."""
    paths = dict(image_path=root / "images" / f"{name}.png",
                 fg_mask_path=root / "fg_masks" / f"{name}.png",
                 hair_mask_path=root / "hair_masks" / f"{name}.png",
                 face_mask_path=root / "face_masks" / f"{name}.png",
                 bald_file_path=root / "bald" / f"{name}.png",
                 bald_fg_mask_path=root / "bald_fg_masks" / f"{name}.png",
                 bald_face_mask_path=root / "bald_face_masks" / f"{name}.png")
    _png(paths["image_path"], rgb)
    _png(paths["bald_file_path"], bald)
    if cfg.render.exr:
        from ..io.images import write_image

        write_image(root / "images_exr" / f"{name}.exr", rgb)
        write_image(root / "bald_exr" / f"{name}.exr", bald)
    for key in ("fg", "hair", "face", "bald_fg", "bald_face"):
        _write_mask(paths[f"{key}_mask_path"], masks[key])
    return paths


def write_sequence(cfg, root: Path, seq: _Sequence, head, scenes, scene_params, split_of, bar=None):
    """Render and write every (timestep, camera) of ``seq`` under ``root``; returns the records."""
    from .subject import split_corners

    face_tri = head.face_triangles()
    corners = split_corners(head.faces, head.f_uv)
    sensors = [camera_to_sensor(c, spp=cfg.render.spp, sampler=cfg.render.sampler)
               for c in seq.cameras]
    records = []
    for t, (p, v, s) in enumerate(zip(seq.params, seq.verts, seq.strands)):
        ti = t + seq.timestep_offset
        fp, sp = _pose_timestep(cfg, root, ti, p, v, s, scene_params, corners, head)
        for c, (cam, sensor) in enumerate(zip(seq.cameras, sensors)):
            heldout = split_of(ti, c) in ("val", "test")
            rgb, bald, masks = _render_view(cfg, scenes, sensor, face_tri, (seq.tag, ti, c), heldout)
            paths = _write_view(cfg, root, f"{ti:05d}_{c:02d}", rgb, bald, masks)
            records.append(FrameRecord(split_of(ti, c), 0, cam, ti, c, flame_param_path=fp,
                                       strands_path=sp, timestep_id=f"frame_{ti:05d}", **paths))
            if bar is not None:
                bar.update(1)
    return records


def default_splits(cfg: CaptureConfig, n_frames: int, n_views: int):
    """``(timestep, camera) -> split``: last timesteps = test, one held-out camera = val."""
    test = cfg.split.test_frames
    if test < 0:
        test = max(1, n_frames // 4) if n_frames >= 2 else 0
    val = cfg.split.val_camera
    if val < 0:
        val = n_views // 2 if n_views >= 4 else None
    first_test = n_frames - test

    def split_of(t, c):
        if t >= first_test:
            return "test"
        return "val" if c == val else "train"
    return split_of


def measure_noise_floors(cfg: CaptureConfig, scenes, camera) -> dict:
    """Noise floor (dB) of each spp the capture used, on one view: two renders with independent
    seeds a, b of the same view; the noise variance of one is mse(a, b) / 2, so its PSNR against
    the converged image is 10 log10(1 / (mse / 2)). Measured on the 8-bit sRGB values the PNGs
    hold (in [0, 1]), as the metrics compare them."""
    import mitsuba as mi

    def srgb8(x):
        x = np.clip(x[..., :3], 0.0, 1.0)
        x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
        return np.round(x * 255) / 255

    out = {}
    for kind, scene in (("train", scenes[0]), ("bald", scenes[1]), ("heldout", scenes[0])):
        spp = cfg.render.spp_of(kind)
        sensor = camera_to_sensor(camera, spp=spp, sampler=cfg.render.sampler)
        a, b = (srgb8(np.array(mi.render(scene, sensor=sensor, spp=spp,
                                         seed=_render_seed(cfg.seed, "noise", kind, k))))
                for k in (0, 1))
        m = float(np.mean((a - b) ** 2)) / 2
        out[kind] = {"spp": spp, "noise_floor_db": round(10 * math.log10(1 / m), 2) if m > 0 else None}
    return out


def _jsonable(x):
    """Dataclass dicts -> JSON types (tuples as lists, arrays as lists)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _manifest(cfg: CaptureConfig, head: HeadAsset, notes: list, n_strands: int, info: dict) -> dict:
    import drjit as dr
    import mitsuba as mi

    from .. import __version__

    return {"format": "physhead-mi synthetic capture", "format_version": FORMAT_VERSION,
            "seed": cfg.seed, "config": _jsonable(dataclasses.asdict(cfg)), "head": head.name,
            "simulation": info.get("simulation"),
            "n_strands": n_strands, "fallbacks": list(notes), "variant": mi.variant(),
            "versions": {"physhead_mi": __version__, "mitsuba": mi.__version__, "drjit": dr.__version__},
            "conventions": {"transform_matrix": "camera-to-world, OpenGL axes (x right, y up, z back)",
                            "intrinsics": "pixels; image spans [0, w] x [0, h]; pixel centres at +0.5",
                            "world": "FLAME frame, metres, y up, face along +z",
                            "images": "8-bit sRGB PNG of linear radiance (clipped at 1)",
                            "masks": "8-bit coverage: fraction of the pixel's area whose first hit is it"}}


def write_assets(cfg: CaptureConfig, head: HeadAsset, folder: Path):
    """The skin albedo texture ``[R, R, 3]`` and the envmap ``[H, W, 3]`` (linear), also written."""
    from ..io.images import write_image

    skin = dataclasses.replace(cfg.skin, resolution=cfg.head.texture_resolution, seed=cfg.seed)
    texture = paint_skin_albedo(head.tex_uv, head.f_uv, head.faces, head.texture_regions(), skin)
    env = sky_envmap(cfg.envmap)
    folder.mkdir(parents=True, exist_ok=True)
    _png(folder / "skin_albedo.png", texture)
    write_image(folder / "envmap.exr", env)
    return texture, env


def generate_capture(cfg: CaptureConfig, out_dir, progress: bool = True) -> dict:
    """Render and write the whole capture to ``out_dir``; returns the manifest."""
    from tqdm import tqdm

    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    notes: list = []
    _hair_source(cfg)  # fail before any rendering
    head = load_head(cfg.head.filename or None)
    if cfg.head.masks:
        official_regions(head, cfg.head.masks)
    info_regions = (f"official FLAME_masks.pkl: {cfg.head.masks}" if cfg.head.masks else
                    "bundled head's own masks" if not cfg.head.filename else
                    "geometric guess (flame.model.geometric_regions; give <head><string name=\"masks\"> "
                    "FLAME_masks.pkl for the official ones)")
    texture, env = write_assets(cfg, head, root / "assets")
    params = motion_params(cfg.motion, head)
    verts = [head.posed_vertices(p) for p in params]
    rest_params = {k: np.zeros_like(v) for k, v in params[0].items()}
    rest_verts = head.posed_vertices(rest_params)
    info: dict = {}
    rest, strands = hair_motion(cfg, head, params, notes, info)
    scenes, sparams = build_scenes(cfg, head, rest_verts, rest, texture, env, root / "assets")
    cams = sphere_cap_rig(cfg.rig)
    static_cams = ring_rig(cfg.static_rig, cfg.static_elevations_deg) if cfg.static else []
    total = len(cams) * len(params) + len(static_cams)
    bar = tqdm(total=total, desc="capture views", unit="view", disable=not progress)
    split_of = default_splits(cfg, len(params), len(cams))
    recs = write_sequence(cfg, root, _Sequence(cams, params, verts, strands), head, scenes,
                          sparams, split_of, bar)
    splits = {s: [r for r in recs if r.split == s] for s in ("train", "val", "test")}
    for s in splits.values():
        for i, r in enumerate(s):
            r.index = i
    write_flame_npz(root / "canonical_flame_param.npz", rest_params)
    manifest = _manifest(cfg, head, notes, 0 if rest is None else len(rest), info)
    manifest["head_regions"] = info_regions
    if static_cams:
        rest_seq = _Sequence(static_cams, [rest_params], [rest_verts], [rest], tag="static")
        srecs = write_sequence(cfg, root / "static", rest_seq, head, scenes, sparams,
                               lambda t, c: "train", bar)
        write_capture_index(root / "static", {"train": srecs}, dict(manifest, static=True))
    bar.close()
    manifest["ground_truth"] = {
        "what": "bald/ (every frame) at the bald spp; val and test images at the held-out spp; "
                "train images at the training spp",
        "spp": {k: cfg.render.spp_of(k) for k in ("train", "bald", "heldout")},
        "noise_floor": (measure_noise_floors(cfg, scenes, cams[0]) if cfg.render.measure_noise
                        else None),
        "noise_floor_method": "two renders of camera 0 (last pose) with independent seeds; "
                              "PSNR of one against the converged image = 10 log10(2 / mse(a, b)), "
                              "8-bit sRGB values in [0, 1]"}
    if cfg.heldout.names():   # issue 19: held-out motions, after the capture's own frames
        manifest["heldout_motions"] = write_heldout_motions(cfg, root, head, scenes, sparams, cams,
                                                            progress)
    write_capture_index(root, splits, manifest)
    return manifest


# ---- held-out motions (issue 19): ground truth for motion the avatar never saw ----------------

HELDOUT_MOTIONS = ("turn_fast", "wind_gust", "nod_talk")


@dataclass
class HeldoutConfig:
    """Held-out motion sequences, rendered from some of the capture's cameras at the held-out spp
    into ``motions/<name>/`` (the capture layout, one ``test`` split), every strand simulated by
    the capture's ``<simulation>`` and saved per frame (``strands/TTTTT.npz``) with the rest pose
    (``strands_rest.npz``, head frame). ``motions``: comma-separated names of
    :data:`HELDOUT_MOTIONS` ("" = none); ``cameras``: capture camera indices ("val" = the val
    camera and camera 0)."""

    motions: str = ""
    frames: int = 8
    fps: float = 24.0
    cameras: str = "val"
    wind_speed: float = 3.0        # m/s, the gust of "wind_gust"

    def names(self) -> list[str]:
        out = [m.strip() for m in self.motions.split(",") if m.strip()]
        bad = [m for m in out if m not in HELDOUT_MOTIONS]
        if bad:
            raise ValueError(f"heldout: unknown motion(s) {', '.join(bad)}; choose from "
                             f"{', '.join(HELDOUT_MOTIONS)}")
        return out

    def __post_init__(self):
        self.names()
        if self.frames < 2 or self.fps <= 0:
            raise ValueError(f"heldout: need frames >= 2 and fps > 0, got {self.frames}, {self.fps}")


def heldout_motion_params(name: str, frames: int, fps: float, head: HeadAsset) -> list[dict]:
    """FLAME parameters per frame of a held-out motion: ``turn_fast`` (±40° yaw in 0.5 s: faster
    and wider than the capture's turn), ``wind_gust`` (a still head: the wind moves the hair),
    ``nod_talk`` (±15° neck pitch at 1 Hz with the jaw opening at 3 Hz)."""
    n_expr = max(head.n_expr, 0)
    out = []
    for t in range(frames):
        s = t / fps
        p = {"translation": np.zeros(3), "rotation": np.zeros(3), "neck_pose": np.zeros(3),
             "jaw_pose": np.zeros(3), "eyes_pose": np.zeros(6), "shape": np.zeros(head.n_shape),
             "expr": np.zeros(n_expr), "static_offset": np.zeros((len(head.v_rest), 3))}
        if name == "turn_fast":
            p["rotation"][1] = math.radians(40.0) * math.sin(2 * math.pi * s / 0.5)
        elif name == "nod_talk":
            p["neck_pose"][0] = math.radians(15.0) * math.sin(2 * math.pi * s)
            p["jaw_pose"][0] = 0.2 * 0.5 * (1 - math.cos(2 * math.pi * 3.0 * s))
            if n_expr:
                p["expr"][0] = 0.8 * math.sin(2 * math.pi * 1.5 * s) ** 2
        out.append(p)
    return out


def heldout_sim_scene(cfg: CaptureConfig, name: str):
    """The capture's ``<simulation>`` scene for the held-out motion ``name`` (``wind_gust`` adds a
    gusty side wind); the evaluation's animation-error sweep starts from the same scene."""
    from ..sim import load_sim_scene
    from ..sim.effects import WindConfig

    if not (cfg.has_simulation and cfg.scene_file):
        raise ValueError("held-out motions need a <simulation> element in the capture scene")
    scene = load_sim_scene(cfg.scene_file, **cfg.defines)
    if name == "wind_gust":
        scene.effects["wind"] = WindConfig(direction=(1.0, 0.0, 0.3), speed=cfg.heldout.wind_speed,
                                           coupling=2.0, gust_amplitude=0.6, gust_frequency=1.5)
    return scene


def heldout_hair(cfg: CaptureConfig, head: HeadAsset, name: str, params: list[dict]):
    """``(rest [m, n, 3] head frame, strands per frame [m, n, 3] world, sim settings)``: every
    strand simulated by the capture's ``<simulation>`` (the same groom, settle and substeps as
    the capture), plus a gusty side wind for ``wind_gust``."""
    from ..sim.run import Simulation

    scene = heldout_sim_scene(cfg, name)
    dt = 1.0 / cfg.heldout.fps
    transforms = [head_transform(head, p) for p in params]
    dense = _file_strands(cfg.hair) if cfg.hair.filename else None
    sim = Simulation(scene, backend=cfg.motion.sim_backend, dense=dense)
    sim.dt, sim.motion = dt, interpolated_motion(transforms, dt)
    rest = np.asarray(sim.rest(), np.float64)
    out = [rest @ transforms[0][0].T + transforms[0][1]]
    for dense_t, _ in sim.run(len(params) - 1):
        out.append(np.asarray(dense_t, np.float64))
    settings = {"substeps": scene.solver.substeps, "iterations": scene.solver.iterations,
                "guides": scene.guides.type, "effects": sorted(scene.effects), "fps": cfg.heldout.fps}
    return rest, out, settings


def _heldout_cameras(cfg: CaptureConfig, cams: list) -> list[int]:
    spec = cfg.heldout.cameras.strip()
    if spec == "val":
        val = cfg.split.val_camera if cfg.split.val_camera >= 0 else (
            len(cams) // 2 if len(cams) >= 4 else None)
        return sorted({0} | ({val} if val is not None else set()))
    idx = [int(c) for c in spec.split(",") if c.strip()]
    if not idx or any(not 0 <= c < len(cams) for c in idx):
        raise ValueError(f"heldout: cameras {spec!r} must be indices in 0..{len(cams) - 1} or 'val'")
    return idx


def write_heldout_motions(cfg: CaptureConfig, root: Path, head: HeadAsset, scenes, sparams,
                          cams: list, progress: bool = True) -> dict:
    """Render every held-out motion of ``cfg.heldout`` into ``root/motions/<name>/``; returns
    ``{name: {frames, fps, cameras, simulation}}`` for the manifest."""
    from tqdm import tqdm

    info = {}
    idx = _heldout_cameras(cfg, cams)
    for name in cfg.heldout.names():
        params = heldout_motion_params(name, cfg.heldout.frames, cfg.heldout.fps, head)
        verts = [head.posed_vertices(p) for p in params]
        rest, strands, settings = heldout_hair(cfg, head, name, params)
        folder = root / "motions" / name
        folder.mkdir(parents=True, exist_ok=True)
        np.savez(folder / "strands_rest.npz", strands=rest.astype(np.float32))
        bar = tqdm(total=len(params) * len(idx), desc=f"motion {name}", unit="view",
                   disable=not progress)
        seq = _Sequence([cams[i] for i in idx], params, verts, strands, tag=f"motion_{name}")
        recs = write_sequence(cfg, folder, seq, head, scenes, sparams, lambda t, c: "test", bar)
        bar.close()
        for i, r in enumerate(recs):
            r.index, r.extra = i, dict(getattr(r, "extra", None) or {}, capture_camera=idx[r.camera_index])
        entry = {"frames": len(params), "fps": cfg.heldout.fps, "cameras": idx,
                 "simulation": settings, "spp": cfg.render.spp_of("heldout")}
        write_capture_index(folder, {"test": recs}, {"format": "physhead-mi held-out motion",
                                                     "motion": name, **entry})
        info[name] = entry
    return info
