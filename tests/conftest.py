"""Shared test set-up: a private Dr.Jit kernel cache, the variant fixtures, markers.

Dr.Jit keeps its kernel cache under $HOME/.drjit and reads HOME when it is imported, so HOME is
pointed at a project-local folder here, before anything imports drjit (override the folder with
PHYSHEAD_TEST_CACHE). The default variant for every test is llvm_ad_rgb; tests that should also
run on the GPU take the ``variant`` fixture, whose cuda_ad_rgb case is skipped without a GPU.
"""

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_cache_home = Path(os.environ.get("PHYSHEAD_TEST_CACHE", REPO / ".cache" / "test-home"))
_cache_home.mkdir(parents=True, exist_ok=True)
os.environ["HOME"] = str(_cache_home)
os.environ.setdefault("MPLBACKEND", "Agg")
assert "drjit" not in sys.modules, "conftest must set HOME before drjit is imported"

import physhead_mi  # noqa: E402  (picks libLLVM before drjit starts)

DEFAULT_TEST_VARIANT = "llvm_ad_rgb"
physhead_mi.set_variant(DEFAULT_TEST_VARIANT)


def _has_cuda() -> bool:
    import drjit as dr

    try:
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:
        return False


def pytest_collection_modifyitems(config, items):
    if _has_cuda():
        return
    skip = pytest.mark.skip(reason="needs a GPU (cuda_ad_rgb)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(params=["llvm_ad_rgb", pytest.param("cuda_ad_rgb", marks=pytest.mark.gpu)])
def variant(request):
    """Run a test on each variant (cuda_ad_rgb only where a GPU exists); restores the default."""
    physhead_mi.set_variant(request.param)
    yield request.param
    physhead_mi.set_variant(DEFAULT_TEST_VARIANT)


@pytest.fixture
def variant_llvm_ad_rgb():
    """The CPU variant explicitly (it is also the default)."""
    physhead_mi.set_variant("llvm_ad_rgb")
    return "llvm_ad_rgb"


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
