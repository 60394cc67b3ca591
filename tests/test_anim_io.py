"""Animation inputs and outputs: FLAME sequences (files, folders, procedural), MP4, USD curves."""

import numpy as np
import pytest

from physhead_mi.flame.sequence import (FlameSequenceError, ProceduralMotion, procedural_sequence,
                                        read_sequence)
from physhead_mi.io.video import VideoError, read_video_frames, to_uint8_srgb, write_video


def _ga_npz(path, T=5, n_expr=10, n_shape=8):
    rng = np.random.default_rng(0)
    np.savez(path, rotation=rng.normal(scale=0.1, size=(T, 3)), neck_pose=np.zeros((T, 3)),
             jaw_pose=np.zeros((T, 3)), eyes_pose=np.zeros((T, 6)), translation=np.zeros((T, 3)),
             expr=rng.normal(size=(T, n_expr)), shape=rng.normal(size=n_shape),
             dynamic_offset=np.zeros((T, 4, 3)))  # an unknown key is ignored
    return path


def test01_sequence_from_time_axis_npz(tmp_path):
    p = _ga_npz(tmp_path / "flame_param.npz")
    seq = read_sequence(p, fps=25, n_shape=10, n_expr=10)
    with np.load(p) as z:
        assert seq.frames == 5
        fp = seq.params(3)
        np.testing.assert_array_equal(fp.rotation, z["rotation"][3])
        np.testing.assert_array_equal(fp.expr, z["expr"][3])
        np.testing.assert_array_equal(fp.shape, z["shape"])
    with pytest.raises(FlameSequenceError, match="out of range"):
        seq.params(5)


def test02_sequence_from_capture_folder(tmp_path):
    for t in range(3):  # the capture's per-timestep files: leading axis 1
        np.savez(tmp_path / f"{t:05d}.npz", rotation=np.full((1, 3), t), expr=np.full((1, 4), -t),
                 shape=np.zeros(2))
    seq = read_sequence(tmp_path, n_shape=2, n_expr=4)
    assert seq.frames == 3
    np.testing.assert_array_equal(seq.per_frame["rotation"][:, 0], [0, 1, 2])
    np.testing.assert_array_equal(seq.per_frame["expr"][:, 1], [0, -1, -2])


def test03_bad_sequences_name_file_and_key(tmp_path):
    p = _ga_npz(tmp_path / "seq.npz", n_expr=50)
    with pytest.raises(FlameSequenceError, match=r"seq.npz: key 'expr' has 50 components but the FLAME model has 10"):
        read_sequence(p, n_shape=10, n_expr=10)
    np.savez(tmp_path / "short.npz", rotation=np.zeros((4, 3)), expr=np.zeros((3, 10)))
    with pytest.raises(FlameSequenceError, match="'expr' has 3 frames, others have 4"):
        read_sequence(tmp_path / "short.npz")
    np.savez(tmp_path / "eyes.npz", eyes_pose=np.zeros((4, 3)))
    with pytest.raises(FlameSequenceError, match=r"'eyes_pose' has shape \(4, 3\), expected \(4, 6\)"):
        read_sequence(tmp_path / "eyes.npz", n_shape=0, n_expr=0)
    np.savez(tmp_path / "nan.npz", rotation=np.full((2, 3), np.nan))
    with pytest.raises(FlameSequenceError, match="NaN"):
        read_sequence(tmp_path / "nan.npz", n_shape=0, n_expr=0)
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(FlameSequenceError, match="trunc.npz: not a readable"):
        read_sequence(tmp_path / "trunc.npz")
    with pytest.raises(FlameSequenceError, match="no such FLAME sequence"):
        read_sequence(tmp_path / "missing.npz")


