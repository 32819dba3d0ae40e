"""The project's own sample model: a low-poly wooden barrel with mirrored UVs and normal maps.

``mi-normalmap sample-model scenes/models`` (:func:`write_sample`) writes

* ``barrel.obj``: 16 segments x 6 rings of a bulging body (smooth ``vn``) plus two flat lids,
  UVs authored the OBJ/Blender way (``v`` up, ``0`` = the image's bottom row), groups
  ``g body`` / ``g lids``, materials ``usemtl wood`` / ``usemtl lid``;
* ``barrel.mtl``: ``map_Kd`` (sRGB colour), ``map_Ks`` (linear specular weight), ``Ns``,
  ``map_Bump -bm`` (body) and ``norm -bm`` (lids);
* ``barrel_wood_{diffuse,specular,normal}.png``, ``barrel_lid_{diffuse,normal}.png``:
  256 x 256 textures made here; the normal maps are :func:`mi_normalmap.textures.height_to_normal`
  of procedural height fields, **OpenGL convention** (``+G`` towards the image's top row).

Mirrored UVs (as artists lay out symmetric props to halve texture memory): the model is
symmetric about the plane ``x = 0`` and both halves use the *same* texels: the body's
``u = |phi| / pi`` runs around each half (``phi = 0`` faces ``+z``), the lids'
``u = |x| / R`` (``v`` along ``-z`` on the top lid, ``+z`` on the bottom one, so that the right
half is the unmirrored island everywhere). The left half (``x < 0``) is therefore a mirrored
UV island, the mirror seams run down the front and the back of the body and across the lids,
and every triangle of one half is the mirror image of a triangle of the other (diagonals
included). With a correct tangent frame the barrel seen from the symmetry plane, lit from
that plane, renders as a mirror-symmetric picture; Mitsuba's built-in ``normalmap`` (no UV
handedness) lights the relief of one half from the wrong side.

Everything is deterministic (fixed seed); sizes are in metres, y up.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._util import atomic_write
from ..textures import height_to_normal, smoothstep, write_texture_png

__all__ = ["BARREL", "SampleFiles", "barrel_geometry", "barrel_textures",
           "write_sample"]

#: Shape of the barrel: height, radius at the middle and at the ends, segments, rings.
BARREL = dict(height=1.2, r_mid=0.5, r_end=0.4, segments=16, rings=6)

_TEXTURE_SIZE = 256
_SEED = 7
_NORMAL_STRENGTH = 4.0          # height units per texel -> slopes of up to ~40 degrees


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Geometry:
    """OBJ pools and faces: ``faces_*`` are (F, 3, 3) 0-based (v, vt, vn) per corner."""

    v: np.ndarray
    vt: np.ndarray
    vn: np.ndarray
    faces_body: np.ndarray
    faces_lids: np.ndarray


def _radius(y, height, r_mid, r_end):
    s = 2.0 * y / height - 1.0
    return r_end + (r_mid - r_end) * (1.0 - s * s), -(r_mid - r_end) * 2.0 * s * 2.0 / height


def barrel_geometry(height: float = BARREL["height"], r_mid: float = BARREL["r_mid"],
                    r_end: float = BARREL["r_end"], segments: int = BARREL["segments"],
                    rings: int = BARREL["rings"]) -> _Geometry:
    """The barrel's OBJ pools (v, vt in the file's v-up UVs, vn) and triangles.

    Segment ``k`` sits at ``phi_k = 2 pi (k - segments/2) / segments``, position
    ``(r sin phi, y, r cos phi)``; ``segments`` must be even so that ``phi = 0`` and
    ``phi = pi`` are vertices (the mirror seams).
    """
    if segments % 2 or segments < 4 or rings < 1:
        raise ValueError(f"barrel_geometry: segments must be even and >= 4, rings >= 1; got "
                         f"segments={segments}, rings={rings}")
    half = segments // 2
    k = np.arange(segments)
    phi = 2.0 * math.pi * (k - half) / segments                  # exact mirror: phi_{S-k} = -phi_k
    sin, cos = np.sin(phi), np.cos(phi)
    sin[np.abs(sin) < 1e-12] = 0.0
    y = height * np.arange(rings + 1) / rings
    r, dr = _radius(y, height, r_mid, r_end)
    # body pools: v and vn per (ring j, segment k); vt per (ring j, |k - half|)
    v_body = np.stack([r[:, None] * sin, np.broadcast_to(y[:, None], (rings + 1, segments)),
                       r[:, None] * cos], axis=-1).reshape(-1, 3)
    n_body = np.stack([np.broadcast_to(sin, (rings + 1, segments)),
                       np.broadcast_to(-dr[:, None], (rings + 1, segments)),
                       np.broadcast_to(cos, (rings + 1, segments))], axis=-1)
    n_body = (n_body / np.linalg.norm(n_body, axis=-1, keepdims=True)).reshape(-1, 3)
    uu = np.arange(half + 1) / half
    vt_body = np.stack(np.broadcast_arrays(uu[None, :], (y / height)[:, None]), axis=-1)
    vt_body = vt_body.reshape(-1, 2)

    def vb(kk, j):
        return j * segments + (kk % segments)

    def tb(kk, j):
        return j * (half + 1) + abs(kk - half)

    body = []
    for j in range(rings):
        for kk in range(segments):
            a, b, c, d = (kk, j), (kk + 1, j), (kk + 1, j + 1), (kk, j + 1)
            # right half (phi >= 0): diagonal a-c; left half: its mirror image, diagonal b-d
            tris = [(a, b, c), (a, c, d)] if kk >= half else [(a, b, d), (b, c, d)]
            for tri in tris:
                body.append([(vb(*p), tb(*p), vb(*p)) for p in tri])
    # lids: the body's end rings plus a centre vertex each, flat normals, u = |x| / R
    nv, nt = len(v_body), len(vt_body)
    centres = np.array([[0.0, 0.0, 0.0], [0.0, height, 0.0]])
    v = np.concatenate([v_body, centres])
    # v runs towards -z on the top lid and +z on the bottom one, so that, as on the body,
    # the right half (x > 0) is the unmirrored island (tangent frame right-handed in v-up UVs)
    vt_top = np.concatenate([np.stack([np.abs(sin), 0.5 - 0.5 * cos], axis=1), [[0.0, 0.5]]])
    vt_bottom = np.concatenate([np.stack([np.abs(sin), 0.5 + 0.5 * cos], axis=1), [[0.0, 0.5]]])
    vt = np.concatenate([vt_body, vt_top, vt_bottom])
    nb = nt + segments + 1                                   # first vt of the bottom lid
    vn = np.concatenate([n_body, [[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]])
    lids = []
    for kk in range(segments):
        k1 = (kk + 1) % segments
        top = [(nv + 1, nt + segments, len(n_body) + 1),
               (vb(kk, rings), nt + kk, len(n_body) + 1),
               (vb(k1, rings), nt + k1, len(n_body) + 1)]
        bottom = [(nv, nb + segments, len(n_body)),
                  (vb(k1, 0), nb + k1, len(n_body)),
                  (vb(kk, 0), nb + kk, len(n_body))]
        lids += [top, bottom]
    return _Geometry(v, vt, vn, np.array(body), np.array(lids))


# ---------------------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------------------
def _grid(size: int):
    """Texel-centre coordinates: ``U`` (0 left .. 1 right), ``V`` in the file's v-up UVs."""
    c = (np.arange(size) + 0.5) / size
    return np.meshgrid(c, 1.0 - c)                       # row 0 = top of the image = v 1


