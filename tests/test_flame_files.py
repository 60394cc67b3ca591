"""FLAME model files: the official pickle layout (chumpy emulated), refused malicious pickles,
.npz round trips, errors that name what is wrong, UVs from a template OBJ, landmarks."""

import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp

from physhead_mi.flame import (FlameModelError, FlameParams, UnsafePickleError, flame_vertices_numpy,
                               load_flame, save_flame_npz, write_template_obj)
from physhead_mi.flame import procedural
from physhead_mi.flame.safe_pickle import load_object_npy, load_pickle


@pytest.fixture(scope="module")
def bundled():
    return load_flame()


class _FakeChumpy:
    """Puts modules ``chumpy`` / ``chumpy.ch`` with a ``Ch`` class into sys.modules while pickling.

    ``Ch`` pickles like chumpy's: protocol 2 NEWOBJ + a state dict (``x`` and bookkeeping).
    The modules are removed again before loading, so the loader cannot rely on them.
    """

    def __enter__(self):
        ch = types.ModuleType("chumpy.ch")

        class Ch:
            def __init__(self, x):
                self.x = np.asarray(x, dtype=np.float64)

            def __getstate__(self):
                return {"x": self.x, "_dirty_vars": {"x"}, "_itr": None, "_depends_on_deps": {},
                        "_make_dense": False, "_make_sparse": False}

        Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
        ch.Ch = Ch
        self.Ch = Ch
        pkg = types.ModuleType("chumpy")
        pkg.ch = ch
        sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, ch
        return self

    def __exit__(self, *exc):
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def _official_dict(Ch):
    """The bundled head in the layout of FLAME 2020's generic_model.pkl."""
    b = procedural.bundled_arrays()
    kt = np.array(b["kintree_table"], dtype=np.int64)
    kt[0, 0] = 4294967295                                  # how the official file stores "no parent"
    return {
        "v_template": np.array(b["v_template"]), "f": np.array(b["f"], dtype=np.uint32),
        "shapedirs": Ch(b["shapedirs"]), "posedirs": np.array(b["posedirs"]),
        "J_regressor": sp.csc_matrix(b["J_regressor"]), "weights": Ch(b["weights"]),
        "kintree_table": kt, "J": Ch(np.array(b["J_regressor"]) @ b["v_template"]),
        "bs_style": "lbs", "bs_type": "lrotmin",
    }


def test01_official_pickle_layout_loads(tmp_path, bundled):
    path = tmp_path / "generic_model.pkl"
    with _FakeChumpy() as fake:
        path.write_bytes(pickle.dumps(_official_dict(fake.Ch), protocol=2))
    assert "chumpy" not in sys.modules
    assert b"chumpy.ch" in path.read_bytes() and b"scipy.sparse" in path.read_bytes()
    m = load_flame(path, n_shape=50, n_expr=20)
    assert "chumpy" not in sys.modules                      # the loader imported nothing
    assert m.n_shape == 50 and m.n_expr == 20 and m.shapedirs.shape == (bundled.n_vertices, 3, 70)
    np.testing.assert_array_equal(m.shapedirs[:, :, :50], bundled.shapedirs[:, :, :50])
    np.testing.assert_array_equal(m.shapedirs[:, :, 50:], bundled.shapedirs[:, :, 300:320])
    np.testing.assert_array_equal(m.posedirs, bundled.posedirs)
    np.testing.assert_array_equal(m.J_regressor, bundled.J_regressor)
    assert m.kintree_table[0].tolist() == [-1, 0, 1, 1, 1]
    p = FlameParams(shape=np.ones(50) * 0.3, expr=np.ones(20) * 0.5, jaw_pose=[0.2, 0, 0])
    full = FlameParams(shape=np.r_[np.ones(50) * 0.3], expr=np.r_[np.ones(20) * 0.5], jaw_pose=[0.2, 0, 0])
    np.testing.assert_allclose(flame_vertices_numpy(m, p), flame_vertices_numpy(bundled, full), atol=1e-14)
    # official files carry no masks: geometric estimates, eyeballs from the eye joints' weights
    assert m.scalp_mask.sum() > 100 and m.regions["face"].sum() > 100
    np.testing.assert_array_equal(m.regions["eye_left"], bundled.regions["eye_left"])
    np.testing.assert_array_equal(m.regions["eye_right"], bundled.regions["eye_right"])
    assert not np.any(m.regions["face"] & m.regions["eye_left"])
    overlap = (m.scalp_mask & bundled.scalp_mask).sum() / bundled.scalp_mask.sum()
    assert overlap > 0.6                                     # a fair guess of the true scalp


def test02_too_many_components_named(tmp_path):
    path = tmp_path / "m.pkl"
    with _FakeChumpy() as fake:
        path.write_bytes(pickle.dumps(_official_dict(fake.Ch), protocol=2))
    with pytest.raises(FlameModelError, match="n_expr=101 but the file has 100 expression"):
        load_flame(path, n_expr=101)