def test04_procedural_motions():
    fps, T = 40.0, 41   # a quarter period (0.25 s) is frame 10, half a period frame 20
    shake = procedural_sequence(ProceduralMotion("shake", amplitude_deg=30, period=1.0), T, fps, n_expr=4)
    yaw = shake.per_frame["rotation"][:, 1]
    assert yaw[0] == 0.0
    assert yaw.max() == pytest.approx(np.radians(30), rel=1e-12) and yaw.argmax() == 10
    np.testing.assert_allclose(yaw[20], 0.0, atol=1e-12)           # half a period: back at 0
    nod = procedural_sequence(ProceduralMotion("nod", amplitude_deg=10), T, fps, n_expr=4)
    assert np.abs(nod.per_frame["neck_pose"][:, 0]).max() == pytest.approx(np.radians(10), rel=1e-3)
    assert np.all(nod.per_frame["rotation"] == 0)
    turn = procedural_sequence(ProceduralMotion("turn", amplitude_deg=40, period=1.0), T, fps, n_expr=4)
    ty = turn.per_frame["rotation"][:, 1]
    assert ty[0] == 0 and ty[20] == pytest.approx(np.radians(40)) and ty[40] == pytest.approx(0, abs=1e-12)
    talk = procedural_sequence(ProceduralMotion("still", expression="talk", expression_index=2, jaw=0.2),
                               T, fps, n_expr=4)
    assert talk.per_frame["jaw_pose"][:, 0].max() == pytest.approx(0.2, rel=0.02)
    assert np.all(talk.per_frame["expr"][:, [0, 1, 3]] == 0) and talk.per_frame["expr"][:, 2].max() > 0.9
    with pytest.raises(FlameSequenceError, match="allowed still, shake, nod, turn"):
        ProceduralMotion("spin")
    with pytest.raises(FlameSequenceError, match=r"expression_index 7 out of range \[0, 4\)"):
        procedural_sequence(ProceduralMotion(expression="smile", expression_index=7), 3, fps, n_expr=4)


def test05_mp4_decodes_to_frames_and_size(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    frames = []
    for k in range(7):
        f = np.zeros((33, 47, 3), np.uint8)  # odd size: padded to even for yuv420p
        f[:, : 5 + 5 * k] = 255
        frames.append(f)
    path = write_video(tmp_path / "v.mp4", frames, fps=12)
    decoded, (w, h) = read_video_frames(path)
    assert len(decoded) == 7 and (w, h) == (48, 34)
    # the white bar grows: the frames are in order and not all the same
    widths = [int((d[16, :, 0] > 128).sum()) for d in decoded]
    assert widths == sorted(widths) and widths[-1] - widths[0] >= 25
    with pytest.raises(VideoError, match="frame 1 is 10×10"):
        write_video(tmp_path / "bad.mp4", [np.zeros((8, 8, 3), np.uint8), np.zeros((10, 10, 3), np.uint8)], 12)


def test06_srgb_conversion():
    x = np.array([[[0.0, 0.0031308, 1.0]], [[0.5, 0.2158605, 2.0]]])
    got = to_uint8_srgb(x)
    np.testing.assert_array_equal(got.ravel(), [0, 10, 255, 188, 128, 255])


def test07_usd_curves_one_time_sample_per_frame(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from physhead_mi.io.usd import UsdExportError, write_strands_usd

    rng = np.random.default_rng(1)
    frames = [rng.normal(size=(6, 4, 3)) for _ in range(5)]
    path = write_strands_usd(tmp_path / "hair.usda", frames, fps=24, width=2e-4)
    stage = Usd.Stage.Open(str(path))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Hair/strands"))
    pts = curves.GetPointsAttr()
    assert pts.GetTimeSamples() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert list(curves.GetCurveVertexCountsAttr().Get()) == [4] * 6
    np.testing.assert_allclose(np.array(pts.Get(3.0)), frames[3].reshape(-1, 3), rtol=1e-6)
    assert stage.GetTimeCodesPerSecond() == 24
    with pytest.raises(UsdExportError, match="frame 1 has shape"):
        write_strands_usd(tmp_path / "bad.usda", [frames[0], frames[0][:3]], fps=24)
