"""glTF 2.0 files (``.gltf`` + buffers, ``.glb``) -> numpy arrays: primitives, materials, images.

The JSON is mapped with `pygltflib <https://gitlab.com/dodgyville/pygltflib>`_; this module
turns its accessors into arrays, walks the node hierarchy of one scene and collects what a
renderer needs. It knows nothing of Mitsuba: :mod:`mi_normalmap.assets.gltf` builds scenes.
For a GLB, the 12-byte header and the chunk headers are read here (the JSON chunk goes to
pygltflib) and the binary chunk is read once into a numpy buffer; tightly packed accessors
are (writable) views of that buffer, not copies.

What comes out (:func:`read_gltf` -> :class:`GltfFile`)
------------------------------------------------------
* One :class:`GltfPrimitive` per (node, mesh primitive) pair of the scene, in depth-first node
  order: attributes as the file holds them (object space of the mesh), plus the node's
  **world matrix** (parents' matrices times the node's ``matrix`` or ``T * R * S``), not
  applied here. Accessors are read with their byte strides, normalised integer types are
  converted to floats as glTF defines (``c / 255``, ``max(c / 127, -1)``, ...), sparse
  accessors are applied. Non-indexed primitives get ``faces = arange(3 F)``.
* Only ``mode = 4`` (TRIANGLES) is accepted; other modes are a ``ValueError``.
* Conventions are the file's: +Y up, metres, right-handed; UVs with ``(0, 0)`` at the image's
  **top-left** corner (which is also how Mitsuba's ``bitmap`` reads UVs, so no flip is
  needed); ``TANGENT`` xyz + w with glTF's ``bitangent = w * cross(normal, tangent.xyz)``
  pointing **up** the picture (towards ``-v``). See docs/tangents.md for how that relates to
  this project's ``vertex_tsign``.
* Materials (:class:`GltfMaterial`) with their textures (:class:`GltfTexture`: image, sampler,
  ``texCoord``, ``KHR_texture_transform``), images (:class:`GltfImage`: bytes from a GLB
  buffer view, a data URI or an external file), cameras and ``KHR_lights_punctual`` lights
  with their world matrices.

Errors: anything wrong with the file (truncated GLB, missing buffer or image file, accessor
outside its buffer, index out of range, NaN position, unsupported mode, an extension listed in
``extensionsRequired`` that is not handled) raises ``ValueError`` or ``OSError`` whose message
starts with the file's path.
"""
from __future__ import annotations

import base64
import struct
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "GltfCamera",
    "GltfFile",
    "GltfImage",
    "GltfLight",
    "GltfMaterial",
    "GltfPrimitive",
    "GltfTexture",
    "read_gltf",
]

#: Extensions this reader (and :mod:`mi_normalmap.assets.gltf`) honours; a file that lists any
#: other in ``extensionsRequired`` is refused.
SUPPORTED_EXTENSIONS = ("KHR_texture_transform", "KHR_lights_punctual")

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_MODES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES",
          5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}

#: Sampler constants (WebGL enums) -> names.
WRAP = {33071: "clamp", 33648: "mirror", 10497: "repeat"}
FILTER_NEAREST = (9728, 9984, 9986)   # NEAREST, NEAREST_MIPMAP_NEAREST, NEAREST_MIPMAP_LINEAR


# ---------------------------------------------------------------------------------------
# What comes out
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GltfTexture:
    """A ``textureInfo`` resolved: which image, how it is sampled and with which UVs.

    Attributes:
        image: index into :attr:`GltfFile.images`.
        tex_coord: the ``TEXCOORD_n`` set (``KHR_texture_transform.texCoord`` wins).
        wrap_s, wrap_t: ``"repeat"``, ``"clamp"`` or ``"mirror"``.
        nearest: the sampler's ``magFilter`` is NEAREST.
        offset, scale: ``KHR_texture_transform`` (defaults ``(0, 0)``, ``(1, 1)``).
        rotation: ``KHR_texture_transform.rotation`` in radians (default 0).
        uv_matrix: (3, 3) ``T * R * S`` of the transform, applied to ``(u, v, 1)``.
    """

    image: int
    tex_coord: int = 0
    wrap_s: str = "repeat"
    wrap_t: str = "repeat"
    nearest: bool = False
    offset: tuple[float, float] = (0.0, 0.0)
    scale: tuple[float, float] = (1.0, 1.0)
    rotation: float = 0.0

    @property
    def has_transform(self) -> bool:
        return self.offset != (0.0, 0.0) or self.scale != (1.0, 1.0) or self.rotation != 0.0

    @property
    def uv_matrix(self) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        t = np.array([[1.0, 0.0, self.offset[0]], [0.0, 1.0, self.offset[1]], [0, 0, 1]])
        r = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return t @ r @ np.diag([self.scale[0], self.scale[1], 1.0])


