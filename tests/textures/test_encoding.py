"""Normal maps as data (mi_normalmap.textures.encoding): encoding, green conventions, strength,
quantisation with its stated angular error bound, and the refusal of bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.support import TOL
from mi_normalmap.textures import encoding as enc

BITS = [8, 16]

#: Hypothesis settings of this module: the machine is shared, so no per-example deadline.
_hyp = settings(deadline=None, max_examples=60)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_unit(n: int, seed: int) -> np.ndarray:
    return _unit(np.random.default_rng(seed).standard_normal((n, 3)))


def _round_trip(n, bits: int, convention: str = "opengl") -> np.ndarray:
    rgb = enc.encode_normals(n, convention)
    codes = enc.quantize(rgb, bits)
    return enc.decode_normals(enc.dequantize(codes, bits), convention)


#: Batches of direction vectors (not all tiny) drawn by hypothesis.
vectors = arrays(np.float64, st.tuples(st.integers(1, 32), st.just(3)),
                 elements=st.floats(-1.0, 1.0, width=64))


# ---------------------------------------------------------------------------------------
# Encoding and decoding
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", enc.CONVENTIONS)
@_hyp
@given(v=vectors)
def test_encode_is_half_n_plus_half(convention, v):
    """encode_normals stores n * 0.5 + 0.5 of the normalised n, green negated for DirectX,
    as float32 in [0, 1] of the input's shape."""
    assume(np.all(np.linalg.norm(v, axis=-1) > 1e-3))
    rgb = enc.encode_normals(v, convention)
    n = _unit(v)
    if convention == "directx":
        n[..., 1] *= -1
    assert rgb.dtype == np.float32 and rgb.shape == v.shape
    assert np.all((rgb >= 0) & (rgb <= 1))
    np.testing.assert_allclose(rgb, n * 0.5 + 0.5, rtol=0, atol=TOL.f32)


@pytest.mark.parametrize("convention", enc.CONVENTIONS)
@_hyp
@given(v=vectors)
def test_decode_inverts_encode(convention, v):
    """decode(encode(n, c), c) gives back the direction of n as a float32 unit vector."""
    assume(np.all(np.linalg.norm(v, axis=-1) > 1e-3))
    n = enc.decode_normals(enc.encode_normals(v, convention), convention)
    assert n.dtype == np.float32 and n.shape == v.shape
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=TOL.f32)
    assert np.all(enc.angle_between(n, v) <= TOL.f32)


def test_directions_of_the_channels():
    """Tangent +x is high red, +y (image up) is high green in OpenGL maps and low green in
    DirectX maps, +z is high blue; a flat normal is (0.5, 0.5, 1)."""
    axes = np.eye(3)
    gl = enc.encode_normals(axes, "opengl")
    dx = enc.encode_normals(axes, "directx")
    np.testing.assert_allclose(np.diag(gl), 1.0, atol=TOL.f32)
    np.testing.assert_allclose(dx[1], [0.5, 0.0, 0.5], atol=TOL.f32)
    np.testing.assert_allclose(gl[2], [0.5, 0.5, 1.0], atol=TOL.f32)


@_hyp
@given(rgb=arrays(np.float64, (16, 3), elements=st.floats(0.0, 1.0, width=32)))
@example(rgb=np.full((16, 3), np.float32(0.49331573), dtype=np.float64))
def test_conventions_differ_by_a_green_flip(rgb):
    """decode(rgb, "directx") == decode(flip_green(rgb), "opengl"); flip_green is an
    involution and convert_convention flips exactly when the conventions differ."""
    assume(np.all(np.linalg.norm(rgb * 2 - 1, axis=-1) > 1e-2))
    # float32 rounding of 1 - g and 2 g - 1 (absolute, ~ulp) is amplified by 1 / |2 rgb - 1|
    # when decode renormalises; found by hypothesis at |2 rgb - 1| = 0.023 (error 1.7e-6).
    length = np.linalg.norm(rgb * 2 - 1, axis=-1, keepdims=True)
    err = np.abs(enc.decode_normals(rgb, "directx")
                 - enc.decode_normals(enc.flip_green(rgb), "opengl"))
    assert (err <= TOL.encoding_flip_abs / length).all(), err.max()
    np.testing.assert_allclose(enc.flip_green(enc.flip_green(rgb)), rgb, atol=TOL.f32)
    np.testing.assert_array_equal(enc.convert_convention(rgb, "opengl", "directx"),
                                  enc.flip_green(rgb))
    np.testing.assert_array_equal(enc.convert_convention(rgb, "directx", "directx"),
                                  rgb.astype(np.float32))


