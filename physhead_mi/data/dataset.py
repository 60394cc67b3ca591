"""Capture datasets in the GaussianAvatars / NeRSemble (VHAP export) layout: typed reader + writer.

Layout (see ``docs/capture.md`` for every key)::

    DIR/
      transforms.json                 all frames (VHAP writes it; optional for reading)
      transforms_{train,val,test}.json
      images/00000_00.png             <timestep>_<camera>, 8-bit sRGB
      fg_masks/00000_00.png           8-bit coverage masks
      flame_param/00000.npz           FLAME parameters of one timestep
      canonical_flame_param.npz       (optional) neutral parameters
      # physhead-mi's own, under their own keys
      hair_masks/, face_masks/, bald/, strands/00000.npz, manifest.json, static/ (a capture)

A JSON file has top-level ``frames`` (a list) and optionally shared intrinsics (``fl_x, fl_y, cx,
cy, w, h, camera_angle_x``), ``timestep_indices``, ``camera_indices``. A frame's own keys win
over the shared ones. ``transform_matrix`` is an OpenGL/NeRF camera-to-world (GaussianAvatars
flips its y and z columns to get OpenCV axes; :class:`~physhead_mi.data.cameras.Camera` keeps
OpenCV axes). Paths are relative to the JSON file's folder; a ``file_path`` without an extension
gets ``.png`` (GaussianAvatars' default), else ``.jpg``.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import mitsuba as mi
import numpy as np

from ..errors import PhysheadError
from ..io.npz import NpzError, read_npz_members
from .cameras import Camera, CameraError

SPLITS = ("train", "val", "test")
FLAME_KEYS = ("translation", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "shape", "expr",
              "static_offset")
# stored with a leading axis of 1 per timestep, as VHAP writes them; shape/static_offset without
FLAME_PER_TIMESTEP = ("translation", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "expr")
FLAME_SIZES = {"translation": 3, "rotation": 3, "neck_pose": 3, "jaw_pose": 3, "eyes_pose": 6}
# our own per-frame file keys (beside GaussianAvatars' file_path / fg_mask_path)
EXTRA_FILE_KEYS = ("hair_mask_path", "face_mask_path", "bald_file_path", "strands_path",
                   "bald_fg_mask_path", "bald_face_mask_path")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


class CaptureError(PhysheadError, ValueError):
    """A capture folder that cannot be read; the message names the file, the frame and the key."""


@dataclass
class FrameRecord:
    """One image of a capture: a camera at a timestep, with the files that belong to it."""

    split: str
    index: int                         # position in the split's ``frames`` list
    camera: Camera
    timestep_index: int
    camera_index: int
    image_path: Path
    fg_mask_path: Path | None = None
    flame_param_path: Path | None = None
    hair_mask_path: Path | None = None
    face_mask_path: Path | None = None
    bald_file_path: Path | None = None
    strands_path: Path | None = None
    bald_fg_mask_path: Path | None = None      # fg / face coverage of the bald render (ours)
    bald_face_mask_path: Path | None = None
    timestep_id: str = ""
    extra: dict = field(default_factory=dict)   # every other key of the frame, untouched

    def load_image(self, linear: bool = True) -> np.ndarray:
        """RGB ``[H, W, 3]`` float32; sRGB files are linearised unless ``linear=False``."""
        return read_rgb(self.image_path, linear=linear)

    def load_mask(self, key: str = "fg_mask_path") -> np.ndarray:
        """A mask ``[H, W]`` float32 in [0, 1] (``fg_mask_path``, ``hair_mask_path``, ...)."""
        path = getattr(self, key)
        if path is None:
            raise CaptureError(f"frame {self.index} of {self.split}: no {key!r}")
        return read_mask(path)


@dataclass
class Capture:
    """A capture folder: frames per split, FLAME parameter files, optional manifest and static capture."""

    root: Path
    splits: dict[str, list[FrameRecord]]
    timestep_indices: list[int]
    camera_indices: list[int]
    manifest: dict | None = None
    static: "Capture | None" = None

    def frames(self, split: str | None = None) -> list[FrameRecord]:
        if split is None:
            return [f for s in self.splits.values() for f in s]
        if split not in self.splits:
            raise CaptureError(f"{self.root}: no split {split!r}; have {sorted(self.splits)}")
        return self.splits[split]

    def cameras(self) -> dict[int, Camera]:
        """One camera per ``camera_index`` (the first frame that names it)."""
        out: dict[int, Camera] = {}
        for f in self.frames():
            out.setdefault(f.camera_index, f.camera)
        return dict(sorted(out.items()))

    def flame_param_path(self, timestep_index: int) -> Path:
        for f in self.frames():
            if f.timestep_index == timestep_index and f.flame_param_path is not None:
                return f.flame_param_path
        raise CaptureError(f"{self.root}: no flame_param_path for timestep {timestep_index}")

    def flame_params(self, timestep_index: int) -> dict[str, np.ndarray]:
        return read_flame_npz(self.flame_param_path(timestep_index))


# ---- files -----------------------------------------------------------------------------------

def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of an image; PNG from its header, other formats by decoding."""
    path = str(path)
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    import cv2

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable image")
    return int(img.shape[1]), int(img.shape[0])