@dataclass(frozen=True)
class GltfMaterial:
    """A glTF material with the glTF defaults filled in.

    Attributes:
        name: the material's name (``material_<i>`` when it has none).
        base_color_factor: (4,) linear RGBA.
        base_color_texture: sRGB-encoded RGB(A) texture, or ``None``.
        metallic_factor, roughness_factor: scalars in [0, 1].
        metallic_roughness_texture: linear texture, roughness in G, metalness in B.
        normal_texture: tangent-space normal map (linear, OpenGL green), or ``None``.
        normal_scale: ``normalTexture.scale`` (scales the decoded x and y).
        alpha_mode: ``"OPAQUE"``, ``"MASK"`` or ``"BLEND"``.
        alpha_cutoff: the MASK threshold (default 0.5).
        double_sided: ``doubleSided``.
        emissive_factor: (3,) linear RGB.
    """

    name: str
    base_color_factor: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    base_color_texture: GltfTexture | None = None
    metallic_factor: float = 1.0
    roughness_factor: float = 1.0
    metallic_roughness_texture: GltfTexture | None = None
    normal_texture: GltfTexture | None = None
    normal_scale: float = 1.0
    alpha_mode: str = "OPAQUE"
    alpha_cutoff: float = 0.5
    double_sided: bool = False
    emissive_factor: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class GltfImage:
    """An image of the file: its bytes live in a GLB buffer view, a data URI or a file.

    Attributes:
        name: a file-name-safe stem (``image_<i>`` when the image has no name).
        mime: ``"image/png"``, ``"image/jpeg"``, ... (from ``mimeType`` or the extension).
        data: the encoded bytes for embedded images, else ``None``.
        path: the external file for ``uri`` images, else ``None``.
        source: the glTF file (named in error messages).
    """

    name: str
    mime: str
    data: bytes | None = None
    path: Path | None = None
    source: Path | None = None

    @property
    def suffix(self) -> str:
        return {"image/png": ".png", "image/jpeg": ".jpg", "image/webp": ".webp"}.get(
            self.mime, ".png")

    def read_bytes(self) -> bytes:
        """The encoded image (``OSError`` naming the glTF file if an external one is gone)."""
        if self.data is not None:
            return self.data
        try:
            return self.path.read_bytes()
        except OSError as exc:
            raise type(exc)(exc.errno, f"{self.source}: image {self.path.name!r} cannot be "
                            f"read ({exc.strerror})", str(self.path)) from None

    def decode(self) -> np.ndarray:
        """(H, W, C) uint8 (or uint16) pixels, C in 1..4, as stored (no colour conversion)."""
        import io as _io

        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(_io.BytesIO(self.read_bytes())) as im:
                im.load()
                if im.mode == "P":
                    im = im.convert("RGBA" if "transparency" in im.info else "RGB")
                elif im.mode not in ("L", "LA", "RGB", "RGBA", "I;16"):
                    im = im.convert("RGBA")
                arr = np.asarray(im)
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise ValueError(f"{self.source}: image {self.name!r} cannot be decoded "
                             f"({exc})") from None
        return arr[..., None] if arr.ndim == 2 else arr


@dataclass(frozen=True, eq=False)
class GltfPrimitive:
    """One mesh primitive as drawn by one node (object-space arrays + the node's world matrix).

    Attributes:
        name: ``<node or mesh name>_<primitive index>`` (not unique; see the assets module).
        mesh, primitive, node: indices in the file.
        world: (4, 4) float64 object-to-world matrix of the node.
        positions: (V, 3) float32 (this and the other arrays may be views of the file's
            buffer, shared with other primitives that use the same accessor).
        normals: (V, 3) float32 or ``None``.
        tangents: (V, 4) float32 (xyz, w) or ``None``.
        texcoords: ``{n: (V, 2) float32}`` for each ``TEXCOORD_n``.
        faces: (F, 3) uint32, counter-clockwise as in the file.
        material: index into :attr:`GltfFile.materials`, or ``None`` (glTF's default material).
    """

    name: str
    mesh: int
    primitive: int
    node: int
    world: np.ndarray
    positions: np.ndarray
    normals: np.ndarray | None
    tangents: np.ndarray | None
    texcoords: dict
    faces: np.ndarray
    material: int | None


