"""``physhead-mi doctor``: what this installation runs on, and whether it can render."""

from __future__ import annotations

import platform
import sys
import time

HELP = "report versions, variant, libLLVM, threads, GPU; exit 0 only if a tiny render works"
NEEDS_VARIANT = False  # it reports a failing variant instead of failing to start


def add_arguments(parser) -> None:
    pass


def _tiny_scene() -> dict:
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 3},
        "sensor": {
            "type": "perspective", "fov": 40,
            "to_world": __import__("mitsuba").ScalarTransform4f().look_at(
                origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 16, "height": 16},
        },
        "shape": {"type": "sphere", "bsdf": {"type": "diffuse"}},
        "emitter": {"type": "constant"},
    }


def gpu_status() -> str:
    import drjit as dr

    try:
        if dr.has_backend(dr.JitBackend.CUDA):
            return "yes (cuda_ad_rgb can be used: --variant cuda_ad_rgb)"
        return "no (no CUDA device or driver; llvm_ad_rgb only)"
    except Exception as e:  # pragma: no cover - depends on the driver
        return f"no ({e})"


def run(args) -> int:
    from ..llvm import LLVMNotFoundError, configure_libllvm
    from ..variant import requested_variant, set_variant

    ok = True
    print(f"python        {sys.version.split()[0]} ({platform.platform()})")
    try:
        choice = configure_libllvm()
        print(f"libLLVM       {choice.describe()}")
    except LLVMNotFoundError as e:
        print(f"libLLVM       NOT USABLE\n{e}")
        ok = False
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    print(f"drjit         {dr.__version__}")
    print(f"mitsuba       {mi.__version__}")
    print(f"gpu           {gpu_status()}")
    name = requested_variant(args.variant)
    try:
        set_variant(name)
    except Exception as e:
        print(f"variant       {name}: FAILED: {e}")
        return 1
    print(f"variant       {mi.variant()}")
    if name.startswith("llvm"):
        v = dr.detail.llvm_version()
        print(f"LLVM backend  {'.'.join(map(str, v))} (as loaded by Dr.Jit), "
              f"{dr.thread_count()} threads")
    from ..variant import registered_plugin_names

    print(f"plugins       {', '.join(registered_plugin_names()) or '(none yet)'}")
    try:
        t0 = time.perf_counter()
        img = mi.render(mi.load_dict(_tiny_scene()), spp=4)
        mean = float(np.mean(np.array(img)))
        dt = time.perf_counter() - t0
        good = mean == mean and 0.0 < mean < 10.0
        print(f"tiny render   {'ok' if good else 'WRONG'}: 16x16, mean {mean:.4f}, {dt:.2f} s")
        ok = ok and good
    except Exception as e:
        print(f"tiny render   FAILED: {e}")
        ok = False
    return 0 if ok else 1