def read_rgb(path, linear: bool = True) -> np.ndarray:
    """An RGB image ``[H, W, 3]`` float32 (8-bit sRGB linearised when ``linear``)."""
    bmp = mi.Bitmap(str(path))
    srgb = bmp.srgb_gamma() and not linear
    arr = np.array(bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=srgb))
    return arr


def read_mask(path) -> np.ndarray:
    """A mask ``[H, W]`` float32 in [0, 1]: 8/16-bit values scaled, colour masks averaged."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable mask image")
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(img.dtype, 1.0)
    img = img.astype(np.float32) / scale
    return img.mean(-1) if img.ndim == 3 else img


def read_flame_npz(path) -> dict[str, np.ndarray]:
    """FLAME parameters of one timestep, leading axis of 1 removed (``eyes_pose`` ``[6]`` etc.).

    Arrays are loaded without pickle (files are data); only :data:`FLAME_KEYS` are read. Missing
    keys are absent, not zero-filled.
    """
    path = str(path)
    try:      # only the FLAME keys are read (others never decompressed), sizes checked first
        raw = read_npz_members(path, FLAME_KEYS)
    except NpzError as e:
        raise CaptureError(f"{path}: not a readable .npz of arrays ({e})") from None
    out = {}
    for k, v in raw.items():
        if k in FLAME_PER_TIMESTEP and v.ndim == 2 and v.shape[0] == 1:
            v = v[0]
        elif k == "static_offset" and v.ndim == 3 and v.shape[0] == 1:
            v = v[0]
        if k in FLAME_SIZES and v.shape != (FLAME_SIZES[k],):
            raise CaptureError(f"{path}: key {k!r} has shape {v.shape}, expected "
                               f"({FLAME_SIZES[k]},) or (1, {FLAME_SIZES[k]})")
        if k in FLAME_KEYS and not np.all(np.isfinite(v)):
            raise CaptureError(f"{path}: key {k!r} has NaN/inf values")
        out[k] = v
    return out


def write_flame_npz(path, params: dict) -> str:
    """Write FLAME parameters of one timestep as VHAP does (per-timestep keys ``[1, D]``)."""
    out = {}
    for k, v in params.items():
        v = np.asarray(v, dtype=np.float32)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"refusing to write {path}: {k!r} has NaN/inf values")
        if k in FLAME_PER_TIMESTEP and v.ndim == 1:
            v = v[None]
        elif k == "static_offset" and v.ndim == 2:
            v = v[None]
        out[k] = v
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez(path, **out)
    return str(path)


# ---- reading -------------------------------------------------------------------------------

MAX_JSON_BYTES = 1 << 28      # a transforms file of 256 MiB is ~10⁶ frames


def _load_json(path: Path, what: str = "frames") -> dict:
    try:
        size = path.stat().st_size
        if size > MAX_JSON_BYTES:
            raise CaptureError(f"{path}: {size} bytes, above the limit of {MAX_JSON_BYTES} for a "
                               "capture's JSON file")
        with open(path, "rb") as fh:
            data = json.loads(fh.read().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise CaptureError(f"{path}: not valid JSON ({type(e).__name__}: {e})") from None
    except OSError as e:
        raise CaptureError(f"{path}: cannot read ({e.strerror or e})") from None
    if what is None:
        if not isinstance(data, dict):
            raise CaptureError(f"{path}: expected a JSON object")
        return data
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise CaptureError(f"{path}: expected an object with a 'frames' list")
    return data


def _resolve(base: Path, rel, json_path: Path, i: int, key: str, check: bool,
             add_extension: bool = False, allow_outside: bool = False) -> Path:
    if not isinstance(rel, str) or not rel or "\0" in rel:
        raise CaptureError(f"{json_path}, frame {i}: key {key!r} must be a non-empty path, got {rel!r}")
    if not allow_outside:
        # lexical: a symlink inside the folder (to a dataset elsewhere) is fine, "../" is not
        inside = not os.path.isabs(rel) and not os.path.normpath(rel).startswith(("..", os.sep))
        if not inside:
            raise CaptureError(f"{json_path}, frame {i}: {key!r} = {rel!r} leaves the capture folder "
                               "(an absolute path or '..'); pass allow_outside=True to read it")
    p = Path(rel) if os.path.isabs(rel) else base / rel
    if add_extension and not p.suffix:
        for ext in (".png", ".jpg"):
            if p.with_name(p.name + ext).exists():
                p = p.with_name(p.name + ext)
                break
        else:
            p = p.with_name(p.name + ".png")
    if check and not p.is_file():
        raise CaptureError(f"{json_path}, frame {i}: {key!r} file not found: {p}")
    return p


def _intrinsic(frame: dict, shared: dict, key: str, json_path: Path, i: int, default=None):
    v = frame.get(key, shared.get(key, default))
    if v is None:
        raise CaptureError(f"{json_path}, frame {i}: missing {key!r} (neither in the frame nor "
                           f"top-level)")
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise CaptureError(f"{json_path}, frame {i}: {key!r} must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise CaptureError(f"{json_path}, frame {i}: {key!r} is {v}")
    return v


def _frame_camera(frame: dict, shared: dict, image: Path, json_path: Path, i: int,
                  check: bool) -> Camera:
    if "w" in frame or "w" in shared:
        w = _intrinsic(frame, shared, "w", json_path, i)
        h = _intrinsic(frame, shared, "h", json_path, i)
    elif check:
        w, h = image_size(image)
    else:
        raise CaptureError(f"{json_path}, frame {i}: no 'w'/'h' and files are not read")
    if "fl_x" in frame or "fl_x" in shared:
        fx = _intrinsic(frame, shared, "fl_x", json_path, i)
    else:  # NeRF-synthetic style: only the horizontal field of view
        ax = _intrinsic(frame, shared, "camera_angle_x", json_path, i)
        if not 0.0 < ax < math.pi:
            raise CaptureError(f"{json_path}, frame {i}: 'camera_angle_x' = {ax} rad; a field of "
                               "view lies in (0, π)")
        fx = 0.5 * w / math.tan(0.5 * ax)
    fy = _intrinsic(frame, shared, "fl_y", json_path, i, default=fx)
    cx = _intrinsic(frame, shared, "cx", json_path, i, default=w / 2)
    cy = _intrinsic(frame, shared, "cy", json_path, i, default=h / 2)
    tm = frame.get("transform_matrix")
    try:
        tm = np.asarray(tm, dtype=np.float64)
    except (TypeError, ValueError):
        tm = None
    if tm is None or tm.shape not in ((4, 4), (3, 4)):
        raise CaptureError(f"{json_path}, frame {i}: 'transform_matrix' must be 4x4 (or 3x4)")
    if tm.shape == (3, 4):
        tm = np.vstack([tm, [0, 0, 0, 1]])
    if w != int(w) or h != int(h):
        raise CaptureError(f"{json_path}, frame {i}: 'w'/'h' must be integers, got {w}, {h}")
    try:
        return Camera.from_opengl(fx, fy, cx, cy, int(w), int(h), tm,
                                  str(frame.get("camera_id", frame.get("camera_index", i))))
    except CameraError as e:
        raise CaptureError(f"{json_path}, frame {i}: {e}") from None


def _int_key(frame: dict, key: str, json_path: Path, i: int, default: int | None) -> int:
    v = frame.get(key, default)
    if v is None:
        raise CaptureError(f"{json_path}, frame {i}: missing {key!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v:
        raise CaptureError(f"{json_path}, frame {i}: {key!r} must be an integer, got {v!r}")
    return int(v)


def _read_frame(frame, shared, split, i, json_path: Path, check: bool,
                allow_outside: bool = False) -> FrameRecord:
    if not isinstance(frame, dict):
        raise CaptureError(f"{json_path}, frame {i}: expected an object, got {type(frame).__name__}")
    base = json_path.parent
    if "file_path" not in frame:
        raise CaptureError(f"{json_path}, frame {i}: missing 'file_path'")
    image = _resolve(base, frame["file_path"], json_path, i, "file_path", check, add_extension=True,
                     allow_outside=allow_outside)
    cam = _frame_camera(frame, shared, image, json_path, i, check)
    if check:
        size = image_size(image)
        if size != (cam.width, cam.height):
            raise CaptureError(f"{json_path}, frame {i}: image {image} is {size[0]}x{size[1]} but "
                               f"'w'/'h' say {cam.width}x{cam.height}")
    paths = {}
    for key in ("fg_mask_path", "flame_param_path") + EXTRA_FILE_KEYS:
        if frame.get(key) is not None:
            paths[key] = _resolve(base, frame[key], json_path, i, key, check,
                                  allow_outside=allow_outside)
            if check and (key.endswith("mask_path") or key == "bald_file_path"):  # bald_* too
                size = image_size(paths[key])
                if size != (cam.width, cam.height):
                    raise CaptureError(f"{json_path}, frame {i}: {key!r} {paths[key]} is "
                                       f"{size[0]}x{size[1]}, the image is {cam.width}x{cam.height}")
    known = {"file_path", "transform_matrix", "timestep_index", "camera_index", "timestep_id",
             *paths, *_INTRINSIC_KEYS}
    return FrameRecord(
        split=split, index=i, camera=cam,
        timestep_index=_int_key(frame, "timestep_index", json_path, i, 0),
        camera_index=_int_key(frame, "camera_index", json_path, i, i),
        image_path=image, timestep_id=str(frame.get("timestep_id", "")),
        extra={k: v for k, v in frame.items() if k not in known}, **paths)


def read_transforms(json_path, split: str = "train", check_files: bool = True, *,
                    allow_outside: bool = False) -> tuple[list[FrameRecord], dict]:
    """Frames of one ``transforms*.json`` and its top-level entries (without ``frames``).

    Paths must stay inside the JSON's folder unless ``allow_outside`` (absolute, ``..``)."""
    json_path = Path(json_path)
    data = _load_json(json_path)
    shared = {k: v for k, v in data.items() if k != "frames"}
    frames = [_read_frame(f, shared, split, i, json_path, check_files, allow_outside)
              for i, f in enumerate(data["frames"])]
    _check_frames(frames, shared, json_path)
    return frames, shared


