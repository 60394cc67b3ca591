"""Hostile inputs against every reader and command (issue 21): a clear, named error within a time
and memory budget — or acceptance where accepting is right.

Each case runs in a child process, forked from a small server that has already imported the
readers (so a case costs milliseconds, not an interpreter start): the child reports its wall time
and its peak resident memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, which includes the
~100–250 MB of imported modules). Budgets: :data:`TIME_BUDGET_S` seconds and
:data:`MEMORY_BUDGET_MB` MB per case (:data:`CLI_MEMORY_BUDGET_MB` for the cases that start the
renderer through the CLI); generous for a loaded 2-core machine, far below what the unbounded
readers took (17 GB for a 224-byte ``.hair`` file, > 2.2 GB and 60 s for a 426-byte pickle).
The reader cases also run under ``RLIMIT_AS`` = :data:`ADDRESS_LIMIT_GB` GB so that a regression
fails with ``MemoryError`` instead of taking the machine.

The files are made in the test (never counted in the budget); the child only reads them.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TIME_BUDGET_S = 10.0
MEMORY_BUDGET_MB = 300
CLI_MEMORY_BUDGET_MB = 600
ADDRESS_LIMIT_GB = 6


# ---------------------------------------------------------------------------------------------
# the budget server (runs in its own interpreter; see _serve)

def _run_case(name: str, folder: Path) -> dict:
    kind, fn = CASES[name]
    t0 = time.perf_counter()
    out = {"error": None, "mro": [], "message": "", "value": None}
    try:
        out["value"] = fn(folder)
    except BaseException as e:  # noqa: BLE001 - reported to the test
        out.update(error=type(e).__name__, mro=[c.__name__ for c in type(e).__mro__],
                   message=str(e)[:3000])
    import resource

    out["seconds"] = time.perf_counter() - t0
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _serve() -> None:
    """Read ``{"case", "dir"}`` lines; fork a child per case; print its result as one JSON line."""
    import resource

    import physhead_mi.cli  # noqa: F401  - imported once, before forking
    import physhead_mi.data.dataset  # noqa: F401
    import physhead_mi.flame.model  # noqa: F401
    import physhead_mi.gaussians.ply  # noqa: F401
    import physhead_mi.hair.io  # noqa: F401

    for line in sys.stdin:
        req = json.loads(line)
        result_file = Path(req["dir"]) / "_result.json"
        pid = os.fork()
        if pid == 0:
            try:
                signal.alarm(int(3 * TIME_BUDGET_S))
                if CASES[req["case"]][0] != "cli":
                    limit = ADDRESS_LIMIT_GB << 30
                    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
                result = _run_case(req["case"], Path(req["dir"]))
                result_file.write_text(json.dumps(result, default=str))
            finally:
                os._exit(0)
        _, status = os.waitpid(pid, 0)
        if result_file.is_file():
            result = json.loads(result_file.read_text())
        else:
            result = {"error": "KILLED", "mro": [], "message": f"wait status {status}",
                      "seconds": 3 * TIME_BUDGET_S, "peak_mb": 0}
        print(json.dumps(result), flush=True)


@pytest.fixture(scope="module")
def budget():
    env = dict(os.environ)
    env.pop("PHYSHEAD_VARIANT", None)
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            "import test_hostile_inputs as t; t._serve()")
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)

    def run(case: str, folder: Path) -> dict:
        proc.stdin.write(json.dumps({"case": case, "dir": str(folder)}) + "\n")
        proc.stdin.flush()
        line = proc.stdout.readline()
        assert line, "the budget server died"
        r = json.loads(line)
        measured.append((case, r["seconds"], r["peak_mb"]))
        limit = CLI_MEMORY_BUDGET_MB if CASES[case][0] == "cli" else MEMORY_BUDGET_MB
        assert r["error"] != "KILLED", r
        assert r["seconds"] < TIME_BUDGET_S, f"{case}: {r['seconds']:.1f} s > {TIME_BUDGET_S} s budget"
        assert r["peak_mb"] < limit, f"{case}: peak RSS {r['peak_mb']:.0f} MB > {limit} MB budget"
        return r

    measured: list = []
    yield run
    proc.stdin.close()
    proc.wait(timeout=30)
    for name, sec, mb in measured:   # shown with pytest -s
        print(f"budget  {name:48s} {sec:6.3f} s  {mb:6.0f} MB")


def refused(r: dict, error: str, match: str) -> None:
    """The case raised ``error`` (its class or a base), a PhysheadError, with ``match`` in it."""
    import re

    assert r["error"] is not None, f"accepted, expected {error}: {r}"
    assert error in r["mro"], r
    assert "PhysheadError" in r["mro"], f"{r['error']} is not a PhysheadError: {r['mro']}"
    assert re.search(match, r["message"]), f"{match!r} not in {r['message']!r}"


# ---------------------------------------------------------------------------------------------
# the cases: name -> (kind, function run in the child on the folder the test prepared)

def _read_strands(name):
    def f(d):
        from physhead_mi.hair.io import read_strands

        s = read_strands(d / name)
        return [len(s), int(s.counts.sum())]
    return f


def _read_gaussians(d):
    from physhead_mi.gaussians.ply import read_gaussians_ply

    return read_gaussians_ply(d / "g.ply").count


def _load_flame(name):
    def f(d):
        from physhead_mi.flame.model import load_flame

        load_flame(d / name)
    return f


def _load_pickle(d):
    from physhead_mi.flame.safe_pickle import load_pickle

    obj = load_pickle(d / "p.pkl")
    depth = 0          # the shared-reference case: still one object per level, shared
    while isinstance(obj, list) and len(obj) == 2:
        assert obj[0] is obj[1]
        obj, depth = obj[0], depth + 1
    return depth


def _read_capture(allow_outside=False):
    def f(d):
        from physhead_mi.data.dataset import read_capture

        cap = read_capture(d / "cap", check_files=False, allow_outside=allow_outside)
        return len(cap.frames())
    return f


def _cli(*argv):
    def f(d):
        import contextlib
        import io

        from physhead_mi.cli import main

        out = str(d / "out.exr") if argv[0] == "render" else str(d / "out")
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            rc = main([*argv, "--out", out])
        return {"rc": rc, "stderr": err.getvalue()}
    return f


def _load_landmarks(d):
    from physhead_mi.flame.model import load_landmark_embedding

    load_landmark_embedding(d / "lmk.npy", n_faces=10)


def _flame_params(d):
    from physhead_mi.flame.params import FlameParams

    FlameParams(shape=np.array([1e30]))


CASES = {
    # PLY (the one reader under both formats)
    "ply_1e12_vertices": ("reader", _read_gaussians),
    "ply_negative_count": ("reader", _read_strands("s.ply")),
    "ply_duplicate_property": ("reader", _read_gaussians),
    "ply_big_endian_header_over_little_endian_data": ("reader", _read_gaussians),
    "ply_log_scale_1000": ("reader", _read_gaussians),
    "ply_no_end_header": ("reader", _read_gaussians),
    "ply_ascii_1e12_vertices": ("reader", _read_strands("s.ply")),
    # strand files
    "hair_2e31_strands_no_segments": ("reader", _read_strands("s.hair")),
    "hair_2e31_strands_segments": ("reader", _read_strands("s.hair")),
    "usc_2e31_strands": ("reader", _read_strands("s.data")),
    "npz_unused_400mb_member": ("reader", _read_strands("s.npz")),
    "npz_member_header_1e12": ("reader", _read_strands("s.npz")),
    "npz_truncated": ("reader", _read_strands("s.npz")),
    "npz_float_neighbours": ("reader", _read_strands("s.npz")),
    "npy_header_1e12": ("reader", _read_strands("s.npy")),
    # FLAME files
    "pickle_shared_references_40_levels": ("reader", _load_pickle),
    "pickle_shared_references_as_model": ("reader", _load_flame("p.pkl")),
    "pickle_self_referential_list": ("reader", _load_pickle),
    "pickle_reconstruct_1e12_shape": ("reader", _load_pickle),
    "pickle_array_state_1e12": ("reader", _load_pickle),
    "pickle_2e5_nodes": ("reader", _load_pickle),
    "pickle_sparse_J_regressor_2e6_squared": ("reader", _load_flame("m.pkl")),
    "flame_float_face_indices": ("reader", _load_flame("m.npz")),
    "flame_negative_skinning_weights": ("reader", _load_flame("m.npz")),
    "flame_npz_member_header_1e12": ("reader", _load_flame("m.npz")),
    "flame_params_shape_1e30": ("reader", _flame_params),
    "landmark_npy_header_1e12": ("reader", _load_landmarks),
    # captures
    "capture_path_with_dotdot": ("reader", _read_capture()),
    "capture_absolute_path": ("reader", _read_capture()),
    "capture_outside_paths_allowed_when_told": ("reader", _read_capture(allow_outside=True)),
    "capture_static_symlink_loop": ("reader", _read_capture()),
    "capture_broken_json": ("reader", _read_capture()),
    "capture_camera_angle_x_0": ("reader", _read_capture()),
    # commands (exit code 2, one line, before anything is rendered)
    "render_res_25000": ("cli", _cli("render", "scenes/basic/spheres.xml", "-D", "res=25000", "-D", "spp=1")),
    "render_res_100000": ("cli", _cli("render", "scenes/basic/spheres.xml", "-D", "res=100000")),
    "render_res_0": ("cli", _cli("render", "scenes/basic/spheres.xml", "-D", "res=0")),
    "render_spp_0": ("cli", _cli("render", "scenes/basic/spheres.xml", "-D", "spp=0")),
    "render_option_spp_0": ("cli", _cli("render", "scenes/basic/spheres.xml", "--spp", "0")),
    "render_flame_shape_1e30": ("cli", _cli("render", "scenes/flame/head.xml", "-D", "shape=1e30")),
    "capture_res_25000": ("cli", _cli("capture", "scenes/synthetic/default.xml", "-D", "res=25000")),
    "capture_option_res_100000": ("cli", _cli("capture", "scenes/synthetic/default.xml", "--res", "100000")),
}


# ---------------------------------------------------------------------------------------------
# file makers

def _ply(path: Path, names, rows, *, count=None, fmt="binary_little_endian", header_extra=""):
    rows = np.asarray(rows, "<f4").reshape(-1, len(names))
    head = (f"ply\nformat {fmt} 1.0\n{header_extra}element vertex {len(rows) if count is None else count}\n"
            + "".join(f"property float {n}\n" for n in names) + "end_header\n")
    path.write_bytes(head.encode() + rows.tobytes())


G_NAMES = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
           "rot_0", "rot_1", "rot_2", "rot_3"]
G_ROW = [0.1, 0.2, 0.3, 0.5, 0.5, 0.5, 0.0, -5.0, -5.0, -5.0, 1.0, 0.0, 0.0, 0.0]


def _hair_header(n_strands, n_points, flags, d_segments=0):
    return (b"HAIR" + struct.pack("<4I", n_strands, n_points, flags, d_segments)
            + struct.pack("<5f", 1e-4, 0, 1, 1, 1) + b"\0" * 88)


def _npy_header(shape, dtype="<f4") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _minimal_flame(**over) -> dict:
    V = 4
    d = dict(v_template=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.1,
             kintree_table=np.array([[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]]),
             shapedirs=np.zeros((V, 3, 2)), posedirs=np.zeros((V, 3, 36)),
             J_regressor=np.full((5, V), 0.25), weights=np.tile([1.0, 0, 0, 0, 0], (V, 1)),
             f=np.array([[0, 1, 2], [0, 2, 3]]))
    d.update(over)
    return d


class _Reduce:
    """Pickles as ``fn(*args)`` (+ BUILD ``state``): the shape of a crafted pickle."""

    def __init__(self, fn, args, state=None):
        self.fn, self.args, self.state = fn, args, state

    def __reduce__(self):
        return (self.fn, self.args) if self.state is None else (self.fn, self.args, self.state)


def _transforms(d: Path, frames, focal: bool = True):
    (d / "cap").mkdir(exist_ok=True)
    base = {"w": 16, "h": 16, "cx": 8.0, "cy": 8.0, **({"fl_x": 20.0, "fl_y": 20.0} if focal else {})}
    frames = [{"transform_matrix": np.eye(4).tolist(), "timestep_index": 0, "camera_index": i, **f}
              for i, f in enumerate(frames)]
    (d / "cap" / "transforms_train.json").write_text(json.dumps({**base, "frames": frames}))


def make(case: str, d: Path) -> None:
    """Write the hostile file(s) of ``case`` into ``d``."""
    if case == "ply_1e12_vertices":
        _ply(d / "g.ply", G_NAMES, [G_ROW], count=10**12)
    elif case == "ply_negative_count":
        (d / "s.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex -5\n"
                                  b"property float x\nproperty float y\nproperty float z\nend_header\n")
    elif case == "ply_duplicate_property":
        _ply(d / "g.ply", G_NAMES + ["x"], [G_ROW + [0.0]])
    elif case == "ply_big_endian_header_over_little_endian_data":
        _ply(d / "g.ply", G_NAMES, [G_ROW, G_ROW], fmt="binary_big_endian")
    elif case == "ply_log_scale_1000":
        _ply(d / "g.ply", G_NAMES, [G_ROW[:7] + [1000.0, -5, -5] + G_ROW[10:]])
    elif case == "ply_no_end_header":
        (d / "g.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n" + b"comment x\n" * 20000)
    elif case == "ply_ascii_1e12_vertices":
        (d / "s.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty "
                                  b"float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n")
    elif case == "hair_2e31_strands_no_segments":          # 224 bytes, as in the issue
        (d / "s.hair").write_bytes(_hair_header(2**31, 2**31, 0x2, d_segments=0) + b"\0" * 96)
    elif case == "hair_2e31_strands_segments":
        (d / "s.hair").write_bytes(_hair_header(2**31, 2**32 - 1, 0x3) + b"\0" * 96)
    elif case == "usc_2e31_strands":
        (d / "s.data").write_bytes(struct.pack("<i", 2**31 - 1) + b"\0" * 100)
    elif case == "npz_unused_400mb_member":
        with zipfile.ZipFile(d / "s.npz", "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
            with z.open("strands.npy", "w") as f:
                np.lib.format.write_array(f, np.zeros((5, 4, 3), np.float32))
            with z.open("unused.npy", "w", force_zip64=True) as f:
                f.write(_npy_header((100 * 2**20,)))
                chunk = bytes(16 << 20)
                for _ in range(25):
                    f.write(chunk)
    elif case == "npz_member_header_1e12":
        with zipfile.ZipFile(d / "s.npz", "w") as z:
            z.writestr("strands.npy", _npy_header((10**12, 1, 3)) + b"\0" * 48)
    elif case == "npz_truncated":
        np.savez(d / "full.npz", strands=np.zeros((10, 4, 3), np.float32))
        (d / "s.npz").write_bytes((d / "full.npz").read_bytes()[:300])
    elif case == "npz_float_neighbours":
        np.savez(d / "s.npz", strands=np.zeros((3, 4, 3), np.float32),
                 neighbours=np.array([[1.0], [2.5], [0.0]]))
    elif case == "npy_header_1e12":
        (d / "s.npy").write_bytes(_npy_header((10**12, 4, 3)) + b"\0" * 48)
    elif case.startswith("pickle_shared_references"):
        x: list = []
        for _ in range(40):
            x = [x, x]
        (d / "p.pkl").write_bytes(pickle.dumps(x, protocol=2))
        assert (d / "p.pkl").stat().st_size < 1000
    elif case == "pickle_self_referential_list":
        a: list = []
        a.append(a)
        (d / "p.pkl").write_bytes(pickle.dumps(a, protocol=2))
    elif case == "pickle_reconstruct_1e12_shape":
        from numpy._core.multiarray import _reconstruct

        (d / "p.pkl").write_bytes(pickle.dumps(_Reduce(_reconstruct, (np.ndarray, (10**12,), b"b")), 2))
    elif case == "pickle_array_state_1e12":
        from numpy._core.multiarray import _reconstruct

        state = (1, (10**12,), np.dtype("f8"), False, b"\0" * 8)
        (d / "p.pkl").write_bytes(pickle.dumps(_Reduce(_reconstruct, (np.ndarray, (0,), b"b"), state), 2))
    elif case == "pickle_2e5_nodes":
        (d / "p.pkl").write_bytes(pickle.dumps([[] for _ in range(200_000)], protocol=2))
    elif case == "pickle_sparse_J_regressor_2e6_squared":
        import scipy.sparse as sp

        m = _minimal_flame(J_regressor=sp.csc_matrix((2_000_000, 2_000_000)))
        (d / "m.pkl").write_bytes(pickle.dumps(m, protocol=2))
    elif case == "flame_float_face_indices":
        np.savez(d / "m.npz", **_minimal_flame(f=np.array([[0, 1, 2.5], [0, 2, 3]])))
    elif case == "flame_negative_skinning_weights":
        np.savez(d / "m.npz", **_minimal_flame(weights=np.tile([1.5, -0.5, 0, 0, 0], (4, 1))))
    elif case == "flame_npz_member_header_1e12":
        with zipfile.ZipFile(d / "m.npz", "w") as z:
            z.writestr("v_template.npy", _npy_header((10**12, 3), "<f8") + b"\0" * 96)
    elif case == "landmark_npy_header_1e12":
        (d / "lmk.npy").write_bytes(_npy_header((10**12, 3), "<f8") + b"\0" * 96)
    elif case == "capture_path_with_dotdot" or case == "capture_outside_paths_allowed_when_told":
        _transforms(d, [{"file_path": "../../etc/passwd"}])
    elif case == "capture_absolute_path":
        _transforms(d, [{"file_path": "/etc/passwd"}])
    elif case == "capture_static_symlink_loop":
        _transforms(d, [{"file_path": "images/0.png"}])
        os.symlink(".", d / "cap" / "static")
    elif case == "capture_broken_json":
        (d / "cap").mkdir()
        (d / "cap" / "transforms_train.json").write_text('{"frames": [')
    elif case == "capture_camera_angle_x_0":
        _transforms(d, [{"file_path": "images/0.png", "camera_angle_x": 0.0}], focal=False)
    elif case in CASES:
        pass    # a case that needs no file
    else:
        raise KeyError(case)


def case(name: str, d: Path, budget) -> dict:
    make(name, d)
    return budget(name, d)


# ---------------------------------------------------------------------------------------------
# PLY

def test01_ply_count_beyond_the_file_is_refused_before_allocating(tmp_path, budget):
    refused(case("ply_1e12_vertices", tmp_path, budget), "GaussianFileError",
            r"g\.ply: truncated: 1000000000000 Gaussians need")


def test02_ply_negative_count_and_duplicate_names(tmp_path, budget):
    refused(case("ply_negative_count", tmp_path, budget), "StrandFileError",
            r"s\.ply: header line 3: bad element line .*non-negative integer count")
    refused(case("ply_duplicate_property", tmp_path, budget), "GaussianFileError",
            r"property 'x' appears twice in element 'vertex'")


def test03_ply_byte_order_mismatch_is_named(tmp_path, budget):
    r = case("ply_big_endian_header_over_little_endian_data", tmp_path, budget)
    refused(r, "GaussianFileError", r"subnormal as binary_big_endian; read as binary_little_endian every value "
                                    r"would be sane")


def test04_ply_log_scale_1000_is_refused_not_inf(tmp_path, budget):
    refused(case("ply_log_scale_1000", tmp_path, budget), "GaussianFileError",
            r"'scale_0' is 1000 at vertex 0: a log standard deviation outside \[-30, 15\]")


def test05_ply_header_without_end_and_ascii_count(tmp_path, budget):
    refused(case("ply_no_end_header", tmp_path, budget), "GaussianFileError",
            r"not a PLY file .*within the first 64 KiB")
    refused(case("ply_ascii_1e12_vertices", tmp_path, budget), "StrandFileError",
            r"truncated: 1000000000000 vertices declared")


# ---------------------------------------------------------------------------------------------
# strand files

def test06_hair_header_claiming_2e31_strands(tmp_path, budget):
    r = case("hair_2e31_strands_no_segments", tmp_path, budget)
    assert (tmp_path / "s.hair").stat().st_size == 224
    refused(r, "StrandFileError", r"header declares 2147483648 strands .* impossible in a file of 224 bytes")
    refused(case("hair_2e31_strands_segments", tmp_path, budget), "StrandFileError",
            r"truncated: segments array of 2147483648 strands needs 4294967296 bytes")
    refused(case("usc_2e31_strands", tmp_path, budget), "StrandFileError",
            r"strand count 2147483647 is impossible for a file of 104 bytes")


def test07_npz_reads_only_the_members_it_needs(tmp_path, budget):
    """400 MB of zeros (0.4 MB on disk) in a member nobody asked for: accepted, never read."""
    r = case("npz_unused_400mb_member", tmp_path, budget)
    assert (tmp_path / "s.npz").stat().st_size < 4 << 20
    assert r["error"] is None, r
    assert r["value"] == [5, 20]
    assert r["peak_mb"] < MEMORY_BUDGET_MB


def test08_npz_and_npy_headers_checked_against_their_sizes(tmp_path, budget):
    refused(case("npz_member_header_1e12", tmp_path, budget), "StrandFileError",
            r"member 'strands': header declares shape \(1000000000000, 1, 3\)")
    refused(case("npy_header_1e12", tmp_path, budget), "StrandFileError",
            r"s\.npy: header declares shape \(1000000000000, 4, 3\)")
    refused(case("npz_truncated", tmp_path, budget), "StrandFileError", r"s\.npz: not a readable \.npz")


def test09_float_neighbour_indices_are_refused_not_truncated(tmp_path, budget):
    refused(case("npz_float_neighbours", tmp_path, budget), "StrandFileError",
            r"'neighbours' holds 2\.5 at \(1, 0\)")


# ---------------------------------------------------------------------------------------------
# FLAME files

def test10_pickle_shared_references_are_converted_once(tmp_path, budget):
    r = case("pickle_shared_references_40_levels", tmp_path, budget)
    assert r["error"] is None and r["value"] == 40, r          # 2⁴⁰ leaves if expanded
    refused(budget("pickle_shared_references_as_model", tmp_path), "FlameModelError",
            r"p\.pkl: expected a dict of arrays, found list")


def test11_pickle_cycles_node_count_and_array_sizes(tmp_path, budget):
    refused(case("pickle_self_referential_list", tmp_path, budget), "PickleFileError",
            r"\[0\] contains itself \(a reference cycle\)")
    refused(case("pickle_reconstruct_1e12_shape", tmp_path, budget), "PickleFileError",
            r"_reconstruct with shape \(1000000000000,\)")
    refused(case("pickle_array_state_1e12", tmp_path, budget), "PickleFileError",
            r"shape \(1000000000000,\) of float64 needs 8000000000000 bytes, the file holds 8")
    refused(case("pickle_2e5_nodes", tmp_path, budget), "PickleFileError",
            r"more than 100000 objects")


def test12_sparse_J_regressor_shape_checked_before_densifying(tmp_path, budget):
    refused(case("pickle_sparse_J_regressor_2e6_squared", tmp_path, budget), "FlameModelError",
            r"key 'J_regressor' has shape \(2000000, 2000000\), expected \(5, 4\)")


def test13_flame_indices_weights_and_member_sizes(tmp_path, budget):
    refused(case("flame_float_face_indices", tmp_path, budget), "FlameModelError",
            r"key 'f' holds index 2\.5 at \(0, 2\)")
    refused(case("flame_negative_skinning_weights", tmp_path, budget), "FlameModelError",
            r"vertex 0 has weight -0\.5 for joint 1; skinning weights must be >= 0")
    refused(case("flame_npz_member_header_1e12", tmp_path, budget), "FlameFileError",
            r"member 'v_template': header declares shape \(1000000000000, 3\)")
    refused(case("flame_params_shape_1e30", tmp_path, budget), "FlameParamsError",
            r"shape\[0\] = 1e\+30 is outside ±100")
    refused(case("landmark_npy_header_1e12", tmp_path, budget), "PickleFileError",
            r"lmk\.npy: header declares shape \(1000000000000, 3\)")


def _evil_pickles(marker: Path) -> dict[str, bytes]:
    """Twelve ways a pickle runs code; each would create ``marker``."""
    touch = f"touch {marker}"
    q = repr(touch)
    py = f"open({str(marker)!r}, 'w')"
    import subprocess as sp  # noqa: F401  - pickled by reference only

    return {
        "os.system protocol 0": pickle.dumps(_Reduce(os.system, (touch,)), 0),
        "os.system protocol 4": pickle.dumps(_Reduce(os.system, (touch,)), 4),
        "posix.system": f"cposix\nsystem\n(S{q}\ntR.".encode(),
        "builtins.eval": pickle.dumps(_Reduce(eval, (py,)), 2),
        "builtins.exec": pickle.dumps(_Reduce(exec, (py,)), 2),
        "builtins.open": pickle.dumps(_Reduce(open, (str(marker), "w")), 2),
        "builtins.getattr": f"cbuiltins\ngetattr\n(cos\n\nS'system'\ntR(S{q}\ntR.".encode(),
        "builtins.__import__": f"cbuiltins\n__import__\n(S'os'\ntR.".encode(),
        "subprocess.Popen": pickle.dumps(_Reduce(sp.Popen, (["touch", str(marker)],)), 2),
        "INST opcode": f"(S{q}\nios\nsystem\n.".encode(),
        "OBJ opcode": f"(cos\nsystem\nS{q}\no.".encode(),
        "copy_reg._reconstructor of Popen": (f"ccopy_reg\n_reconstructor\n(csubprocess\nPopen\n"
                                              f"c__builtin__\nobject\nNtR.").encode(),
    }


def test14_twelve_code_execution_pickles_are_refused_and_never_run(tmp_path):
    from physhead_mi.flame.model import load_flame
    from physhead_mi.flame.safe_pickle import UnsafePickleError

    marker = tmp_path / "pwned"
    evil = _evil_pickles(marker)
    assert len(evil) == 12
    for name, data in evil.items():
        path = tmp_path / "generic_model.pkl"
        path.write_bytes(data)
        with pytest.raises(UnsafePickleError, match=r"refusing to load global|_reconstructor called "
                                                    r"with") as e:
            load_flame(path)
        assert "generic_model.pkl" in str(e.value) or "_reconstructor" in str(e.value), name
        assert not marker.exists(), f"{name}: the payload ran"
    # the payloads are real: plain pickle would have run them (checked on the harmless one)
    pickle.loads(evil["builtins.open"])
    assert marker.exists()


# ---------------------------------------------------------------------------------------------
# captures

def test15_capture_paths_must_stay_inside_the_folder(tmp_path, budget):
    refused(case("capture_path_with_dotdot", tmp_path, budget), "CaptureError",
            r"'file_path' = '\.\./\.\./etc/passwd' leaves the capture folder")
    refused(case("capture_absolute_path", _fresh(tmp_path, "abs"), budget), "CaptureError",
            r"'/etc/passwd' leaves the capture folder")
    r = case("capture_outside_paths_allowed_when_told", _fresh(tmp_path, "allowed"), budget)
    assert r["error"] is None and r["value"] == 1, r


def _fresh(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    d.mkdir()
    return d


def test16_capture_static_loop_broken_json_zero_fov(tmp_path, budget):
    refused(case("capture_static_symlink_loop", tmp_path, budget), "CaptureError",
            r"static leads back to .* \(a link loop\)")
    refused(case("capture_broken_json", _fresh(tmp_path, "json"), budget), "CaptureError",
            r"transforms_train\.json: not valid JSON")
    refused(case("capture_camera_angle_x_0", _fresh(tmp_path, "fov"), budget), "CaptureError",
            r"'camera_angle_x' = 0\.0 rad; a field of view lies in \(0, π\)")


# ---------------------------------------------------------------------------------------------
# commands: exit 2 and one line, nothing rendered

@pytest.mark.parametrize("name, match", [
    ("render_res_25000", r"25000x25000 pixels .* reaches Dr\.Jit's 32-bit array limit"),
    ("render_res_100000", r"100000x100000 pixels"),
    ("render_res_0", r"width = 0 must be >= 1"),
    ("render_spp_0", r"spp = 0 must be >= 1"),
    ("render_option_spp_0", r"--spp 0: samples per pixel must be >= 1"),
    ("render_flame_shape_1e30", r"shape\[0\] = 1e\+30 is outside ±100"),
    ("capture_res_25000", r"\(rig\): 25000x25000 pixels"),
    ("capture_option_res_100000", r"\(rig\): 100000x100000 pixels"),
])
def test17_commands_refuse_sizes_before_rendering(tmp_path, budget, name, match):
    r = case(name, tmp_path, budget)
    assert r["error"] is None and r["value"]["rc"] == 2, r
    err = r["value"]["stderr"]
    lines = [ln for ln in err.splitlines() if ln.startswith("physhead-mi ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    import re

    assert re.search(match, lines[0]), lines[0]
    assert not list(tmp_path.glob("out*")), "something was written"


# ---------------------------------------------------------------------------------------------
# capture into the same folder: re-run, overwrite, interrupt -> complete new output or refusal

SMALL = ["--views", "2", "--frames", "1", "--res", "16", "--spp", "1", "--strands", "50", "--quiet"]


def _small_scene(folder: Path) -> Path:
    """The default capture scene with the hair moved rigidly (no simulation), a 64² skin texture
    and one mask ray per pixel: what is tested here is the folder handling, not the images."""
    text = (REPO / "scenes/synthetic/default.xml").read_text()
    for old, new in (('value="512"/>', 'value="64"/>'),
                     ('<float name="radius" value="2.5e-4"/>',
                      '<float name="radius" value="2.5e-4"/><string name="source" value="groom"/>'),
                     ('<integer name="mask_samples" value="4"/>', '<integer name="mask_samples" value="1"/>')):
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "small.xml"
    path.write_text(text)
    return path


def _capture(out: Path, *extra, wait=True):
    cmd = [sys.executable, "-m", "physhead_mi", "capture", str(_small_scene(out.parent)),
           "--out", str(out), *SMALL, *extra]
    if not wait:
        return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)


def _interrupt_after_first_image(out: Path, sig, *extra):
    partial = out.with_name(out.name + ".partial")
    t0 = time.time()
    proc = _capture(out, *extra, wait=False)

    def new_image():   # the previous interrupted run's staging folder is still there at first
        try:
            return any(p.stat().st_mtime >= t0 for p in partial.glob("images/*.png"))
        except OSError:    # being cleared by the new run
            return False

    while not new_image() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.1)
    assert proc.poll() is None, f"finished before it could be interrupted: {proc.communicate()}"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def test18_capture_rerun_overwrite_and_interrupt_never_mix(tmp_path):
    from physhead_mi.data.dataset import CaptureError, read_capture
    from physhead_mi.io.output import MANIFEST, read_manifest

    out = tmp_path / "cap"
    first = _capture(out, "--static-views", "2")
    assert first.returncode == 0, first.stderr
    assert read_capture(out).static is not None
    before = (out / MANIFEST).read_bytes()

    again = _capture(out, "--static-views", "0")                # no --overwrite: refused
    assert again.returncode == 2, again.stderr
    assert "not empty; pass --overwrite" in again.stderr and "Traceback" not in again.stderr
    assert (out / MANIFEST).read_bytes() == before

    new = _capture(out, "--static-views", "0", "--overwrite")   # replaced as a whole
    assert new.returncode == 0, new.stderr
    cap = read_capture(out)
    assert cap.static is None and not (out / "static").exists()   # the old static/ did not survive
    files = read_manifest(out)["files"]
    assert not any(f.startswith("static/") for f in files)
    listed = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {MANIFEST}
    assert listed == set(files)
    after_new = (out / MANIFEST).read_bytes()

    for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 128 + signal.SIGTERM)):
        rc, err = _interrupt_after_first_image(out, sig, "--static-views", "2", "--overwrite")
        assert rc == code, err
        assert "nothing complete was left behind" in err and "Traceback" not in err, err
        assert (out / MANIFEST).read_bytes() == after_new           # the finished one untouched
        assert read_capture(out).static is None
        partial = out.with_name("cap.partial")
        assert partial.is_dir() and not (partial / MANIFEST).exists()
        with pytest.raises(CaptureError, match="an interrupted output"):
            read_capture(partial)

    img = sorted((out / "images").glob("*.png"))[0]               # a changed file is refused
    img.write_bytes(img.read_bytes() + b"\0")
    with pytest.raises(CaptureError, match=r"has \d+ bytes, .* says \d+: the folder was changed"):
        read_capture(out)
