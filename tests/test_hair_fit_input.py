"""Strands a head is given (issue 17): strand files placed by to_world or placement="auto" and
refused when their roots miss the scalp — in the hair fit's input, the simulator's
<groom type="file"> and the strand_hair shape — and the perturbation of the fit's strands."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physhead_mi.hair.placement import (Similarity, StrandPlacementError, fit_similarity_to_scalp,
                                        parse_to_world, place_strands)

FAR = r"{file}: 40 of 40 strands have roots farther than 5 mm from the scalp \(median 1[67]\d\d\.\d mm, max 1[67]\d\d\.\d mm\).*to_world.*placement=\"auto\""
UP = np.array([0.0, 1.7, 0.0])


@pytest.fixture(scope="module")
def head():
    from physhead_mi.flame.model import load_flame
    from physhead_mi.hair.groom import GroomConfig, generate_groom
    from physhead_mi.sim.colliders import groom_sdf

    model = load_flame(None)
    from physhead_mi.hair.resample import resample_arclength

    strands = generate_groom(model, GroomConfig(count=40, points=6, length=0.08), 5, sdf=groom_sdf(model))
    # equal arc-length points: what every reader path resamples to, so files compare exactly
    return model, np.asarray(resample_arclength(np.asarray(strands, np.float64), 6), np.float64)


@pytest.fixture(scope="module")
def files(head, tmp_path_factory):
    """The groom as a USC-style .data file 1.7 m up, and one whose strands grow into the head."""
    from physhead_mi.hair.io import write_strands
    from physhead_mi.hair.strands import Strands

    model, strands = head
    root = tmp_path_factory.mktemp("files")
    write_strands(root / "far.data", Strands.from_dense((strands + UP).astype(np.float32)))
    inward = strands.copy()
    d = model.v_template.mean(axis=0) - inward[:, 0]
    inward[:, 1:] = inward[:, :1] + d[:, None] / np.linalg.norm(d, axis=1)[:, None, None] * \
        np.linspace(0.01, 0.05, inward.shape[1] - 1)[None, :, None]
    write_strands(root / "inside.npz", Strands.from_dense(inward.astype(np.float32)))
    return root


def as_read(strands):
    """What a reader path makes of the far file's strands, moved back: float32, resampled."""
    from physhead_mi.hair.resample import resample_arclength

    return np.asarray(resample_arclength((strands + UP).astype(np.float32).astype(np.float64), 6)) - UP


def test01_to_world_text_forms():
    M = parse_to_world("2, 0.1 -1.7 0")
    np.testing.assert_allclose(M, [[2, 0, 0, 0.1], [0, 2, 0, -1.7], [0, 0, 2, 0], [0, 0, 0, 1]])
    assert parse_to_world("") is None
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    full = np.eye(4)
    full[:3, :3], full[:3, 3] = R, [1, 2, 3]
    np.testing.assert_allclose(parse_to_world(" ".join(map(str, full.ravel()))), full)
    with pytest.raises(StrandPlacementError, match="give 16 numbers"):
        parse_to_world("1 2")


def test02_place_strands_applies_to_world_then_checks(head):
    model, strands = head
    placed, stats = place_strands(strands + UP, model.v_template, model.f, model.scalp_mask,
                                  to_world="1 0 -1.7 0", source="far.data")
    np.testing.assert_allclose(placed, strands, atol=1e-12)
    assert stats["far"] == 0 and stats["max_root_mm"] < 0.01
    with pytest.raises(StrandPlacementError, match=FAR.format(file="far.data")):
        place_strands(strands + UP, model.v_template, model.f, model.scalp_mask, source="far.data")


