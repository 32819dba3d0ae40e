"""Shared fixtures and the project's named tolerances.

Every numeric tolerance used by a test lives in :data:`TOL` with the reason it has the value
it has. Add a tolerance here (in the section of its topic) rather than writing a literal in a
test.
"""
from __future__ import annotations

import os
from types import SimpleNamespace

import pytest

from mi_normalmap.variant import probe_backends

# ---------------------------------------------------------------------------------------
# Named tolerances
# ---------------------------------------------------------------------------------------
TOL = SimpleNamespace(
    # --- float32 arithmetic -----------------------------------------------------------
    # A handful of float32 operations on O(1) values: a few ulps (ulp(1) = 1.2e-7).
    f32=1e-6,
    # Agreement between two float32 pipelines that compute the same thing in a different
    # order (e.g. a Python re-implementation vs Mitsuba's C++): issue-specified 1e-5.
    f32_pipeline=1e-5,
    # --- encoding (issue 2) -----------------------------------------------------------
    # --- plugins (issue 2) ------------------------------------------------------------
    # --- reference (issue 2) ----------------------------------------------------------
    # --- tangents (issue 3) -----------------------------------------------------------
)


# ---------------------------------------------------------------------------------------
# Variants
# ---------------------------------------------------------------------------------------
def _skip_reason(variant: str) -> str | None:
    import mitsuba as mi

    if variant not in mi.variants():
        return f"{variant} is not in this Mitsuba build"
    status = probe_backends()
    if variant.startswith("llvm_") and not status.llvm_ok:
        return status.message
    if variant.startswith("cuda_") and not status.cuda_ok:
        return "no working CUDA device on this machine"
    return None


def use_variant(variant: str) -> str:
    """Activate ``variant`` (skipping the test if this machine cannot run it)."""
    import mitsuba as mi

    reason = _skip_reason(variant)
    if reason:
        pytest.skip(reason)
    if mi.variant() != variant:
        mi.set_variant(variant)
    return variant


#: Variants every variant-parametrised test runs in. CUDA is skipped where absent.
VARIANTS = ["scalar_rgb", "llvm_ad_rgb", "cuda_ad_rgb"]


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
