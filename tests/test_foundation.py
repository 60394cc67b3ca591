"""Foundation: libLLVM choice, variant choice, plugin registration, scene errors, the CLI."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import physhead_mi
from physhead_mi import llvm
from physhead_mi.cli import main as cli_main
from physhead_mi.props import Param, PluginParameterError, read_props
from physhead_mi.mitsuba_scene import SceneError, load_scene, parse_defines

REPO = Path(__file__).resolve().parents[1]


def _old_llvm(tmp_path) -> str:
    """A libLLVM 15 to refuse: the real one where installed, else a file that only looks like it."""
    for p in ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", "/usr/lib/llvm-15/lib/libLLVM-15.so.1"):
        if os.path.isfile(p):
            return p
    fake = tmp_path / "libLLVM-15.so.1"
    fake.write_bytes(b"\x7fELF not really")
    return str(fake)


def test01_llvm_chosen_is_at_least_16():
    choice = llvm.configure_libllvm()
    import drjit as dr

    assert choice.version is not None and choice.version[0] >= llvm.MIN_LLVM_MAJOR
    assert dr.detail.llvm_version()[0] >= llvm.MIN_LLVM_MAJOR  # the one Dr.Jit really loaded
    assert os.environ[llvm.ENV_VAR] == choice.path


@pytest.mark.parametrize("name, expected", [
    ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", (15, 0, 0)),  # .1 is the soname
    ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", (19, 1, 0)),
    ("/usr/lib/llvm-17/lib/libLLVM-17.0.6.so", (17, 0, 6)),
    ("/usr/lib/llvm-18/lib/libLLVM.so", (18, 0, 0)),
    ("/opt/x/libLLVM.so", None),
])
def test02_version_from_name(name, expected):
    assert llvm.version_from_name(name) == expected


def test03_user_llvm15_is_refused_not_aborted(tmp_path):
    """With DRJIT_LIBLLVM_PATH at LLVM 15 the interpreter survives and says what to do."""
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=_old_llvm(tmp_path))
    code = "import physhead_mi; physhead_mi.set_variant('llvm_ad_rgb')"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1, out  # a Python exception, not SIGABRT (-6 / 134)
    assert "LLVMNotFoundError" in out.stderr
    assert "is LLVM 15" in out.stderr and "apt-get install -y libllvm19" in out.stderr

    doctor = subprocess.run([sys.executable, "-m", "physhead_mi", "doctor"], env=env,
                            capture_output=True, text=True, timeout=120)
    assert doctor.returncode == 1
    assert "NOT USABLE" in doctor.stdout


def test04_no_llvm_found_lists_what_was_tried(monkeypatch):
    monkeypatch.setattr(llvm, "candidates", lambda: ["/x/libLLVM-14.so.1", "/x/libLLVM-15.so"])
    with pytest.raises(llvm.LLVMNotFoundError) as e:
        llvm.choose_libllvm(environ={})
    msg = str(e.value)
    assert "/x/libLLVM-14.so.1 (LLVM 14, too old)" in msg and "/x/libLLVM-15.so" in msg
    assert "apt-get install -y libllvm19" in msg


def test05_unknown_variant_is_a_clear_error():
    with pytest.raises(physhead_mi.variant.VariantError, match="supports llvm_ad_rgb, cuda_ad_rgb"):
        physhead_mi.set_variant("llvm_ad_spectrall")


def test06_plugin_registration_is_idempotent():
    first = physhead_mi.register_plugins()
    second = physhead_mi.register_plugins()
    assert first == second
    assert all(n.startswith("physhead_mi.plugins.") for n in first)


def test07_cli_render_writes_exr_and_png(tmp_path):
    exr, png = tmp_path / "a.exr", tmp_path / "a.png"
    rc = cli_main(["render", str(REPO / "scenes/basic/spheres.xml"), "-D", "res=32",
                   "--spp", "4", "--out", str(exr), "--out", str(png)])
    assert rc == 0
    from physhead_mi.io.images import read_image

    img = read_image(exr)
    assert img.shape[:2] == (32, 32) and np.isfinite(img).all()
    # the spheres are lit by a constant emitter: the background is exactly 1, the spheres darker
    assert abs(float(img[0, 0, 0]) - 1.0) < 1e-4
    assert img[16, 8, :3].max() < 0.9
    import mitsuba as mi

    b = mi.Bitmap(str(png))
    assert b.component_format() == mi.Struct.Type.UInt8 and b.srgb_gamma()


def test08_misspelled_plugin_names_file_line_and_alternatives(tmp_path):
    f = tmp_path / "bad_plugin.xml"
    f.write_text('<scene version="3.0.0">\n  <integrator type="pathh"/>\n</scene>\n')
    with pytest.raises(SceneError) as e:
        load_scene(f)
    msg = str(e.value)
    assert str(f) in msg and "line 2" in msg
    assert "unknown plugin type 'pathh'" in msg and "Did you mean 'path'" in msg


def test09_bad_parameter_names_the_element(tmp_path):
    f = tmp_path / "bad_param.xml"
    f.write_text('<scene version="3.0.0">\n  <integrator type="path">'
                 '<integer name="max_dept" value="3"/></integrator>\n</scene>\n')
    with pytest.raises(SceneError) as e:
        load_scene(f)
    msg = str(e.value)
    assert str(f) in msg and '<integrator type="path">' in msg and "max_dept" in msg

    g = tmp_path / "bad_value.xml"
    g.write_text('<scene version="3.0.0">\n  <integrator type="path">'
                 '<integer name="max_depth" value="-5"/></integrator>\n</scene>\n')
    with pytest.raises(SceneError, match=r"max_depth.*-1 \(infinite\) or a value >= 0"):
        load_scene(g)


def test10_cli_reports_scene_errors_with_exit_2(tmp_path, capsys):
    f = tmp_path / "bad.xml"
    f.write_text('<scene version="3.0.0"><shape type="spheer"/></scene>')
    assert cli_main(["render", str(f)]) == 2
    assert "unknown plugin type 'spheer'" in capsys.readouterr().err


def test11_defines_and_props_validation():
    assert parse_defines(["a=1", "b=x=y"]) == {"a": "1", "b": "x=y"}
    with pytest.raises(SceneError, match="key=value"):
        parse_defines(["novalue"])

    import mitsuba as mi

    spec = (Param("count", 4, low=1, high=16), Param("mode", "a", choices=("a", "b")))
    props = mi.Properties("x")
    props["count"] = 8
    assert read_props(props, "demo", spec) == {"count": 8, "mode": "a"}
    props["count"] = 99
    with pytest.raises(PluginParameterError, match=r"count=99 is out of range \[1, 16\]"):
        read_props(props, "demo", spec)
    props = mi.Properties("x")
    props["mdoe"] = "b"
    with pytest.raises(PluginParameterError, match="unknown parameter.*'mdoe'.*allowed: count, mode"):
        read_props(props, "demo", spec)


def test12_png_is_srgb_encoded(tmp_path):
    from physhead_mi.io.images import write_image
    import mitsuba as mi

    img = np.full((4, 4, 3), 0.5, np.float32)
    write_image(tmp_path / "g.png", img)
    raw = np.array(mi.Bitmap(str(tmp_path / "g.png")))
    # sRGB OETF: 1.055 * 0.5^(1/2.4) - 0.055 = 0.7354 -> 187.5
    assert np.all(np.abs(raw.astype(int) - 188) <= 1)
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "n.png", np.full((2, 2, 3), np.nan, np.float32))


def test13_python_plugin_errors_keep_file_and_element(tmp_path):
    """A Python plugin's own validation error reaches the user with file, line and element."""
    import mitsuba as mi

    class _Probe(mi.SamplingIntegrator):
        def __init__(self, props):
            super().__init__(props)
            self.cfg = read_props(props, "probe_integrator", (Param("k", 4, low=1, high=8),))

        def sample(self, scene, sampler, ray, medium=None, active=True):
            return mi.Spectrum(1.0), True, []

    mi.register_integrator("probe_integrator", lambda p: _Probe(p))
    f = tmp_path / "probe.xml"
    f.write_text('<scene version="3.0.0">\n <integrator type="probe_integrator">\n'
                 '  <integer name="k" value="99"/>\n </integrator>\n</scene>\n')
    with pytest.raises(SceneError) as e:
        load_scene(f)
    msg = str(e.value)
    assert f"{f}, line 2" in msg and '<integrator type="probe_integrator">' in msg
    assert "k=99 is out of range [1, 8]" in msg and "Traceback" not in msg
