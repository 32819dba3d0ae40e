"""Regenerate the glTF 2.0 test assets ``tests/data/gltf/*`` (pygltflib + a reference MikkTSpace).

Two meshes, each written several ways:

* ``quad_islands``: five flat unit quads in the z = 0 plane (facing +z), each its own UV island
  over the whole texture: as authored (u along +x, image-up along +y), mirrored in u, and
  rotated by 90, 180 and 270 degrees. TEXCOORD_0 is stored as normalised uint16.
* ``sphere_mirrored``: a latitude-longitude sphere (+Y up, front +Z) whose left half (x < 0)
  re-uses the right half's UVs mirrored (``u = |phi| / pi``), the layout of symmetric game
  assets; POSITION and NORMAL are interleaved in one strided buffer view.

Their ``TANGENT`` comes from a real MikkTSpace, not ours: the npm package ``mikktspace`` run by
``tools/mikktspace_reference.js`` on the unindexed triangles with the file's normals and UVs
(glTF UVs have v down the picture, as Mitsuba's). glTF's ``w`` is the **negative** of
MikkTSpace's sign on those UVs (glTF's bitangent points up the picture; three.js's
``computeMikkTSpaceTangents`` negates it the same way), so ``TANGENT = (t, -w_mikk)``.
Vertices whose corners get different reference tangents are split before writing, so every
variant of one mesh has the same vertices.

Variants: ``<mesh>.glb`` (TANGENT), ``<mesh>_notangent.glb``, ``<mesh>_mirrornode.glb``
(TANGENT, under a node chain whose world matrix mirrors: det < 0), ``<mesh>.gltf`` +
``<mesh>.bin`` + ``<mesh>_normal.png`` (external files) and ``<mesh>_notangent_mirrornode.gltf``
(+ ``.bin``; buffer and image as data URIs). The normal maps are PNGs: a constant tilt for
the quad, smooth bumps for the sphere.

Plus one file per mesh written by **another tool**: ``<mesh>_gltf_transform.glb`` is
``<mesh>_notangent.glb`` unwelded and given ``TANGENT`` by glTF-Transform 4
(``@gltf-transform/functions`` ``tangents()``, which runs the same npm ``mikktspace`` and
applies glTF's sign itself: it negates MikkTSpace's ``w``) and written by its own writer
(``tools/gltf_transform_tangents.mjs``). Our code takes no part in that file.

Usage (Node.js >= 18 and npm on PATH)::

    python tools/make_gltf_fixtures.py                     # installs the npm packages in a temp dir
    python tools/make_gltf_fixtures.py --node-modules /path/to/node_modules
"""
from __future__ import annotations

import argparse
import base64
import io
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pygltflib as G  # noqa: E402
from make_mikktspace_fixtures import install_package, reference_tangents  # noqa: E402

from mi_normalmap.meshes import TriMesh, split_vertices  # noqa: E402

OUT = ROOT / "tests" / "data" / "gltf"

#: The quad's constant normal-map texel (tangent space, OpenGL green: +y = image up).
QUAD_TEXEL_NORMAL = (0.35, 0.45)
#: Island rotations (degrees) and mirroring of ``quad_islands``, left to right.
QUAD_ISLANDS = (("authored", 0, False), ("mirrored_u", 0, True), ("rot90", 90, False),
                ("rot180", 180, False), ("rot270", 270, False))


# ---------------------------------------------------------------------------------------
# Meshes (float32 positions / normals / uvs, int faces); glTF UVs: v = 0 at the image top
# ---------------------------------------------------------------------------------------
def _grid(n):
    s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return s.reshape(-1), t.reshape(-1), faces


def mesh_quad_islands():
    P, N, UV, F = [], [], [], []
    for i, (_, angle, mirror) in enumerate(QUAD_ISLANDS):
        s, t, faces = _grid(4)
        x0 = 1.25 * i
        P.append(np.stack([x0 + s, t, 0 * s], -1))
        N.append(np.tile([0.0, 0.0, 1.0], (s.size, 1)))
        uv = np.stack([s, 1 - t], -1)                  # authored: +u = +x, image up = +y
        if mirror:
            uv[:, 0] = 1 - uv[:, 0]
        th = np.radians(angle)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        uv = (uv - 0.5) @ rot.T + 0.5
        UV.append(uv)
        F.append(faces + sum(len(p) for p in P[:-1]))
    P, N, UV, F = (np.concatenate(a) for a in (P, N, UV, F))
    # TEXCOORD_0 is written as normalised uint16: quantise here so that the reference
    # tangents are computed on exactly the UVs a reader gets back.
    UV = np.round(np.clip(UV, 0, 1) * 65535) / 65535
    return P.astype(np.float32), N.astype(np.float32), UV.astype(np.float32), F


