"""The pure frame/decode math of ``tangentnormalmap`` (mi_normalmap.perturb).

Proved here: the green convention is defined against the picture (``+G`` tilts the normal toward
the image's top row for ``"opengl"``, the bottom row for ``"directx"``, on surfaces of either
UV handedness and with either tangent source); the decoded direction and ``strength`` follow
``encoding.decode_normals`` exactly; the UV handedness and the Gram-Schmidt tangent are the
textbook formulas; the perturbed frame is orthonormal and right-handed and equals Mitsuba's
(``reference.perturbed_frame``) wherever Mitsuba's is defined, and is finite everywhere else;
the shadowing term equals Mitsuba's and stays finite; ``to_uv`` flips are followed, rotations
rejected. Batches run in ``llvm_ad_rgb``; the scalar variant is checked on a few rows.
"""
from __future__ import annotations

import numpy as np
import pytest
from tests.support import TOL

from mi_normalmap import reference

from mi_normalmap.textures import encoding

from mi_normalmap.plugins import perturb


# ---------------------------------------------------------------------------------------
# helpers: numpy (N, k) <-> the active variant's types
# ---------------------------------------------------------------------------------------
def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _vec(mi, a):
    """(N, 3) numpy -> mi.Vector3f (JIT); in scalar variants call with one row."""
    a = np.asarray(a, np.float32)
    return mi.Vector3f(a.T) if a.ndim == 2 else mi.Vector3f(*a.tolist())


def _frame(mi, s, t, n):
    return mi.Frame3f(_vec(mi, s), _vec(mi, t), _vec(mi, n))


def _np(x):
    """A Dr.Jit value (JIT vector, JIT float, Frame3f) as numpy, batch axis first."""
    import mitsuba as mi

    if isinstance(x, mi.Frame3f):
        return np.stack([_np(x.s), _np(x.t), _np(x.n)], axis=-1)  # (..., 3, 3) columns s,t,n
    a = np.array(x, dtype=np.float64)
    return a.T if a.ndim == 2 else a


def _random_frames(rng, n):
    """(N, 3) world-space orthonormal right-handed frames (s, t, n), like si.sh_frame."""
    nn = _unit(rng.normal(size=(n, 3)))
    s = _unit(np.cross(nn, rng.normal(size=(n, 3))))
    return s, np.cross(nn, s), nn


def _texels(rng, n):
    """(N, 3) raw texels in [0, 1] with b > 0.5 (a normal map's usual range)."""
    return np.concatenate([rng.uniform(0.05, 0.95, (n, 2)), rng.uniform(0.55, 1.0, (n, 1))], 1)


# ---------------------------------------------------------------------------------------
# conventions
# ---------------------------------------------------------------------------------------
def test_green_sign_values_and_errors():
    """+B is image-down in Mitsuba's UVs: OpenGL green goes along -B, DirectX along +B."""
    assert perturb.green_sign("opengl") == -1.0
    assert perturb.green_sign("directx") == 1.0
    assert perturb.CONVENTIONS == encoding.CONVENTIONS
    with pytest.raises(ValueError, match=r"convention must be one of \('opengl', 'directx'\); "
                                         r"got 'OpenGL'"):
        perturb.green_sign("OpenGL")


