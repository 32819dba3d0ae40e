"""Tangent-space normal map BSDF (XML type ``tangentnormalmap``): ``normalmap``, right on any mesh.

Wraps a nested BSDF and perturbs its shading frame with a tangent-space normal map, like
Mitsuba 3.9.1's built-in ``normalmap``, and adds what that one lacks: the UV handedness
(mirrored UV islands shade like unmirrored ones), an OpenGL/DirectX green switch, smooth
per-vertex tangents from the mesh (MikkTSpace, no seams on curved low-poly meshes) and a
strength.

Parameters
----------
==========================  ========  =========  ===============================================
Name                        Type      Default    Meaning
==========================  ========  =========  ===============================================
``normalmap``               texture   (required) the normal map, read **raw** (``raw=true`` on a
                                                 ``bitmap``): ``n = 2 rgb - 1`` in tangent space
(nested BSDF)               bsdf      (required) the material whose frame is perturbed (exactly
                                                 one; any name)
``convention``              string    ``opengl`` how the map stores green: ``"opengl"`` (glTF,
                                                 Blender: ``+G`` tilts the normal toward the
                                                 image's **top** row) or ``"directx"`` (Unreal,
                                                 3ds Max: toward the **bottom** row)
``strength``                float     1          glTF ``normalTexture.scale``: the decoded x and
                                                 y are multiplied by it, then the vector is
                                                 renormalised (0 = flat, < 0 inverts)
``tangents``                string    ``auto``   ``"auto"``: a mesh's ``vertex_tangent`` (dim 3)
                                                 and ``vertex_tsign`` (dim 1) attributes where
                                                 the shape has both, else per-face frames;
                                                 ``"face"``: always per-face frames
``flip_invalid_normals``    boolean   true       Mitsuba's meaning: a perturbed normal facing
                                                 away from the viewer is mirrored about the
                                                 shading normal (Schuessler et al. 2017)
``use_shadowing_function``  boolean   true       Mitsuba's meaning: multiply ``eval``,
                                                 ``eval_pdf`` and ``sample`` (not ``pdf``) by the
                                                 Estevez et al. 2019 terminator term
==========================  ========  =========  ===============================================

A bad value raises ``ValueError`` naming the property, the value and the accepted values
(``mi.load_dict`` / ``mi.load_file`` re-raise it as a ``RuntimeError`` ending with that line);
an unknown property is rejected by Mitsuba itself.

The tangent frame
-----------------
The map's vector ``(x, y, z)`` is read in the frame ``(T, B, N)``: ``N`` the shading normal,
``T`` the tangent along ``+u``, and the bitangent ``B = w * cross(N, T)`` along ``+dp/dv``
(``w`` = +-1, the UV handedness). Mitsuba's ``bitmap`` has ``v = 0`` on the top row of the
file, so ``+dp/dv`` points *down* the picture: an ``"opengl"`` map's ``y`` is taken along
``-B``, a ``"directx"`` map's along ``+B``. Then:

* **per-face** (``tangents="face"``, or a shape without both attributes): ``T = si.sh_frame.s``
  (Mitsuba's ``dp_du`` made orthogonal to the normal) and
  ``w = h = sign(dot(cross(n, dp_du), dp_dv))``, evaluated as ``sign(dot(sh_frame.t, dp_dv))``
  (the same sign, also defined where ``dp_du = 0``; ``+1`` where it is 0). This reads
  ``si.dp_dv``, which Mitsuba's integrators compute (ray flags ``dPdUV``, part of the
  default ``RayFlags.All``).
* **per-vertex** (``tangents="auto"`` on a mesh with ``vertex_tangent`` and ``vertex_tsign``,
  as written by ``mi_normalmap.meshes.to_mitsuba`` / ``write_ply``): the interpolated tangent,
  Gram-Schmidt-orthogonalised against the shading normal, and ``w = sign(vertex_tsign)``
  (``bitangent = tsign * cross(normal, tangent)``, MikkTSpace's sign, relative to the UVs as
  Mitsuba holds them). A tangent that is zero or (within 6e-4 degrees) parallel to the normal
  falls back to the per-face frame. In JIT variants, where at most 4 meshes alive in the
  process hold both attributes, they are read from those meshes' buffers, with no call
  through the shape pointer: in ``llvm_*`` variants from a per-triangle table built from the
  buffers the first time a render sees them (20 floats, 80 bytes, a triangle, kept while the
  mesh lives: the first corner and the attributes' values and gradients over the triangle,
  read as 5 packets of 4 floats and evaluated with 12 multiply-adds), else by gathers of the face, its corners and their
  attributes with Mitsuba's barycentric fit. Both give Mitsuba's values to float rounding.
  The table is a copy: where a buffer it is made from carries a gradient (a differentiated
  render) the gathers are read, so derivatives reach the buffers in both AD modes; a buffer
  replaced through ``mi.traverse`` gets a new table at the next render, with no new kernel.
  Meshes over 2M triangles, and calls recorded by ``dr.freeze``, read the gathers. With more
  than 4 such meshes, the attributes go through the shape pointer's ``eval_attribute_*``
  calls: the same values, a slower render (each call is a function call in the kernel).

Spaces: ``vertex_tangent`` is read in the space of the mesh's ``vertex_positions``, which is
world space: Mitsuba's mesh loaders bake ``to_world`` into positions and normals, but never
transform attributes, and a mesh keeps no ``to_world`` to apply afterwards. Meshes built by
``mi_normalmap.meshes.to_mitsuba`` (identity ``to_world``) are consistent. A PLY carrying
tangents that is loaded with a ``to_world`` other than a translation needs its tangents
transformed too: bake the transform with ``mi_normalmap.meshes.transform_mesh`` (positions,
normals, tangents, and the sign flip of a mirroring transform) and write or build the mesh
in place, or after loading set ``params["<shape>.vertex_tangent"]`` to ``M @ t`` per vertex
(``M`` the linear part of ``to_world``) through ``mi.traverse``.

With ``tangents="face"`` and the right convention this plugin renders exactly like the
built-in: where ``h = -1`` (``sphere``; OBJ files authored v-up, which Mitsuba flips) an
OpenGL map gives the built-in's image with the same map; where ``h = +1`` (``rectangle``,
``disk``, PLY with v running down the picture) the built-in's image with the green channel
inverted (a DirectX map). ``convention="directx"`` with a DirectX map renders like
``"opengl"`` with the OpenGL map.

The texture's ``to_uv``: translations and positive scales (tiling) need nothing; a negative
scale (a mirrored texture) mirrors the tangent-space x (u) or y (v) accordingly; a rotation or
shear is rejected with ``ValueError`` (an orthonormal frame cannot follow it exactly). It is
checked at load and again when the texture's parameters change.

Perturbed frame and stability
-----------------------------
As the built-in, relative to ``si.sh_frame``: ``flip_invalid_normals``, normalise, the frame's
tangent is ``T`` made orthogonal to the perturbed normal (``(1, 0, 0)`` for per-face frames,
as Mitsuba), ``wi`` and ``wo`` go to that frame, and the result is zero unless
``cos_theta(wo)`` has the same sign in both frames. Unlike the built-in, every input gives
finite values (tested with property tests): a texel that decodes to the zero vector
(``rgb = (0.5, 0.5, 0.5)``, or ``strength = 0`` with ``b = 0.5``) or to a non-finite one
leaves the surface unperturbed (normal ``(0, 0, 1)``); a perturbed normal in the tangent plane
(``b = 0.5``) or parallel to ``T`` gets a well-defined frame (its tangent then is ``B``'s
direction); at grazing ``wo`` the shadowing term is 0 (1 for an unperturbed normal); a ``wi``
or ``wo`` below the surface gives 0 exactly as the nested BSDF does (``eval``, ``pdf``,
``sample`` weight and pdf, ``eval_pdf``), and so does a ``wi`` lying exactly in the perturbed
tangent plane (where Mitsuba 3.9.1's ``roughplastic.pdf`` returns NaN).

Differentiable parameters (``mi.traverse``): ``normalmap.*`` (e.g. ``normalmap.data``, the
texels; flagged discontinuous, as the built-in's), ``strength`` (a one-element
``mi.Vector1f``: assign a float), ``nested_bsdf.*``. Components and flags are the nested
BSDF's. The Python trampoline cannot override ``BSDF.sh_frame``, so the ``sh_normal`` AOV
shows the unperturbed frame.

Examples
--------
XML (register the plugins first: ``mi_normalmap.register()``)::

    <bsdf type="tangentnormalmap">
        <texture name="normalmap" type="bitmap">
            <string name="filename" value="textures/brick_normal_opengl.png"/>
            <boolean name="raw" value="true"/>
        </texture>
        <string name="convention" value="opengl"/>
        <float name="strength" value="1.0"/>
        <bsdf type="blinnphong">
            <float name="exponent" value="64"/>
        </bsdf>
    </bsdf>

Python dictionary (``mi.load_dict``)::

    {
        "type": "tangentnormalmap",
        "normalmap": {"type": "bitmap", "filename": "textures/brick_normal_opengl.png",
                      "raw": True},
        "convention": "opengl",
        "strength": 1.0,
        "tangents": "auto",
        "bsdf": {"type": "diffuse"},
    }

The math lives in :mod:`mi_normalmap.plugins.perturb`; this class reads properties, evaluates the
texture and the mesh attributes, and calls it. Tested in ``scalar_rgb`` and ``llvm_ad_rgb``;
written for any RGB or spectral variant (not polarised ones).
"""
from __future__ import annotations