def _check_frames(frames: list[FrameRecord], shared: dict, json_path: Path) -> None:
    seen: dict[tuple[int, int], int] = {}
    for f in frames:
        key = (f.timestep_index, f.camera_index)
        if key in seen:
            raise CaptureError(f"{json_path}: frames {seen[key]} and {f.index} are both timestep "
                               f"{key[0]}, camera {key[1]}")
        seen[key] = f.index
    for list_key, attr in (("timestep_indices", "timestep_index"), ("camera_indices", "camera_index")):
        if list_key in shared:
            listed = set(shared[list_key])
            missing = sorted({getattr(f, attr) for f in frames} - listed)
            if missing:
                raise CaptureError(f"{json_path}: frames use {attr} {missing} that top-level "
                                   f"{list_key!r} does not list ({sorted(listed)})")


def read_capture(folder, *, check_files: bool = True, allow_outside: bool = False,
                 _nested: bool = False) -> Capture:
    """Read a capture folder (ours or a real GaussianAvatars / NeRSemble export).

    Reads ``transforms_{train,val,test}.json`` (those present); a folder with only
    ``transforms.json`` gives one ``train`` split. With ``check_files`` every referenced file must
    exist and images/masks must match the JSON's ``w``/``h``. A ``manifest.json`` (ours) is
    checked against the frame counts; a ``static/`` sub-folder is read as the static capture.

    Refused with :class:`CaptureError`: a folder whose output manifest (``.physhead_output.json``,
    written last by the ``capture`` command) does not match its files, or an interrupted one
    (``<out>.partial``); frame paths that leave the folder (absolute, ``..``) unless
    ``allow_outside``; a ``static/`` that links back to the capture or holds a ``static/`` itself.
    """
    root = Path(folder)
    if not root.is_dir():
        raise CaptureError(f"capture folder not found: {root}")
    _check_output_manifest(root, nested=_nested)
    found = {s: root / f"transforms_{s}.json" for s in SPLITS if (root / f"transforms_{s}.json").is_file()}
    if not found and (root / "transforms.json").is_file():
        found = {"train": root / "transforms.json"}
    if not found:
        raise CaptureError(f"{root}: no transforms_train.json / transforms_val.json / "
                           f"transforms_test.json or transforms.json")
    splits = {s: read_transforms(p, s, check_files, allow_outside=allow_outside)[0]
              for s, p in found.items()}
    frames = [f for fs in splits.values() for f in fs]
    manifest = None
    if (root / "manifest.json").is_file():
        manifest = _load_json(root / "manifest.json", what=None)
        _check_manifest(root, manifest, splits)
    if check_files:
        _check_flame_files(frames, root)
    static = None
    if (root / "static").is_dir():
        if _nested:
            raise CaptureError(f"{root / 'static'}: a static capture inside a static capture "
                               "(a link loop?); refused")
        real, here = (root / "static").resolve(), root.resolve()
        if real == here or real in here.parents:
            raise CaptureError(f"{root / 'static'} leads back to {real}, which holds the capture "
                               "itself (a link loop); refused")
        static = read_capture(root / "static", check_files=check_files,
                              allow_outside=allow_outside, _nested=True)
    return Capture(root=root, splits=splits,
                   timestep_indices=sorted({f.timestep_index for f in frames}),
                   camera_indices=sorted({f.camera_index for f in frames}),
                   manifest=manifest, static=static)