@pytest.mark.parametrize("convention", perturb.CONVENTIONS)
@pytest.mark.parametrize("h", [1.0, -1.0])
@pytest.mark.parametrize("source", ["face", "vertex"])
def test_plus_green_tilts_toward_the_documented_image_row(llvm, convention, h, source):
    """A texel with more green than 0.5 tilts the world normal toward the image's top row
    (``-dp/dv``: v = 0 is the top row) for "opengl" and toward the bottom row for "directx",
    whatever the UV handedness ``h`` and whether the tangent is per face or a vertex tangent;
    more red always tilts it toward ``+dp/du`` (the image's right).

    The surface is a random frame with ``dp_du`` along ``s`` (or a random in-plane vertex
    tangent) and ``dp_dv`` on the side of ``t`` given by ``h``, with some shear.
    """
    import mitsuba as mi

    rng = np.random.default_rng(1)
    n_rows = 500
    s, t, nn = _random_frames(rng, n_rows)
    if source == "face":
        tangent, dp_du = None, s * rng.uniform(0.5, 2, (n_rows, 1))
    else:
        angle = rng.uniform(-np.pi, np.pi, n_rows)[:, None]
        dp_du = np.cos(angle) * s + np.sin(angle) * t  # the vertex tangent, world space
    b_dir = np.cross(nn, _unit(dp_du))
    dp_dv = h * b_dir * rng.uniform(0.5, 2, (n_rows, 1)) + 0.3 * _unit(dp_du)  # sheared
    frame = _frame(mi, s, t, nn)
    w = perturb.uv_handedness(frame.t, _vec(mi, dp_dv)) if source == "face" else h
    if source == "vertex":
        c, sn, ok = perturb.local_tangent(_vec(mi, dp_du), frame)
        assert np.all(_np(ok))
        tangent = (c, sn)
    for rgb, toward in (((0.5, 0.8, 0.7), "green"), ((0.8, 0.5, 0.7), "red")):
        texel = np.tile(rgb, (n_rows, 1))
        sign_b = perturb.green_sign(convention)
        local = perturb.texel_to_local(mi.Color3f(texel.T.astype(np.float32)), 1.0, 1.0,
                                       sign_b, w, tangent)
        world = _np(frame.to_world(local))
        if toward == "green":
            up_the_picture = np.sum(world * -dp_dv, axis=1)
            expected = 1.0 if convention == "opengl" else -1.0
            assert np.all(np.sign(up_the_picture) == expected)
        else:
            assert np.all(np.sum(world * dp_du, axis=1) > 0)


@pytest.mark.parametrize("convention", perturb.CONVENTIONS)
def test_face_frame_reproduces_mitsubas_reading_for_the_matching_convention(llvm, convention):
    """Per-face frames: with ``h = -1`` an OpenGL texel gives Mitsuba's local vector
    ``2 rgb - 1`` exactly, with ``h = +1`` a DirectX texel does (the identities the
    built-in ``normalmap`` comparison tests rely on); the other map gives green negated."""
    import mitsuba as mi

    rng = np.random.default_rng(2)
    texel = _texels(rng, 200).astype(np.float32)
    h = -1.0 if convention == "opengl" else 1.0
    sign_b = perturb.green_sign(convention)
    got = _np(perturb.texel_to_local(mi.Color3f(texel.T), 1.0, 1.0, sign_b, h))
    np.testing.assert_array_equal(got, (texel * 2.0 - 1.0).astype(np.float32))
    other = _np(perturb.texel_to_local(mi.Color3f(texel.T), 1.0, 1.0, sign_b, -h))
    np.testing.assert_array_equal(other[:, 1], -got[:, 1])


# ---------------------------------------------------------------------------------------
# decoding and strength
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("strength", [1.0, 0.0, 0.35, 2.5, -1.0])
@pytest.mark.parametrize("convention", perturb.CONVENTIONS)
def test_strength_and_decode_match_encoding_decode_normals(llvm, strength, convention):
    """normalize(decode_texel(rgb, s)) is encoding.decode_normals(rgb, convention, s) once
    green is read in the map's convention: decode_normals' +y is image-up, i.e. along -B,
    so its y equals ``-green_sign * y``. Same glTF scale semantics, every strength."""
    import mitsuba as mi

    rng = np.random.default_rng(3)
    rgb = _texels(rng, 1000).astype(np.float32)
    n = _np(perturb.decode_texel(mi.Color3f(rgb.T), mi.Float(strength)))
    n = _unit(n) * np.array([1.0, -perturb.green_sign(convention), 1.0])
    want = encoding.decode_normals(rgb, convention, strength)
    np.testing.assert_allclose(n, want, rtol=0, atol=TOL.perturb_f32)


