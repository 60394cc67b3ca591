"""The strand_hair shape, the curve files for path-traced references, and both hair scenes."""

import numpy as np
import pytest

from physhead_mi.gaussians.quaternion import quat_to_matrix_numpy
from physhead_mi.gaussians.strands import SH_C0, strand_geometry_numpy
from physhead_mi.hair.curves import HairBSDF, curve_shape_dict, read_curve_file, write_curve_file
from physhead_mi.hair.io import write_strands
from physhead_mi.hair.resample import resample_arclength
from physhead_mi.hair.strands import Strands


def _curtain(m=30, n=12, wiggle=0.01):
    """Strands hanging in the z = 0 plane in front of the scenes' camera (metres)."""
    t = np.linspace(0, 1, n)
    pts = np.zeros((m, n, 3))
    pts[:, :, 0] = np.linspace(-0.08, 0.08, m)[:, None] + wiggle * np.sin(6 * t)[None]
    pts[:, :, 1] = 0.08 - 0.16 * t[None]
    return pts.astype(np.float32)


@pytest.fixture
def curtain_file(tmp_path):
    path = tmp_path / "curtain.npz"
    write_strands(path, Strands.from_dense(_curtain()))
    return path


def _load(path, **kw):
    import mitsuba as mi

    return mi.load_dict({"type": "strand_hair", "id": "hair", "filename": str(path), **kw})


def test01_parameters_named_by_id_and_built_from_the_resampled_strands(curtain_file):
    import mitsuba as mi

    shape = _load(curtain_file, points_per_strand=8, thickness=3e-4, color=[0.2, 0.3, 0.4])
    params = mi.traverse(mi.load_dict({"type": "scene", "hair": shape}))
    for key in ("hair.data", "hair.opacities", "hair.sh_coeffs"):
        assert key in params, key
    data = np.asarray(params["hair.data"]).reshape(-1, 10)
    assert data.shape == (30 * 7, 10)
    ref_means, ref_scales, ref_quats = strand_geometry_numpy(resample_arclength(_curtain(), 8),
                                                             thickness=3e-4)
    np.testing.assert_allclose(data[:, :3], ref_means, atol=1e-6)        # strand-major
    np.testing.assert_allclose(data[:, 3:6], ref_scales, rtol=1e-4)
    q = np.concatenate([data[:, 9:10], data[:, 6:9]], axis=1)           # Mitsuba's x y z w
    np.testing.assert_allclose(quat_to_matrix_numpy(q), quat_to_matrix_numpy(ref_quats), atol=1e-4)
    np.testing.assert_allclose(np.asarray(params["hair.opacities"]), 1.0)
    dc = np.asarray(params["hair.sh_coeffs"]).reshape(-1, 3)
    np.testing.assert_allclose(0.5 + SH_C0 * dc, np.tile([0.2, 0.3, 0.4], (210, 1)), atol=1e-6)


def test02_transform_count_and_errors(curtain_file):
    import mitsuba as mi
    from physhead_mi.props import PluginParameterError

    moved = _load(curtain_file, to_world=mi.ScalarTransform4f().translate([0.0, 0.0, 0.25]))
    data = np.asarray(mi.traverse(moved)["data"]).reshape(-1, 10)
    np.testing.assert_allclose(data[:, 2], 0.25, atol=1e-6)             # the curtain moved in z
    few = np.asarray(mi.traverse(_load(curtain_file, strand_count=10))["data"]).reshape(-1, 10)
    many = np.asarray(mi.traverse(_load(curtain_file, strand_count=50))["data"]).reshape(-1, 10)
    assert len(few) == 10 * 15 and len(many) == 50 * 15
    with pytest.raises(Exception, match="unknown parameter.*'colour'"):
        _load(curtain_file, colour=[1, 0, 0])
    with pytest.raises(Exception, match="frame='frenet' is not allowed"):
        _load(curtain_file, frame="frenet")
    with pytest.raises(Exception, match="'filename' is required"):
        mi.load_dict({"type": "strand_hair"})
    with pytest.raises(Exception, match="nope.npz: no such strand file"):
        _load(curtain_file.parent / "nope.npz")
    assert PluginParameterError  # the error type the messages above come from