@dataclass(frozen=True)
class GltfCamera:
    """A camera placed by a node; it looks along its local -Z with +Y up.

    ``kind`` is ``"perspective"`` (``yfov`` radians, ``aspect`` or ``None``) or
    ``"orthographic"`` (``xmag``, ``ymag`` half extents). ``znear``/``zfar`` as in the file
    (``zfar`` ``None``: infinite).
    """

    name: str
    node: int
    world: np.ndarray
    kind: str
    yfov: float = 0.8
    aspect: float | None = None
    xmag: float = 1.0
    ymag: float = 1.0
    znear: float = 0.01
    zfar: float | None = None


@dataclass(frozen=True)
class GltfLight:
    """A ``KHR_lights_punctual`` light placed by a node (it points along its local -Z).

    ``kind``: ``"point"``, ``"spot"`` or ``"directional"``; ``intensity`` in candela (point,
    spot) or lux (directional); cone angles in radians.
    """

    name: str
    node: int
    world: np.ndarray
    kind: str
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 1.0
    range: float | None = None
    inner_cone_angle: float = 0.0
    outer_cone_angle: float = np.pi / 4.0


@dataclass(frozen=True, eq=False)
class GltfFile:
    """What :func:`read_gltf` found in one scene of a glTF file."""

    path: Path
    scene: int
    primitives: tuple[GltfPrimitive, ...]
    materials: tuple[GltfMaterial, ...]
    images: tuple[GltfImage, ...]
    cameras: tuple[GltfCamera, ...] = ()
    lights: tuple[GltfLight, ...] = ()
    extensions_used: tuple[str, ...] = field(default_factory=tuple)


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------
class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self._buffers: dict[int, np.ndarray] = {}
        self._accessors: dict[int, np.ndarray] = {}
        self._glb_bin: np.ndarray | None = None
        self.gltf = self._load()

    def fail(self, message: str) -> ValueError:
        return ValueError(f"{self.path}: {message}")

    # -- the container ------------------------------------------------------------------
    def _read_glb(self) -> str:
        """Check the GLB header, return its JSON chunk as text and keep its BIN chunk.

        The same reading as pygltflib's ``load_from_bytes`` (chunks in file order, the JSON
        chunk first, the first BIN chunk is buffer 0, chunks of other types skipped), but the
        BIN chunk is read once, straight into a numpy buffer that the accessors then view
        instead of copying (pygltflib's path copies it twice as ``bytes``).
        """
        size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            head = fh.read(20)
            if len(head) < 12 or head[:4] != b"glTF":
                raise self.fail("not a GLB file (no 'glTF' magic in its 12-byte header)")
            _, version, length = struct.unpack("<4sII", head[:12])
            if version != 2:
                raise self.fail(f"GLB version {version}; accepted: 2 (glTF 2.0)")
            if length > size:
                raise self.fail(f"truncated GLB: the header says {length} bytes, the file has "
                                f"{size}")
            if len(head) < 20:
                raise self.fail("truncated GLB: no JSON chunk")
            json_len, kind = struct.unpack("<II", head[12:20])
            if kind != 0x4E4F534A or 20 + json_len > length:
                raise self.fail("truncated or malformed GLB: the JSON chunk does not fit the "
                                "file")
            raw_json = fh.read(json_len)
            at = 20 + json_len
            while self._glb_bin is None and at + 8 <= length:
                chunk_len, kind = struct.unpack("<II", fh.read(8))
                at += 8
                if kind == 0x004E4942:                       # "BIN\0"
                    blob = np.empty(min(chunk_len, length - at), dtype=np.uint8)
                    got = fh.readinto(memoryview(blob))
                    self._glb_bin = blob[:got]
                else:
                    fh.seek(chunk_len, 1)
                at += chunk_len
        return raw_json.decode("utf-8")

    def _load(self):
        import pygltflib

        path = self.path
        if not path.is_file():
            raise FileNotFoundError(2, f"no such glTF file: {path}", str(path))
        try:
            if path.suffix.lower() == ".glb":
                gltf = pygltflib.GLTF2.gltf_from_json(self._read_glb())
            else:
                gltf = pygltflib.GLTF2().load(str(path))
        except (ValueError, KeyError, TypeError, AttributeError, struct.error,
                UnicodeDecodeError) as exc:
            if str(exc).startswith(f"{path}: "):            # ours, from _read_glb
                raise
            raise self.fail(f"not a readable glTF 2.0 file ({type(exc).__name__}: "
                            f"{' '.join(str(exc).split())[:200]})") from None
        if gltf is None:
            raise self.fail("not a readable glTF 2.0 file")
        version = str(getattr(gltf.asset, "version", "") or "")
        if not version.startswith("2."):
            raise self.fail(f"asset.version {version!r}; accepted: 2.x (glTF 2.0)")
        required = [e for e in (gltf.extensionsRequired or []) if e not in SUPPORTED_EXTENSIONS]
        if required:
            raise self.fail(f"requires the extension {required[0]!r}, which is not supported "
                            f"(supported: {', '.join(SUPPORTED_EXTENSIONS)})")
        return gltf

    def _item(self, kind: str, index, what: str):
        items = getattr(self.gltf, kind) or []
        if not isinstance(index, int) or not 0 <= index < len(items):
            raise self.fail(f"{what} refers to {kind}[{index}], but the file has {len(items)}")
        return items[index]

    def _uri_bytes(self, uri: str, what: str) -> bytes:
        if uri.startswith("data:"):
            header, sep, payload = uri.partition(",")
            if not sep:
                raise self.fail(f"{what}: malformed data URI")
            try:
                if header.endswith(";base64"):
                    return base64.b64decode(payload, validate=True)
                return urllib.parse.unquote_to_bytes(payload)
            except ValueError as exc:
                raise self.fail(f"{what}: malformed base64 data URI ({exc})") from None
        file = self.path.parent / urllib.parse.unquote(uri)
        try:
            return file.read_bytes()
        except OSError as exc:
            raise type(exc)(exc.errno, f"{self.path}: {what} file {uri!r} cannot be read "
                            f"({exc.strerror}; looked for {file})", str(file)) from None

    def _file_array(self, uri: str, what: str) -> np.ndarray:
        """An external buffer file read straight into a writable uint8 array."""
        file = self.path.parent / urllib.parse.unquote(uri)
        try:
            return np.fromfile(file, dtype=np.uint8)
        except OSError as exc:
            raise type(exc)(exc.errno, f"{self.path}: {what} file {uri!r} cannot be read "
                            f"({exc.strerror}; looked for {file})", str(file)) from None

    def buffer(self, index: int) -> np.ndarray:
        """A buffer's bytes as a writable (N,) uint8 array (read once, cached)."""
        if index not in self._buffers:
            buf = self._item("buffers", index, "a bufferView")
            if buf.uri is None:
                data = self._glb_bin if index == 0 else None
                if data is None:
                    raise self.fail(f"buffers[{index}] has no uri and the file has no GLB "
                                    f"binary chunk")
            elif buf.uri.startswith("data:"):
                data = np.frombuffer(bytearray(self._uri_bytes(buf.uri, f"buffers[{index}]")),
                                     dtype=np.uint8)
            else:
                data = self._file_array(buf.uri, f"buffers[{index}]")
            if buf.byteLength is not None and len(data) < buf.byteLength:
                raise self.fail(f"buffers[{index}] holds {len(data)} bytes, fewer than its "
                                f"byteLength {buf.byteLength} (truncated)")
            self._buffers[index] = data
        return self._buffers[index]

    def view(self, index: int, what: str) -> tuple[np.ndarray, int, int, int | None]:
        """``(buffer, start, length, byte_stride)`` of a bufferView, bounds checked."""
        bv = self._item("bufferViews", index, what)
        data = self.buffer(bv.buffer)
        start, length = int(bv.byteOffset or 0), int(bv.byteLength or 0)
        if start < 0 or length < 0 or start + length > len(data):
            raise self.fail(f"bufferViews[{index}] (bytes {start}..{start + length}) lies "
                            f"outside buffers[{bv.buffer}] ({len(data)} bytes)")
        return data, start, length, bv.byteStride

    def _strided(self, view_index, offset, count, dtype, width, what, stride_ok=True):
        data, start, length, stride = self.view(view_index, what)
        item = np.dtype(dtype).itemsize
        elem = item * width
        stride = int(stride) if (stride and stride_ok) else elem
        if count == 0:
            return np.zeros((0, width), dtype)
        need = offset + stride * (count - 1) + elem
        if offset < 0 or need > length:
            raise self.fail(f"{what}: {count} elements of {elem} bytes (stride {stride}) from "
                            f"byte {offset} need {need} bytes, but bufferViews[{view_index}] "
                            f"has {length} (truncated or inconsistent)")
        if (start + offset) % item:
            raise self.fail(f"{what}: byte offset {start + offset} is not a multiple of the "
                            f"component size {item}")
        arr = np.ndarray((count, width), dtype=dtype, buffer=data, offset=start + offset,
                         strides=(stride, item))
        # Tightly packed: a view of the buffer (no copy); interleaved: a contiguous copy.
        return arr if stride == elem else np.array(arr)

    def accessor(self, index: int, what: str) -> np.ndarray:
        """(count, width) array of an accessor (normalised ints as float32), cached."""
        if index in self._accessors:
            return self._accessors[index]
        acc = self._item("accessors", index, what)
        name = f"accessors[{index}] ({what})"
        if acc.componentType not in _COMPONENT or acc.type not in _WIDTH:
            raise self.fail(f"{name}: componentType {acc.componentType} / type {acc.type!r} "
                            "is not a glTF 2.0 accessor type")
        dtype, width = _COMPONENT[acc.componentType], _WIDTH[acc.type]
        count = int(acc.count or 0)
        if acc.bufferView is None:
            arr = np.zeros((count, width), dtype)
        else:
            arr = self._strided(acc.bufferView, int(acc.byteOffset or 0), count, dtype, width,
                                name)
        sparse = acc.sparse
        if sparse is not None and int(sparse.count or 0) > 0:
            n = int(sparse.count)
            si, sv = sparse.indices, sparse.values
            if si.componentType not in (5121, 5123, 5125):
                raise self.fail(f"{name}: sparse indices componentType {si.componentType}; "
                                "accepted: 5121, 5123, 5125")
            idx = self._strided(si.bufferView, int(si.byteOffset or 0), n,
                                _COMPONENT[si.componentType], 1, f"{name} sparse indices",
                                stride_ok=False)[:, 0].astype(np.int64)
            vals = self._strided(sv.bufferView, int(sv.byteOffset or 0), n, dtype, width,
                                 f"{name} sparse values", stride_ok=False)
            if idx.size and (idx.min() < 0 or idx.max() >= count):
                raise self.fail(f"{name}: a sparse index is {int(idx.max())}, out of range "
                                f"for {count} elements")
            arr = arr.copy()
            arr[idx] = vals
        if acc.normalized and acc.componentType in _NORMALIZE:
            arr = np.maximum(arr.astype(np.float32) / np.float32(_NORMALIZE[acc.componentType]),
                             np.float32(-1.0))
        self._accessors[index] = arr
        return arr

    def float_attribute(self, index: int, what: str, width: int) -> np.ndarray:
        arr = self.accessor(index, what)
        if arr.shape[1] != width:
            raise self.fail(f"accessors[{index}] ({what}) has {arr.shape[1]} components; "
                            f"expected {width}")
        arr = arr.astype(np.float32, copy=False)
        if np.isfinite(arr).all():
            return arr
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise self.fail(f"{what} (accessors[{index}]) element {row} is "
                            f"{arr[row].tolist()}; values must be finite")
        return arr

    # -- textures and materials ---------------------------------------------------------
    def texture(self, info, what: str) -> GltfTexture | None:
        if info is None or getattr(info, "index", None) is None:
            return None
        tex = self._item("textures", info.index, what)
        source = tex.source
        ext = tex.extensions or {}
        if source is None:
            raise self.fail(f"{what}: textures[{info.index}] has no image source "
                            f"(extensions: {', '.join(ext) or 'none'})")
        self._item("images", source, f"textures[{info.index}]")
        wrap_s = wrap_t = "repeat"
        nearest = False
        if tex.sampler is not None:
            smp = self._item("samplers", tex.sampler, f"textures[{info.index}]")
            wrap_s = WRAP.get(smp.wrapS if smp.wrapS is not None else 10497)
            wrap_t = WRAP.get(smp.wrapT if smp.wrapT is not None else 10497)
            if wrap_s is None or wrap_t is None:
                raise self.fail(f"samplers[{tex.sampler}]: wrap mode {smp.wrapS}/{smp.wrapT}; "
                                "accepted: 33071, 33648, 10497")
            nearest = smp.magFilter in FILTER_NEAREST
        tex_coord = int(getattr(info, "texCoord", None) or 0)
        kw = {}
        tt = (getattr(info, "extensions", None) or {}).get("KHR_texture_transform")
        if tt:
            kw = dict(offset=tuple(float(x) for x in tt.get("offset", (0.0, 0.0))),
                      scale=tuple(float(x) for x in tt.get("scale", (1.0, 1.0))),
                      rotation=float(tt.get("rotation", 0.0)))
            if "texCoord" in tt:
                tex_coord = int(tt["texCoord"])
        return GltfTexture(image=int(source), tex_coord=tex_coord, wrap_s=wrap_s,
                           wrap_t=wrap_t, nearest=nearest, **kw)

    def material(self, index: int, m) -> GltfMaterial:
        what = f"materials[{index}]"
        pbr = m.pbrMetallicRoughness
        kw = {}
        if pbr is not None:
            if pbr.baseColorFactor is not None:
                kw["base_color_factor"] = tuple(float(x) for x in pbr.baseColorFactor)
            kw["base_color_texture"] = self.texture(pbr.baseColorTexture,
                                                    f"{what}.baseColorTexture")
            if pbr.metallicFactor is not None:
                kw["metallic_factor"] = float(pbr.metallicFactor)
            if pbr.roughnessFactor is not None:
                kw["roughness_factor"] = float(pbr.roughnessFactor)
            kw["metallic_roughness_texture"] = self.texture(
                pbr.metallicRoughnessTexture, f"{what}.metallicRoughnessTexture")
        if m.normalTexture is not None:
            kw["normal_texture"] = self.texture(m.normalTexture, f"{what}.normalTexture")
            scale = getattr(m.normalTexture, "scale", None)
            kw["normal_scale"] = 1.0 if scale is None else float(scale)
        mode = m.alphaMode or "OPAQUE"
        if mode not in ("OPAQUE", "MASK", "BLEND"):
            raise self.fail(f"{what}.alphaMode {mode!r}; accepted: OPAQUE, MASK, BLEND")
        return GltfMaterial(
            name=m.name or f"material_{index}", alpha_mode=mode,
            alpha_cutoff=0.5 if m.alphaCutoff is None else float(m.alphaCutoff),
            double_sided=bool(m.doubleSided),
            emissive_factor=tuple(float(x) for x in (m.emissiveFactor or (0.0, 0.0, 0.0))),
            **kw)

    def image(self, index: int, im) -> GltfImage:
        stem = "".join(c if c.isalnum() or c in "-_" else "_"
                       for c in (im.name or "")) or f"image_{index}"
        mime = im.mimeType or ""
        if im.bufferView is not None:
            data, start, length, _ = self.view(im.bufferView, f"images[{index}]")
            return GltfImage(stem, mime or "image/png",
                             data=data[start:start + length].tobytes(), source=self.path)
        if not im.uri:
            raise self.fail(f"images[{index}] has neither a uri nor a bufferView")
        if im.uri.startswith("data:"):
            mime = mime or im.uri[5:].split(";")[0].split(",")[0]
            return GltfImage(stem, mime or "image/png",
                             data=self._uri_bytes(im.uri, f"images[{index}]"),
                             source=self.path)
        file = self.path.parent / urllib.parse.unquote(im.uri)
        if not file.is_file():
            raise FileNotFoundError(2, f"{self.path}: images[{index}] file {im.uri!r} not "
                                       f"found (looked for {file})", str(file))
        if not mime:
            mime = {".jpg": "image/jpeg", ".jpeg": "image/jpeg",
                    ".webp": "image/webp"}.get(file.suffix.lower(), "image/png")
        return GltfImage(im.name and stem or file.stem, mime, path=file, source=self.path)

    # -- geometry -----------------------------------------------------------------------
    def primitive(self, mesh_index: int, k: int, prim, node_index: int, world, name: str):
        what = f"meshes[{mesh_index}].primitives[{k}]"
        mode = 4 if prim.mode is None else int(prim.mode)
        if mode != 4:
            raise self.fail(f"{what}: mode {mode} ({_MODES.get(mode, 'unknown')}) is not "
                            "supported; accepted: 4 (TRIANGLES)")
        attrs = prim.attributes
        if _attribute(attrs, "POSITION") is None:
            raise self.fail(f"{what} has no POSITION attribute")
        positions = self.float_attribute(_attribute(attrs, "POSITION"), f"{what} POSITION", 3)
        nv = len(positions)
        normals = tangents = None
        if _attribute(attrs, "NORMAL") is not None:
            normals = self.float_attribute(_attribute(attrs, "NORMAL"), f"{what} NORMAL", 3)
        if _attribute(attrs, "TANGENT") is not None:
            tangents = self.float_attribute(_attribute(attrs, "TANGENT"), f"{what} TANGENT", 4)
        texcoords = {}
        for n in range(8):
            index = _attribute(attrs, f"TEXCOORD_{n}")
            if index is not None:
                texcoords[n] = self.float_attribute(index, f"{what} TEXCOORD_{n}", 2)
        for label, arr in (("NORMAL", normals), ("TANGENT", tangents),
                           *((f"TEXCOORD_{n}", a) for n, a in texcoords.items())):
            if arr is not None and len(arr) != nv:
                raise self.fail(f"{what}: {label} has {len(arr)} elements but POSITION has "
                                f"{nv}; all attributes need the same count")
        if prim.indices is not None:
            idx = self.accessor(prim.indices, f"{what} indices")
            if idx.shape[1] != 1 or idx.dtype.kind != "u":
                raise self.fail(f"{what}: indices must be unsigned integer scalars")
            idx = idx.reshape(-1)
        else:
            idx = np.arange(nv, dtype=np.uint32)
        if idx.size % 3 or idx.size == 0:
            raise self.fail(f"{what}: {idx.size} indices is not a positive multiple of 3 "
                            "(TRIANGLES)")
        if idx.size and int(idx.max()) >= nv:
            at = int(np.argmax(idx >= nv))
            raise self.fail(f"{what}: index {at} is {int(idx[at])}, out of range for {nv} "
                            f"vertices (accepted: 0 <= index < {nv})")
        faces = idx.astype(np.uint32, copy=False).reshape(-1, 3)
        material = prim.material
        if material is not None:
            self._item("materials", material, what)
        return GltfPrimitive(name=name, mesh=mesh_index, primitive=k, node=node_index,
                             world=world, positions=positions, normals=normals,
                             tangents=tangents, texcoords=texcoords, faces=faces,
                             material=material)