def test_strength_is_differentiable(llvm):
    """d(decoded x)/d(strength) by forward AD is ``2 r - 1`` (x is linear in strength)."""
    import drjit as dr
    import mitsuba as mi

    rgb = np.array([[0.2, 0.7, 0.9], [0.9, 0.1, 0.6]], np.float32)
    s = mi.Float(1.5)
    dr.enable_grad(s)
    n = perturb.decode_texel(mi.Color3f(rgb.T), s)
    dr.forward(s)
    np.testing.assert_allclose(np.array(dr.grad(n.x)), rgb[:, 0] * 2 - 1, atol=TOL.f32)
    assert np.all(np.array(dr.grad(n.z)) == 0)


# ---------------------------------------------------------------------------------------
# handedness and Gram-Schmidt
# ---------------------------------------------------------------------------------------
def test_uv_handedness_is_the_sign_of_the_uv_triple_product(llvm):
    """h = sign(dot(cross(n, dp_du), dp_dv)) for Mitsuba's frame (s from dp_du), including
    strongly sheared UVs; +1 where dp_dv has no component along t (degenerate UVs)."""
    import mitsuba as mi

    rng = np.random.default_rng(4)
    n_rows = 2000
    _, _, nn = _random_frames(rng, n_rows)
    dp_du, dp_dv = rng.normal(size=(2, n_rows, 3))
    s = _unit(dp_du - nn * np.sum(nn * dp_du, 1, keepdims=True))
    frame = _frame(mi, s, np.cross(nn, s), nn)
    got = _np(perturb.uv_handedness(frame.t, _vec(mi, dp_dv)))
    want = np.sign(np.sum(np.cross(nn, dp_du) * dp_dv, axis=1))
    keep = np.abs(np.sum(np.cross(nn, _unit(dp_du)) * _unit(dp_dv), 1)) > 1e-4  # float32 ties
    np.testing.assert_array_equal(got[keep], want[keep])
    degenerate = perturb.uv_handedness(frame.t, _vec(mi, np.zeros((n_rows, 3))))
    assert np.all(_np(degenerate) == 1.0)


def test_local_tangent_is_gram_schmidt_in_the_shading_frame(llvm):
    """(c, s_) are the components of normalize(T - n dot(n, T)) along (s, t): unit, and
    that vector rebuilt in world space is orthogonal to n and the numpy Gram-Schmidt."""
    import mitsuba as mi

    rng = np.random.default_rng(5)
    n_rows = 2000
    s, t, nn = _random_frames(rng, n_rows)
    tangent = rng.normal(size=(n_rows, 3)) * rng.uniform(1e-3, 1e3, (n_rows, 1))
    c, sn, ok = perturb.local_tangent(_vec(mi, tangent), _frame(mi, s, t, nn))
    c, sn = _np(c), _np(sn)
    assert np.all(_np(ok))
    np.testing.assert_allclose(c * c + sn * sn, 1.0, atol=TOL.frame_ortho)
    world = c[:, None] * s + sn[:, None] * t
    want = _unit(tangent - nn * np.sum(nn * tangent, 1, keepdims=True))
    np.testing.assert_allclose(world, want, atol=TOL.perturb_f32)


@pytest.mark.parametrize("tangent", [(0.0, 0.0, 0.0), (0.0, 0.0, 2.0), (0.0, 0.0, -1.0),
                                     (1e-8, 0.0, 1.0), (np.nan, 0.0, 0.0), (np.inf, 1.0, 0.0)])
def test_local_tangent_degenerate_falls_back_to_s(llvm, tangent):
    """Zero, normal-parallel (also within float32 noise of it) and non-finite tangents give
    the per-face tangent (1, 0) and valid = False."""
    import mitsuba as mi

    frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    c, sn, ok = perturb.local_tangent(mi.Vector3f(*tangent), frame)
    assert (_np(c)[0], _np(sn)[0], bool(_np(ok)[0])) == (1.0, 0.0, False)


