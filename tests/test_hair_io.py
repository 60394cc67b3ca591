"""Strand file formats: round trips, byte layouts written by hand, every malformed case's error."""

import struct

import numpy as np
import pytest

from physhead_mi.hair.io import StrandFileError, read_strands, write_strands
from physhead_mi.hair.strands import Strands


def _ragged(rng, counts=(5, 1, 0, 7, 2)):
    pts = [rng.normal(size=(c, 3)).astype(np.float32) for c in counts]
    return Strands.from_list(pts)


def _dense(rng, m=6, n=100):
    return Strands.from_dense(rng.normal(size=(m, n, 3)).astype(np.float32))


def _same(a: Strands, b: Strands, atol=0.0):
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_allclose(a.points, b.points, rtol=0, atol=atol)


# ------------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("ext", [".hair", ".data", ".npz", ".npy", ".ply"])
def test01_round_trip_dense(tmp_path, rng, ext):
    s = _dense(rng)
    write_strands(tmp_path / f"s{ext}", s)
    _same(read_strands(tmp_path / f"s{ext}"), s)


@pytest.mark.parametrize("ext", [".data", ".npz"])
def test02_round_trip_ragged_with_empty_and_single(tmp_path, rng, ext):
    s = _ragged(rng)
    write_strands(tmp_path / f"s{ext}", s)
    t = read_strands(tmp_path / f"s{ext}")
    _same(t, s)
    assert list(t.counts) == [5, 1, 0, 7, 2]


def test03_hair_round_trip_ragged_with_extras(tmp_path, rng):
    r = _ragged(rng, counts=(3, 1, 6))
    P = len(r.points)
    s = Strands(r.points, r.counts, thickness=rng.uniform(1e-5, 1e-4, P),
                transparency=rng.uniform(0, 1, P), colors=rng.uniform(0, 1, (P, 3)))
    write_strands(tmp_path / "s.hair", s)
    t = read_strands(tmp_path / "s.hair")
    _same(t, s)
    for k in ("thickness", "transparency", "colors"):
        np.testing.assert_array_equal(getattr(t, k), getattr(s, k))
    assert t.extras["info"] == "physhead-mi" and t.extras["flags"] == 0x1F


def test04_axis_and_units_conversion(tmp_path):
    """A z-up cm file point (1, 2, 3) is (0.01, 0.03, −0.02) m in y-up; writing converts back."""
    s = Strands.from_dense(np.array([[[1.0, 2.0, 3.0], [1.0, 2.0, 5.0]]], np.float32))
    write_strands(tmp_path / "raw.npy", s)   # as stored in the file
    t = read_strands(tmp_path / "raw.npy", up="z", units="cm")
    np.testing.assert_allclose(t.points, [[0.01, 0.03, -0.02], [0.01, 0.05, -0.02]], rtol=1e-6)
    # the file's z (up) became y: the strand now rises along +y
    assert t.points[1, 1] > t.points[0, 1]
    write_strands(tmp_path / "back.npy", t, up="z", units="cm")
    np.testing.assert_allclose(np.load(tmp_path / "back.npy"), s.dense(), rtol=1e-6)
    with pytest.raises(ValueError, match="up='x'"):
        read_strands(tmp_path / "raw.npy", up="x")
    with pytest.raises(ValueError, match="units='inch'"):
        read_strands(tmp_path / "raw.npy", units="inch")


# ------------------------------------------------------------------------------- .hair layout
def _hair_header(n_strands, n_points, flags, d_seg=0, d_thick=1.0, d_trans=0.0, d_col=(1, 1, 1),
                 info=b"test"):
    return (b"HAIR" + struct.pack("<4I", n_strands, n_points, flags, d_seg)
            + struct.pack("<2f", d_thick, d_trans) + struct.pack("<3f", *d_col)
            + info.ljust(88, b"\0"))


def test05_hair_defaults_for_absent_arrays(tmp_path):
    """Written by hand per the spec: no segments array (default 2 segments), points only."""
    pts = np.arange(2 * 3 * 3, dtype="<f4")
    (tmp_path / "d.hair").write_bytes(
        _hair_header(2, 6, 0x2, d_seg=2, d_thick=0.25, d_trans=0.5, d_col=(0.1, 0.2, 0.3)) + pts.tobytes())
    t = read_strands(tmp_path / "d.hair")
    assert list(t.counts) == [3, 3]
    np.testing.assert_array_equal(t.points.reshape(-1), pts)
    np.testing.assert_allclose(t.thickness, 0.25)
    np.testing.assert_allclose(t.transparency, 0.5)
    np.testing.assert_allclose(t.colors, np.tile([0.1, 0.2, 0.3], (6, 1)), rtol=1e-6)
    assert t.extras["info"] == "test"