import math
import re

from . import mesh_attributes, perturb
from ._variant_class import per_variant

__all__ = ["plugin_class", "XML_TYPE", "TANGENT_MODES"]

#: The plugin's XML type (``<bsdf type="tangentnormalmap">``).
XML_TYPE = "tangentnormalmap"

#: Accepted values of ``tangents``.
TANGENT_MODES = ("auto", "face")

#: Mesh attributes read with ``tangents="auto"`` (both are needed).
TANGENT_ATTRIBUTE = "vertex_tangent"
SIGN_ATTRIBUTE = "vertex_tsign"
_ATTRIBUTES = (TANGENT_ATTRIBUTE, SIGN_ATTRIBUTE)
_NAMES_DIMS = ((TANGENT_ATTRIBUTE, 3), (SIGN_ATTRIBUTE, 1))
#: JIT variants read the tangent attributes by direct gathers where at most this many meshes
#: reachable through ``si.shape`` hold them (each adds its gathers to every call); with more,
#: through the shape pointer's attribute calls.
_DIRECT_MESHES = 4
#: ``llvm_*`` variants read the attributes of such a mesh from its per-triangle affine table
#: (:func:`mesh_attributes.face_table`) where no buffer it is built from is being
#: differentiated; ``False`` keeps the vertex gathers everywhere (tests compare the two).
_FACE_TABLES = True

