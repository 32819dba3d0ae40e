"""Regenerate the MikkTSpace reference fixtures ``tests/data/mikktspace_*.npz``.

The reference is a real MikkTSpace implementation, not ours: the npm package ``mikktspace``
1.1.1 (Don McCurdy's WebAssembly build of the Rust crate ``mikktspace`` 0.3, a translation of
Morten Mikkelsen's ``mikktspace.c``; glTF-Transform uses it), run by Node.js on an unindexed
triangle soup exactly as glTF tools feed it (``genTangSpaceDefault``, 180 degree threshold).

Usage (Node.js >= 18 and npm on PATH)::

    python tools/make_mikktspace_fixtures.py                 # installs the package in a temp dir
    python tools/make_mikktspace_fixtures.py --node-modules /path/to/node_modules

Each fixture holds ``positions`` (V, 3), ``uvs`` (V, 2), ``faces`` (F, 3), ``normals`` (V, 3)
(Mitsuba-style generated normals, passed to the reference as they are) and ``tangents``
(F, 3, 4): the reference's xyz + w per corner. The meshes are generated here from fixed seeds,
so the fixtures are reproducible; ``tests/tangents/test_api.py`` compares our ``mikktspace`` method
with them.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mi_normalmap.tangents.numpy_baseline import vertex_normals  # noqa: E402

PACKAGE = "mikktspace@1.1.1"
SCRIPT = Path(__file__).with_name("mikktspace_reference.js")
OUT = ROOT / "tests" / "data"


# ---------------------------------------------------------------------------------------
# Test meshes (float32 positions/uvs, int32 faces)
# ---------------------------------------------------------------------------------------
def _grid_faces(nx, ny, rng=None):
    """Two triangles per cell of an (nx+1) x (ny+1) vertex grid; random diagonals if rng."""
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    flip = np.zeros(a.shape, bool) if rng is None else rng.random(a.shape) < 0.5
    t1 = np.where(flip[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    t2 = np.where(flip[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
    return np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)]).astype(np.int32)


def mesh_grid():
    """Flat regular 6x6 grid, uv = (x, y): the trivial case."""
    n = 6
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    P = np.stack([x, y, 0 * x], -1).reshape(-1, 3)
    return P, P[:, :2].copy(), _grid_faces(n, n)


def mesh_mirrored():
    """Plane whose right half has mirrored UVs (u = 2 - x), seam vertices shared
    (Khronos NormalTangentMirrorTest layout); mildly bumped so normals vary."""
    nx, ny = 8, 4
    x, y = np.meshgrid(np.linspace(0, 2, nx + 1), np.linspace(0, 1, ny + 1))
    z = 0.05 * np.sin(3 * x) * np.cos(4 * y)
    P = np.stack([x, y, z], -1).reshape(-1, 3)
    u = np.where(x <= 1, x, 2 - x)
    return P, np.stack([u, y], -1).reshape(-1, 2), _grid_faces(nx, ny)


def mesh_zero_area_uv():
    """Bumpy plane with a strip of collapsed UVs (zero-area UV triangles, MikkTSpace's
    'group with anything' case) and one vertex whose UV makes a collinear UV triangle."""
    n = 8
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    z = 0.1 * np.sin(5 * x + 1) * np.sin(4 * y)
    P = np.stack([x, y, z], -1).reshape(-1, 3)
    uv = np.stack([x, y], -1)
    uv[4, :, 1] = uv[3, :, 1]             # rows 3 and 4 share v: the strip between is flat in UV
    uv[6, 2] = (uv[6, 1] + uv[6, 3]) / 2  # collinear with its row neighbours
    return P, uv.reshape(-1, 2), _grid_faces(n, n)


def mesh_bumpy_irregular(seed=3):
    """Asset-like: jittered vertices, random diagonals, displaced heights and a non-affine
    UV map, so a plain angle-weighted average differs from MikkTSpace."""
    rng = np.random.default_rng(seed)
    n = 16
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    jit = rng.uniform(-0.35, 0.35, (2, n + 1, n + 1)) / n
    jit[:, [0, -1], :] = 0
    jit[:, :, [0, -1]] = 0
    x, y = x + jit[0], y + jit[1]
    z = 0.12 * np.sin(7 * x) * np.cos(5 * y) + 0.02 * rng.normal(size=x.shape)
    P = np.stack([x, y, z], -1).reshape(-1, 3)
    uv = np.stack([x + 0.08 * np.sin(6 * y), y + 0.08 * np.sin(5 * x)], -1).reshape(-1, 2)
    return P, uv, _grid_faces(n, n, rng)


def mesh_sphere_poles(seed=5):
    """Lat-long sphere with a UV seam (duplicated vertices), pole vertices duplicated per
    column (so half the pole quads are degenerate triangles) and a bumpy radius."""
    nu, nv = 16, 10
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    th, ph = np.pi * v, 2 * np.pi * u
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    d[:, -1] = d[:, 0]                                 # exact seam duplicates
    d[0, :] = [0, 0, 1]
    d[-1, :] = [0, 0, -1]
    d = d.astype(np.float32)
    r = 1 + 0.06 * np.sin(5 * d[..., 0] + 3 * d[..., 1]) * np.cos(4 * d[..., 2])
    P = (d * r[..., None]).reshape(-1, 3)
    return P, np.stack([u, v], -1).reshape(-1, 2), _grid_faces(nu, nv)


def mesh_torus():
    """Smooth torus with duplicated seam vertices in both directions."""
    nu, nv = 24, 12
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    th, ph = 2 * np.pi * u, 2 * np.pi * v
    R, r = 1.0, 0.35
    P = np.stack([(R + r * np.cos(ph)) * np.cos(th), (R + r * np.cos(ph)) * np.sin(th),
                  r * np.sin(ph)], -1).reshape(-1, 3)
    return P, np.stack([u, v], -1).reshape(-1, 2), _grid_faces(nu, nv)


MESHES = {
    "grid": mesh_grid,
    "mirrored": mesh_mirrored,
    "zero_area_uv": mesh_zero_area_uv,
    "bumpy_irregular": mesh_bumpy_irregular,
    "sphere_poles": mesh_sphere_poles,
    "torus": mesh_torus,
}


# ---------------------------------------------------------------------------------------
# Reference
# ---------------------------------------------------------------------------------------
def reference_tangents(P, UV, F, N, node_modules: str) -> np.ndarray:
    """Run the npm ``mikktspace`` package on the unindexed soup; (F, 3, 4) float32."""
    T = len(F)
    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d, "in.bin"), Path(d, "out.bin")
        with open(src, "wb") as fh:
            fh.write(np.uint32(T).tobytes())
            for arr in (P, N, UV):
                fh.write(np.ascontiguousarray(arr[F], np.float32).tobytes())
        env = dict(os.environ, NODE_PATH=node_modules)
        subprocess.run(["node", str(SCRIPT), str(src), str(dst)], check=True, env=env)
        return np.fromfile(dst, np.float32).reshape(T, 3, 4)


def install_package(prefix: str) -> str:
    subprocess.run(["npm", "install", "--silent", "--prefix", prefix, PACKAGE], check=True)
    return str(Path(prefix, "node_modules"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--node-modules", help="node_modules dir containing 'mikktspace'")
    ap.add_argument("--out", default=str(OUT), help="output directory (tests/data)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        nm = args.node_modules or install_package(tmp)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        for name, make in MESHES.items():
            P, UV, F = make()
            P, UV, F = P.astype(np.float32), UV.astype(np.float32), F.astype(np.int32)
            N = vertex_normals(P, F)
            ref = reference_tangents(P, UV, F, N, nm)
            path = Path(args.out, f"mikktspace_{name}.npz")
            np.savez_compressed(path, positions=P, uvs=UV, faces=F, normals=N, tangents=ref,
                                reference=np.array(f"npm {PACKAGE} (Rust mikktspace 0.3, WASM)"))
            print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: "
                  f"V={len(P)} F={len(F)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
