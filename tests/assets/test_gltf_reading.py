"""How mi_normalmap.io.gltf / assets.gltf read a file without extra work: the GLB chunk read once
and viewed, Mitsuba's own PNG reader for plain normal textures, nothing imported that a load
does not use. Every path is checked against an independent decode (pygltflib's own GLB blob,
PIL's pixels) and against the path it replaced.
"""
from __future__ import annotations

import io
import json
import struct
import subprocess
import sys

import numpy as np
import pygltflib
import pytest

from mi_normalmap.assets import gltf as ag
from mi_normalmap.io import gltf as gio

from tests.assets.test_gltf import DATA, tiny_doc, write_glb

GLBS = sorted(p.name for p in DATA.iterdir() if p.suffix == ".glb")
_DTYPES = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _reference(g: pygltflib.GLTF2, index: int) -> np.ndarray:
    """An accessor decoded from pygltflib's own ``binary_blob()`` (no sparse, as the fixtures)."""
    acc = g.accessors[index]
    view = g.bufferViews[acc.bufferView]
    dtype, width = np.dtype(_DTYPES[acc.componentType]), _WIDTH[acc.type]
    stride = view.byteStride or dtype.itemsize * width
    arr = np.ndarray((acc.count, width), dtype, buffer=g.binary_blob(),
                     offset=(view.byteOffset or 0) + (acc.byteOffset or 0),
                     strides=(stride, dtype.itemsize))
    if acc.normalized:
        return arr.astype(np.float32) / np.float32(np.iinfo(dtype).max)
    return arr


@pytest.mark.parametrize("name", GLBS)
def test_glb_accessors_equal_pygltflibs_blob_and_packed_ones_are_views(name):
    """Every attribute and the indices equal a decode of pygltflib's own GLB blob; tightly
    packed accessors that need no conversion are writable views of the one BIN chunk (no
    copy); strided, normalised or widened ones are contiguous arrays of their own."""
    g = pygltflib.GLTF2().load(str(DATA / name))
    (prim,) = gio.read_gltf(DATA / name).primitives
    attrs = g.meshes[0].primitives[0].attributes
    pairs = [(prim.positions, attrs.POSITION), (prim.normals, attrs.NORMAL),
             (prim.texcoords[0], attrs.TEXCOORD_0), (prim.tangents, attrs.TANGENT)]
    indices = g.meshes[0].primitives[0].indices
    if indices is None:                         # glTF-Transform's unwelded files
        np.testing.assert_array_equal(prim.faces.reshape(-1), np.arange(prim.faces.size))
    else:
        pairs.append((prim.faces.reshape(-1, 1), indices))
    roots, packed_count = set(), 0
    for arr, index in pairs:
        if index is None:
            assert arr is None
            continue
        ref = _reference(g, index)
        np.testing.assert_array_equal(arr.reshape(ref.shape), ref)
        assert arr.flags.c_contiguous and arr.flags.writeable
        acc = g.accessors[index]
        stride = g.bufferViews[acc.bufferView].byteStride
        packed = stride in (None, 0, ref.dtype.itemsize * ref.shape[1]) and not acc.normalized
        if packed and arr.dtype == ref.dtype:          # (uint8/16 indices become uint32)
            assert arr.base is not None, "a packed accessor was copied"
            roots.add(id(_root(arr)))
            packed_count += 1
        else:
            assert arr.base is None or _root(arr).size == arr.size   # an array of its own
    # Every packed accessor views the one BIN chunk (glTF-Transform's files interleave all).
    assert len(roots) == min(packed_count, 1)
    assert packed_count >= 1 or "gltf_transform" in name


def _root(a: np.ndarray) -> np.ndarray:
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def test_glb_chunks_are_read_as_pygltflib_reads_them(tmp_path):
    """A chunk of an unknown type between JSON and BIN is skipped (as pygltflib does); a BIN
    chunk shorter than its buffer is refused naming the file; the arrays do not change."""
    doc, blob = tiny_doc(tangents=True)
    plain = gio.read_gltf(write_glb(tmp_path / "plain.glb", doc, blob)).primitives[0]
    data = (tmp_path / "plain.glb").read_bytes()
    (json_len,) = struct.unpack("<I", data[12:16])
    at = 20 + json_len
    extra = struct.pack("<II", 8, 0x12345678) + b"\1" * 8
    body = data[12:at] + extra + data[at:]
    (tmp_path / "extra.glb").write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    other = gio.read_gltf(tmp_path / "extra.glb").primitives[0]
    for a, b in ((plain.positions, other.positions), (plain.faces, other.faces),
                 (plain.tangents, other.tangents), (plain.texcoords[0], other.texcoords[0])):
        np.testing.assert_array_equal(a, b)
    short = data[:len(data) - 64]           # BIN chunk header still claims the full length
    (tmp_path / "short.glb").write_bytes(short[:8] + struct.pack("<I", len(short)) + short[12:])
    with pytest.raises(ValueError, match=r"short\.glb: buffers\[0\] holds \d+ bytes, fewer than "
                                         r"its byteLength \d+ \(truncated\)"):
        gio.read_gltf(tmp_path / "short.glb")


