"""Tangent-space normal mapping as pure Dr.Jit math, wrapped by :mod:`.plugins.tangentnormalmap`.

Every function here is side-effect free and works in any Mitsuba variant: arguments are the
*active* variant's types (``mi.Float``, ``mi.Vector3f``, ``mi.Color3f``, ``mi.Frame3f``: one
value in ``scalar_*``, a batch of N in JIT variants), and the functions that build new vectors
build the active variant's ``mi.Vector3f`` / ``mi.Frame3f``. Everything is float32.

Spaces
------
* **map space** ``(x, y, z)``: a texel decoded as ``(2 r - 1, 2 g - 1, 2 b - 1)``; ``+x``
  is ``+u`` (the image's right-hand column), ``+z`` the surface normal, ``+y`` is up *or*
  down the picture according to the map's green convention.
* **UV frame** ``(T, B, N)``: ``N`` the shading normal, ``T`` the unit tangent along ``+u``
  (perpendicular to ``N``), ``B = w * cross(N, T)`` the unit bitangent along ``+dp/dv``.
  ``w`` in {-1, +1} is the UV *handedness*: ``+1`` where ``(T, +dp/dv, N)`` is right-handed.
  Mitsuba's ``bitmap`` has ``v = 0`` on the **top** row of the file, so ``+dp/dv`` points
  *down* the picture.
* **local frame**: Mitsuba's shading frame ``si.sh_frame = (s, t, n)``,
  ``s = normalize(dp_du - n dot(n, dp_du))``, ``t = cross(n, s)``; always right-handed, it
  ignores ``dp_dv``. Directions ``wi``/``wo`` of a BSDF are in this frame. A UV frame is
  represented *in* it by the in-plane tangent ``T = (c, s_, 0)`` and the sign ``w``; the
  per-face frame is ``c = 1, s_ = 0`` (``T = s``) with ``w = h`` from :func:`uv_handedness`.
* **world**: the scene's coordinates.

Green conventions (see ``docs/conventions.md``), against the picture as a person sees it:
``"opengl"``: ``+G`` tilts the normal toward the image's **top** row, i.e. along ``-B``;
``"directx"``: toward the **bottom** row, along ``+B``. :func:`green_sign` is that sign.

Relation to Mitsuba's built-in ``normalmap``
-------------------------------------------
The built-in reads a texel as ``(2 r - 1) s + (2 g - 1) t + (2 b - 1) n``, i.e. UV frame
``T = s``, ``B = t``: the green channel points along ``+dp/dv`` where ``h = +1`` (rectangle,
disk, PLY with v running down the picture: a DirectX map reads right) and along ``-dp/dv``
where ``h = -1`` (sphere, OBJ authored v-up, which Mitsuba flips: an OpenGL map reads right).
With the per-face frame and the right convention the functions here reproduce it exactly:
:func:`uv_normal_to_local` gives ``(x, green_sign * h * y, z)``, which is ``(x, y, z)`` for an
OpenGL map where ``h = -1`` and for a DirectX map where ``h = +1``. :func:`perturbed_frame`
and :func:`shadowing_term` are Mitsuba's ``frame()`` and ``eval_shadow_terminator``, made
finite for every input.
"""
from __future__ import annotations

import drjit as dr

from ..textures.encoding import CONVENTIONS

__all__ = [
    "CONVENTIONS",
    "green_sign",
    "uv_axis_signs",
    "decode_texel",
    "uv_handedness",
    "local_tangent",
    "uv_normal_to_local",
    "texel_to_local",
    "perturbed_frame",
    "frame_to_world",
    "shadowing_term",
]


#: ``sin^2`` of the angle between a tangent and the normal below which the tangent counts as
#: degenerate: ``sin < 1e-5`` (within 6e-4 degrees of ``+-n``), where the float32 rounding of
#: its in-plane components (~1e-7 of its length) would be more than 1 % of them.
_TANGENT_EPS2 = 1e-10


def green_sign(convention: str) -> float:
    """Sign taking a decoded green component ``y = 2 g - 1`` to the component along ``+B``.

    ``B`` points along ``+dp/dv``, which is *down* the picture in Mitsuba's UVs (``v = 0`` is
    the top row), so:

    Returns:
        ``-1.0`` for ``"opengl"`` (``+G`` toward the top row), ``+1.0`` for ``"directx"``
        (``+G`` toward the bottom row).

    Raises:
        ValueError: ``convention`` is not one of :data:`CONVENTIONS`.
    """
    if convention == "opengl":
        return -1.0
    if convention == "directx":
        return 1.0
    raise ValueError(f"mi_normalmap.plugins.perturb.green_sign(): convention must be one of "
                     f"{CONVENTIONS}; got {convention!r}")