def _check_output_manifest(root: Path, nested: bool) -> None:
    """A folder written by an output helper must match its manifest (written last)."""
    from ..io.output import MANIFEST, PARTIAL_SUFFIX, OutputError, read_manifest

    if root.name.endswith(PARTIAL_SUFFIX) and not (root / MANIFEST).is_file():
        raise CaptureError(f"{root}: an interrupted output (no {MANIFEST}); re-run the command "
                           "with --resume, or read the finished folder")
    if nested or not (root / MANIFEST).is_file():
        return          # a capture from another tool (or our library called directly)
    try:
        read_manifest(root)
    except OutputError as e:
        raise CaptureError(f"{e} (a mixed or changed capture is refused)") from None


def _check_manifest(root: Path, manifest: dict, splits: dict) -> None:
    counts = manifest.get("frame_counts", {})
    for split, n in counts.items():
        have = len(splits.get(split, []))
        if have != n:
            raise CaptureError(f"{root / f'transforms_{split}.json'}: has {have} frames, "
                               f"manifest.json 'frame_counts' says {n}")


def _check_flame_files(frames: list[FrameRecord], root: Path) -> None:
    """Every timestep's FLAME file parses; one timestep points at one file."""
    by_t: dict[int, Path] = {}
    for f in frames:
        if f.flame_param_path is None:
            continue
        prev = by_t.setdefault(f.timestep_index, f.flame_param_path)
        if prev.resolve() != f.flame_param_path.resolve():
            raise CaptureError(f"{root}: timestep {f.timestep_index} has two flame_param_path "
                               f"values: {prev} and {f.flame_param_path} ({f.split}, frame {f.index})")
    for path in set(by_t.values()):
        read_flame_npz(path)


