"""GaussianSet validation and conversions, 3DGS .ply files, the `gaussians` shape plugin."""

import struct

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.gaussians.gaussian_set import (GaussianSet, GaussianSetError, from_ellipsoid_data,
                                        to_ellipsoid_data)
from physhead_mi.gaussians.ply import GaussianPlyError, read_gaussians_ply, write_gaussians_ply
from physhead_mi.gaussians.sh import eval_sh_numpy, sh_basis_numpy, SH_C0
from physhead_mi.gaussians.shape import make_gaussian_shape, make_strand_gaussian_shape
from physhead_mi.props import PluginParameterError


def random_set(rng, n=7, degree=3):
    q = rng.normal(size=(n, 4))
    return GaussianSet(means=rng.normal(size=(n, 3)).astype(np.float32),
                       scales=np.exp(rng.uniform(-8, -2, (n, 3))).astype(np.float32),
                       quats=(q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
                       opacities=rng.uniform(0.01, 0.99, n).astype(np.float32),
                       sh=rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32))


# ------------------------------------------------------------------------------ GaussianSet
def test01_validate_names_the_field(rng):
    g = random_set(rng)
    assert g.validate() is g and g.count == 7 and g.sh_degree == 3
    bad = random_set(rng)
    bad.quats[2] *= 2
    with pytest.raises(GaussianSetError, match=r"quats\[2\].*norm 2"):
        bad.validate()
    bad = random_set(rng)
    bad.means[1, 2] = np.nan
    with pytest.raises(GaussianSetError, match=r"means has a non-finite value.*\(1, 2\)"):
        bad.validate()
    bad = random_set(rng)
    bad.scales[0, 0] = -1
    with pytest.raises(GaussianSetError, match="scales must be > 0"):
        bad.validate()
    bad = random_set(rng)
    bad.opacities[0] = 1.5
    with pytest.raises(GaussianSetError, match="opacities must lie in"):
        bad.validate()
    bad = random_set(rng)
    bad.sh = bad.sh[:, :5]
    with pytest.raises(GaussianSetError, match="K=5"):
        bad.validate()
    with pytest.raises(GaussianSetError, match="scales has shape"):
        GaussianSet(g.means, g.scales[:3], g.quats, g.opacities, g.sh).validate()


def test02_ellipsoid_layout_is_xyzw(rng):
    g = random_set(rng)
    d = to_ellipsoid_data(g).reshape(-1, 10)
    assert np.array_equal(d[:, 6:9], g.quats[:, 1:4]) and np.array_equal(d[:, 9], g.quats[:, 0])
    back = from_ellipsoid_data(d, g.opacities, g.sh.reshape(-1))
    for f in ("means", "scales", "quats", "opacities", "sh"):
        assert np.array_equal(getattr(back, f), getattr(g, f))
    # Mitsuba's own quaternion (x, y, z, w) gives the same rotation as our w-first one
    from test_splat_reference import quat_to_matrix_wxyz

    m = np.array(dr.quat_to_matrix(mi.Matrix3f, mi.Quaternion4f(*[float(v) for v in d[0, 6:10]])))
    assert np.allclose(m.reshape(3, 3), quat_to_matrix_wxyz(g.quats[:1])[0], atol=1e-6)


def test03_drjit_round_trip(rng):
    g = random_set(rng)
    t = g.to_drjit()
    assert isinstance(t.sh, mi.TensorXf) and t.sh.shape == (7, 16, 3)
    assert np.array_equal(t.to_numpy().sh, g.sh)


def test04_sh_basis_matches_drjit_and_3dgs_dc(rng):
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ours = sh_basis_numpy(d, 3)
    basis = dr.sh_eval(mi.Vector3f(*d.T.astype(np.float32)), 3)
    theirs = np.stack([np.broadcast_to(np.asarray(b, np.float64).ravel(), (5,)) for b in basis], 1)
    assert np.allclose(ours, theirs, atol=1e-5)
    sh = np.zeros((1, 1, 3))
    sh[0, 0] = (np.array([0.2, 0.5, 0.9]) - 0.5) / SH_C0
    assert np.allclose(eval_sh_numpy(d[:1], sh), [[0.2, 0.5, 0.9]])


