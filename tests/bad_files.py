"""Makers of good and broken input files for the bad-input tests (no Mitsuba needed).

Each maker writes into a folder and returns the path. The good files are the smallest that
the command line renders or reads; the broken ones change one thing.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from mi_normalmap.io.exr import write_exr
from mi_normalmap.io.ply import write_ply_arrays

#: A scene rendering one shape (``SHAPE``) in a 16x16 film with a box filter, 1 spp.
SCENE = """<scene version="3.0.0">
    <default name="width" value="16"/>
    <default name="height" value="16"/>
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0.3,0.3,3" target="0.3,0.3,0" up="0,1,0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="1"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$width"/>
            <integer name="height" value="$height"/><rfilter type="box"/></film>
    </sensor>
    {shape}
    <emitter type="constant"/>
</scene>
"""

MESH_SHAPE = '<shape type="{kind}"><string name="filename" value="{file}"/></shape>'
NORMALMAP_SHAPE = """<shape type="rectangle">
        <bsdf type="{bsdf}">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="{file}"/>
                <boolean name="raw" value="true"/>
            </texture>
            {extra}
            <bsdf type="diffuse"/>
        </bsdf>
    </shape>"""


def scene(folder: Path, shape: str, name: str = "scene.xml") -> Path:
    path = Path(folder) / name
    path.write_text(SCENE.format(shape=shape), encoding="utf-8")
    return path


def mesh_scene(folder: Path, mesh: Path, kind: str | None = None, name: str = "scene.xml"):
    kind = kind or mesh.suffix.lstrip(".")
    return scene(folder, MESH_SHAPE.format(kind=kind, file=mesh.name), name)


def normalmap_scene(folder: Path, image: Path, bsdf: str = "tangentnormalmap",
                    extra: str = "", name: str = "scene.xml") -> Path:
    return scene(folder, NORMALMAP_SHAPE.format(bsdf=bsdf, file=image.name, extra=extra), name)


# ---------------------------------------------------------------------------------------
# meshes
# ---------------------------------------------------------------------------------------
TRIANGLE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)


def ply(folder: Path, name: str = "mesh.ply", faces=((0, 1, 2),), positions=TRIANGLE) -> Path:
    """A binary PLY (float32 x, y, z; uchar-counted int32 face lists)."""
    path = Path(folder) / name
    p = np.asarray(positions, np.float32)
    write_ply_arrays(path, {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]},
                     np.asarray(faces, np.int64))
    return path


def ply_bad_index(folder: Path, index: int, name: str = "mesh.ply") -> Path:
    """A PLY whose last face index is ``index`` (int32 in the file)."""
    path = ply(folder, name)
    data = path.read_bytes()
    fmt = next(ln for ln in data.split(b"\n") if ln.startswith(b"property list"))
    assert fmt.split()[3] in (b"int", b"int32", b"uint", b"uint32"), fmt
    code = "<i" if fmt.split()[3] in (b"int", b"int32") else "<I"
    path.write_bytes(data[:-4] + struct.pack(code, index & 0xFFFFFFFF if code == "<I" else index))
    return path


def ascii_ply(folder: Path, body: str, name: str = "mesh.ply", vertices: int = 3,
              faces: int = 1) -> Path:
    path = Path(folder) / name
    path.write_text("ply\nformat ascii 1.0\n"
                    f"element vertex {vertices}\nproperty float x\nproperty float y\n"
                    f"property float z\nelement face {faces}\n"
                    "property list uchar int vertex_indices\nend_header\n" + body)
    return path


def obj(folder: Path, text: str, name: str = "mesh.obj") -> Path:
    path = Path(folder) / name
    path.write_text(text, encoding="utf-8")
    return path


GOOD_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n"


def serialized(folder: Path, faces=((0, 1, 2),), name: str = "mesh.serialized",
               positions=TRIANGLE, version: int = 4) -> Path:
    """A Mitsuba ``serialized`` mesh (single precision, positions only), as Mitsuba's
    ``serialized`` plugin reads it (tests/io/test_validate.py loads one with Mitsuba)."""
    pos = np.asarray(positions, "<f4")
    tri = np.asarray(faces, "<u4")
    body = struct.pack("<I", 0x1000) + (b"mesh\0" if version == 4 else b"")
    body += struct.pack("<QQ", len(pos), len(tri)) + pos.tobytes() + tri.tobytes()
    data = struct.pack("<HH", 0x041C, version) + zlib.compress(body)
    data += struct.pack("<Q" if version == 4 else "<I", 0) + struct.pack("<I", 1)
    path = Path(folder) / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------
def png(folder: Path, name: str = "normal.png", channels: int = 3, bits: int = 8,
        size: int = 8) -> Path:
    """A flat normal map (128, 128, 255) PNG, or a grey one (``channels=1``, 8 or 16 bit)."""
    from PIL import Image

    path = Path(folder) / name
    if channels == 1:
        arr = np.full((size, size), 32768 if bits == 16 else 128,
                      np.uint16 if bits == 16 else np.uint8)
        Image.fromarray(arr).save(path)
    else:
        arr = np.zeros((size, size, channels), np.uint8)
        arr[..., :3] = (128, 128, 255)
        if channels == 4:
            arr[..., 3] = 255
        Image.fromarray(arr).save(path)
    return path


def png_corrupt(folder: Path, name: str = "normal.png", size: int = 64) -> Path:
    """A PNG whose compressed pixel data (IDAT) is overwritten with noise, CRC fixed up, so
    that the file opens (header fine) but does not decode."""
    path = png(folder, name, size=size)
    data = bytearray(path.read_bytes())
    at = data.find(b"IDAT")
    length = struct.unpack(">I", data[at - 4:at])[0]
    rng = np.random.default_rng(1)
    data[at + 4 + 2:at + 4 + length] = rng.integers(0, 256, length - 2, np.uint8).tobytes()
    crc = zlib.crc32(bytes(data[at:at + 4 + length])) & 0xFFFFFFFF
    data[at + 4 + length:at + 8 + length] = struct.pack(">I", crc)
    path.write_bytes(bytes(data))
    return path


def exr(folder: Path, name: str = "a.exr", image=None, channels=None) -> Path:
    path = Path(folder) / name
    write_exr(path, np.ones((8, 8, 3), np.float32) if image is None else image,
              channels=channels)
    return path


def raw(folder: Path, name: str, data: bytes | str) -> Path:
    """A file holding exactly ``data``."""
    path = Path(folder) / name
    path.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return path


def truncated(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[:max(1, int(len(data) * keep))])
    return path