_DOC = __doc__


def _fail(name: str, value, accepted: str) -> ValueError:
    return ValueError(f"{XML_TYPE}: {name}={value!r} is not accepted; accepted: {accepted}")


def _choice(props, name: str, default: str, accepted: tuple[str, ...]) -> str:
    value = props.get(name, default)
    if not isinstance(value, str) or value not in accepted:
        raise _fail(name, value, ", ".join(repr(a) for a in accepted))
    return value


def _boolean(props, name: str, default: bool) -> bool:
    value = props.get(name, default)
    if not isinstance(value, bool):
        raise _fail(name, value, "true or false (a boolean)")
    return value


def _strength(props) -> float:
    value = props.get("strength", 1.0)
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(float(value)):
        raise _fail("strength", value, "a finite float")
    return float(value)


def _nested_bsdf(mi, props):
    """The single nested BSDF among the object properties (``ValueError`` otherwise)."""
    found = [(name, obj) for name, obj in props.objects() if isinstance(obj, mi.BSDF)]
    if len(found) != 1:
        names = ", ".join(name for name, _ in found) or "none"
        raise ValueError(f"{XML_TYPE}: needs exactly one nested BSDF; got {len(found)} "
                         f"({names}); accepted: one <bsdf> child (any name)")
    return found[0][1]