# ------------------------------------------------------------------------------------- .ply
def test05_ply_round_trip_full_sh(tmp_path, rng):
    g = random_set(rng, degree=3)
    path = tmp_path / "g.ply"
    write_gaussians_ply(path, g)
    raw = path.read_bytes()
    assert raw.count(b"property float") == 62  # x y z, normals, 3 + 45 SH, opacity, 3 + 4
    back = read_gaussians_ply(path)
    assert np.array_equal(back.means, g.means)
    assert np.allclose(back.scales, g.scales, rtol=1e-6)
    assert np.allclose(back.quats, g.quats, atol=1e-7)
    assert np.allclose(back.opacities, g.opacities, atol=1e-6)
    assert np.array_equal(back.sh, g.sh)
    write_gaussians_ply(tmp_path / "again.ply", back)  # a second round trip changes nothing more
    again = read_gaussians_ply(tmp_path / "again.ply")
    assert np.allclose(again.opacities, back.opacities, atol=1e-7)


def _write_raw_ply(path, names, rows, count=None, fmt="binary_little_endian"):
    header = f"ply\nformat {fmt} 1.0\nelement vertex {len(rows) if count is None else count}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    body = b"".join(struct.pack("<" + "f" * len(names), *r) for r in rows)
    path.write_bytes(header.encode() + body)


DEG0 = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
        "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def test06_degree0_file_with_14_properties_and_activations(tmp_path):
    row = [0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 0.0, np.log(0.01), np.log(0.02), np.log(0.03),
           2.0, 0.0, 0.0, 2.0]  # unnormalised w-first quaternion
    _write_raw_ply(tmp_path / "d0.ply", DEG0, [row, row])
    g = read_gaussians_ply(tmp_path / "d0.ply")
    assert g.count == 2 and g.sh.shape == (2, 1, 3) and len(DEG0) == 14
    assert np.allclose(g.opacities, 0.5)                      # sigmoid(0)
    assert np.allclose(g.scales[0], [0.01, 0.02, 0.03])       # exp(log scale)
    c = np.sqrt(0.5)
    assert np.allclose(g.quats[0], [c, 0, 0, c])              # normalised, w first
    assert np.allclose(g.sh[0, 0], [1, 2, 3])


def test07_channel_major_f_rest(tmp_path):
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(9)] + \
        DEG0[6:]
    rest = list(range(10, 19))  # R: 10 11 12, G: 13 14 15, B: 16 17 18
    row = [0, 0, 0, 1, 2, 3] + rest + [0, 0, 0, 0, 1, 0, 0, 0]
    _write_raw_ply(tmp_path / "d1.ply", names, [row])
    g = read_gaussians_ply(tmp_path / "d1.ply")
    assert np.array_equal(g.sh[0], [[1, 2, 3], [10, 13, 16], [11, 14, 17], [12, 15, 18]])


def test08_bad_files_name_file_and_property(tmp_path):
    row = [0.0] * 10 + [1.0, 0, 0, 0]
    _write_raw_ply(tmp_path / "trunc.ply", DEG0, [row, row], count=5)
    with pytest.raises(GaussianPlyError, match=r"trunc\.ply: truncated.*5 Gaussians"):
        read_gaussians_ply(tmp_path / "trunc.ply")
    _write_raw_ply(tmp_path / "miss.ply", [n for n in DEG0 if n != "opacity"], [row[:-1]])
    with pytest.raises(GaussianPlyError, match=r"miss\.ply: missing 3DGS property opacity"):
        read_gaussians_ply(tmp_path / "miss.ply")
    bad = list(row)
    bad[8] = float("nan")
    _write_raw_ply(tmp_path / "nan.ply", DEG0, [row, bad])
    with pytest.raises(GaussianPlyError, match=r"nan\.ply: property 'scale_1' has a non-finite "
                                               r"value \(nan\) at vertex 1"):
        read_gaussians_ply(tmp_path / "nan.ply")
    (tmp_path / "text.ply").write_text("hello")
    with pytest.raises(GaussianPlyError, match="not a PLY file"):
        read_gaussians_ply(tmp_path / "text.ply")
    _write_raw_ply(tmp_path / "ascii.ply", DEG0, [row], fmt="ascii")
    with pytest.raises(GaussianPlyError, match="format 'ascii' not supported"):
        read_gaussians_ply(tmp_path / "ascii.ply")
    with pytest.raises(GaussianPlyError, match="cannot read"):
        read_gaussians_ply(tmp_path / "none.ply")


# ----------------------------------------------------------------------------- shape plugin
def test09_shape_from_ply_keeps_id_and_parameter_names(tmp_path, rng):
    g = random_set(rng, n=5, degree=1)
    write_gaussians_ply(tmp_path / "s.ply", g)
    scene = mi.load_dict({"type": "scene", "face": {"type": "gaussians", "id": "face",
                                                    "filename": str(tmp_path / "s.ply")}})
    params = mi.traverse(scene)
    for key in ("face.data", "face.opacities", "face.sh_coeffs"):
        assert key in params
    back = from_ellipsoid_data(params["face.data"], params["face.opacities"],
                               params["face.sh_coeffs"])
    assert np.allclose(back.means, g.means) and np.allclose(back.sh, g.sh)
    assert dr.width(params["face.sh_coeffs"]) == 5 * 4 * 3