def test06_hair_writer_layout(tmp_path):
    """The header and arrays our writer emits, checked byte by byte."""
    s = Strands.from_list([np.zeros((2, 3)), np.ones((4, 3))])
    write_strands(tmp_path / "w.hair", s)
    b = (tmp_path / "w.hair").read_bytes()
    assert b[:4] == b"HAIR" and len(b) == 128 + 2 * 2 + 6 * 12
    assert struct.unpack_from("<4I", b, 4) == (2, 6, 0x3, 0)
    assert struct.unpack_from("<2f", b, 20) == pytest.approx((1e-4, 0.0))   # 0.1 mm default
    write_strands(tmp_path / "cm.hair", s, units="cm")
    assert struct.unpack_from("<f", (tmp_path / "cm.hair").read_bytes(), 20)[0] == pytest.approx(1e-2)
    assert struct.unpack_from("<2H", b, 128) == (1, 3)
    np.testing.assert_array_equal(np.frombuffer(b, "<f4", 18, 132).reshape(6, 3), s.points)


@pytest.mark.parametrize("case, match", [
    ("short_header", r"truncated \.hair header \(20 of 128 bytes\)"),
    ("magic", r"not a \.hair file \(signature b'HAIX'"),
    ("reserved", r"reserved flag bits set \(flags = 0x23"),
    ("no_points", r"has no points array"),
    ("count_mismatch", r"header says 7 points but the segments add up to 6"),
    ("truncated_points", r"truncated: points array of 6 points needs 72 bytes at offset 132"),
    ("trailing", r"4 unexpected bytes after the arrays"),
    ("nan", r"1 point\(s\) with NaN/inf in strand\(s\) \[1\]"),
    ("bad_thickness", r"thickness outside \[0.0, inf\]"),
])
def test07_hair_malformed(tmp_path, case, match):
    seg = struct.pack("<2H", 1, 3)
    pts = np.zeros((6, 3), "<f4")
    if case == "nan":
        pts[4, 1] = np.nan
    body = {
        "short_header": b"HAIR" + b"\0" * 16,
        "magic": b"HAIX" + _hair_header(2, 6, 0x3)[4:] + seg + pts.tobytes(),
        "reserved": _hair_header(2, 6, 0x23) + seg + pts.tobytes(),
        "no_points": _hair_header(2, 6, 0x1) + seg,
        "count_mismatch": _hair_header(2, 7, 0x3) + seg + pts.tobytes(),
        "truncated_points": _hair_header(2, 6, 0x3) + seg + pts.tobytes()[:-8],
        "trailing": _hair_header(2, 6, 0x3) + seg + pts.tobytes() + b"\0" * 4,
        "nan": _hair_header(2, 6, 0x3) + seg + pts.tobytes(),
        "bad_thickness": _hair_header(2, 6, 0x7) + seg + pts.tobytes() + np.full(6, -1, "<f4").tobytes(),
    }[case]
    path = tmp_path / "bad.hair"
    path.write_bytes(body)
    with pytest.raises(StrandFileError, match=match) as e:
        read_strands(path)
    assert str(path) in str(e.value)


def test08_hair_writer_refuses_what_it_cannot_store(tmp_path, rng):
    with pytest.raises(StrandFileError, match="cannot store strands with 0 points"):
        write_strands(tmp_path / "x.hair", _ragged(rng))


