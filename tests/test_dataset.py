"""Capture reader/writer: our layout round trip, a GaussianAvatars-style folder, corrupted folders."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from physhead_mi.data.cameras import RigConfig, sphere_cap_rig
from physhead_mi.data.dataset import (CaptureError, FrameRecord, read_capture, read_flame_npz,
                                      write_capture_index, write_flame_npz)
from physhead_mi.io.images import write_image

W, H = 12, 8


def _write_png(path, value, size=(W, H), channels=3):
    """RGB: linear ``value`` as 8-bit sRGB; masks (1 channel): the value itself, 8-bit."""
    if channels > 1:
        write_image(path, np.full((size[1], size[0], channels), value, np.float32))
    else:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), np.full((size[1], size[0]), round(value * 255), np.uint8))


def _flame(t):
    return {"translation": [0.0, 0.01 * t, 0.0], "rotation": [0.1 * t, 0, 0], "neck_pose": [0, 0, 0],
            "jaw_pose": [0.05 * t, 0, 0], "eyes_pose": np.zeros(6), "shape": np.linspace(0, 1, 10),
            "expr": np.full(5, 0.2 * t), "static_offset": np.zeros((7, 3))}


def _make_capture(root: Path, n_t=2, n_c=2):
    """A small capture written with the writer: 2 timesteps x 2 cameras, all our keys."""
    cams = sphere_cap_rig(RigConfig(n_views=n_c, width=W, height=H, principal_jitter=0.1, seed=1))
    splits = {"train": [], "test": []}
    for t in range(n_t):
        fp = write_flame_npz(root / "flame_param" / f"{t:05d}.npz", _flame(t))
        for c, cam in enumerate(cams):
            name = f"{t:05d}_{c:02d}.png"
            paths = {}
            for key, folder in (("image_path", "images"), ("fg_mask_path", "fg_masks"),
                                ("hair_mask_path", "hair_masks"), ("face_mask_path", "face_masks"),
                                ("bald_file_path", "bald")):
                paths[key] = root / folder / name
                _write_png(paths[key], 0.1 * (t + 1) + 0.01 * c, channels=1 if "mask" in key else 3)
            strands = root / "strands" / f"{t:05d}.npz"
            strands.parent.mkdir(parents=True, exist_ok=True)
            np.savez(strands, points=np.zeros((3, 4, 3), np.float32))
            rec = FrameRecord("train" if t == 0 else "test", c, cam, t, c, flame_param_path=Path(fp),
                              strands_path=strands, **paths)
            splits[rec.split].append(rec)
    write_capture_index(root, splits, manifest={"seed": 0})
    return cams


def test01_round_trip_of_our_layout(tmp_path):
    cams = _make_capture(tmp_path)
    cap = read_capture(tmp_path)
    assert sorted(cap.splits) == ["test", "train"]
    assert len(cap.frames("train")) == 2 and len(cap.frames("test")) == 2
    assert cap.timestep_indices == [0, 1] and cap.camera_indices == [0, 1]
    for c, cam in cap.cameras().items():
        ref = cams[c]
        assert np.allclose(cam.c2w, ref.c2w, atol=1e-12)
        assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == \
            (ref.fx, ref.fy, ref.cx, ref.cy, ref.width, ref.height)
    f = cap.frames("test")[1]
    assert f.image_path == tmp_path / "images" / "00001_01.png"
    assert f.hair_mask_path == tmp_path / "hair_masks" / "00001_01.png"
    assert np.allclose(f.load_image(), 0.21, atol=4e-3)  # sRGB 8-bit, linearised
    assert np.allclose(f.load_image(linear=False), 0.4941, atol=5e-3)
    assert np.allclose(f.load_mask("hair_mask_path"), 0.21, atol=1 / 255)
    p = cap.flame_params(1)
    assert p["eyes_pose"].shape == (6,) and p["static_offset"].shape == (7, 3)
    assert np.allclose(p["rotation"], [0.1, 0, 0]) and np.allclose(p["expr"], 0.2)
    # on disk as VHAP writes them: a leading axis of 1 on per-timestep keys
    with np.load(tmp_path / "flame_param" / "00001.npz") as z:
        assert z["expr"].shape == (1, 5) and z["shape"].shape == (10,)
    data = json.loads((tmp_path / "transforms_train.json").read_text())
    assert data["timestep_indices"] == [0] and data["camera_indices"] == [0, 1]
    assert set(data["frames"][0]) >= {"file_path", "fg_mask_path", "transform_matrix", "fl_x", "fl_y",
                                      "cx", "cy", "w", "h", "timestep_index", "camera_index",
                                      "flame_param_path", "hair_mask_path", "face_mask_path",
                                      "bald_file_path", "strands_path"}
    assert json.loads((tmp_path / "transforms.json").read_text())["frames"].__len__() == 4


def test02_reads_a_gaussianavatars_style_folder(tmp_path):
    """Top-level intrinsics, file_path without extension, camera_angle_x only, 3x4 matrix."""
    (tmp_path / "images").mkdir()
    _write_png(tmp_path / "images" / "00000_00.png", 0.5)
    _write_png(tmp_path / "images" / "00000_01.jpg", 0.5)
    write_flame_npz(tmp_path / "flame_param" / "00000.npz", _flame(0))
    gl = np.eye(4)
    gl[2, 3] = 1.0  # OpenGL camera at z=1 looking along -z (at the origin)
    frames = [
        {"file_path": "images/00000_00", "transform_matrix": gl.tolist(), "timestep_index": 0,
         "camera_index": 0, "flame_param_path": "flame_param/00000.npz"},
        {"file_path": "images/00000_01", "transform_matrix": gl[:3].tolist(), "timestep_index": 0,
         "camera_index": 1, "camera_angle_x": 2 * np.arctan(W / 2 / 30.0), "fl_y": 30.0},
    ]
    top = {"fl_x": 20.0, "fl_y": 20.0, "cx": 6.5, "cy": 4.0, "w": W, "h": H}
    (tmp_path / "transforms_train.json").write_text(json.dumps({**top, "frames": frames}))
    cap = read_capture(tmp_path)
    f0, f1 = cap.frames("train")
    assert f0.image_path.name == "00000_00.png" and f1.image_path.name == "00000_01.jpg"
    assert (f0.camera.fx, f0.camera.cx) == (20.0, 6.5)
    # a frame's own key wins: fl_x is top-level 20 here, camera_angle_x is per frame but fl_x wins
    assert f1.camera.fx == 20.0 and f1.camera.fy == 30.0
    uv, z = f0.camera.project([[0, 0, 0]])
    assert np.allclose(uv[0], [6.5, 4.0]) and np.isclose(z[0], 1.0)
    # NeRF-synthetic style: only camera_angle_x anywhere
    del top["fl_x"], top["fl_y"]
    top["camera_angle_x"] = 2 * np.arctan(W / 2 / 20.0)
    frames[1].pop("fl_y")
    (tmp_path / "transforms_train.json").write_text(json.dumps({**top, "frames": frames}))
    f0, f1 = read_capture(tmp_path).frames("train")
    assert np.isclose(f0.camera.fx, 20.0) and np.isclose(f1.camera.fx, 30.0)
    assert np.isclose(f1.camera.fy, 30.0)


def test03_only_transforms_json_is_one_train_split(tmp_path):
    _make_capture(tmp_path)
    for s in ("train", "test"):
        (tmp_path / f"transforms_{s}.json").unlink()
    (tmp_path / "manifest.json").unlink()
    cap = read_capture(tmp_path)
    assert list(cap.splits) == ["train"] and len(cap.frames()) == 4


def _corrupt(root: Path, split: str, fn):
    p = root / f"transforms_{split}.json"
    data = json.loads(p.read_text())
    fn(data)
    p.write_text(json.dumps(data))


@pytest.mark.parametrize("name, mutate, match", [
    ("missing image", lambda r: (r / "images" / "00001_00.png").unlink(),
     r"transforms_test.json, frame 0: 'file_path' file not found: .*00001_00.png"),
    ("missing mask", lambda r: (r / "hair_masks" / "00000_01.png").unlink(),
     r"transforms_train.json, frame 1: 'hair_mask_path' file not found"),
    ("image size", lambda r: _write_png(r / "images" / "00000_01.png", 0.3, size=(W + 1, H)),
     r"transforms_train.json, frame 1: image .*00000_01.png is 13x8 but 'w'/'h' say 12x8"),
    ("mask size", lambda r: _write_png(r / "fg_masks" / "00001_01.png", 0.3, size=(W, H - 2), channels=1),
     r"transforms_test.json, frame 1: 'fg_mask_path' .* is 12x6, the image is 12x8"),
    ("no transform", lambda r: _corrupt(r, "train", lambda d: d["frames"][0].pop("transform_matrix")),
     r"transforms_train.json, frame 0: 'transform_matrix' must be 4x4"),
    ("nan focal", lambda r: _corrupt(r, "train", lambda d: d["frames"][1].update(fl_x=float("nan"))),
     r"transforms_train.json, frame 1: 'fl_x' is nan"),
    ("non-rigid", lambda r: _corrupt(r, "train", lambda d: d["frames"][1].update(
        transform_matrix=(2 * np.eye(4)).tolist())), r"transforms_train.json, frame 1: .*not a rigid"),
    ("duplicate", lambda r: _corrupt(r, "train", lambda d: d["frames"][1].update(camera_index=0)),
     r"transforms_train.json: frames 0 and 1 are both timestep 0, camera 0"),
    ("index list", lambda r: _corrupt(r, "test", lambda d: d.update(timestep_indices=[0])),
     r"transforms_test.json: frames use timestep_index \[1\] that top-level 'timestep_indices'"),
    ("count", lambda r: _corrupt(r, "test", lambda d: d["frames"].pop()),
     r"transforms_test.json: has 1 frames, manifest.json 'frame_counts' says 2"),
    ("bad npz", lambda r: (r / "flame_param" / "00001.npz").write_bytes(b"not a zip"),
     r"00001.npz: not a readable .npz"),
    ("npz shape", lambda r: np.savez(r / "flame_param" / "00001.npz", eyes_pose=np.zeros((1, 3))),
     r"00001.npz: key 'eyes_pose' has shape \(3,\), expected \(6,\)"),
    ("two flame files", lambda r: _corrupt(r, "test", lambda d: d["frames"][1].update(
        flame_param_path="flame_param/00000.npz")), r"timestep 1 has two flame_param_path values"),
    ("bad json", lambda r: (r / "transforms_val.json").write_text("{frames: ["), r"transforms_val.json: not valid JSON"),
    ("timestep type", lambda r: _corrupt(r, "train", lambda d: d["frames"][0].update(timestep_index="a")),
     r"frame 0: 'timestep_index' must be an integer"),
])
def test04_corrupted_folder_errors_name_file_and_key(tmp_path, name, mutate, match):
    _make_capture(tmp_path)
    read_capture(tmp_path)  # intact first: the error below comes from the corruption
    mutate(tmp_path)
    with pytest.raises(CaptureError, match=match):
        read_capture(tmp_path)


def test05_missing_folder_and_empty_folder(tmp_path):
    with pytest.raises(CaptureError, match="capture folder not found"):
        read_capture(tmp_path / "nope")
    with pytest.raises(CaptureError, match="no transforms_train.json"):
        read_capture(tmp_path)


def test06_static_subfolder_is_read_as_the_static_capture(tmp_path):
    _make_capture(tmp_path)
    _make_capture(tmp_path / "static", n_t=1, n_c=3)
    cap = read_capture(tmp_path)
    assert cap.static is not None and len(cap.static.frames()) == 3
    shutil.rmtree(tmp_path / "static" / "images")
    with pytest.raises(CaptureError, match="static.*file not found"):
        read_capture(tmp_path)


def test07_flame_npz_refuses_pickles_and_nan(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.savez(tmp_path / "obj.npz", shape=np.array([{"a": 1}], dtype=object))
    with pytest.raises(CaptureError, match="not a readable"):
        read_flame_npz(tmp_path / "obj.npz")
    np.savez(tmp_path / "nan.npz", expr=np.array([[np.nan, 0.0]]))
    with pytest.raises(CaptureError, match="'expr' has NaN"):
        read_flame_npz(tmp_path / "nan.npz")
    with pytest.raises(ValueError, match="NaN/inf"):
        write_flame_npz(tmp_path / "x.npz", {"expr": [np.inf]})