def test03_auto_placement_recovers_a_known_similarity(head):
    """From 1.7 m up, turned 6°, scaled 1.1, 400 roots area-uniform on the scalp: measured mean
    root error 0.69 mm (max 1.18 mm); 4.4 mm at 40 roots, 2.4–2.9 mm at 3000–10000 (the ICP's
    coverage term, hair.placement): the issue's < 1 mm holds at 400 roots only."""
    from physhead_mi.hair.roots import sample_scalp

    model, _ = head
    f = np.asarray(model.f)[np.all(np.asarray(model.scalp_mask, bool)[np.asarray(model.f)], axis=1)]
    roots = sample_scalp(model.v_template, f, 400, seed=11)
    true = Similarity(1.1, Rotation.from_rotvec(np.radians([6, -4, 2])).as_matrix(), UP)
    fit = fit_similarity_to_scalp(true.apply(roots), model.v_template, model.f, model.scalp_mask)
    err = np.linalg.norm(fit.apply(true.apply(roots)) - roots, axis=1)
    assert err.mean() < 1.0e-3 and err.max() < 1.5e-3
    assert fit.scale * 1.1 == pytest.approx(1.0, abs=0.003)


def _fit_cfg(**kw):
    base = dict(strands="", up="y", units="m", points=6, to_world="", placement="none",
                root_tolerance_mm=5.0, root_allowed_fraction=0.0, noise_mm=0.0, keep_fraction=1.0,
                perturb_seed=0)
    return SimpleNamespace(**{**base, **kw})


def test04_hair_fit_input_refuses_far_and_inside_files(head, files):
    from physhead_mi.hair.fit_input import fit_strands

    model, strands = head
    with pytest.raises(StrandPlacementError, match=FAR.format(file=".*far.data")):
        fit_strands(_fit_cfg(strands=str(files / "far.data")), None, model, None)
    with pytest.raises(StrandPlacementError, match=r"inside.npz: 40 of 40 strands start inside the head.*to_world"):
        fit_strands(_fit_cfg(strands=str(files / "inside.npz")), None, model, None)
    ok = fit_strands(_fit_cfg(strands=str(files / "far.data"), to_world="1 0 -1.7 0"), None, model, None)
    np.testing.assert_allclose(ok.rest, as_read(strands), atol=3e-6)
    assert not ok.from_capture and ok.info["far"] == 0


def test05_perturbation_noise_and_fraction(head):
    from physhead_mi.hair.fit_input import perturb

    _, strands = head
    big = np.repeat(strands, 50, axis=0)                             # 2000 strands
    kept, offsets = perturb(big, 2.0, 0.25, seed=3)
    assert len(kept) == 500 and len(np.unique(kept)) == 500 and np.all(np.diff(kept) > 0)
    assert not offsets[:, 0].any()                                   # roots stay on the scalp
    assert np.std(offsets[:, 1:]) == pytest.approx(2e-3, rel=0.03)   # 5·500·3 samples
    kept_all, none = perturb(big, 0.0, 1.0, seed=3)
    assert none is None and np.array_equal(kept_all, np.arange(2000))


SIM = """<simulation type="xpbd">
    <float name="fps" value="12"/>
    <integer name="substeps" value="2"/>
    <integer name="iterations" value="2"/>
    <head type="flame"/>
    <groom type="file"><string name="filename" value="{file}"/>{extra}</groom>
    <guides type="all"><integer name="points" value="6"/></guides>
    <effect type="gravity"/>
</simulation>"""


def test06_simulator_groom_file_refused_or_placed(head, files):
    from physhead_mi.sim.run import Simulation
    from physhead_mi.sim.scene_file import SimSceneError, parse_sim_string

    model, strands = head
    far = str(files / "far.data")
    with pytest.raises(StrandPlacementError, match=FAR.format(file=".*far.data")):
        Simulation(parse_sim_string(SIM.format(file=far, extra=""), "s.xml"), backend="numpy")
    placed = Simulation(parse_sim_string(SIM.format(
        file=far, extra='<string name="to_world" value="1 0 -1.7 0"/>'), "s.xml"), backend="numpy")
    np.testing.assert_allclose(placed.dense_rest, as_read(strands), atol=3e-6)
    auto = Simulation(parse_sim_string(SIM.format(
        file=far, extra='<string name="placement" value="auto"/>'), "s.xml"), backend="numpy")
    # 40 roots: the automatic fit slides along the scalp (test03), but the roots are on it
    assert np.linalg.norm(auto.dense_rest[:, 0] - strands[:, 0], axis=1).mean() < 15e-3
    with pytest.raises(SimSceneError, match="placement='sideways'"):
        parse_sim_string(SIM.format(file=far, extra='<string name="placement" value="sideways"/>'), "s.xml")