@pytest.mark.parametrize("tilt", [1e-4, 1e-3, 0.5])
def test_local_tangent_close_to_the_normal_is_kept(llvm, tilt):
    """A tangent whose in-plane part is small but well above float32 noise (sin >= 1e-4) is
    used, not replaced: (0, tilt, 1) gives exactly the in-plane direction (0, 1)."""
    import mitsuba as mi

    frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    c, sn, ok = perturb.local_tangent(mi.Vector3f(0.0, tilt, 1.0), frame)
    assert (_np(c)[0], _np(sn)[0], bool(_np(ok)[0])) == (0.0, 1.0, True)


def test_uv_normal_to_local_is_the_tbn_product(llvm):
    """(x, y_B, z) -> x T + y_B w cross(N, T) + z N in the local frame, for both signs;
    tangent=None is the per-face frame T = s (the same as tangent (1, 0)), and the length is
    kept (the UV frame is orthonormal)."""
    import mitsuba as mi

    rng = np.random.default_rng(6)
    n_rows = 1000
    v = rng.normal(size=(n_rows, 3)).astype(np.float32)
    angle = rng.uniform(-np.pi, np.pi, n_rows)
    c, sn = np.cos(angle), np.sin(angle)
    w = np.where(rng.random(n_rows) < 0.5, -1.0, 1.0)
    got = _np(perturb.uv_normal_to_local(_vec(mi, v), mi.Float(w),
                                         (mi.Float(c), mi.Float(sn))))
    T = np.stack([c, sn, 0 * c], 1)
    B = w[:, None] * np.cross([0.0, 0.0, 1.0], T)
    want = v[:, :1] * T + v[:, 1:2] * B + v[:, 2:] * np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(got, want, atol=TOL.perturb_f32 * 10)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), np.linalg.norm(v, axis=1),
                               rtol=TOL.perturb_f32)
    face = _np(perturb.uv_normal_to_local(_vec(mi, v), mi.Float(w)))
    same = _np(perturb.uv_normal_to_local(_vec(mi, v), mi.Float(w), (1.0, 0.0)))
    np.testing.assert_array_equal(face, same)


# ---------------------------------------------------------------------------------------
# the perturbed frame
# ---------------------------------------------------------------------------------------
def _assert_orthonormal_right_handed(f):
    """(N, 3, 3) columns s, t, n: orthonormal with det = +1, finite."""
    assert np.all(np.isfinite(f))
    gram = np.einsum("nki,nkj->nij", f, f)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape),
                               atol=TOL.frame_ortho)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=TOL.frame_ortho)


@pytest.mark.parametrize("flip", [True, False])
def test_perturbed_frame_equals_mitsubas(llvm, flip):
    """For per-face frames it is Mitsuba's ``frame()`` (reference.perturbed_frame, float64),
    flip rule included, for texels on the whole sphere and views from both sides."""
    import mitsuba as mi

    rng = np.random.default_rng(7)
    n_rows = 4000
    n = rng.normal(size=(n_rows, 3)).astype(np.float32)
    wi = _unit(rng.normal(size=(n_rows, 3))).astype(np.float32)
    got = _np(perturb.perturbed_frame(_vec(mi, n), _vec(mi, wi), flip))
    want = reference.perturbed_frame(n, wi, flip)
    _assert_orthonormal_right_handed(got)
    keep = np.isfinite(want).all(axis=(1, 2)) & (np.abs(_unit(n)[:, 0]) < 0.999)
    np.testing.assert_allclose(got[keep], want[keep], atol=TOL.perturb_f32 * 10)


def test_perturbed_frame_keeps_the_uv_tangent(llvm):
    """With a vertex tangent T = (c, s_, 0) the frame's s' is normalize(T - n' dot(n', T)):
    an anisotropic nested BSDF stays aligned with +u; orthonormal, right-handed."""
    import mitsuba as mi

    rng = np.random.default_rng(8)
    n_rows = 2000
    n = (_texels(rng, n_rows) * 2 - 1).astype(np.float32)
    wi = _unit(rng.normal(size=(n_rows, 3)) + [0, 0, 2]).astype(np.float32)
    angle = rng.uniform(-np.pi, np.pi, n_rows)
    T = np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1)
    f = _np(perturb.perturbed_frame(_vec(mi, n), _vec(mi, wi), False,
                                    (mi.Float(T[:, 0]), mi.Float(T[:, 1]))))
    _assert_orthonormal_right_handed(f)
    nn = _unit(n.astype(np.float64))
    np.testing.assert_allclose(f[:, :, 2], nn, atol=TOL.perturb_f32)
    want_s = _unit(T - nn * np.sum(nn * T, 1, keepdims=True))
    np.testing.assert_allclose(f[:, :, 0], want_s, atol=TOL.perturb_f32 * 10)