# ---------------------------------------------------------------------------------- USC .data
def test09_usc_data_layout(tmp_path):
    """Bytes written by hand: count, then (n_i, xyz…) per strand, including 0 and 1 points."""
    raw = struct.pack("<i", 3) + struct.pack("<i", 0) + struct.pack("<i", 1) + struct.pack("<3f", 1, 2, 3) \
        + struct.pack("<i", 2) + struct.pack("<6f", 4, 5, 6, 7, 8, 9)
    (tmp_path / "h.data").write_bytes(raw)
    t = read_strands(tmp_path / "h.data")
    assert list(t.counts) == [0, 1, 2]
    np.testing.assert_array_equal(t.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    write_strands(tmp_path / "w.data", t)
    assert (tmp_path / "w.data").read_bytes() == raw


@pytest.mark.parametrize("raw, match", [
    (b"\1\0", r"truncated: the strand count needs 4 bytes at offset 0, the file has 2 bytes"),
    (struct.pack("<i", -1), r"strand count -1 is impossible"),
    (struct.pack("<i", 1000), r"strand count 1000 is impossible for a file of 4 bytes"),
    (struct.pack("<2i", 2, -3) + b"\0" * 4, r"strand 0 has a negative point count \(-3\)"),
    (struct.pack("<2i", 1, 2) + b"\0" * 20, r"truncated: strand 0 \(2 points\) needs 24 bytes at offset 8"),
    (struct.pack("<2i", 2, 1) + b"\0" * 12, r"truncated: the point count of strand 1 needs 4 bytes at offset 20"),
    (struct.pack("<2i", 1, 0) + b"\0" * 3, r"3 unexpected bytes after strand 0"),
])
def test10_usc_data_malformed(tmp_path, raw, match):
    path = tmp_path / "bad.data"
    path.write_bytes(raw)
    with pytest.raises(StrandFileError, match=match) as e:
        read_strands(path)
    assert str(path) in str(e.value)


# -------------------------------------------------------------------------------------- NumPy
def test11_npz_variants(tmp_path, rng):
    parts = [rng.normal(size=(k, 3)) for k in (3, 5)]
    np.savez(tmp_path / "list.npz", *parts)             # arr_0, arr_1
    t = read_strands(tmp_path / "list.npz")
    assert list(t.counts) == [3, 5]
    np.testing.assert_allclose(t.points, np.concatenate(parts), rtol=1e-6)
    s = _dense(rng, 4, 8)
    s.neighbours = np.array([[1], [0], [3], [2]])
    write_strands(tmp_path / "nb.npz", s)
    np.testing.assert_array_equal(read_strands(tmp_path / "nb.npz").neighbours, s.neighbours)


@pytest.mark.parametrize("arrays, match", [
    ({"foo": np.zeros((2, 3))}, r"keys \['foo'\]; expected 'strands'"),
    ({"strands": np.zeros((2, 3))}, r"'strands' has shape \(2, 3\), expected \[m, n, 3\]"),
    ({"points": np.zeros((4, 3)), "counts": np.array([2, 3])}, r"'counts' add up to 5 but 'points' has 4"),
    ({"points": np.zeros((4, 3)), "counts": np.array([2.0, 2.0])}, r"'counts' must be a 1-D array of non-negative integers"),
    ({"strands": np.zeros((2, 3, 3)), "neighbours": np.array([[5], [0]])}, r"'neighbours' must be \[m, k\]"),
    ({"strands": np.array([[["a"] * 3] * 2])}, r"'strands' has dtype <U1, expected numbers"),
])
def test12_npz_malformed(tmp_path, arrays, match):
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(StrandFileError, match=match):
        read_strands(tmp_path / "bad.npz")


def test13_npy_and_npz_refuse_pickles_and_garbage(tmp_path):
    ragged = np.empty(2, dtype=object)
    ragged[0], ragged[1] = np.zeros((2, 3)), np.zeros((3, 3))
    np.save(tmp_path / "obj.npy", ragged, allow_pickle=True)
    with pytest.raises(StrandFileError, match="would need pickle: refused"):
        read_strands(tmp_path / "obj.npy")
    np.save(tmp_path / "flat.npy", np.zeros((10, 3)))
    with pytest.raises(StrandFileError, match=r"shape \(10, 3\), expected \[m, n, 3\]"):
        read_strands(tmp_path / "flat.npy")
    (tmp_path / "junk.npz").write_bytes(b"PK\3\4 not really a zip")
    with pytest.raises(StrandFileError, match="not a readable .npz"):
        read_strands(tmp_path / "junk.npz")
    with pytest.raises(StrandFileError, match="unknown strand format '.abc'"):
        read_strands(tmp_path / "x.abc")
    with pytest.raises(StrandFileError, match="dense"):
        write_strands(tmp_path / "r.npy", Strands.from_list([np.zeros((2, 3)), np.zeros((3, 3))]))


# ---------------------------------------------------------------------------------------- PLY
def _gaussianhaircut_ply(path, pts):
    """The layout GaussianHaircut's export_curves.py writes (plyfile: x y z nx ny nz as f4)."""
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % len(pts)
              + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
              + "end_header\n")
    table = np.zeros((len(pts), 6), "<f4")
    table[:, :3] = pts
    path.write_bytes(header.encode() + table.tobytes())


