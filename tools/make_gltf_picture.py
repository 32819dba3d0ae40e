"""The glTF picture of docs/models.md: a mirrored-UV asset, our loader vs Mitsuba's built-in.

``tests/data/gltf/sphere_mirrored.glb`` (left half = the right half's UVs mirrored, TANGENT
from a reference MikkTSpace), seen and lit from its symmetry plane, so a correct render is its
own mirror image. Left: ``mi.load_dict(mi_normalmap.load_gltf(...))`` as it comes (principled
inside tangentnormalmap, the file's tangents, ``vertex_tsign = -w``). Right: the same mesh with
Mitsuba's built-in ``normalmap`` and the same normal texture: the mirrored half's bumps are lit
from the wrong side.

Usage::

    .venv/bin/python tools/make_gltf_picture.py [--out docs/img/gltf_mirrored_sphere.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ASSET = ROOT / "tests" / "data" / "gltf" / "sphere_mirrored.glb"
NORMAL = ROOT / "tests" / "data" / "gltf" / "sphere_mirrored_normal.png"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "gltf_mirrored_sphere.png"))
    ap.add_argument("--spp", type=int, default=512)
    ap.add_argument("--res", type=int, default=256)
    args = ap.parse_args(argv)

    import mitsuba as mi

    import mi_normalmap as mn
    from mi_normalmap.images import side_by_side
    from mi_normalmap.io.png import write_png
    from mi_normalmap.meshes import to_mitsuba

    mn.set_variant()
    mn.register()
    scene = mn.load_gltf(ASSET, width=args.res, height=args.res, spp=args.spp)
    eye, target = [0.0, 1.2, 4.0], [0.0, 0.0, 0.0]
    scene["camera"]["to_world"] = mi.ScalarTransform4f().look_at(origin=eye, target=target,
                                                                 up=[0, 1, 0])
    scene["camera"]["fov"] = 38.0
    scene["light"] = {"type": "point", "position": [0.0, 3.0, 2.0],
                      "intensity": {"type": "rgb", "value": 12.0}}
    scene["fill"] = {"type": "point", "position": [0.0, -1.5, 3.0],
                     "intensity": {"type": "rgb", "value": 3.0}}
    ours = np.asarray(mi.render(mi.load_dict(scene)))
    (name,) = [k for k, v in scene.items() if isinstance(v, mi.Mesh)]
    from mi_normalmap.assets import gltf as ag

    part = ag.read_gltf_model(ASSET).parts[0]
    mesh = to_mitsuba(part.mesh, name="builtin")
    mesh.set_bsdf(mi.load_dict({
        "type": "normalmap",
        "normalmap": {"type": "bitmap", "filename": str(NORMAL), "raw": True},
        "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": 0.7},
                 "metallic": 0.0, "roughness": 0.5}}))
    builtin_scene = {k: v for k, v in scene.items() if k != name}
    builtin_scene["builtin"] = mesh
    builtin = np.asarray(mi.render(mi.load_dict(builtin_scene)))
    picture = side_by_side([ours, builtin],
                               ["load_gltf: tangentnormalmap, file TANGENT (tsign = -w)",
                                "same mesh, Mitsuba's built-in normalmap"])
    print(write_png(args.out, picture))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