@pytest.mark.parametrize("bits", BITS)
def test_flip_green_on_integer_codes(bits):
    """On integer codes flip_green maps G to 2**bits - 1 - G exactly, keeping R, B and dtype,
    and agrees with flipping the dequantised floats."""
    codes = enc.quantize(np.random.default_rng(3).random((50, 3)), bits)
    flipped = enc.flip_green(codes)
    top = 2**bits - 1
    assert flipped.dtype == codes.dtype
    np.testing.assert_array_equal(flipped[:, [0, 2]], codes[:, [0, 2]])
    np.testing.assert_array_equal(flipped[:, 1].astype(int), top - codes[:, 1].astype(int))
    np.testing.assert_allclose(enc.dequantize(flipped, bits),
                               enc.flip_green(enc.dequantize(codes, bits)), atol=TOL.f32)


@_hyp
@given(rgb=arrays(np.float64, (16, 3), elements=st.floats(0.0, 1.0, width=32)),
       strength=st.floats(-4.0, 4.0))
def test_strength_scales_the_slopes(rgb, strength):
    """strength is glTF's normalTexture.scale: the decoded direction is that of
    (s x, s y, z) with (x, y, z) = rgb * 2 - 1, so the slopes x/z and y/z scale by s."""
    raw = rgb * 2 - 1
    assume(np.all(np.abs(raw[:, 2]) > 1e-2))
    n1 = enc.decode_normals(rgb).astype(np.float64)
    ns = enc.decode_normals(rgb, strength=strength).astype(np.float64)
    expected = _unit(raw * [strength, strength, 1.0])
    np.testing.assert_allclose(ns, expected, atol=TOL.f32)
    slopes1 = n1[:, :2] / n1[:, 2:]
    slopes_s = ns[:, :2] / ns[:, 2:]
    scale = np.maximum(1.0, np.abs(slopes_s))          # relative where slopes are large
    np.testing.assert_allclose(slopes_s / scale, strength * slopes1 / scale, atol=10 * TOL.f32)


def test_strength_zero_flattens():
    """strength = 0 decodes every texel with a non-zero blue offset to (0, 0, sign(z))."""
    rgb = np.random.default_rng(5).random((100, 3))
    rgb[:, 2] = np.where(rgb[:, 2] < 0.5, rgb[:, 2] * 0.9, 0.55 + rgb[:, 2] * 0.45)
    n = enc.decode_normals(rgb, strength=0.0)
    np.testing.assert_array_equal(n[:, :2], 0.0)
    np.testing.assert_array_equal(n[:, 2], np.sign(rgb[:, 2] * 2 - 1))


@pytest.mark.parametrize("shape", [(3,), (7, 3), (4, 5, 3), (2, 3, 4, 3)])
def test_any_leading_shape(shape):
    """Every function keeps arbitrary leading dimensions (..., 3)."""
    v = np.random.default_rng(6).standard_normal(shape) + [0, 0, 3]
    rgb = enc.encode_normals(v)
    codes = enc.quantize(rgb, 8)
    assert rgb.shape == codes.shape == enc.decode_normals(rgb).shape == shape
    assert enc.dequantize(codes, 8).shape == enc.flip_green(codes).shape == shape
    assert enc.angle_between(v, rgb).shape == shape[:-1]


@pytest.mark.parametrize("angle", [1e-8, 1e-5, 1e-2, 1.0, 3.0])
def test_angle_between_is_accurate(angle):
    """angle_between recovers a known angle to float64 precision, also at tiny angles where
    acos(dot) loses all digits; it ignores the vectors' lengths."""
    a = np.array([2.0, 0.0, 0.0])
    b = 0.5 * np.array([math.cos(angle), math.sin(angle), 0.0])
    assert enc.angle_between(a, b) == pytest.approx(angle, rel=TOL.encoding_angle_f64)


# ---------------------------------------------------------------------------------------
# Quantisation
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("bits", BITS)
def test_quantize_picks_the_nearest_code(bits):
    """quantize returns the nearest code (within half a step) in the right unsigned dtype,
    and dequantize(quantize(.)) is the identity on codes."""
    top = 2**bits - 1
    rgb = np.random.default_rng(7).random((10_000, 3))
    codes = enc.quantize(rgb, bits)
    assert codes.dtype == enc.BIT_DEPTHS[bits]
    assert np.all(np.abs(codes / top - rgb) <= 0.5 / top + 1e-12)
    all_codes = np.random.default_rng(8).integers(0, top + 1, (10_000, 3))
    all_codes[:2] = [[0, top, 0], [top, 0, top]]
    np.testing.assert_array_equal(enc.quantize(enc.dequantize(all_codes, bits), bits),
                                  all_codes)