def test10_shape_errors():
    with pytest.raises(Exception, match="needs 'filename'"):
        mi.load_dict({"type": "gaussians"})
    with pytest.raises(Exception, match="not a multiple of 10"):
        mi.load_dict({"type": "gaussians", "data": mi.TensorXf(np.zeros((1, 7), np.float32))})
    with pytest.raises(Exception, match="extent"):
        mi.load_dict({"type": "gaussians", "extent": 0.5,
                      "data": mi.TensorXf(np.zeros((1, 10), np.float32))})


def test11_moving_data_moves_the_hits(rng):
    g = random_set(rng, n=1, degree=0)
    g.means[:] = 0
    g.scales[:] = 0.01
    scene = mi.load_dict({"type": "scene", "g": make_gaussian_shape("g", g)})
    shape = scene.shapes()[0]
    ray = mi.Ray3f(mi.Point3f(0.5, 0, -1), mi.Vector3f(0, 0, 1))
    ray0 = mi.Ray3f(mi.Point3f(0.0, 0, -1), mi.Vector3f(0, 0, 1))
    # a placeholder until a BVH traversal needs the hulls (what gaussian_splat's BVH path asks)
    assert not shape.hulls_built and not bool(scene.ray_intersect_preliminary(ray0).is_valid()[0])
    assert shape.ensure_hulls() and not shape.ensure_hulls()
    scene.parameters_changed([])
    assert bool(scene.ray_intersect_preliminary(ray0).is_valid()[0])
    assert not bool(scene.ray_intersect_preliminary(ray).is_valid()[0])
    params = mi.traverse(scene)
    d = np.array(params["g.data"])
    d[0] = 0.5
    params["g.data"] = mi.Float(d)
    params.update()
    assert bool(scene.ray_intersect_preliminary(ray).is_valid()[0])


def test12_strand_shape_checks_segment_count(rng):
    strands = rng.normal(size=(3, 5, 3))
    g = random_set(rng, n=12, degree=0)
    s = make_strand_gaussian_shape("hair", strands, g)
    assert s.strand_points == 5 and s.footprint_filter
    with pytest.raises(GaussianSetError, match=r"12 Gaussians for 3 strands of 3 segments \(expected 9\)"):
        make_strand_gaussian_shape("hair", strands[:, :4], g)


def test13_scene_files_load_and_render(tmp_path, rng, repo_root):
    """scenes/gaussians/*.xml with .ply files written here; AOV channels come out."""
    from physhead_mi.mitsuba_scene import load_scene

    g = random_set(rng, n=20, degree=3)
    g.means = (g.means * 0.03).astype(np.float32)
    g.scales = np.full((20, 3), 0.01, np.float32)
    write_gaussians_ply(tmp_path / "a.ply", g)
    hair = random_set(rng, n=30, degree=0)
    hair.means = (hair.means * 0.03).astype(np.float32)
    hair.scales = np.tile(np.array([[0.01, 1e-4, 1e-4]], np.float32), (30, 1))
    write_gaussians_ply(tmp_path / "h.ply", hair)
    sc = load_scene(str(repo_root / "scenes/gaussians/splat_ply.xml"), ply=str(tmp_path / "a.ply"),
                    res="16")
    img = np.array(mi.render(sc))
    assert img.shape == (16, 16, 3) and img.max() > 0
    sc = load_scene(str(repo_root / "scenes/gaussians/hair_filter.xml"),
                    hair=str(tmp_path / "h.ply"), face=str(tmp_path / "a.ply"), res="16")
    img = np.array(mi.render(sc))
    assert img.shape == (16, 16, 3 + 2 + 2)  # rgb, alpha, depth, coverage_face, coverage_hair
    assert np.allclose(img[..., 3], img[..., 5] + img[..., 6], atol=1e-5)  # layers sum to alpha


def test14_gaussian_set_is_a_drjit_pytree(rng):
    g = random_set(rng, n=3, degree=0).to_drjit()
    dr.enable_grad(g.means)
    h = dr.detach(g)
    assert isinstance(h, GaussianSet) and not dr.grad_enabled(h.means)
    assert dr.grad_enabled(g.means) and np.array_equal(h.to_numpy().means, g.to_numpy().means)
