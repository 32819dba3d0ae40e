"""Test support, imported normally (``from tests.support import TOL, use_variant``).

* :data:`TOL`: every numeric tolerance a test uses, with the reason it has its value. Add a
  tolerance here (in the section of its topic) rather than writing a literal in a test.
* :data:`REPO`, :data:`DATA`: the repository root and ``tests/data``.
* :func:`use_variant`: activate a Mitsuba variant with our plugins, or skip.
* :func:`traversed_arrays`, :func:`assert_bsdf_outputs_finite`: BSDF test helpers.

Fixtures live in ``conftest.py``.
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from mi_normalmap.variant import probe_backends

#: The repository root and the test data folder.
REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"

# ---------------------------------------------------------------------------------------
# Named tolerances
# ---------------------------------------------------------------------------------------
TOL = SimpleNamespace(
    # --- float32 arithmetic -----------------------------------------------------------
    # A handful of float32 operations on O(1) values: a few ulps (ulp(1) = 1.2e-7).
    f32=1e-6,
    # Agreement between two float32 pipelines that compute the same thing in a different
    # order (e.g. a Python re-implementation vs Mitsuba's C++): the specified bound 1e-5.
    f32_pipeline=1e-5,
    # --- encoding -----------------------------------------------------------
    # The stated quantisation bound must not be loose: the largest round-trip error over
    # 2e5 random unit vectors must reach this fraction of it (measured: 0.972 at 8 bits,
    # 0.965 at 16 bits).
    encoding_bound_tightness=0.9,
    # atan2(|a x b|, a . b) in float64: a few ulps (2.2e-16) relative, even at 1e-8 rad.
    encoding_angle_f64=1e-12,
    # A linear value stored in an 8-bit sRGB PNG: half a code (1/510) times the largest slope
    # of the sRGB decoding curve (2.275 at 1.0) is 4.46e-3.
    maps_srgb8=4.5e-3,
    # decode after a green flip vs decode with the other convention: float32 rounding of
    # 1 - g and of 2 g - 1 (a few ulps of 1, absolute), divided by |2 rgb - 1| on renormalising.
    encoding_flip_abs=8 * 2.0 ** -24,
    # --- plugins ------------------------------------------------------------
    # blinnphong eval (float32) vs reference.blinnphong_eval (float64), relative: the
    # specified bound; measured max 1.4e-7 (p = 32) and 4.4e-6 (p = 200, on the lobe's peak).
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
    # --- reference ----------------------------------------------------------
    # float64 identities on O(1) values (orthonormality, exact texel reads): ~1e-15.
    ref_f64=1e-12,
    # float32 ray/camera maths on O(1..5) coordinates vs float64: a few ulps of 4 (5e-7).
    ref_geometry=2e-6,
    # bitmap lookups: float32 uv * size (< 25 texels here) rounds by ~2e-6 texel; times
    # texel differences <= 1, plus float32 interpolation: measured 1.2e-6.
    ref_texture=5e-6,
    # normalmap + BSDF eval, Mitsuba (float32) vs reference (float64): the specified bound.
    ref_pointwise=1e-5,
    # the two TBN formulations (float64 both ways): the specified bound 1e-5 (they agree to 1e-12).
    ref_formulations=1e-5,
    # relative RMSE of a 256 spp direct render vs the reference over fully covered pixels:
    # the specified bound (a faithful reference reaches 0.7e-3 facing, 2.5e-3 grazing).
    ref_image_rel_rmse=5e-3,
    # error ratio per 4x spp: 2 for unbiased Monte Carlo; the RMSE of 4096 pixels is
    # estimated to ~3%, so a ratio is 2 +- 0.1 (1 sd); a bias would pull it towards 1.
    ref_spp_trend=(1.6, 2.5),
    # --- tangents -----------------------------------------------------------
    # meshes: angle between a vector and its float32-normalised copy: a few ulps of 1
    # (~1e-7 rad = 6e-6 deg), x15 margin.
    f32_angle_deg=1e-4,
    # meshes: tangents computed on v and on 1 - v: float32 1 - v moves uv differences of ~0.1
    # by ~1 ulp of 1 (6e-8), turning tangents by ~1e-6 rad = 6e-5 deg; x15 margin.
    uv_flip_angle_deg=1e-3,
    # tangents: |t| - 1 and t.n after the two-pass float32 Gram-Schmidt: a few ulps of 1.
    frame_ortho=2e-6,
    # mikktspace vs the real MikkTSpace (npm mikktspace 1.1.1): the specified bound 0.05 degree
    # (measured <= 4e-5 degree on every fixture: float32 rounding and summation order).
    mikk_angle_deg=0.05,
    # the same float32 math in two implementations (Dr.Jit's float32 sums vs numpy bincount):
    # measured <= 1e-5 degree, except where average's sum partly cancels (mirrored seam,
    # measured 1.6e-3 degree): the summation-order difference is amplified by 1/|sum|.
    impl_angle_deg=1e-2,
    # the MikkTSpace weight's float32 acos (Cephes polynomial, sqrt as u * rsqrt(u)) vs numpy's
    # float64 arccos on [-1, 1]: about 2 ulps of pi (measured 4.4e-7; Dr.Jit's own 3.0e-7).
    acos_f32=5e-7,
    # our mitsuba_frame vs Mitsuba's own si.sh_frame: the specified bound 1e-5.
    sh_frame=1e-5,
    # AD vs central differences of float32 tangents (step ~1e-4 per coordinate): measured
    # <= 4e-4 relative on the bumpy mesh (truncation from near-folded UV triangles).
    tangent_grad_rel=2e-2,
    # --- tangentnormalmap ---------------------------------------------------
    # perturb's float32 frame/decode math vs float64 numpy on unit vectors: a handful of
    # float32 operations (normalise, one Gram-Schmidt), a few ulps of 1 (measured <= 5e-7).
    perturb_f32=2e-6,
    # tangentnormalmap vs the built-in normalmap (and vs itself with another convention or an
    # equivalent texture), same seed: the specified bound max abs pixel difference.
    tnm_identity=1e-4,
    # "renders differently" (the check that an identity test could fail): a max abs pixel
    # difference 20x the identity tolerance, which float32 rounding cannot produce (the
    # identities measure <= 1e-6); the smallest such difference measured here is 9e-3.
    tnm_different=2e-3,
    # central differences of a prb render (same samples via seed_grad, direct light from a
    # point light only) w.r.t. strength (step 1e-2) and along a random direction of all
    # texels (step 1e-3: at 1e-2 a flip_invalid_normals decision changes somewhere and the
    # difference is off by 3x; from 3e-3 to 3e-4 it is stable). AD agrees to <= 2e-4
    # relative (measured); the threshold, relative to the derivative, leaves 10x.
    tnm_fd_step=1e-2,
    tnm_fd_step_texel=1e-3,
    tnm_fd_gradient=2e-3,
    # sample weight * pdf vs eval and bs.pdf vs pdf: the same float32 quantities computed
    # along two code paths (sample vs eval of the nested roughplastic), a few ulps.
    tnm_sample_consistency=1e-5,
    # --- chapter scenes -----------------------------------------------------
    # brickwall_tangent.xml vs brickwall.xml, same seed, max abs pixel difference:
    # the specified bound identity bound. Measured 6.3e-5 (64 px, 16 spp): float32 rounding gives
    # <= 1e-5; the rest is the one texel where the shipped DirectX map's green code is not
    # 255 minus the OpenGL one (a rounding tie at g = 0.5).
    chapter_identity=1e-4,
    # a wrong scene judged against the right one's reference: measured / predicted noise
    # must be far outside measure.NOISE_RATIO (the world-space ground measures 7.9 at 16 spp).
    chapter_wrong_ratio=4.0,
    # mean shading normal of the ground (BSDF probe at every 4th texel centre), degrees from
    # the expected axis: +y for tangent space, +z for the world-space mistake. The map's own
    # mean normal is within 0.003 degrees of +z; the probe measures 0.015 for both.
    ground_mean_normal_deg=0.5,
    # mirrored.xml seen by a camera mirrored about x = 0 (same seed: the mirror-image rays):
    # relative RMSE to the unmirrored view. A symmetric shading: float32 rounding of the
    # mirrored rays (measured 2.3e-6); the built-in's inverted half: measured 0.12.
    mirror_symmetric=1e-4,
    mirror_broken=0.05,
    # shading-normal jump across mesh edges (probe on both sides at a relative distance eps
    # from the edge): per-face p95 / MikkTSpace p95 at eps = 1e-5 (measured 62 torus, 141
    # sphere); MikkTSpace's jump shrinks like eps (p95 ratio between eps and 10 eps measured
    # 0.099 and 0.102), the per-face jump does not (measured 0.94-1.0).
    seam_eps=1e-5,
    seam_ratio=20.0,
    seam_continuous=(0.05, 0.2),
    seam_discontinuous=0.5,
    # --- models -------------------------------------------------------------
    # load_obj vs Mitsuba's obj plugin + built-in normalmap on a flat quad: the plugin's
    # identity (a), the specified bound max abs pixel difference (measured 6e-8).
    models_vs_builtin=1e-4,
    # XML (PLY meshes) vs load_obj's in-memory meshes at equal seed, max abs pixel
    # difference: the required identity threshold. Only the normals differ: Mitsuba's ply
    # loader renormalises them (1 ulp; measured 2.0e-5 on the barrel, peak 1.3).
    models_round_trip=1e-4,
    # noise-free render of the mirror-symmetric barrel vs its mirror image, max abs relative
    # to the peak: mirrored triangles round differently in float32 (measured 1.9e-6).
    mirror_symmetry=1e-5,
    # ... the same with the built-in normalmap, RMS asymmetry / RMS image: "visibly wrong"
    # (measured 0.53; a 5% change is plain to see).
    mirror_builtin_visible=0.05,
    # RMS change of the noise-free barrel when its tangents turn 90 degrees about the
    # normals / RMS image (measured 0.27): the plugin reads the attributes.
    attribute_effect=0.05,
    # bake: central-difference step (float64) for the height field's gradient, and the
    # agreement, relative to the largest gradient: truncation (step^2 / 6) |d3h| ~ 1e-7.
    bake_fd_step=1e-5,
    bake_fd_gradient=1e-6,
    # error ratio when the grid or texel spacing halves: 4 for second order (measured 3.94
    # for height_to_normal, 4.02 / 4.00 for the ray-cast normals / heights); first order is 2.
    second_order=(3.5, 4.5),
    # height_to_normal (R = 256) vs the analytic map, interior texels (measured 0.285 deg).
    bake_max_deg_h2n=0.35,
    # ray-cast bake on 320 cells vs the analytic map, R = 48 (measured 0.179 deg).
    bake_max_deg_320=0.25,
    # Mitsuba's interpolated shading normal (float32) vs numpy's (float64): float32
    # normalisation, ~1e-7 rad (measured 6.1e-6 deg in scalar_rgb and llvm_ad_rgb), x15.
    bake_interp_deg=1e-4,
    # comparison renders (noise-free, 48 px, reference 256 cells, map 128^2): fair view, map
    # error / reference normals on flat geometry (measured 1.06: 8-bit map, bilinear texels),
    bake_floor_ratio=1.15,
    # ... map error / bare quad error (measured 0.082), grazing view the same (measured 0.80).
    bake_fair_gain=0.15,
    bake_grazing_loss=0.5,
    # --- exr/render ---------------------------------------------------------
    # compare()'s metrics are float64 means over <= 1e4 O(1) values: ~1e-14 relative error.
    f64_metric=1e-12,
    # Mean of 4 passes vs one render of 4x the spp (box filter): z-score of the summed
    # per-pixel difference, ~N(0, 1) if both estimate the same image; 5 sd.
    render_mean_z=5.0,
    # |log| of the ratio of that difference's energy to the energy between two single renders:
    # measured sd 0.027 (64x64, 16 spp, 20 seeds), so 0.15 is 5.5 sd. The bugs it catches
    # sit far outside: passes sharing a seed give log 2.5 = 0.92, full-spp passes -0.47.
    render_log_var_ratio=0.15,
    # --- recovery ---------------------------------------------------------------------
    # render_lights vs Mitsuba's direct/prb (independent seeds): rmse(ours - theirs) over
    # rmse(theirs - theirs again) is ~1 for the same expected image. With 3 x 32 x 32 x K
    # values the ratio of two RMSEs is known to ~2 %; 1.2 is 10 sd, and a missing cosine or a
    # wrong 1/d^2 gives > 3 (a light moved by 1 % of its distance gives 1.3).
    multilight_noise_ratio=1.2,
    # the same, same seed, same sampler: the very same samples, float32 summation order only.
    multilight_same_seed=1e-5,
    # gradient vectors (all texels) of ours vs prb at 64 spp, independent seeds: |ours - prb|
    # over |prb - prb again|, ~1 for equal expected gradients; sd of that ratio ~5 % here.
    multilight_grad_ratio=1.3,
    # central differences of render_lights along a unit random direction of all 3 x 32 x 32
    # texels: float32 image rounding (~1e-7 per value) limits the step from below (measured:
    # FD wanders by 5-10 % at 1e-4..3e-4), kinks and flip decisions from above; 1e-2 agrees
    # with AD to 3e-4 relative (blinnphong and diffuse), judged by tnm_fd_gradient.
    multilight_fd_step_texel=1e-2,
    # photometric stereo on analytic Lambertian data (exact model, float32 images): the
    # normal's error is float32 rounding of the radiances (~1e-7 relative) over the
    # conditioning of the 6 x 3 system (~10): 1e-6 rad = 6e-5 deg; x20 margin.
    ps_analytic_deg=2e-3,
    # the batched neighbour model (hits once, bitmap lookup in the kernel) vs render_lights
    # with the same fixed quadrature: the same samples and float32 arithmetic in another
    # order; per-texel summed squared residuals agree to ~1e-6 relative of the largest
    # (measured 4e-6 absolute on a largest of 0.9); 1e-4 leaves room, a wrong texel or
    # weight in the lookup gives > 1e-2.
    refine_model_rel=1e-4,
    # joint unknowns (24 x 24 Blinn-Phong quad, direct data at 64 spp, 80 iterations from a
    # flat map, ks 0.15, p 16, grey albedo): measured ks 0.290 (3 %), p 29.9 (7 %), albedo
    # median |error| 0.035; the margins cover the Monte Carlo noise of the loop's renders.
    joint_specular_rel=0.10,
    joint_exponent_rel=0.15,
    joint_albedo_median=0.06,
    # vertex positions -> MikkTSpace tangents -> render (torus, |direction| ~ 1 per
    # coordinate): measured FD 95.798 at 3e-4 and 95.804 at 1e-4 vs AD 95.790 (1e-4
    # relative); at 1e-3 the step crosses a flip decision of some texel's perturbed normal
    # (a discontinuity of the render; FD -416). 2e-4 sits between.
    mesh_fd_step_positions=2e-4,
    # --- glTF assets -------------------------------------------------------------------
    # A render with the file's tangents vs one with ours (same seed): the specified 1e-4.
    gltf_render_parity=1e-4,
    # Mean radiance of a flat, constant-normal UV island vs the analytic Lambertian value,
    # relative: the 8-bit texel is decoded exactly in both, one ray per pixel, so only float32
    # shading remains: measured <= 1.4e-6. The frame errors it catches are >= 4e-2.
    gltf_island_radiance=1e-3,
    # Left-right asymmetry of the mirrored sphere's render (L1, relative) as a multiple of the
    # L1 difference between two seeds of the same render (pure sampling noise): measured
    # 1.13-1.15 (fixed seeds, so deterministic); Mitsuba's built-in normalmap: 39-46.
    gltf_symmetry_vs_noise=1.5,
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


def traversed_arrays(params) -> dict:
    """``mi.traverse`` values as float64 numpy arrays, by key (transforms as their 4x4
    matrix, singleton axes squeezed): parameters of two scenes compare with numpy."""
    import numpy as np

    out = {}
    for key in params.keys():
        v = params[key]
        v = v.matrix if "Transform" in type(v).__name__ else v
        out[key] = np.squeeze(np.array(v)).astype(np.float64)
    return out


def assert_bsdf_outputs_finite(bsdf, si, wo, u) -> None:
    """``eval``, ``pdf``, ``eval_pdf`` and ``sample`` of ``bsdf`` at ``si`` (towards ``wo``;
    sample values ``u = (u0, u1, u2)``) are finite, and the values, pdfs and weight >= 0."""
    import drjit as dr
    import mitsuba as mi

    ctx = mi.BSDFContext()
    value, pdf = bsdf.eval_pdf(ctx, si, wo)
    bs, weight = bsdf.sample(ctx, si, u[0], mi.Point2f(u[1], u[2]))
    for x in (bsdf.eval(ctx, si, wo), bsdf.pdf(ctx, si, wo), value, pdf, weight, bs.pdf, bs.wo):
        assert dr.all(dr.isfinite(x)), x
    for x in (value, pdf, weight, bs.pdf):
        assert dr.all(x >= 0), x


def default_sigint() -> None:
    """``preexec_fn`` for a child a test interrupts with SIGINT: its SIGINT back to the default.

    A process started in the background by a non-interactive shell (``cmd &`` in a script, as
    CI runners and ``nohup ... &`` do) inherits SIGINT *ignored*, its children too, and Python
    then installs no KeyboardInterrupt handler: the child would never see the test's Ctrl-C
    (seen: a suite run launched that way failed the two Ctrl-C tests, passing otherwise).
    Our commands keep an inherited ignore on purpose (a background job is not meant to get
    the terminal's Ctrl-C), so the tests set the disposition of the terminal's foreground job.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