def node_matrix(node) -> np.ndarray:
    """The (4, 4) float64 local matrix of a node: ``matrix`` (column-major) or ``T * R * S``."""
    if node.matrix is not None and len(node.matrix) == 16:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
    t = np.asarray(node.translation if node.translation is not None else (0, 0, 0), float)
    x, y, z, w = (node.rotation if node.rotation is not None else (0, 0, 0, 1))
    q = np.array([x, y, z, w], dtype=np.float64)
    q = q / (np.linalg.norm(q) or 1.0)
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = np.asarray(node.scale if node.scale is not None else (1, 1, 1), float)
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def read_gltf(path, *, scene_index: int | None = None) -> GltfFile:
    """Read one scene of a ``.gltf`` / ``.glb`` file into arrays (see the module docstring).

    Args:
        path: the file; external buffers and images are resolved against its folder.
        scene_index: which ``scenes[i]``; ``None``: the file's ``scene``, else the first.

    Raises:
        FileNotFoundError: the file, a buffer or an image file is missing.
        OSError: a buffer or image file cannot be read.
        ValueError: a malformed, truncated or unsupported file (the message starts with the
            path and names the offending element).
    """
    path = Path(path)
    try:
        return _read(path, scene_index)
    except (AttributeError, TypeError, KeyError, IndexError) as exc:
        # pygltflib keeps JSON it cannot map (a wrong type, a missing field) as plain values;
        # what the checks above did not name is reported here, still naming the file.
        raise ValueError(f"{path}: malformed glTF ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:200]})") from None