def uv_axis_signs(to_uv, where: str = "mi_normalmap.plugins.perturb.uv_axis_signs(): to_uv") \
        -> tuple[float, float]:
    """How a texture's ``to_uv`` transform orients the texture on the surface.

    A texture reads the image at ``uv' = A uv + b`` (``to_uv``, 3 x 3 affine in homogeneous
    2-D coordinates). Translations (offsets) and positive scales (tiling) leave the texture's
    ``+u``/``+v`` along the surface's; a negative scale mirrors that axis, which mirrors the
    tangent-space vectors the map stores. A rotation or shear would turn the texture's axes
    away from the surface's ``T``/``B``, which an orthonormal UV frame cannot follow exactly,
    so it is rejected.

    Args:
        to_uv: (3, 3) array-like (numpy, ``mi.ScalarAffineTransform3f.matrix``), the affine
            matrix with the linear part ``A`` in the upper-left 2 x 2 block.
        where: how error messages name the matrix (a plugin passes its property).

    Returns:
        ``(sign_u, sign_v)``: ``sign(A[0, 0])`` and ``sign(A[1, 1])`` as floats (+-1.0).

    Raises:
        ValueError: ``to_uv`` is not a finite 3 x 3 matrix, or ``A`` is not diagonal with a
            non-zero diagonal (the message shows ``A``).
    """
    import numpy as np

    m = np.asarray(to_uv, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{where} must be a finite 3 x 3 affine matrix; got "
                         f"{m.tolist() if m.size <= 16 else m.shape}")
    a = m[:2, :2]
    scale = float(np.max(np.abs(a)))
    if scale == 0.0 or abs(a[0, 1]) > 1e-6 * scale or abs(a[1, 0]) > 1e-6 * scale \
            or a[0, 0] == 0.0 or a[1, 1] == 0.0:
        raise ValueError(f"{where} has the linear part {a.tolist()}, a rotation, "
                         f"shear or collapse of the texture; accepted: translations and "
                         f"(possibly negative) scales of u and v, i.e. a diagonal linear part")
    return (1.0 if a[0, 0] > 0.0 else -1.0), (1.0 if a[1, 1] > 0.0 else -1.0)


def decode_texel(rgb, strength=1.0):
    """A normal-map texel as an unnormalised map-space vector, with glTF's ``scale``.

    ``n = (2 r - 1, 2 g - 1, 2 b - 1) * (strength, strength, 1)``: ``strength`` scales the
    tangential components only (0 flattens, 1 keeps, > 1 exaggerates, < 0 inverts the relief),
    as glTF's ``normalTexture.scale`` and :func:`mi_normalmap.textures.encoding.decode_normals`; the
    result is normalised later (:func:`perturbed_frame`), so it need not be unit.

    Args:
        rgb: ``mi.Color3f`` (or any 3-vector) of raw, linear texel values in [0, 1].
        strength: ``mi.Float`` or float (differentiable).

    Returns:
        ``mi.Vector3f`` in map space.
    """
    import mitsuba as mi

    return mi.Vector3f((rgb.x * 2.0 - 1.0) * strength, (rgb.y * 2.0 - 1.0) * strength,
                       rgb.z * 2.0 - 1.0)


def uv_handedness(t, dp_dv):
    """Per-face UV handedness ``h``: ``+1`` where ``(T, +dp/dv, N)`` is right-handed, else -1.

    For the per-face frame ``T = s = normalize(dp_du - n dot(n, dp_du))`` and
    ``t = cross(n, s)`` (Mitsuba's ``si.sh_frame``), ``h = sign(dot(t, dp_dv))``, which equals
    ``sign(dot(cross(n, dp_du), dp_dv))`` wherever ``dp_du`` is not parallel to ``n`` and stays
    defined where ``dp_du = 0`` (a sphere's poles, where ``s`` is Mitsuba's fallback).

    Args:
        t: ``mi.Vector3f``, world space: ``si.sh_frame.t``.
        dp_dv: ``mi.Vector3f``, world space: ``si.dp_dv``.

    Returns:
        ``mi.Float`` in {-1, +1} (``+1`` where ``dot(t, dp_dv)`` is 0 or NaN: degenerate UVs).
    """
    import mitsuba as mi

    return dr.select(dr.dot(t, dp_dv) < 0.0, mi.Float(-1.0), mi.Float(1.0))