def mesh_sphere_mirrored():
    nu, nv = 32, 16
    phi, th = np.meshgrid(np.linspace(-np.pi, np.pi, nu + 1), np.linspace(0, np.pi, nv + 1))
    d = np.stack([np.sin(th) * np.sin(phi), np.cos(th), np.sin(th) * np.cos(phi)], -1)
    uv = np.stack([np.abs(phi) / np.pi, th / np.pi], -1)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    # Counter-clockwise seen from outside (+normal): rows go down (theta), columns +phi.
    faces = np.concatenate([np.stack([a, e, c], -1).reshape(-1, 3),
                            np.stack([a, c, b], -1).reshape(-1, 3)])
    P = d.reshape(-1, 3)
    tri = P[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    faces = faces[area > 1e-9]                          # drop the degenerate pole triangles
    return (P.astype(np.float32), P.astype(np.float32), uv.reshape(-1, 2).astype(np.float32),
            faces)


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def normal_png(kind: str) -> bytes:
    """Tangent-space normal map, OpenGL green (+G towards the image's top row), 8-bit."""
    n = 64
    if kind == "quad":
        x, y = QUAD_TEXEL_NORMAL
        v = np.broadcast_to(np.array([x, y, np.sqrt(1 - x * x - y * y)]), (n, n, 3))
    else:
        col, row = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n)
        x = 0.45 * np.sin(2 * np.pi * 3 * col) * np.cos(2 * np.pi * 2 * row)
        y = 0.45 * np.cos(2 * np.pi * 2 * col + 0.5) * np.sin(2 * np.pi * 3 * row)
        v = np.stack([x, y, np.sqrt(np.maximum(1 - x * x - y * y, 0.05))], -1)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return _png(np.round((v + 1) / 2 * 255).astype(np.uint8))


def reference_mesh(P, N, UV, F, node_modules):
    """Split mesh + per-vertex glTF TANGENT (xyz, -w_mikk) from the reference MikkTSpace."""
    corner = reference_tangents(P, UV, F.astype(np.int32), N, node_modules)
    mesh, t, w = split_vertices(TriMesh(P, F, UV, N), corner)
    tangent = np.concatenate([t, -w[:, None]], axis=1).astype(np.float32)
    return mesh, tangent


# ---------------------------------------------------------------------------------------
# Writing glTF
# ---------------------------------------------------------------------------------------
class _Blob:
    def __init__(self):
        self.data = bytearray()
        self.views: list = []

    def add(self, raw: bytes, target=None, stride=None) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append(G.BufferView(buffer=0, byteOffset=len(self.data),
                                       byteLength=len(raw), target=target, byteStride=stride))
        self.data += raw
        return len(self.views) - 1


def build(mesh: TriMesh, tangent, png: bytes, *, with_tangent: bool, mirror_node: bool,
          interleave: bool, uv_uint16: bool, external: str | None, data_uri: bool,
          material_kw: dict) -> tuple[G.GLTF2, bytes]:
    blob = _Blob()
    accessors = []

    def accessor(view, ctype, count, kind, offset=0, normalized=False, lo=None, hi=None):
        accessors.append(G.Accessor(bufferView=view, byteOffset=offset, componentType=ctype,
                                    count=count, type=kind, normalized=normalized,
                                    min=lo or [], max=hi or []))
        return len(accessors) - 1

    V = mesh.vertex_count
    attrs = {}
    lo, hi = mesh.positions.min(0).tolist(), mesh.positions.max(0).tolist()
    if interleave:
        inter = np.concatenate([mesh.positions, mesh.normals], axis=1).astype(np.float32)
        view = blob.add(inter.tobytes(), G.ARRAY_BUFFER, stride=24)
        attrs["POSITION"] = accessor(view, G.FLOAT, V, G.VEC3, 0, lo=lo, hi=hi)
        attrs["NORMAL"] = accessor(view, G.FLOAT, V, G.VEC3, 12)
    else:
        attrs["POSITION"] = accessor(blob.add(mesh.positions.tobytes(), G.ARRAY_BUFFER),
                                     G.FLOAT, V, G.VEC3, lo=lo, hi=hi)
        attrs["NORMAL"] = accessor(blob.add(mesh.normals.tobytes(), G.ARRAY_BUFFER),
                                   G.FLOAT, V, G.VEC3)
    if with_tangent:
        attrs["TANGENT"] = accessor(blob.add(tangent.tobytes(), G.ARRAY_BUFFER), G.FLOAT, V,
                                    G.VEC4)
    if uv_uint16:
        q = np.round(mesh.uvs.astype(np.float64) * 65535).astype(np.uint16)
        attrs["TEXCOORD_0"] = accessor(blob.add(q.tobytes(), G.ARRAY_BUFFER), G.UNSIGNED_SHORT,
                                       V, G.VEC2, normalized=True)
    else:
        attrs["TEXCOORD_0"] = accessor(blob.add(mesh.uvs.tobytes(), G.ARRAY_BUFFER), G.FLOAT,
                                       V, G.VEC2)
    idx = mesh.faces.reshape(-1).astype(np.uint16 if V < 65536 else np.uint32)
    indices = accessor(blob.add(idx.tobytes(), G.ELEMENT_ARRAY_BUFFER),
                       G.UNSIGNED_SHORT if idx.dtype == np.uint16 else G.UNSIGNED_INT,
                       idx.size, G.SCALAR)
    if external is not None:
        image = G.Image(uri=f"{external}_normal.png", mimeType="image/png")
    elif data_uri:
        image = G.Image(uri="data:image/png;base64," + base64.b64encode(png).decode(),
                        mimeType="image/png")
    else:
        image = G.Image(bufferView=blob.add(png), mimeType="image/png", name="normal")
    nodes = [G.Node(mesh=0, name="asset")]
    roots = [0]
    if mirror_node:
        # A parent rotating 30 degrees about +Y and a child mirroring x (scale -1, 1, 1):
        # world det < 0.
        c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
        nodes = [G.Node(name="turn", rotation=[0.0, float(s), 0.0, float(c)], children=[1],
                        translation=[0.1, 0.0, 0.0]),
                 G.Node(mesh=0, name="mirrored", scale=[-1.0, 1.0, 1.0])]
    material = G.Material(
        name="normalmapped",
        pbrMetallicRoughness=G.PbrMetallicRoughness(**material_kw),
        normalTexture=G.NormalMaterialTexture(index=0, texCoord=0, scale=1.0))
    gltf = G.GLTF2(
        asset=G.Asset(version="2.0", generator="mi-normalmap tools/make_gltf_fixtures.py"),
        scene=0, scenes=[G.Scene(nodes=roots)], nodes=nodes,
        meshes=[G.Mesh(name="asset", primitives=[G.Primitive(
            attributes=G.Attributes(**attrs), indices=indices, material=0, mode=G.TRIANGLES)])],
        materials=[material],
        textures=[G.Texture(source=0, sampler=0)],
        samplers=[G.Sampler(magFilter=G.LINEAR, minFilter=G.LINEAR_MIPMAP_LINEAR,
                            wrapS=G.REPEAT, wrapT=G.REPEAT)],
        images=[image], accessors=accessors, bufferViews=blob.views,
        buffers=[G.Buffer(byteLength=len(blob.data))])
    return gltf, bytes(blob.data)