def _png(arr: np.ndarray, **kw) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG", **kw)
    return buf.getvalue()


def _model_with_image(tmp_path, png: bytes):
    doc, blob = tiny_doc(tangents=True, image=False)
    start = len(blob)
    blob = blob + png + b"\0" * (-len(png) % 4)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": start, "byteLength": len(png)})
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["images"] = [{"bufferView": len(doc["bufferViews"]) - 1, "mimeType": "image/png"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"normalTexture": {"index": 0}}]
    return ag.read_gltf_model(write_glb(tmp_path / "m.glb", json.loads(json.dumps(doc)), blob))


RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)


@pytest.mark.parametrize("kind", ["rgb", "rgba"])
def test_an_8bit_png_normal_texture_is_decoded_by_mitsuba_to_pils_pixels(llvm, tmp_path, kind):
    """8-bit RGB / RGBA PNGs go through Mitsuba's reader; the pixels equal PIL's, and the
    normal map's bitmap holds the RGB channels as the PIL path made them."""
    import mitsuba as mi

    arr = RGB if kind == "rgb" else np.dstack([RGB, RNG.integers(0, 256, (5, 7), np.uint8)])
    model = _model_with_image(tmp_path, _png(arr))
    textures = ag._Textures(model)
    bm = textures.decoded_by_mitsuba(0)
    assert bm is not None and bm.channel_count() == arr.shape[2]
    np.testing.assert_array_equal(np.asarray(bm), model.file.images[0].decode())
    scene = ag.scene_dict(model, framing=False)
    data = np.asarray(mi.traverse(scene["quad_0"].bsdf())["normalmap.data"])
    np.testing.assert_array_equal(data, RGB)


@pytest.mark.parametrize("kind", ["palette", "grey_alpha", "grey_16bit"])
def test_other_pngs_still_go_through_pil(llvm, tmp_path, kind):
    """A palette, a non-8-bit or a non-RGB PNG is not handed to Mitsuba's reader: PIL decodes it
    as before (a palette PNG of RGB colours loads with those colours)."""
    import mitsuba as mi
    from PIL import Image

    if kind == "palette":
        im = Image.fromarray(RGB).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
        buf = io.BytesIO()
        im.save(buf, format="PNG")
        png, want = buf.getvalue(), np.asarray(im.convert("RGB"))
    elif kind == "grey_16bit":
        png = _png((RGB[..., 0].astype(np.uint16) * 257))   # I;16 grey: refused for a normal map
        model = _model_with_image(tmp_path, png)
        assert ag._Textures(model).decoded_by_mitsuba(0) is None
        with pytest.raises(ValueError, match="has 1 channel"):
            ag.scene_dict(model, framing=False)
        return
    else:
        png, want = _png(np.dstack([RGB[..., 0], RGB[..., 1]])), None    # LA: 2 channels
        model = _model_with_image(tmp_path, png)
        assert ag._Textures(model).decoded_by_mitsuba(0) is None
        with pytest.raises(ValueError, match="has 2 channel"):
            ag.scene_dict(model, framing=False)
        return
    model = _model_with_image(tmp_path, png)
    assert ag._Textures(model).decoded_by_mitsuba(0) is None
    scene = ag.scene_dict(model, framing=False)
    data = np.asarray(mi.traverse(scene["quad_0"].bsdf())["normalmap.data"])
    np.testing.assert_array_equal(data, want)


_PROBE = r"""
import sys
import mitsuba as mi
import mi_normalmap as mn
mn.set_variant("llvm_ad_rgb"); mn.register()
mi.load_dict(mn.load_gltf(sys.argv[1], width=8, height=8, spp=1))
print(" ".join(m for m in ("mi_normalmap.tangents.api", "numba", "PIL")
               if m in sys.modules))
"""


@pytest.mark.parametrize("name,expect", [("quad_islands.glb", ""),
                                         ("quad_islands_notangent.glb",
                                          "mi_normalmap.tangents.api")])
def test_a_load_imports_only_what_it_uses(name, expect):
    """A fresh process that loads a GLB with TANGENT and 8-bit PNG textures imports neither
    our MikkTSpace stack (nor Numba) nor PIL; one without TANGENT does import MikkTSpace."""
    proc = subprocess.run([sys.executable, "-c", _PROBE, str(DATA / name)],
                          capture_output=True, text=True, check=True)
    got = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    assert (got.split() or [""])[0] == expect, proc.stdout