class _Evil:
    """Pickles to ``os.system(cmd)``: what a malicious model file would contain."""

    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


class _EvalEvil:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test03_malicious_pickle_is_refused_without_side_effect(tmp_path, protocol):
    marker = tmp_path / "pwned"
    payload = {"v_template": np.zeros((3, 3)), "shapedirs": _Evil(f"touch {marker}")}
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps(payload, protocol=protocol))
    with pytest.raises(UnsafePickleError, match=r"refusing to load global '(posix|os)\.system'"):
        load_flame(path)
    assert not marker.exists()                              # os.system was never called
    with pytest.raises(UnsafePickleError, match=r"(__builtin__|builtins)\.eval"):
        load_pickle(pickle.dumps([_EvalEvil()], protocol=protocol))


def test04_reconstructor_cannot_build_other_classes():
    """copy_reg._reconstructor is allowed, but only for placeholders: not for arbitrary types."""
    evil = b"ccopy_reg\n_reconstructor\n(c__builtin__\nobject\nc__builtin__\nobject\nNtR."
    with pytest.raises(UnsafePickleError, match="_reconstructor called with"):
        load_pickle(evil)


def test05_missing_keys_and_wrong_shapes_are_named(tmp_path, bundled):
    good = {k: np.array(v) for k, v in procedural.bundled_arrays().items()
            if k in ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")}
    good["shapedirs"] = good["shapedirs"][:, :, :10]         # small files: the test writes seven
    cases = [
        ({k: v for k, v in good.items() if k != "posedirs"}, "missing key\\(s\\) 'posedirs'"),
        (dict(good, weights=good["weights"][:, :4]), r"key 'weights' has shape \(5460, 4\), expected \(5460, 5\)"),
        (dict(good, shapedirs=good["shapedirs"][:-1]), r"key 'shapedirs' has shape \(5459, 3, 10\)"),
        (dict(good, J_regressor=good["J_regressor"].T), r"key 'J_regressor' has shape \(5460, 5\)"),
        (dict(good, f=good["f"] + 10), "key 'f' indexes vertices outside"),
        (dict(good, v_template=np.where(np.arange(5460)[:, None] == 7, np.nan, good["v_template"])),
         "key 'v_template' contains NaN"),
        (dict(good, weights=good["weights"] * 2), "rows must sum to 1"),
    ]
    assert good["v_template"].shape[0] == 5460
    for i, (d, msg) in enumerate(cases):
        path = tmp_path / f"bad{i}.npz"
        np.savez(path, **d)
        with pytest.raises(FlameModelError, match=msg) as e:
            load_flame(path)
        assert str(path) in str(e.value)


def test06_npz_round_trip(tmp_path, bundled):
    small = load_flame(n_shape=20, n_expr=10)
    save_flame_npz(tmp_path / "m.npz", small)
    m = load_flame(tmp_path / "m.npz")
    assert (m.n_shape, m.n_expr) == (20, 10)
    for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "f", "uv", "f_uv"):
        np.testing.assert_array_equal(getattr(m, k), getattr(small, k))
    assert sorted(m.regions) == sorted(small.regions) and m.expr_names == small.expr_names
    m5 = load_flame(tmp_path / "m.npz", n_shape=5, n_expr=3)
    np.testing.assert_array_equal(m5.shapedirs[:, :, 5:], small.shapedirs[:, :, 20:23])


def test07_uv_from_template_obj(tmp_path, bundled):
    obj = tmp_path / "head_template.obj"
    write_template_obj(obj, bundled)
    m = load_flame(n_shape=2, n_expr=2, uv_obj=obj)
    # the UV of every face corner is the one written (seams included)
    np.testing.assert_allclose(m.uv[m.f_uv], bundled.uv[bundled.f_uv], atol=1e-8)
    bad = tmp_path / "other.obj"
    write_template_obj(bad, bundled, vertices=bundled.v_template + 0.01)
    with pytest.raises(FlameModelError, match="are not the model's"):
        load_flame(n_shape=2, n_expr=2, uv_obj=bad)


def test08_landmark_embedding_npy_is_read_safely(tmp_path, bundled):
    emb = {"lmk_face_idx": np.array([0, 10, 99]), "lmk_b_coords": np.full((3, 3), 1 / 3)}
    path = tmp_path / "landmark_embedding.npy"
    np.save(path, np.array(emb, dtype=object), allow_pickle=True)
    assert load_object_npy(path)["lmk_face_idx"].tolist() == [0, 10, 99]
    m = load_flame(n_shape=1, n_expr=1, landmarks=path)
    assert m.landmarks.faces_idx.tolist() == [0, 10, 99] and m.landmarks.bary.shape == (3, 3)
    evil = tmp_path / "evil.npy"
    np.save(evil, np.array([_Evil(f"touch {tmp_path / 'pwned'}")], dtype=object), allow_pickle=True)
    with pytest.raises(UnsafePickleError):
        load_object_npy(evil)
    assert not (tmp_path / "pwned").exists()
