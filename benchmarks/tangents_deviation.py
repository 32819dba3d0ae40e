"""How far this checkout's MikkTSpace tangents are from another checkout's, mesh by mesh.

Usage::

    .venv/bin/python benchmarks/tangents_deviation.py --before CHECKOUT   # ~1 min

For the tori of ``benchmarks/tangents.py`` (10k, 100k, 1M triangles), its UV sphere, and the
MikkTSpace fixtures of ``tests/data`` (``mikktspace_*.npz``), each with and without UVs and
with given and generated normals, ``corner_tangents(P, UV, F, N, method="mikktspace")`` of
this checkout against the same call with the package of ``CHECKOUT`` (copied beside this one
and imported in the same process, as ``tangents.py --before`` does): the largest and mean
angle between the tangents (degrees, float64), the fraction of output floats with equal
bits, whether every sign ``w`` is equal, and how many corners differ by more than 1e-3 deg.
Where a fixture has the real MikkTSpace's tangents (npm ``mikktspace`` 1.1.1; given normals,
UVs), the largest angle of each version against them and whether ``w`` equals theirs; up to
200k triangles, the same against the numpy baseline (``backend="numpy"``). The tests' bounds
for these: ``TOL.mikk_angle_deg`` (0.05 deg against the real MikkTSpace, w identical) and
``TOL.impl_angle_deg`` (0.01 deg against numpy).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tangents as bench  # noqa: E402  (meshes, the --before import)

ROOT = Path(__file__).resolve().parents[1]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rows of ``a`` and ``b`` in float64 (atan2: exact near zero)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def meshes() -> dict:
    out = {f"torus {2 * nu * nv:,}": bench.as_inputs(bench.torus(nu, nv))
           for nu, nv in ((100, 50), (316, 158), (1000, 500))}
    out["uv sphere 64"] = bench.as_inputs(bench.uv_sphere(64))
    for f in sorted((ROOT / "tests" / "data").glob("mikktspace_*.npz")):
        d = np.load(f)
        out[f.stem] = (d["positions"], d["uvs"], d["faces"], d["normals"], d["tangents"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, required=True, metavar="CHECKOUT")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from mi_normalmap import tangents

    before = bench._import_before(args.before)
    print(f"== mikktspace: this checkout against {args.before} (degrees) ==")
    print(f"{'mesh':<28} {'UV':<3} {'normals':<9} {'max':>8} {'mean':>8} {'same bits':>9} "
          f"{'same w':>6} {'>1e-3':>6}  reference (this / before)")
    worst, all_w = 0.0, True
    for name, mesh in meshes().items():
        P, UV, F, N = mesh[:4]
        for uvs in (UV, None):
            for nrm in (N, None):
                a = tangents.corner_tangents(P, uvs, F, nrm)
                b = before.corner_tangents(P, uvs, F, nrm)
                d = angle_deg(a[..., :3], b[..., :3])
                same_w = bool(np.array_equal(a[..., 3], b[..., 3]))
                worst, all_w = max(worst, float(d.max())), all_w and same_w
                ref = ""
                if len(mesh) > 4 and uvs is not None and nrm is not None:
                    r = mesh[4]
                    ref = (f"npm MikkTSpace {angle_deg(a[..., :3], r[..., :3]).max():.1e} / "
                           f"{angle_deg(b[..., :3], r[..., :3]).max():.1e}, w equal "
                           f"{np.array_equal(a[..., 3], r[..., 3])}; ")
                if len(F) <= 200_000:
                    c = tangents.corner_tangents(P, uvs, F, nrm, backend="numpy")
                    ref += (f"numpy {angle_deg(a[..., :3], c[..., :3]).max():.1e} / "
                            f"{angle_deg(b[..., :3], c[..., :3]).max():.1e}")
                print(f"{name:<28} {'yes' if uvs is not None else 'no':<3} "
                      f"{'given' if nrm is not None else 'generated':<9} {d.max():>8.1e} "
                      f"{d.mean():>8.1e} {np.mean(a == b):>9.3f} {str(same_w):>6} "
                      f"{int((d > 1e-3).sum()):>6}  {ref}")
    print(f"largest: {worst:.2e} deg; w identical everywhere: {all_w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