def _band(x, lo, hi, edge):
    return smoothstep((x - lo) / edge) * smoothstep((hi - x) / edge)


def barrel_textures(size: int = _TEXTURE_SIZE, seed: int = _SEED) -> dict[str, np.ndarray]:
    """The five textures as (size, size, 3) float arrays in [0, 1], row 0 = top.

    Keys: ``wood_diffuse`` (linear RGB), ``wood_specular`` (linear weight), ``wood_normal``,
    ``lid_diffuse`` (linear RGB), ``lid_normal`` (OpenGL-convention normal-map RGB).
    """
    from ..textures import encode_normals

    rng = np.random.default_rng(seed)
    u, v = _grid(size)
    # --- body: 8 vertical planks per half, 4 iron hoops with rivets ---------------------
    planks = 8
    fu = u * planks
    d = np.minimum(fu % 1.0, 1.0 - fu % 1.0) / planks               # to the nearest joint
    groove = smoothstep(d / 0.010)
    plank = np.minimum(np.floor(fu).astype(int), planks - 1)
    phase = rng.uniform(0, 2 * math.pi, planks)[plank]
    grain = np.sin(2 * math.pi * (fu * 5.0 + 0.35 * np.sin(2 * math.pi * v * 3.0 + phase)))
    hoop = np.zeros_like(u)
    rivet = np.zeros_like(u)
    for lo, hi in ((0.06, 0.15), (0.30, 0.35), (0.65, 0.70), (0.85, 0.94)):
        hoop = np.maximum(hoop, _band(v, lo, hi, 0.008))
        rho2 = ((fu % 1.0 - 0.5) / planks) ** 2 + (v - (lo + hi) / 2) ** 2
        rivet = np.maximum(rivet, np.clip(1.0 - rho2 / 0.011 ** 2, 0.0, 1.0) ** 2)
    height = 0.5 * groove + 0.02 * grain
    height = height * (1 - hoop) + (0.75 + 0.12 * rivet) * hoop
    tint = rng.uniform(0.8, 1.15, planks)[plank][..., None]
    wood = np.array([0.30, 0.15, 0.06]) * tint * (1.0 + 0.18 * grain[..., None])
    wood = wood * (0.45 + 0.55 * groove[..., None])
    iron = np.array([0.06, 0.06, 0.065]) * (1.0 + 1.5 * rivet[..., None])
    wood_diffuse = wood * (1 - hoop[..., None]) + iron * hoop[..., None]
    wood_specular = np.repeat((0.03 + 0.37 * hoop)[..., None], 3, axis=-1)
    wood_normal = encode_normals(height_to_normal(height, _NORMAL_STRENGTH, wrap="clamp"))
    # --- lids: a half disc (u = |x| / R, centre at u = 0, v = 0.5), 4 boards per half -----
    boards = 4
    fb = u * boards
    d = np.minimum(fb % 1.0, 1.0 - fb % 1.0) / boards
    groove = smoothstep(d / 0.012)
    board = np.minimum(np.floor(fb).astype(int), boards - 1)
    rho = np.hypot(u, 2.0 * v - 1.0)
    chime = smoothstep((rho - 0.90) / 0.02)                          # raised rim
    cut = 1.0 - _band(rho, 0.83, 0.87, 0.01)                          # carved ring
    bung_r = np.hypot(u - 0.5, 2.0 * (v - 0.75))
    bung = 1.0 - smoothstep((bung_r - 0.10) / 0.02)
    bung_ring = _band(bung_r, 0.10, 0.125, 0.008)
    grain = np.sin(2 * math.pi * (fb * 5.0 + 0.3 * np.sin(2 * math.pi * v * 2.0 + board)))
    height = (0.45 * groove + 0.02 * grain) * cut * (1 - chime) + 0.7 * chime
    height = height * (1 - bung) + 0.62 * bung - 0.25 * bung_ring
    tint = rng.uniform(0.85, 1.1, boards)[board][..., None]
    lid = np.array([0.36, 0.20, 0.09]) * tint * (1.0 + 0.15 * grain[..., None])
    lid = lid * (0.5 + 0.5 * (groove * cut)[..., None])
    lid = lid * (1 - bung[..., None]) + np.array([0.18, 0.09, 0.04]) * bung[..., None]
    lid_normal = encode_normals(height_to_normal(height, _NORMAL_STRENGTH, wrap="clamp"))
    return {"wood_diffuse": np.clip(wood_diffuse, 0, 1), "wood_specular": wood_specular,
            "wood_normal": wood_normal, "lid_diffuse": np.clip(lid, 0, 1),
            "lid_normal": lid_normal}


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------
_MTL = """\
# barrel.mtl, written by `mi-normalmap sample-model` (mi-normalmap).
# Normal maps are OpenGL-style (+G towards the image's top row), as Blender writes them;
# specular maps hold linear weights, diffuse maps sRGB colour.
newmtl wood
Ns 48
map_Kd barrel_wood_diffuse.png
map_Ks barrel_wood_specular.png
map_Bump -bm 1 barrel_wood_normal.png

newmtl lid
Ks 0.04 0.04 0.04
Ns 24
map_Kd barrel_lid_diffuse.png
norm -bm 0.8 barrel_lid_normal.png
"""