@pytest.mark.parametrize("convention", enc.CONVENTIONS)
@pytest.mark.parametrize("bits", BITS)
@_hyp
@given(v=vectors)
def test_round_trip_within_stated_bound(bits, convention, v):
    """For any direction, encode -> quantize -> dequantize -> decode moves it by no more than
    quantization_error_bound(bits)."""
    assume(np.all(np.linalg.norm(v, axis=-1) > 1e-3))
    err = enc.angle_between(v, _round_trip(v, bits, convention))
    assert err.max() <= enc.quantization_error_bound(bits)


def _adversarial(bits: int) -> np.ndarray:
    """Directions chosen to maximise the rounding error.

    * The six axes and directions a fraction of a code step away from them (the channels at
      0.5 sit exactly on, or just beside, a rounding tie).
    * For random code triples: the corners of the code's rounding cell (every channel half a
      code off), projected to the sphere.
    """
    step = 2.0 / (2**bits - 1)                      # one code in [-1, 1]
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    near = []
    for frac in (0.49, 0.5, 0.51, 1.0, 1.49, 1e-3):
        for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            near.append([sx * frac * step, sy * frac * step, 1.0])
            near.append([1.0, sx * frac * step, sy * frac * step])
            near.append([sx * frac * step, -1.0, sy * frac * step])
    rng = np.random.default_rng(bits)
    top = 2**bits - 1
    centres = np.rint((_random_unit(2000, bits + 1) * 0.5 + 0.5) * top) / top * 2 - 1
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T   # (8, 3)
    shrink = 1.0 - 1e-3 * rng.random((len(centres), 8, 1))     # stay inside the cell
    corners = centres[:, None, :] + signs[None] * 0.5 * step * shrink
    return _unit(np.concatenate([axes, np.array(near), corners.reshape(-1, 3)]))


@pytest.mark.parametrize("convention", enc.CONVENTIONS)
@pytest.mark.parametrize("bits", BITS)
def test_round_trip_adversarial_cases(bits, convention):
    """Near-axis directions and corners of rounding cells also respect the bound."""
    v = _adversarial(bits)
    err = enc.angle_between(v, _round_trip(v, bits, convention))
    assert err.max() <= enc.quantization_error_bound(bits)


@pytest.mark.parametrize("bits", BITS)
def test_stated_bound_is_not_loose(bits):
    """The largest error over 2e5 random unit vectors reaches
    TOL.encoding_bound_tightness of the stated bound: it is a bound worth stating."""
    v = _random_unit(200_000, seed=bits)
    worst = enc.angle_between(v, _round_trip(v, bits)).max()
    assert worst >= TOL.encoding_bound_tightness * enc.quantization_error_bound(bits)


def test_more_bits_tighter_bound():
    """The 16-bit bound is smaller than the 8-bit one by about the ratio of code steps."""
    ratio = enc.quantization_error_bound(8) / enc.quantization_error_bound(16)
    assert 0.9 * 65535 / 255 < ratio < 65535 / 255


# ---------------------------------------------------------------------------------------
# Dr.Jit inputs
# ---------------------------------------------------------------------------------------
def test_drjit_scalar_vector_input():
    """A Dr.Jit scalar 3-vector is accepted and treated like a (3,) numpy array."""
    import drjit as dr

    v = dr.scalar.Array3f(0.3, -0.2, 0.9)
    np.testing.assert_array_equal(enc.encode_normals(v),
                                  enc.encode_normals(np.array([0.3, -0.2, 0.9], np.float32)))


def test_drjit_jit_vectors_and_tensors(llvm):
    """JIT 3-vectors (structure of arrays, shape (3, N)) are read as N vectors; tensors as
    their numpy shape. Results equal the numpy path."""
    import mitsuba as mi

    v = np.random.default_rng(9).standard_normal((5, 3)) + [0, 0, 2]
    vec = mi.Vector3f(v[:, 0], v[:, 1], v[:, 2])
    expected = enc.encode_normals(v.astype(np.float32))
    np.testing.assert_array_equal(enc.encode_normals(vec), expected)
    tensor = mi.TensorXf(expected.reshape(5, 1, 3))
    np.testing.assert_array_equal(enc.decode_normals(tensor),
                                  enc.decode_normals(expected).reshape(5, 1, 3))