DEGENERATE_NORMALS = {
    "zero": (0.0, 0.0, 0.0),
    "nan": (np.nan, 0.0, 1.0),
    "inf": (np.inf, 0.0, 1.0),
    "along +s": (1.0, 0.0, 0.0),
    "along -s": (-3.0, 0.0, 0.0),
    "in the tangent plane": (0.6, 0.8, 0.0),
    "tiny": (1e-30, 0.0, 1e-30),
    "huge": (3e38, 3e38, 3e38),
}


@pytest.mark.parametrize("name", DEGENERATE_NORMALS)
@pytest.mark.parametrize("tangent", [None, (0.6, 0.8)])
def test_perturbed_frame_is_finite_for_degenerate_normals(variant, name, tangent):
    """Zero/NaN/Inf normals give the unperturbed (0, 0, 1); normals parallel to T or in the
    tangent plane, tiny and huge ones give finite orthonormal right-handed frames with
    n' = normalize(n). In every variant."""
    import mitsuba as mi

    n = DEGENERATE_NORMALS[name]
    wi = mi.Vector3f(0.0, 0.6, 0.8)
    tan = None if tangent is None else (mi.Float(tangent[0]), mi.Float(tangent[1]))
    f = _np(perturb.perturbed_frame(mi.Vector3f(*n), wi, False, tan)).reshape(1, 3, 3)
    _assert_orthonormal_right_handed(f)
    if name in ("zero", "nan", "inf"):
        np.testing.assert_array_equal(f[0, :, 2], [0.0, 0.0, 1.0])
    else:
        want = _unit(np.array(n, np.float64) / np.max(np.abs(n)))
        np.testing.assert_allclose(f[0, :, 2], want, atol=TOL.perturb_f32)


def test_frame_to_world_composes(llvm):
    """frame_to_world(local, base) has the axes base @ local (3 x 3 column matrices)."""
    import mitsuba as mi

    rng = np.random.default_rng(9)
    base = _random_frames(rng, 100)
    local = _random_frames(rng, 100)
    got = _np(perturb.frame_to_world(_frame(mi, *local), _frame(mi, *base)))
    want = np.einsum("nij,njk->nik", np.stack(base, -1), np.stack(local, -1))
    np.testing.assert_allclose(got, want, atol=TOL.perturb_f32)


# ---------------------------------------------------------------------------------------
# shadowing term
# ---------------------------------------------------------------------------------------
def test_shadowing_term_equals_mitsubas(llvm):
    """Estevez's G from the rewritten formula equals reference.shadowing_term (Mitsuba's form,
    float64) for random perturbed normals and directions on both sides."""
    import mitsuba as mi

    rng = np.random.default_rng(10)
    n = _unit(rng.normal(size=(5000, 3)) + [0, 0, 1])
    wo = _unit(rng.normal(size=(5000, 3)))
    got = _np(perturb.shadowing_term(_vec(mi, n), _vec(mi, wo)))
    want = reference.shadowing_term(n[:, 2], wo[:, 2])
    np.testing.assert_allclose(got, want, atol=TOL.perturb_f32)
    assert np.all((got >= 0) & (got <= 1))


