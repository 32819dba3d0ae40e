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
    # The stated quantisation bound must not be loose: the largest round-trip error over
    # 2e5 random unit vectors must reach this fraction of it (measured: 0.972 at 8 bits,
    # 0.965 at 16 bits).
    encoding_bound_tightness=0.9,
    # atan2(|a x b|, a . b) in float64: a few ulps (2.2e-16) relative, even at 1e-8 rad.
    encoding_angle_f64=1e-12,
    # A linear value stored in an 8-bit sRGB PNG: half a code (1/510) times the largest slope
    # of the sRGB decoding curve (2.275 at 1.0) is 4.46e-3.
    maps_srgb8=4.5e-3,
    # --- plugins (issue 2) ------------------------------------------------------------
    # blinnphong eval (float32) vs reference.blinnphong_eval (float64), relative: issue-
    # specified; measured max 1.4e-7 (p = 32) and 4.4e-6 (p = 200, on the lobe's peak).
    blinnphong_eval=1e-5,
    # ...plus, for kd = 0 only, an absolute floor as a fraction of the lobe's peak: far tails
    # are exp(-x), x up to ~700 at p = 1000, with x * eps relative error in float32.
    blinnphong_tail=1e-12,
    # chi-square goodness of fit of sample() vs pdf(): 1 % level (Sidak-corrected over the
    # cases); 1e6 samples on mitsuba.chi2's SphericalDomain histogram with res=201.
    chi2_significance=0.01,
    chi2_samples=1_000_000,
    # sample weight * pdf vs eval: a division and a multiplication in float32 (a few ulps).
    sample_weight=2e-6,
    # midpoint quadrature of eval over a 1000 x 2000 (theta, phi) grid: O(h^2) ~ 1e-5 for the
    # p = 1000 lobe; 1e-4 relative keeps the MC standard error the dominant term.
    quadrature=1e-4,
    # central differences in float32: step 0.05 in p (truncation ~(h ln cos)^2 / 6 < 1e-6),
    # 1e-2 on a reflectance or texel (the loss is linear in it: only rounding remains); both
    # leave float32 rounding of a 3,000-term sum at ~1e-4 of the gradient; threshold 1e-3.
    fd_step_exponent=0.05,
    fd_step_linear=1e-2,
    fd_gradient=1e-3,
    # forward-mode AD d(eval)/dp per direction vs a float64 central difference (step 1e-4,
    # error ~1e-9) of the reference, as a fraction of max |d eval/dp| (measured 1.2e-7).
    fd_step_f64=1e-4,
    ad_vs_reference=1e-5,
    # --- reference (issue 2) ----------------------------------------------------------
    # float64 identities on O(1) values (orthonormality, exact texel reads): ~1e-15.
    ref_f64=1e-12,
    # float32 ray/camera maths on O(1..5) coordinates vs float64: a few ulps of 4 (5e-7).
    ref_geometry=2e-6,
    # bitmap lookups: float32 uv * size (< 25 texels here) rounds by ~2e-6 texel; times
    # texel differences <= 1, plus float32 interpolation: measured 1.2e-6.
    ref_texture=5e-6,
    # normalmap + BSDF eval, Mitsuba (float32) vs reference (float64): issue-specified.
    ref_pointwise=1e-5,
    # the two TBN formulations (float64 both ways): issue-specified 1e-5 (they agree to 1e-12).
    ref_formulations=1e-5,
    # relative RMSE of a 256 spp direct render vs the reference over fully covered pixels:
    # issue-specified (a faithful reference reaches 0.7e-3 facing, 2.5e-3 grazing).
    ref_image_rel_rmse=5e-3,
    # error ratio per 4x spp: 2 for unbiased Monte Carlo; the RMSE of 4096 pixels is
    # estimated to ~3%, so a ratio is 2 +- 0.1 (1 sd); a bias would pull it towards 1.
    ref_spp_trend=(1.6, 2.5),
    # --- tangents (issue 3) -----------------------------------------------------------
    # meshes: angle between a vector and its float32-normalised copy: a few ulps of 1
    # (~1e-7 rad = 6e-6 deg), x15 margin.
    f32_angle_deg=1e-4,
    # meshes: tangents computed on v and on 1 - v: float32 1 - v moves uv differences of ~0.1
    # by ~1 ulp of 1 (6e-8), turning tangents by ~1e-6 rad = 6e-5 deg; x15 margin.
    uv_flip_angle_deg=1e-3,
    # tangents: |t| - 1 and t.n after the two-pass float32 Gram-Schmidt: a few ulps of 1.
    frame_ortho=2e-6,
    # mikktspace vs the real MikkTSpace (npm mikktspace 1.1.1): issue-specified 0.05 degree
    # (measured <= 4e-5 degree on every fixture: float32 rounding and summation order).
    mikk_angle_deg=0.05,
    # the same float32 math in two implementations (Dr.Jit atomics vs numpy bincount):
    # measured <= 1e-5 degree, except where average's sum partly cancels (mirrored seam,
    # measured 1.6e-3 degree): the summation-order difference is amplified by 1/|sum|.
    impl_angle_deg=1e-2,
    # our mitsuba_frame vs Mitsuba's own si.sh_frame: issue-specified 1e-5.
    sh_frame=1e-5,
    # AD vs central differences of float32 tangents (step ~1e-4 per coordinate): measured
    # <= 4e-4 relative on the bumpy mesh (truncation from near-folded UV triangles).
    tangent_grad_rel=2e-2,
    # --- exr/render (issue 2) ---------------------------------------------------------
    # compare()'s metrics are float64 means over <= 1e4 O(1) values: ~1e-14 relative error.
    f64_metric=1e-12,
    # Mean of 4 passes vs one render of 4x the spp (box filter): z-score of the summed
    # per-pixel difference, ~N(0, 1) if both estimate the same image; 5 sd.
    render_mean_z=5.0,
    # |log| of the ratio of that difference's energy to the energy between two single renders:
    # measured sd 0.027 (64x64, 16 spp, 20 seeds), so 0.15 is 5.5 sd. The bugs it catches
    # sit far outside: passes sharing a seed give log 2.5 = 0.92, full-spp passes -0.47.
    render_log_var_ratio=0.15,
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