def test14_ply_layouts_of_the_strand_reconstructors(tmp_path, rng):
    pts = rng.normal(size=(300, 3)).astype(np.float32)
    _gaussianhaircut_ply(tmp_path / "gh.ply", pts)            # 3 strands × 100, no comment
    t = read_strands(tmp_path / "gh.ply")
    assert list(t.counts) == [100, 100, 100]
    np.testing.assert_array_equal(t.points, pts)
    import trimesh                                            # NeuralHaircut: trimesh.PointCloud + colours
    cols = rng.integers(0, 256, size=(300, 4))
    trimesh.PointCloud(pts, colors=cols).export(tmp_path / "nh.ply")
    t = read_strands(tmp_path / "nh.ply")
    np.testing.assert_array_equal(t.points, pts)
    np.testing.assert_allclose(t.colors, cols[:, :3] / 255.0, atol=1e-6)
    t = read_strands(tmp_path / "gh.ply", points_per_strand=50)
    assert list(t.counts) == [50] * 6
    # ascii and big-endian variants of the same data
    ascii_ = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
              "property double z\nend_header\n" + "".join(f"{i} {i + 1} {i + 2}\n" for i in range(4)))
    (tmp_path / "a.ply").write_text(ascii_)
    np.testing.assert_array_equal(read_strands(tmp_path / "a.ply", points_per_strand=2).points[:, 0], [0, 1, 2, 3])
    big = ("ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
           "property float z\nend_header\n").encode() + np.arange(6, dtype=">f4").tobytes()
    (tmp_path / "b.ply").write_bytes(big)
    np.testing.assert_array_equal(read_strands(tmp_path / "b.ply", points_per_strand=2).points.ravel(), np.arange(6))


@pytest.mark.parametrize("body, match", [
    (b"not a ply", r"not a PLY file"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\0" * 1000, r"truncated: 100 vertices need 1200 bytes"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\0" * 36, r"3 vertices is not a multiple of 100"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"end_header\n" + b"\0" * 8, r"vertex element has no 'z' property"),
    (b"ply\nformat weird 1.0\nelement vertex 1\nend_header\n", r"format \['weird', '1.0'\] not one of"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n1 2 3\n", r"truncated: 2 vertices declared, 1 lines found"),
])
def test15_ply_malformed(tmp_path, body, match):
    (tmp_path / "bad.ply").write_bytes(body)
    with pytest.raises(StrandFileError, match=match) as e:
        read_strands(tmp_path / "bad.ply")
    assert "bad.ply" in str(e.value)


def test16_nonfinite_keep_then_clean(tmp_path, rng):
    s = _dense(rng, 3, 4)
    s.points[5] = np.inf
    write_strands(tmp_path / "n.npz", s)
    with pytest.raises(StrandFileError, match=r"strand\(s\) \[1\]; read with nonfinite='keep'"):
        read_strands(tmp_path / "n.npz")
    t = read_strands(tmp_path / "n.npz", nonfinite="keep")
    assert np.isinf(t.points[5]).all()


def test17_usc_fast_path_and_its_fallback(tmp_path, rng):
    """Counts (2, 1, 3) have the size of a uniform (2, 2, 2) file: the fast path must not take it."""
    parts = [rng.normal(size=(c, 3)).astype(np.float32) for c in (2, 1, 3)]
    write_strands(tmp_path / "r.data", Strands.from_list(parts))
    assert (tmp_path / "r.data").stat().st_size == 4 + 3 * (4 + 12 * 2)
    t = read_strands(tmp_path / "r.data")
    assert list(t.counts) == [2, 1, 3]
    np.testing.assert_array_equal(t.points, np.concatenate(parts))
    u = _dense(rng, 50, 7)                                       # uniform: the vectorized path
    write_strands(tmp_path / "u.data", u)
    _same(read_strands(tmp_path / "u.data"), u)
