"""Shared fixtures only; tolerances and helpers are in :mod:`tests.support`."""
from __future__ import annotations

import os

import pytest
from hypothesis import settings

from tests.support import VARIANTS, use_variant

# CI (CI=true, as .ci/run is invoked) runs hypothesis derandomized: the same examples every
# run, so a submission cannot turn red by chance; local runs keep exploring new examples, and
# what they find is pinned with @example.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(autouse=True, scope="session")
def _own_probe_cache(tmp_path_factory):
    """The command line keeps the backend probe's verdict in the user's cache folder
    (mi_normalmap.variant.probe_cache_dir): the tests, and the processes they start, use a
    folder of their own."""
    os.environ["MI_NORMALMAP_CACHE_DIR"] = str(tmp_path_factory.mktemp("probe-cache"))


@pytest.fixture(params=VARIANTS)
def variant(request) -> str:
    """Each of :data:`VARIANTS` in turn, activated, with our plugins registered."""
    import mi_normalmap

    use_variant(request.param)
    mi_normalmap.register()
    return request.param


@pytest.fixture(params=["llvm_ad_rgb", "cuda_ad_rgb"])
def jit_variant(request) -> str:
    """The JIT (differentiable) variants, activated, with our plugins registered."""
    import mi_normalmap

    use_variant(request.param)
    mi_normalmap.register()
    return request.param


@pytest.fixture
def llvm():
    """``llvm_ad_rgb`` activated with our plugins registered (skip if LLVM is broken)."""
    import mi_normalmap

    use_variant("llvm_ad_rgb")
    mi_normalmap.register()
    return "llvm_ad_rgb"


@pytest.fixture
def scalar():
    """``scalar_rgb`` activated with our plugins registered."""
    import mi_normalmap

    use_variant("scalar_rgb")
    mi_normalmap.register()
    return "scalar_rgb"


@pytest.fixture
def artifacts_dir(tmp_path_factory) -> "os.PathLike[str]":
    """Where tests write debug images on failure (``$MI_NORMALMAP_ARTIFACTS`` or a tmp dir)."""
    from pathlib import Path

    root = os.environ.get("MI_NORMALMAP_ARTIFACTS")
    if root:
        p = Path(root)
        p.mkdir(parents=True, exist_ok=True)
        return p
    return tmp_path_factory.mktemp("artifacts")