# ---- writing ---------------------------------------------------------------------------------

def frame_to_json(rec: FrameRecord, root: Path) -> dict:
    """The JSON object of a frame, paths relative to ``root``, GaussianAvatars keys first."""
    cam = rec.camera

    def rel(p):
        return None if p is None else os.path.relpath(p, root)

    out = {
        "timestep_index": rec.timestep_index,
        "timestep_id": rec.timestep_id or f"frame_{rec.timestep_index:05d}",
        "camera_index": rec.camera_index,
        "camera_id": cam.camera_id,
        "fl_x": cam.fx, "fl_y": cam.fy, "cx": cam.cx, "cy": cam.cy, "w": cam.width, "h": cam.height,
        "camera_angle_x": math.radians(cam.fov_x_deg), "camera_angle_y": math.radians(cam.fov_y_deg),
        "transform_matrix": cam.c2w_opengl().tolist(),
        "file_path": rel(rec.image_path),
        "fg_mask_path": rel(rec.fg_mask_path),
        "flame_param_path": rel(rec.flame_param_path),
    }
    for key in EXTRA_FILE_KEYS:
        if getattr(rec, key) is not None:
            out[key] = rel(getattr(rec, key))
    out.update(rec.extra)
    return {k: v for k, v in out.items() if v is not None}


def write_transforms(path, frames: list[FrameRecord], root) -> str:
    """Write one ``transforms*.json`` with shared intrinsics of the first frame (as VHAP does)."""
    root = Path(root)
    data = {"frames": [frame_to_json(f, root) for f in frames]}
    if frames:
        first = data["frames"][0]
        for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y"):
            data[k] = first[k]
    data["timestep_indices"] = sorted({f.timestep_index for f in frames})
    data["camera_indices"] = sorted({f.camera_index for f in frames})
    with open(path, "w") as fh:
        json.dump(data, fh, indent=2)
    return str(path)


def write_capture_index(root, splits: dict[str, list[FrameRecord]], manifest: dict | None = None) -> None:
    """``transforms_{split}.json`` for each split, ``transforms.json`` with all, ``manifest.json``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for split, frames in splits.items():
        write_transforms(root / f"transforms_{split}.json", frames, root)
    write_transforms(root / "transforms.json", [f for fs in splits.values() for f in fs], root)
    if manifest is not None:
        manifest = dict(manifest)
        manifest["frame_counts"] = {s: len(fs) for s, fs in splits.items()}
        with open(root / "manifest.json", "w") as fh:
            json.dump(manifest, fh, indent=2, sort_keys=True)