def _normalmap_texture(mi, props):
    if "normalmap" not in props:
        raise ValueError(f"{XML_TYPE}: normalmap is missing; accepted: a texture, e.g. a "
                         f"bitmap with raw=true")
    # A texture object, or an RGB value (a constant normal, e.g. {"type": "rgb", ...}).
    if props.type("normalmap") not in (mi.Properties.Type.Object, mi.Properties.Type.Color):
        raise _fail("normalmap", props.get("normalmap"), "a texture, e.g. a bitmap with "
                    "raw=true")
    texture = props.get_texture("normalmap")
    if not isinstance(texture, mi.Texture):
        raise _fail("normalmap", texture, "a texture, e.g. a bitmap with raw=true")
    return texture


def check_normalmap_texture(mi, texture, xml_type: str = XML_TYPE) -> None:
    """Refuse a bitmap normal map without 3 or 4 channels; warn about ``raw=false``.

    A 1- or 2-channel bitmap cannot hold a normal (Mitsuba would fail deep inside the first
    render); a bitmap loaded with ``raw=false`` is sRGB-decoded, which bends every normal
    (``UserWarning``). Textures other than ``bitmap`` (e.g. a constant ``rgb``) pass.

    Raises:
        ValueError: the bitmap's channel count is not 3 or 4 (names the file).
    """
    import warnings

    params = mi.traverse(texture)
    if "data" not in params:
        return
    shape = tuple(params["data"].shape)
    described = texture.to_string() if hasattr(texture, "to_string") else str(texture)
    name = re.search(r'name = "([^"]*)"', described)
    label = f" ({name[1]})" if name else ""
    if len(shape) != 3 or shape[2] not in (3, 4):
        raise ValueError(f"{xml_type}: normalmap{label} has {shape[-1]} channel(s); accepted: "
                         "an RGB or RGBA bitmap (3 or 4 channels) holding n = 2 rgb - 1")
    if re.search(r"raw = (0|false)", described):
        warnings.warn(f"{xml_type}: normalmap{label} is loaded with raw=false, so Mitsuba "
                      "sRGB-decodes it and the normals are wrong; set raw=true on the bitmap",
                      UserWarning, stacklevel=2)


def _texture_axis_signs(mi, texture) -> tuple[float, float]:
    """:func:`perturb.uv_axis_signs` of the texture's ``to_uv`` (``(1, 1)`` if it has none)."""
    params = mi.traverse(texture)
    if "to_uv" not in params:
        return 1.0, 1.0
    return perturb.uv_axis_signs(params["to_uv"].matrix, where=f"{XML_TYPE}: normalmap.to_uv")