# ---------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------
_GOOD = np.full((2, 3), 0.75)
_NAN = np.array([[0.5, 0.5, 1.0], [0.5, np.nan, 1.0]])
_INF = np.array([[0.5, np.inf, 1.0]])

BAD_INPUT = [
    # (function, args, kwargs, exception, pattern)
    (enc.encode_normals, (np.ones((4, 2)),), {}, ValueError,
     r"n must have shape \(\.\.\., 3\).*\(4, 2\)"),
    (enc.encode_normals, (np.float64(1.0),), {}, ValueError, r"n must have shape.*got shape \(\)"),
    (enc.encode_normals, (_NAN,), {}, ValueError, r"n must be finite.*nan at index \(1, 1\)"),
    (enc.encode_normals, (_INF,), {}, ValueError, r"n must be finite.*inf"),
    (enc.encode_normals, (np.zeros((2, 3)),), {}, ValueError, r"n holds 2 zero-length"),
    (enc.encode_normals, (_GOOD, "vulkan"), {}, ValueError,
     r"convention must be one of \('opengl', 'directx'\); got 'vulkan'"),
    (enc.encode_normals, (np.array([["a", "b", "c"]]),), {}, TypeError, r"n must be a real"),
    (enc.decode_normals, (np.ones((3, 4)),), {}, ValueError, r"rgb must have shape.*\(3, 4\)"),
    (enc.decode_normals, (_NAN,), {}, ValueError, r"rgb must be finite"),
    (enc.decode_normals, (np.array([[0.5, 0.5, 1.5]]),), {}, ValueError,
     r"rgb must lie in \[0, 1\].*1\.5 at index \(0, 2\)"),
    (enc.decode_normals, (np.full((1, 3), 0.5),), {}, ValueError,
     r"decode_normals\(\): rgb holds 1 zero-length normal"),
    (enc.decode_normals, (np.array([[0.9, 0.1, 0.5]]),), {"strength": 0.0}, ValueError,
     r"zero-length"),
    (enc.decode_normals, (np.array([[128, 128, 255]], np.uint8),), {}, TypeError,
     r"integer dtype uint8.*dequantize"),
    (enc.decode_normals, (_GOOD, "dx"), {}, ValueError, r"convention must be one of"),
    (enc.decode_normals, (_GOOD,), {"strength": float("nan")}, ValueError,
     r"strength must be a finite real number; got nan"),
    (enc.decode_normals, (_GOOD,), {"strength": "2"}, TypeError, r"strength must be a real"),
    (enc.quantize, (_GOOD, 10), {}, ValueError, r"bits must be one of \(8, 16\); got 10"),
    (enc.quantize, (_GOOD, True), {}, ValueError, r"bits must be one of \(8, 16\); got True"),
    (enc.quantize, (np.array([[-0.1, 0.5, 1.0]]), 8), {}, ValueError, r"rgb must lie in \[0, 1\]"),
    (enc.dequantize, (np.array([[0, 256, 3]]), 8), {}, ValueError,
     r"codes must lie in \[0, 255\] for bits=8.*256 at index \(0, 1\)"),
    (enc.dequantize, (np.array([[0.0, 1.0, 3.0]]), 8), {}, TypeError, r"integer array"),
    (enc.dequantize, (np.array([[1, 2]]), 16), {}, ValueError, r"codes must have shape"),
    (enc.dequantize, (np.array([[1, 2, 3]]), 12), {}, ValueError, r"bits must be one of"),
    (enc.quantization_error_bound, (32,), {}, ValueError, r"bits must be one of.*got 32"),
    (enc.flip_green, (np.ones((3, 2)),), {}, ValueError, r"rgb must have shape"),
    (enc.flip_green, (np.ones((3, 2), np.uint8),), {}, ValueError, r"rgb must have shape"),
    (enc.convert_convention, (_GOOD, "opengl", "metal"), {}, ValueError,
     r"convention must be one of.*'metal'"),
    (enc.angle_between, (np.ones(3), np.ones(2)), {}, ValueError, r"b must have shape"),
]


@pytest.mark.parametrize("func, args, kwargs, exc, pattern", BAD_INPUT,
                         ids=[f"{c[0].__name__}-{i}" for i, c in enumerate(BAD_INPUT)])
def test_bad_input_is_refused(func, args, kwargs, exc, pattern):
    """Bad shapes, non-finite values, zero-length vectors, out-of-range values, unknown
    conventions and bit depths raise a typed error naming the function, the parameter, the
    value received and what is accepted."""
    with pytest.raises(exc, match=pattern) as info:
        func(*args, **kwargs)
    assert f"mi_normalmap.textures.{func.__name__}()" in str(info.value)