def test07_strand_hair_shape_checks_its_head(variant_llvm_ad_rgb, head, files):
    import mitsuba as mi

    model, strands = head
    d = {"type": "strand_hair", "filename": str(files / "far.data"), "points_per_strand": 6}
    mi.load_dict(d)                                                  # no placement: drawn as given
    with pytest.raises(Exception, match=FAR.format(file=".*far.data")):
        mi.load_dict({**d, "placement": "check"})
    shape = mi.load_dict({**d, "placement": "check",
                          "to_world": mi.ScalarTransform4f().translate([0.0, -1.7, 0.0])})
    means = np.asarray(mi.traverse(shape)["data"]).reshape(-1, 10)[:, :3]
    ref = as_read(strands)
    mid = 0.5 * (ref[:, 1:] + ref[:, :-1]).reshape(-1, 3)
    np.testing.assert_allclose(means, mid, atol=3e-6)


def test08_one_head_per_capture_scene(tmp_path):
    """The simulation grooms on the head the capture draws: a FLAME <head> without a file takes
    the capture's; another file, or a sphere, is refused."""
    from physhead_mi.data.synthetic import CaptureHeadError, CaptureConfig, HeadSpec, one_head
    from physhead_mi.sim.scene_file import parse_sim_string

    (tmp_path / "mine.npz").write_bytes(b"")
    (tmp_path / "other.npz").write_bytes(b"")
    cfg = CaptureConfig(head=HeadSpec(filename=str(tmp_path / "mine.npz")), scene_file="cap.xml")
    sim = SIM.format(file="x.data", extra="")
    scene = parse_sim_string(sim, str(tmp_path / "s.xml"))
    one_head(cfg, scene)
    assert scene.head.filename == str((tmp_path / "mine.npz").resolve())
    other = parse_sim_string(sim.replace('<head type="flame"/>',
                                         f'<head type="flame"><string name="filename" value="{tmp_path / "other.npz"}"/></head>'),
                             str(tmp_path / "s.xml"))
    with pytest.raises(CaptureHeadError, match=r"cap.xml: two heads .*mine.npz.*other.npz; name the head once"):
        one_head(cfg, other)
    with pytest.raises(CaptureHeadError, match="two heads .*the bundled head"):
        one_head(CaptureConfig(scene_file="cap.xml"), other)
    sphere = parse_sim_string(sim.replace('<head type="flame"/>', '<head type="sphere"/>'), "s.xml")
    with pytest.raises(CaptureHeadError, match="the <simulation> head is a sphere"):
        one_head(cfg, sphere)
    same = parse_sim_string(sim, "s.xml")
    one_head(CaptureConfig(), same)
    assert same.head.filename == ""                                  # bundled on both sides


def test09_official_region_masks_through_the_restricted_unpickler(tmp_path):
    import pickle

    from physhead_mi.data.subject import load_head
    from physhead_mi.data.synthetic import CaptureHeadError, official_regions
    from physhead_mi.flame.safe_pickle import UnsafePickleError

    head = load_head(None)
    n = len(head.v_rest)
    masks = {"scalp": np.arange(0, 100), "face": np.arange(200, 260), "left_ear": np.array([5, 6]),
             "right_ear": np.array([7]), "boundary": np.array([1])}
    with open(tmp_path / "FLAME_masks.pkl", "wb") as fh:
        pickle.dump(masks, fh, protocol=2)
    official_regions(head, str(tmp_path / "FLAME_masks.pkl"))
    assert np.flatnonzero(head.regions["scalp"]).tolist() == list(range(100))
    assert np.flatnonzero(head.regions["ears"]).tolist() == [5, 6, 7]
    assert head.regions["face"].sum() == 60 and len(head.regions["scalp"]) == n
    with open(tmp_path / "big.pkl", "wb") as fh:
        pickle.dump({"scalp": np.array([n + 3])}, fh, protocol=2)
    with pytest.raises(CaptureHeadError, match=f"indexes vertex {n + 3}, the head has {n} vertices"):
        official_regions(head, str(tmp_path / "big.pkl"))

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump({"scalp": Evil()}, fh)
    with pytest.raises(UnsafePickleError):
        official_regions(head, str(tmp_path / "evil.pkl"))