def local_tangent(tangent, frame):
    """A tangent vector (e.g. a mesh's ``vertex_tangent``) as the in-plane unit ``(c, s_)``.

    Gram-Schmidt against the shading normal done in the local frame: the vector's components
    along ``frame.s`` and ``frame.t``, normalised. Where that remainder is degenerate (a zero
    or non-finite tangent, or one within 6e-4 degrees of ``+-n``) the result is ``(1, 0)``
    (``T = s``, the per-face tangent) with ``valid`` false.

    Args:
        tangent: ``mi.Vector3f`` (or ``mi.Color3f``), any length, in the space of ``frame``.
        frame: ``mi.Frame3f``, the shading frame (world space), orthonormal.

    Returns:
        ``(c, s_, valid)``: ``mi.Float`` with ``c^2 + s_^2 = 1`` and ``mi.Bool``.
    """
    import mitsuba as mi

    v = mi.Vector3f(tangent.x, tangent.y, tangent.z)
    x, y, z = dr.dot(v, frame.s), dr.dot(v, frame.t), dr.dot(v, frame.n)
    planar = x * x + y * y
    total = planar + z * z
    valid = dr.isfinite(total) & (planar > _TANGENT_EPS2 * total) & (planar > 0.0)
    inv = dr.rsqrt(dr.select(valid, planar, 1.0))
    return dr.select(valid, x * inv, 1.0), dr.select(valid, y * inv, 0.0), valid


def uv_normal_to_local(n_uv, w, tangent=None):
    """A vector given by its UV-frame components ``(x, y_B, z)`` in the local frame.

    ``x T + y_B B + z N`` with ``T = (c, s_, 0)``, ``B = w * cross(N, T) = w (-s_, c, 0)``,
    ``N = (0, 0, 1)``: ``(x c - w y_B s_, x s_ + w y_B c, z)``.

    Args:
        n_uv: ``mi.Vector3f``, components along ``T``, ``B`` (``+dp/dv``) and ``N``.
        w: ``mi.Float`` or float in {-1, +1}, the UV handedness.
        tangent: ``(c, s_)`` from :func:`local_tangent`, or ``None`` for the per-face frame
            ``T = s`` (then the result is ``(x, w y_B, z)``, with no rotation).

    Returns:
        ``mi.Vector3f``, local frame, unnormalised (the length of ``n_uv``).
    """
    import mitsuba as mi

    y = n_uv.y * w
    if tangent is None:
        return mi.Vector3f(n_uv.x, y, n_uv.z)
    c, s = tangent
    return mi.Vector3f(n_uv.x * c - y * s, n_uv.x * s + y * c, n_uv.z)


def texel_to_local(rgb, strength, sign_u, sign_b, w, tangent=None):
    """A texel as the local-frame (unnormalised) perturbed normal: the whole decode chain.

    :func:`decode_texel`, then the map-space ``(x, y, z)`` becomes the UV-frame
    ``(sign_u x, sign_b y, z)`` and goes through :func:`uv_normal_to_local`.

    Args:
        rgb: ``mi.Color3f`` raw texel in [0, 1].
        strength: ``mi.Float`` or float, glTF ``scale``.
        sign_u: float, ``+1``, or ``-1`` where the texture is mirrored in u (its ``to_uv``).
        sign_b: float: :func:`green_sign` of the map's convention, times ``-1`` where the
            texture is mirrored in v.
        w, tangent: the UV frame, as for :func:`uv_normal_to_local`.

    Returns:
        ``mi.Vector3f``, local frame (relative to ``si.sh_frame``), unnormalised.
    """
    import mitsuba as mi

    n = decode_texel(rgb, strength)
    return uv_normal_to_local(mi.Vector3f(n.x * sign_u, n.y * sign_b, n.z), w, tangent)