def test03_curve_file_round_trip_and_mitsuba_control_points(tmp_path):
    import mitsuba as mi

    pts = _curtain(m=4, n=5)
    radius = np.linspace(1e-4, 2e-4, 20).reshape(4, 5)
    path = write_curve_file(tmp_path / "c.txt", pts, radius)
    text = path.read_text()
    assert text.count("\n\n") == 3 and len(text.splitlines()) == 4 * 5 + 3   # blank line between
    back, r = read_curve_file(path)
    np.testing.assert_allclose(np.stack(back), pts, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(np.stack(r), radius, rtol=1e-7)
    shape = mi.load_dict(curve_shape_dict(path, bsdf=HairBSDF(eumelanin=0.5)))
    cp = np.asarray(mi.traverse(shape)["control_points"]).reshape(-1, 4)
    np.testing.assert_allclose(cp[:, :3], pts.reshape(-1, 3), atol=1e-7)
    np.testing.assert_allclose(cp[:, 3], radius.reshape(-1), rtol=1e-6)
    assert shape.primitive_count() == 4 * 4                             # prim = strand·(n−1) + seg
    bspline = mi.load_dict(curve_shape_dict(path, kind="bsplinecurve", shape_id="bs"))
    assert bspline.id() == "bs" and bspline.primitive_count() == 4 * (5 - 3)   # cubic: n − 3 each
    cp = np.asarray(mi.traverse(bspline)["control_points"]).reshape(-1, 4)
    np.testing.assert_allclose(cp[:, :3], pts.reshape(-1, 3), atol=1e-7)
    with pytest.raises(ValueError, match="bsplinecurve needs >= 4 points"):
        write_curve_file(tmp_path / "b.txt", pts[:, :3], 1e-4, kind="bsplinecurve")
    with pytest.raises(ValueError, match="radius must be finite and > 0"):
        write_curve_file(tmp_path / "z.txt", pts, 0.0)
    with pytest.raises(ValueError, match=r"HairBSDF.azimuthal_roughness=0.0"):
        HairBSDF(azimuthal_roughness=0.0).to_dict()


def test04_scene_renders_with_gaussian_splat_and_as_curves_with_path(tmp_path, curtain_file, repo_root):
    """The two hair scenes draw the same strands: the splat alpha matches the curves' silhouette."""
    import mitsuba as mi
    from physhead_mi.mitsuba_scene import load_scene

    curves = write_curve_file(tmp_path / "curtain.txt", resample_arclength(_curtain(), 12), 5e-4)
    # footprint filter off: the Gaussians are made thick (5e-4 m) so both renders resolve them
    splat = load_scene(repo_root / "scenes/hair/strands_splat.xml", strands=curtain_file, res=48,
                       thickness=5e-4, points=12, aovs="true", footprint="false")
    assert "hair.sh_coeffs" in mi.traverse(splat)
    img = np.asarray(mi.render(splat, spp=4))
    alpha = img[..., 3]
    path = load_scene(repo_root / "scenes/hair/strands_path.xml", curves=curves, res=48, spp=8)
    ref = np.asarray(mi.render(path))
    assert np.isfinite(img).all() and np.isfinite(ref).all()
    hair = 1.0 - ref.mean(axis=-1) / ref.mean(axis=-1).max()            # dark strands, white sky
    assert 0.05 < (alpha > 0.2).mean() < 0.6 and 0.05 < (hair > 0.15).mean() < 0.6
    # strands are sub-pixel (1 mm at 7 mm per pixel): compare coverage over 4 × 4 pixel blocks
    blocks = lambda a: a.reshape(12, 4, 12, 4).mean(axis=(1, 3))  # noqa: E731
    a_b, h_b = blocks(alpha), blocks(hair)
    corr = np.corrcoef(a_b.ravel(), h_b.ravel())[0, 1]
    shifted = np.corrcoef(a_b.ravel(), np.roll(h_b, 3, axis=0).ravel())[0, 1]
    assert corr > 0.85, corr                                            # measured 0.94–0.97
    assert shifted < 0.6                                                # the match is not generic
    assert img[..., :3][alpha > 0.5].mean() > 0.05                       # hair colour 0.35, 0.2, 0.1

    # the scene's defaults: thickness 1e-4 m (sub-pixel) with the pixel-footprint filter on,
    # against curves of the equal-coverage radius √(2π)/2 · σ (docs/hair.md)
    thin = load_scene(repo_root / "scenes/hair/strands_splat.xml", strands=curtain_file, res=48,
                      points=12, aovs="true")
    alpha = np.asarray(mi.render(thin, spp=8))[..., 3]
    r_eq = np.sqrt(2 * np.pi) / 2 * 1e-4
    curves = write_curve_file(tmp_path / "thin.txt", resample_arclength(_curtain(), 12), r_eq)
    ref = np.asarray(mi.render(load_scene(repo_root / "scenes/hair/strands_path.xml",
                                          curves=curves, res=48, spp=16)))
    hair = 1.0 - ref.mean(axis=-1) / ref.mean(axis=-1).max()
    corr = np.corrcoef(blocks(alpha).ravel(), blocks(hair).ravel())[0, 1]
    assert corr > 0.85, corr                                            # measured 0.97
    assert 0.005 < alpha.mean() < 0.05


def test05_prepare_repairs_and_reports(tmp_path):
    """NaN points in a file are dropped and reported; strand_count densifies; k-NN is attached."""
    from physhead_mi.hair.prepare import StrandHairConfig, prepare_strands

    pts = _curtain(m=20, n=10)
    pts[3, 4] = np.nan
    write_strands(tmp_path / "nan.npz", Strands.from_dense(pts))
    out = prepare_strands(StrandHairConfig(str(tmp_path / "nan.npz"), strand_count=40,
                                           points_per_strand=6, knn=3))
    assert out.report.nonfinite_points == 1 and out.report.strands_out == 20
    assert out.dense.shape == (40, 6, 3) and np.isfinite(out.dense).all()
    assert out.notes == ["densified 20 → 40 strands in root space"]
    assert out.strands.neighbours.shape == (40, 3)
    # strand 3 lost its 5th point: the polyline joins points 4 and 6 (arc length shrinks a little)
    np.testing.assert_allclose(out.dense[3, 0], pts[3, 0], atol=1e-7)
    np.testing.assert_allclose(out.dense[3, -1], pts[3, -1], atol=1e-7)


def test06_file_colours_reach_the_gaussians(tmp_path):
    """Per-point colours in the file → per-segment SH DC (mean of the two resampled end points)."""
    import mitsuba as mi

    pts = _curtain(m=8, n=10)
    t = np.linspace(0, 1, 10)
    colors = np.zeros((8, 10, 3), np.float32)
    colors[..., 0] = np.linspace(0.1, 0.8, 8)[:, None]                # red varies per strand
    colors[..., 1] = 0.2
    colors[..., 2] = 0.6 * t[None]                                     # blue along each strand
    write_strands(tmp_path / "col.npz", Strands(pts.reshape(-1, 3), np.full(8, 10),
                                                 colors=colors.reshape(-1, 3)))
    shape = _load(tmp_path / "col.npz", points_per_strand=10, file_colors=True)
    rgb = 0.5 + SH_C0 * np.asarray(mi.traverse(shape)["sh_coeffs"]).reshape(8, 9, 3)
    np.testing.assert_allclose(rgb[..., 0], np.repeat(np.linspace(0.1, 0.8, 8)[:, None], 9, 1), atol=1e-5)
    np.testing.assert_allclose(rgb[..., 1], 0.2, atol=1e-5)
    # blue is linear in the point index, the strands are not uniform in arc length: compare with
    # the colours resampled at the same arc lengths, averaged per segment
    s = Strands(pts.reshape(-1, 3), np.full(8, 10), colors=colors.reshape(-1, 3)).resampled(10)
    c = s.colors.reshape(8, 10, 3)
    np.testing.assert_allclose(rgb[..., 2], 0.5 * (c[:, 1:, 2] + c[:, :-1, 2]), atol=1e-5)
    assert np.ptp(rgb[..., 2]) > 0.4                                   # the gradient survived
    plain = _load(tmp_path / "col.npz", points_per_strand=10)          # default: the base colour
    rgb = 0.5 + SH_C0 * np.asarray(mi.traverse(plain)["sh_coeffs"]).reshape(-1, 3)
    np.testing.assert_allclose(rgb, np.tile([0.08, 0.05, 0.03], (72, 1)), atol=1e-6)
    dense = _load(tmp_path / "col.npz", points_per_strand=10, file_colors=True, strand_count=20)
    red = (0.5 + SH_C0 * np.asarray(mi.traverse(dense)["sh_coeffs"]).reshape(20, 9, 3))[..., 0]
    # new strands take the colours of the input strand nearest their root
    assert np.all(np.min(np.abs(red[:, :1] - np.linspace(0.1, 0.8, 8)[None]), axis=1) < 1e-5)


def test07_curve_radius_per_strand_and_ragged(tmp_path):
    parts = [np.zeros((2, 3)), np.ones((3, 3)), np.full((4, 3), 2.0)]
    path = write_curve_file(tmp_path / "r.txt", Strands.from_list(parts), [1e-4, 2e-4, 3e-4])
    _, r = read_curve_file(path)
    assert [list(x) for x in r] == [[1e-4] * 2, [2e-4] * 3, [3e-4] * 4]
    with pytest.raises(ValueError, match="radius has 2 values; give one, one per strand"):
        write_curve_file(tmp_path / "x.txt", Strands.from_list(parts), [1e-4, 2e-4])
    assert Strands.from_list(parts).to_list()[2].shape == (4, 3)


def test08_animation_frame_update_of_a_strand_shape(curtain_file):
    """update_strand_shape writes the packed Gaussians of moved strands into <id>.data."""
    import mitsuba as mi

    from physhead_mi.gaussians.gaussian_set import to_ellipsoid_data
    from physhead_mi.gaussians.strands import (strand_ellipsoid_data, strand_gaussians,
                                               update_strand_shape)

    strands = resample_arclength(_curtain(), 12).astype(np.float32)       # what the shape holds
    packed = strand_ellipsoid_data(strands, 30, 12).numpy()
    np.testing.assert_allclose(packed, to_ellipsoid_data(strand_gaussians(strands)), atol=1e-7)
    scene = mi.load_dict({"type": "scene", "hair": _load(curtain_file, points_per_strand=12)})
    params = mi.traverse(scene)
    np.testing.assert_allclose(np.asarray(params["hair.data"]), packed, atol=1e-6)
    moved = strands + np.array([0.0, 0.0, 0.05], np.float32)
    moved[:, 1:, 0] += 0.01 * np.linspace(0, 1, 11, dtype=np.float32)   # and bent a little
    update_strand_shape(params, "hair", moved, 30, 12)
    data = np.asarray(mi.traverse(scene)["hair.data"]).reshape(-1, 10)
    ref_m, ref_s, _ = strand_geometry_numpy(moved)
    np.testing.assert_allclose(data[:, :3], ref_m, atol=1e-6)
    np.testing.assert_allclose(data[:, 3:6], ref_s, rtol=1e-5)
    with pytest.raises(KeyError, match="no parameter 'hare.data'"):
        update_strand_shape(params, "hare", moved, 30, 12)
    with pytest.raises(ValueError, match="holds 330 Gaussians, the strands give 300"):
        update_strand_shape(params, "hair", moved[:, :11], 30, 11)


def test09_reference_curves_are_the_shapes_geometry(tmp_path, curtain_file):
    """Chosen (strand_count < file) strands: the curve file's segment midpoints = Gaussian means."""
    import mitsuba as mi

    from physhead_mi.hair.prepare import StrandHairConfig, write_reference_curves

    T = mi.ScalarTransform4f().translate([0.0, 0.1, 0.0])
    shape = _load(curtain_file, strand_count=12, points_per_strand=9, seed=4, to_world=T)
    means = np.asarray(mi.traverse(shape)["data"]).reshape(-1, 10)[:, :3]
    cfg = StrandHairConfig(str(curtain_file), strand_count=12, points_per_strand=9, seed=4)
    path = write_reference_curves(cfg, tmp_path / "ref.txt", to_world=np.array(T.matrix))
    pts, r = read_curve_file(path)
    pts = np.stack(pts)
    assert pts.shape == (12, 9, 3)
    np.testing.assert_allclose((0.5 * (pts[:, 1:] + pts[:, :-1])).reshape(-1, 3), means, atol=1e-6)
    np.testing.assert_allclose(np.concatenate(r), np.sqrt(2 * np.pi) / 2 * 1e-4, rtol=1e-6)