def _build(mi, dr):
    """Define the ``tangentnormalmap`` class for the active variant (see :func:`per_variant`)."""
    jit = dr.is_jit_v(mi.Float)
    llvm = jit and dr.backend_v(mi.Float) == dr.JitBackend.LLVM

    class TangentNormalMap(mi.BSDF):
        def __init__(self, props):
            super().__init__(props)
            self.m_nested_bsdf = _nested_bsdf(mi, props)
            self.m_normalmap = _normalmap_texture(mi, props)
            check_normalmap_texture(mi, self.m_normalmap)
            self.m_convention = _choice(props, "convention", "opengl", perturb.CONVENTIONS)
            self.m_tangents = _choice(props, "tangents", "auto", TANGENT_MODES)
            self.m_flip_invalid_normals = _boolean(props, "flip_invalid_normals", True)
            self.m_use_shadowing_function = _boolean(props, "use_shadowing_function", True)
            # A Dr.Jit array (not a Python float), so that mi.traverse can update it in place.
            self.m_strength = mi.Vector1f(_strength(props))
            self._read_axis_signs()
            nested = self.m_nested_bsdf
            self.m_components = [nested.flags(i) for i in range(nested.component_count())]
            self.m_flags = nested.flags()

        def _read_axis_signs(self):
            sign_u, sign_v = _texture_axis_signs(mi, self.m_normalmap)
            self._sign_u = sign_u
            self._sign_b = perturb.green_sign(self.m_convention) * sign_v

        @property
        def texel_axis_signs(self) -> tuple[float, float]:
            """``(sign_u, sign_b)``: the signs the texel's x and y get in the UV frame (the
            texture's ``to_uv`` mirrors and the green convention folded in)."""
            return self._sign_u, self._sign_b

        # -- frames ----------------------------------------------------------------------
        def uv_frame(self, si, active):
            """``(w, tangent)`` of the UV frame at ``si``: the handedness ``w`` (``mi.Float``
            +-1) and the tangent as ``(cos, sin)`` in ``si.sh_frame``'s tangent plane from the
            mesh's ``vertex_tangent`` / ``vertex_tsign`` where available, else ``(w, None)``
            (per-face frame)."""
            h = perturb.uv_handedness(si.sh_frame.t, si.dp_dv)
            if self.m_tangents == "face":
                return h, None
            shape = si.shape
            if not jit and shape is None:
                return h, None
            meshes = (mesh_attributes.meshes_with(shape, _ATTRIBUTES, _DIRECT_MESHES)
                      if jit else None)
            if meshes is not None:
                # Every mesh the pointer can reach that holds both attributes, read without a
                # call through the pointer: from its face table (llvm, no buffer being
                # differentiated) or by gathers (one face and barycentric lookup for both
                # attributes); lanes on any other shape keep the per-face frame.
                if not meshes:
                    return h, None
                tangent = tsign = has = None
                tables = (mesh_attributes.face_tables(meshes, _NAMES_DIMS)
                          if llvm and _FACE_TABLES else [None] * len(meshes))
                for mesh, table in zip(meshes, tables):
                    lanes = active & (shape == mi.ShapePtr(mesh))
                    if table is not None:
                        t, sign = mesh_attributes.interpolate_face_table(
                            table, _NAMES_DIMS, si, lanes)
                    else:
                        t, sign = mesh_attributes.interpolate_vertex_attributes(
                            mesh, _NAMES_DIMS, si, lanes)
                    if tangent is None:
                        tangent, tsign, has = t, sign, lanes
                    else:
                        tangent = dr.select(lanes, t, tangent)
                        tsign = dr.select(lanes, sign, tsign)
                        has = has | lanes
            else:
                # Mitsuba's own vectorised attribute calls on the shape pointer (scalar
                # variants, and JIT ones where too many meshes hold tangents): derivatives flow
                # through them to the attribute buffers, both ways (a Python dr.dispatch
                # reading the attributes isolates the gradients: forward-mode AD through a
                # mesh's vertex_tangent fails).
                has = (shape.has_attribute(TANGENT_ATTRIBUTE, active)
                       & shape.has_attribute(SIGN_ATTRIBUTE, active))
                if not jit and not has:
                    return h, None
                mask = active & has
                tangent = shape.eval_attribute_3(TANGENT_ATTRIBUTE, si, mask)
                tsign = shape.eval_attribute_1(SIGN_ATTRIBUTE, si, mask)
            c, s, ok = perturb.local_tangent(tangent, si.sh_frame)
            ok = ok & active & has
            w = dr.select(tsign < 0.0, mi.Float(-1.0), mi.Float(1.0))
            return (dr.select(ok, w, h),
                    (dr.select(ok, c, 1.0), dr.select(ok, s, 0.0)))

        def _local_frame(self, si, active, rgb=None):
            """The perturbed frame relative to ``si.sh_frame`` (``mi.Frame3f``); ``rgb``
            replaces the texture lookup where given."""
            if rgb is None:
                rgb = self.m_normalmap.eval_3(si, active)
            w, tangent = self.uv_frame(si, active)
            n = perturb.texel_to_local(rgb, self.m_strength.x, self._sign_u, self._sign_b,
                                       w, tangent)
            return perturb.perturbed_frame(n, si.wi, self.m_flip_invalid_normals, tangent)

        def _perturb(self, si, active, rgb=None):
            """``(perturbed_si, local_frame, active)``: the interaction handed to the nested
            BSDF; ``active`` is cleared where ``wi`` lies exactly in the perturbed tangent
            plane (no reflection there; Mitsuba 3.9.1's ``roughplastic.pdf`` returns NaN)."""
            local = self._local_frame(si, active, rgb)
            perturbed = mi.SurfaceInteraction3f(si)
            perturbed.sh_frame = perturb.frame_to_world(local, si.sh_frame)
            perturbed.wi = local.to_local(si.wi)
            return perturbed, local, active & (mi.Frame3f.cos_theta(perturbed.wi) != 0.0)

        def _perturb_wo(self, si, wo, active, rgb=None):
            """:meth:`_perturb` plus ``wo`` in the perturbed frame and the same-side mask."""
            perturbed, local, active = self._perturb(si, active, rgb)
            perturbed_wo = local.to_local(wo)
            active = active & (mi.Frame3f.cos_theta(wo)
                               * mi.Frame3f.cos_theta(perturbed_wo) > 0.0)
            return perturbed, perturbed_wo, local, active

        # -- BSDF interface --------------------------------------------------------------
        def sample(self, ctx, si, sample1, sample2, active=True):
            perturbed, local, active = self._perturb(si, active)
            bs, weight = self.m_nested_bsdf.sample(ctx, perturbed, sample1, sample2, active)
            active = active & dr.any(mi.unpolarized_spectrum(weight) != 0.0)
            wo = local.to_world(bs.wo)
            active = active & (mi.Frame3f.cos_theta(bs.wo) * mi.Frame3f.cos_theta(wo) > 0.0)
            # A failed sample keeps a finite direction: the nested BSDF may return NaN for a wi
            # lying in the perturbed tangent plane (e.g. roughplastic at cos_theta(wi') = 0).
            bs.wo = dr.select(active, wo, mi.Vector3f(0.0, 0.0, 1.0))
            bs.pdf = dr.select(active, bs.pdf, 0.0)
            if self.m_use_shadowing_function:
                weight = weight * perturb.shadowing_term(local.n, wo)
            return bs, dr.select(active, weight, 0.0)

        def eval(self, ctx, si, wo, active=True):
            perturbed, perturbed_wo, local, active = self._perturb_wo(si, wo, active)
            value = self.m_nested_bsdf.eval(ctx, perturbed, perturbed_wo, active)
            if self.m_use_shadowing_function:
                value = value * perturb.shadowing_term(local.n, wo)
            return dr.select(active, value, 0.0)

        def eval_texel(self, ctx, si, wo, rgb, active=True):
            """:meth:`eval` with the texel value ``rgb`` (``mi.Color3f``, raw) given per lane
            instead of read from the map (for searches over candidate normals)."""
            perturbed, perturbed_wo, local, active = self._perturb_wo(si, wo, active, rgb)
            value = self.m_nested_bsdf.eval(ctx, perturbed, perturbed_wo, active)
            if self.m_use_shadowing_function:
                value = value * perturb.shadowing_term(local.n, wo)
            return dr.select(active, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            perturbed, perturbed_wo, _, active = self._perturb_wo(si, wo, active)
            pdf = self.m_nested_bsdf.pdf(ctx, perturbed, perturbed_wo, active)
            return dr.select(active, pdf, 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            perturbed, perturbed_wo, local, active = self._perturb_wo(si, wo, active)
            value, pdf = self.m_nested_bsdf.eval_pdf(ctx, perturbed, perturbed_wo, active)
            if self.m_use_shadowing_function:
                value = value * perturb.shadowing_term(local.n, wo)
            return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

        def eval_diffuse_reflectance(self, si, active=True):
            return self.m_nested_bsdf.eval_diffuse_reflectance(si, active)

        def traverse(self, callback):
            flags = mi.ParamFlags.Differentiable
            callback.put("nested_bsdf", self.m_nested_bsdf, flags)
            callback.put("normalmap", self.m_normalmap, flags | mi.ParamFlags.Discontinuous)
            callback.put("strength", self.m_strength, flags)

        def parameters_changed(self, keys):
            self._read_axis_signs()

        def to_string(self):
            return (f"TangentNormalMap[convention={self.m_convention!r}, "
                    f"tangents={self.m_tangents!r}, strength={self.m_strength.x}, "
                    f"flip_invalid_normals={self.m_flip_invalid_normals}, "
                    f"use_shadowing_function={self.m_use_shadowing_function},\n"
                    f"  normalmap={self.m_normalmap},\n  nested_bsdf={self.m_nested_bsdf}]")

    TangentNormalMap.__doc__ = _DOC
    return TangentNormalMap


#: ``plugin_class()`` -> the ``TangentNormalMap`` class for the active variant.
plugin_class = per_variant(_build)