def perturbed_frame(n, wi, flip_invalid_normals=True, tangent=None):
    """The perturbed shading frame relative to ``si.sh_frame`` (Mitsuba's ``frame()``, finite).

    1. ``flip_invalid_normals``: where ``cos_theta(wi) * dot(wi, n) <= 0`` (the perturbed
       normal faces away from the viewer), ``n = (-n.x, -n.y, n.z)``.
    2. ``n' = n / |n|`` (scaled by its largest component first: no under- or overflow);
       where ``n`` is zero or not finite (a texel of ``(0.5, 0.5, 0.5)``, a NaN texel)
       ``n' = (0, 0, 1)``: the surface is left unperturbed.
    3. ``s' = normalize(T - n' dot(n', T))``, ``T = (c, s_, 0)`` the UV tangent (``(1, 0, 0)``
       for ``tangent=None``, Mitsuba's choice), so an anisotropic nested BSDF keeps its
       orientation along ``+u``; where ``n'`` is parallel to ``T`` it is
       ``B0 = cross(N, T) = (-s_, c, 0)``. ``s'`` is evaluated in closed form (see the code),
       which keeps it orthogonal to ``n'`` to a few ulps also where ``n'`` is close to ``T``
       (Mitsuba's Gram-Schmidt pass loses digits there).
    4. ``t' = cross(n', s')``.

    Args:
        n: ``mi.Vector3f``, local frame, any length (:func:`texel_to_local`).
        wi: ``mi.Vector3f``, local frame, unit: ``si.wi``.
        flip_invalid_normals: Python bool.
        tangent: ``(c, s_)`` or ``None``, as for :func:`uv_normal_to_local`.

    Returns:
        ``mi.Frame3f``, orthonormal, right-handed, local frame (finite for every input).
    """
    import mitsuba as mi

    if flip_invalid_normals:
        flip = mi.Frame3f.cos_theta(wi) * dr.dot(wi, n) <= 0.0
        n = mi.Vector3f(dr.select(flip, -n.x, n.x), dr.select(flip, -n.y, n.y), n.z)
    # Scale by the largest component first, so that tiny or huge vectors neither underflow
    # nor overflow when squared.
    m = dr.maximum(dr.maximum(dr.abs(n.x), dr.abs(n.y)), dr.abs(n.z))
    ok = (m > 0.0) & dr.isfinite(m)
    n = n * (1.0 / dr.select(ok, m, 1.0))
    length2 = dr.squared_norm(n)
    ok &= dr.isfinite(length2)                 # a NaN component that the maximum skipped
    inv = dr.rsqrt(dr.select(ok, length2, 1.0))
    nn = mi.Vector3f(dr.select(ok, n.x * inv, 0.0), dr.select(ok, n.y * inv, 0.0),
                     dr.select(ok, n.z * inv, 1.0))
    # s' = normalize(T - n' dot(n', T)) in closed form: in the in-plane basis (T, B0, N),
    # B0 = cross(N, T), n' = (a, b, z) has |T - n' a|^2 = 1 - a^2 = b^2 + z^2 = r^2, so
    # s' = (r, -a b / r, -a z / r): unit and orthogonal to n' to a few ulps for every n'
    # (no cancellation where n' is close to T). Where r = 0 (n' = +-T), s' = B0.
    if tangent is None:
        c, s = 1.0, 0.0
        a, b = nn.x, nn.y
    else:
        c, s = tangent
        a = dr.fma(nn.x, c, nn.y * s)
        b = dr.fma(nn.y, c, -nn.x * s)
    r2 = dr.fma(b, b, nn.z * nn.z)
    off = r2 > 0.0
    inv_r = dr.rsqrt(dr.select(off, r2, 1.0))
    s_t = dr.select(off, r2 * inv_r, 0.0)
    s_b = dr.select(off, -a * b * inv_r, 1.0)
    s_n = dr.select(off, -a * nn.z * inv_r, 0.0)
    if tangent is None:
        ss = mi.Vector3f(s_t, s_b, s_n)
    else:
        ss = mi.Vector3f(s_t * c - s_b * s, dr.fma(s_t, s, s_b * c), s_n)
    return mi.Frame3f(ss, dr.cross(nn, ss), nn)


def frame_to_world(local, base):
    """A frame given relative to ``base`` (e.g. :func:`perturbed_frame`) in ``base``'s space.

    Args:
        local: ``mi.Frame3f`` relative to ``base``.
        base: ``mi.Frame3f``, e.g. ``si.sh_frame`` (world space).

    Returns:
        ``mi.Frame3f`` whose axes are ``base.to_world`` of ``local``'s axes.
    """
    import mitsuba as mi

    return mi.Frame3f(base.to_world(local.s), base.to_world(local.t), base.to_world(local.n))


def shadowing_term(n, wo):
    """Estevez et al. 2019 shadowing term for a perturbed normal (Mitsuba's
    ``eval_shadow_terminator``), finite for every input.

    ``G = 2 / (1 + sqrt(1 + a2 * tan^2(theta_wo)))``, ``a2 = min(0.125 tan^2(theta_n), 1)``,
    evaluated as ``G = 2 |wo.z| / (|wo.z| + sqrt(wo.z^2 + a2 (1 - wo.z^2)))`` (the same value,
    multiplied through by ``|wo.z|``), which has no division by zero: ``G = 0`` for a grazing
    ``wo`` (``wo.z = 0``) unless ``a2 = 0`` (unperturbed normal), where ``G = 1``.

    Args:
        n: ``mi.Vector3f``, unit, local frame: the perturbed normal (``perturbed_frame(...).n``).
        wo: ``mi.Vector3f``, unit, local frame (the *unperturbed* shading frame).

    Returns:
        ``mi.Float`` in [0, 1].
    """
    nz2 = n.z * n.z
    sin2 = dr.maximum(1.0 - nz2, 0.0)
    saturated = 0.125 * sin2 >= nz2                      # also catches nz2 = 0
    a2 = dr.select(saturated, 1.0, 0.125 * sin2 / dr.select(saturated, 1.0, nz2))
    cz = dr.abs(wo.z)
    cz2 = cz * cz
    root2 = cz2 + a2 * dr.maximum(1.0 - cz2, 0.0)
    positive = root2 > 0.0
    denom = cz + dr.sqrt(dr.select(positive, root2, 1.0))
    return dr.select(positive, 2.0 * cz / denom, 1.0)