def write(path: Path, gltf: G.GLTF2, data: bytes, *, data_uri: bool = False) -> None:
    if path.suffix == ".glb":
        gltf.set_binary_blob(data)
        gltf.save_binary(str(path))
    elif data_uri:
        gltf.buffers[0].uri = "data:application/octet-stream;base64," + \
            base64.b64encode(data).decode()
        gltf.save_json(str(path))
    else:
        gltf.buffers[0].uri = path.with_suffix(".bin").name
        path.with_suffix(".bin").write_bytes(data)
        gltf.save_json(str(path))
    print(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


MESHES = {
    "quad_islands": (mesh_quad_islands, "quad", dict(uv_uint16=True, interleave=False),
                     dict(baseColorFactor=[0.8, 0.8, 0.8, 1.0], metallicFactor=0.0,
                          roughnessFactor=1.0)),
    "sphere_mirrored": (mesh_sphere_mirrored, "sphere", dict(uv_uint16=False, interleave=True),
                        dict(baseColorFactor=[0.7, 0.7, 0.7, 1.0], metallicFactor=0.0,
                             roughnessFactor=0.5)),
}


GLTF_TRANSFORM = ("@gltf-transform/core@4.5.1", "@gltf-transform/functions@4.5.1")


def gltf_transform_tangents(src: Path, dst: Path, node_modules: str) -> None:
    env = dict(os.environ, NODE_PATH=node_modules)
    subprocess.run(["node", str(Path(__file__).with_name("gltf_transform_tangents.mjs")),
                    str(src), str(dst)], check=True, env=env)
    print(dst.relative_to(ROOT) if dst.is_relative_to(ROOT) else dst)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--node-modules", help="node_modules dir containing 'mikktspace'")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        nm = args.node_modules or install_package(tmp)
        if not Path(nm, "@gltf-transform", "functions").is_dir():
            subprocess.run(["npm", "install", "--silent", "--prefix", str(Path(nm).parent),
                            *GLTF_TRANSFORM], check=True)
        for name, (make, kind, layout, mat) in MESHES.items():
            mesh, tangent = reference_mesh(*make(), nm)
            png = normal_png(kind)
            common = dict(material_kw=mat, **layout)
            for suffix, kw in (
                    (".glb", dict(with_tangent=True, mirror_node=False)),
                    ("_notangent.glb", dict(with_tangent=False, mirror_node=False)),
                    ("_mirrornode.glb", dict(with_tangent=True, mirror_node=True))):
                write(out / f"{name}{suffix}",
                      *build(mesh, tangent, png, external=None, data_uri=False, **kw, **common))
            (out / f"{name}_normal.png").write_bytes(png)
            write(out / f"{name}.gltf",
                  *build(mesh, tangent, png, with_tangent=True, mirror_node=False,
                         external=name, data_uri=False, **common))
            write(out / f"{name}_notangent_mirrornode.gltf",
                  *build(mesh, tangent, png, with_tangent=False, mirror_node=True,
                         external=None, data_uri=True, **common), data_uri=True)
            gltf_transform_tangents(out / f"{name}_notangent.glb",
                                    out / f"{name}_gltf_transform.glb", nm)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