@pytest.mark.parametrize("n, wo, want", [
    ((0, 0, 1), (1, 0, 0), 1.0),     # unperturbed normal, grazing wo (Mitsuba: 0 * inf)
    ((1, 0, 0), (1, 0, 0), 0.0),     # normal in the tangent plane, grazing wo
    ((1, 0, 0), (0, 0, 1), 1.0),     # normal in the tangent plane, wo along n
    ((0.6, 0, 0.8), (0, 0, -1), 1.0),
    ((0.6, 0, 0.8), (1, 0, 0), 0.0),
])
def test_shadowing_term_limits(variant, n, wo, want):
    """The limits at grazing directions and tangent-plane normals are finite and the
    continuous limits of G (1 where unperturbed, 0 at a grazing wo otherwise)."""
    import mitsuba as mi

    got = float(_np(perturb.shadowing_term(mi.Vector3f(*n), mi.Vector3f(*wo))).ravel()[0])
    assert got == pytest.approx(want, abs=TOL.f32)


# ---------------------------------------------------------------------------------------
# to_uv
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("matrix, signs", [
    (np.eye(3), (1.0, 1.0)),
    ([[4, 0, 0.25], [0, 3, -1], [0, 0, 1]], (1.0, 1.0)),
    ([[-1, 0, 1], [0, 1, 0], [0, 0, 1]], (-1.0, 1.0)),
    ([[2, 0, 0], [0, -2, 1], [0, 0, 1]], (1.0, -1.0)),
    ([[-1, 0, 0], [0, -1, 0], [0, 0, 1]], (-1.0, -1.0)),
])
def test_uv_axis_signs_follow_scales_and_flips(matrix, signs):
    """Translations and positive scales keep the axes; negative scales mirror them."""
    assert perturb.uv_axis_signs(matrix) == signs


@pytest.mark.parametrize("matrix", [
    [[0, -1, 0], [1, 0, 0], [0, 0, 1]],                        # 90 degree rotation
    [[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]],                # 37 degree rotation
    [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]],                       # shear
    [[0, 0, 0], [0, 1, 0], [0, 0, 1]],                         # collapsed u
    [[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]],
])
def test_uv_axis_signs_rejects_rotations_and_shears(matrix):
    """Anything but a diagonal linear part raises ValueError showing the matrix."""
    with pytest.raises(ValueError, match=r"to_uv (has the linear part|must be a finite)"):
        perturb.uv_axis_signs(matrix)


def test_scalar_variant_agrees_with_llvm():
    """The whole chain (decode, vertex tangent, frame, shadowing) gives the same numbers in
    scalar_rgb as in llvm_ad_rgb, row by row (the module is variant-agnostic)."""
    from tests.support import use_variant

    rng = np.random.default_rng(11)
    rows = 6
    rgb = _texels(rng, rows).astype(np.float32)
    wi = _unit(rng.normal(size=(rows, 3)) + [0, 0, 1]).astype(np.float32)
    wo = _unit(rng.normal(size=(rows, 3)) + [0, 0, 1]).astype(np.float32)
    tangent = rng.normal(size=(rows, 3)).astype(np.float32)
    s, t, nn = (a.astype(np.float32) for a in _random_frames(rng, rows))

    def chain(mi, rgb, wi, wo, tangent, s, t, nn):
        frame = _frame(mi, s, t, nn)
        c, sn, _ = perturb.local_tangent(_vec(mi, tangent), frame)
        local = perturb.texel_to_local(mi.Color3f(rgb.T) if rgb.ndim == 2 else
                                       mi.Color3f(*rgb.tolist()), 0.7, -1.0, -1.0,
                                       -1.0, (c, sn))
        f = perturb.perturbed_frame(local, _vec(mi, wi), True, (c, sn))
        g = perturb.shadowing_term(f.n, _vec(mi, wo))
        return np.concatenate([_np(f).reshape(-1, 9), _np(g).reshape(-1, 1)], axis=1)

    import mitsuba as mi

    use_variant("llvm_ad_rgb")
    batch = chain(mi, rgb, wi, wo, tangent, s, t, nn)
    use_variant("scalar_rgb")
    rows_out = np.concatenate([chain(mi, *(a[k] for a in (rgb, wi, wo, tangent, s, t, nn)))
                               for k in range(rows)])
    np.testing.assert_allclose(rows_out, batch, atol=TOL.perturb_f32)