def _attribute(attrs, name: str):
    if isinstance(attrs, dict):
        return attrs.get(name)
    return getattr(attrs, name, None)


def _read(path: Path, scene_index) -> GltfFile:
    r = _Reader(path)
    g = r.gltf
    scenes = g.scenes or []
    if scene_index is None:
        scene_index = g.scene if g.scene is not None else 0
    if isinstance(scene_index, bool) or not isinstance(scene_index, int) \
            or not 0 <= scene_index < max(len(scenes), 1):
        raise ValueError(f"{path}: scene_index={scene_index!r} is out of range; the file has "
                         f"{len(scenes)} scene(s)")
    if scenes:
        roots = list(scenes[scene_index].nodes or [])
    else:   # no scenes: every node that is nobody's child
        children = {c for n in (g.nodes or []) for c in (n.children or [])}
        roots = [i for i in range(len(g.nodes or [])) if i not in children]
    light_defs = ((g.extensions or {}).get("KHR_lights_punctual") or {}).get("lights", [])
    prims, cams, lights = [], [], []
    visiting: set[int] = set()

    def visit(index: int, parent: np.ndarray, depth: int) -> None:
        node = r._item("nodes", index, "a scene")
        if index in visiting or depth > 256:
            raise r.fail(f"nodes[{index}] is its own ancestor (the node graph has a cycle)")
        visiting.add(index)
        world = parent @ node_matrix(node)
        if not np.isfinite(world).all():
            raise r.fail(f"nodes[{index}] has a non-finite transform")
        label = node.name or f"node_{index}"
        if node.mesh is not None:
            mesh = r._item("meshes", node.mesh, f"nodes[{index}]")
            for k, prim in enumerate(mesh.primitives or []):
                prims.append(r.primitive(node.mesh, k, prim, index, world,
                                         f"{node.name or mesh.name or f'mesh_{node.mesh}'}_{k}"))
        if node.camera is not None:
            c = r._item("cameras", node.camera, f"nodes[{index}]")
            if c.type == "orthographic" and c.orthographic is not None:
                o = c.orthographic
                cams.append(GltfCamera(c.name or label, index, world, "orthographic",
                                       xmag=float(o.xmag), ymag=float(o.ymag),
                                       znear=float(o.znear or 0.0),
                                       zfar=None if o.zfar is None else float(o.zfar)))
            elif c.perspective is not None:
                p = c.perspective
                cams.append(GltfCamera(c.name or label, index, world, "perspective",
                                       yfov=float(p.yfov),
                                       aspect=None if p.aspectRatio is None
                                       else float(p.aspectRatio),
                                       znear=float(p.znear or 0.01),
                                       zfar=None if p.zfar is None else float(p.zfar)))
        ext = (node.extensions or {}).get("KHR_lights_punctual")
        if ext is not None:
            li = ext.get("light")
            if not isinstance(li, int) or not 0 <= li < len(light_defs):
                raise r.fail(f"nodes[{index}] refers to KHR_lights_punctual light {li!r}, but "
                             f"the file defines {len(light_defs)}")
            d = light_defs[li]
            kind = d.get("type")
            if kind not in ("point", "spot", "directional"):
                raise r.fail(f"KHR_lights_punctual light {li}: type {kind!r}; accepted: "
                             "point, spot, directional")
            spot = d.get("spot") or {}
            lights.append(GltfLight(d.get("name") or f"light_{li}", index, world, kind,
                                    color=tuple(float(x) for x in d.get("color", (1, 1, 1))),
                                    intensity=float(d.get("intensity", 1.0)),
                                    range=d.get("range"),
                                    inner_cone_angle=float(spot.get("innerConeAngle", 0.0)),
                                    outer_cone_angle=float(spot.get("outerConeAngle",
                                                                    np.pi / 4))))
        for child in node.children or []:
            visit(child, world, depth + 1)
        visiting.discard(index)

    for root in roots:
        visit(root, np.eye(4), 0)
    materials = tuple(r.material(i, m) for i, m in enumerate(g.materials or []))
    images = tuple(r.image(i, im) for i, im in enumerate(g.images or []))
    return GltfFile(path=path, scene=scene_index, primitives=tuple(prims),
                    materials=materials, images=images, cameras=tuple(cams),
                    lights=tuple(lights), extensions_used=tuple(g.extensionsUsed or ()))