_OBJ_HEADER = """\
# barrel.obj, written by `mi-normalmap sample-model` (mi-normalmap).
# A low-poly barrel, symmetric about x = 0, whose left half (x < 0) is a mirrored UV island:
# both halves use the same texels. UVs are OBJ-style (v = 0 at the image's bottom row).
mtllib barrel.mtl
o barrel
"""


@dataclass(frozen=True)
class SampleFiles:
    """Paths written by :func:`write_sample`."""

    obj: Path
    mtl: Path
    textures: tuple[Path, ...]

    def all_paths(self) -> tuple[Path, ...]:
        """OBJ, MTL and textures."""
        return (self.obj, self.mtl) + self.textures


def _obj_text(g: _Geometry) -> str:
    lines = [_OBJ_HEADER]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in g.v]
    lines += [f"vt {s:.9g} {t:.9g}" for s, t in g.vt]
    lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in g.vn]
    for group, material, faces in (("body", "wood", g.faces_body), ("lids", "lid", g.faces_lids)):
        lines += [f"g {group}", f"usemtl {material}", "s 1"]
        lines += ["f " + " ".join(f"{a + 1}/{b + 1}/{c + 1}" for a, b, c in face)
                  for face in faces]
    return "\n".join(lines) + "\n"


def write_sample(outdir) -> SampleFiles:
    """Write the barrel (OBJ, MTL, 5 PNG textures) into ``outdir`` (created if missing).

    Each file is replaced atomically. Returns the paths.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    tex = barrel_textures()
    written = []
    for key, srgb in (("wood_diffuse", True), ("wood_specular", False), ("wood_normal", False),
                      ("lid_diffuse", True), ("lid_normal", False)):
        written.append(write_texture_png(out / f"barrel_{key}.png", tex[key], srgb=srgb))
    mtl = atomic_write(out / "barrel.mtl", lambda f: f.write(_MTL.encode("utf-8")))
    obj_text = _obj_text(barrel_geometry())
    obj = atomic_write(out / "barrel.obj", lambda f: f.write(obj_text.encode("utf-8")))
    return SampleFiles(obj, mtl, tuple(written))
