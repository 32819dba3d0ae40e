"""The meshes of the chapter scenes: a mirrored plane, a low-poly UV sphere, a low-poly torus.

Each generator returns a :class:`~mi_normalmap.meshes.TriMesh` (float32, counter-clockwise
winding seen from outside, unit analytic vertex normals, UVs *as Mitsuba holds them*: ``v = 0``
is the top row of an image texture). :func:`with_tangents` adds MikkTSpace tangents
(:func:`mi_normalmap.tangents.corner_tangents`, split with
:func:`mi_normalmap.meshes.split_vertices`), and :func:`write_chapter_meshes` writes the PLY
files the scenes load (``scenes/meshes/*.ply``, properties ``tangent_x/_y/_z`` and ``tsign_x``,
which Mitsuba loads as ``vertex_tangent`` and ``vertex_tsign``).

UV layout: every mesh shows the texture **upright and unmirrored** to a viewer outside it
(``+u`` to the viewer's right, ``+v`` down), except the right half of the mirrored plane, whose
``u`` runs right to left. Upright and unmirrored in Mitsuba's UVs (``v`` down) means
``det[dp_du, dp_dv, n] < 0``: the bitangent handedness ``h = -1`` of Mitsuba's ``sphere``
(see ``docs/conventions.md``); the mirrored half has ``h = +1``.

The UV seams of the sphere and the torus (``u = 0`` / ``u = u_tiles``, and the torus's
``v = 0`` / ``v = v_tiles``) are duplicated vertices. With integer tile counts the texture
value is continuous across them (the texture repeats).

Importing this module does no work; nothing here needs Mitsuba.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._util import check_integer
from ..meshes import TriMesh, grid_faces, split_vertices, write_ply
from ..tangents import corner_tangents

__all__ = [
    "MESH_FILES",
    "mirrored_plane",
    "uv_sphere",
    "torus",
    "with_tangents",
    "write_chapter_meshes",
]

#: File name (inside the meshes folder) -> generator called with its defaults.
MESH_FILES = {
    "mirrored_plane.ply": "mirrored_plane",
    "sphere.ply": "uv_sphere",
    "torus.ply": "torus",
}


def _count(func: str, name: str, value, low: int) -> int:
    return check_integer(func, name, value, low=low)


def _positive(func: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not (math.isfinite(value) and value > 0):
        raise ValueError(f"{func}: {name}={value!r} is invalid; accepted: a finite number > 0")
    return float(value)


def mirrored_plane(columns: int = 4, rows: int = 8) -> TriMesh:
    """The plane ``[-1, 1]^2`` (z = 0, normal +z) whose right half has mirrored UVs.

    The NormalTangentMirrorTest idea (Khronos glTF sample assets): the left half maps
    ``u = x + 1`` (0 at the left edge, 1 at the centre), the right half ``u = 1 - x`` (1 at the
    centre, 0 at the right edge), so the right half shows the left half's texture mirrored
    about ``x = 0``. Both halves use ``v = 1 - y`` (``v = 0`` at the top edge ``y = 1``, two
    texture tiles from top to bottom, so a square texel stays square). Seen from ``+z`` the
    left half has ``h = -1`` and the right half ``h = +1``. The centre column of vertices
    (``x = 0``, ``u = 1``) is shared by both halves, as a mirror modifier leaves it: a tangent
    generator must split it by UV orientation (MikkTSpace does). The triangulation is
    mirror-symmetric too (every right-half cell is the mirror image of a left-half cell), so
    the mesh, UVs included, is its own mirror image about ``x = 0``.

    Args:
        columns: grid cells across each half (``>= 1``).
        rows: grid cells from top to bottom (``>= 1``).
    """
    columns = _count("mirrored_plane", "columns", columns, 1)
    rows = _count("mirrored_plane", "rows", rows, 1)
    nx = 2 * columns + 1
    x = np.linspace(-1.0, 1.0, nx)
    y = np.linspace(1.0, -1.0, rows + 1)  # row 0 at the top
    xx, yy = np.meshgrid(x, y)  # (rows + 1, nx)
    u = 1.0 - np.abs(xx)
    v = 1.0 - yy
    positions = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    uvs = np.stack([u, v], -1).reshape(-1, 2)
    normals = np.tile([0.0, 0.0, 1.0], (positions.shape[0], 1))
    faces = grid_faces(rows, nx - 1, lambda r, c: r * nx + c, mirror_from=columns)
    return TriMesh(positions, faces, uvs, normals)


def uv_sphere(segments: int = 16, rings: int = 8, *, u_tiles: int = 2, v_tiles: int = 1,
              radius: float = 1.0) -> TriMesh:
    """A low-poly UV sphere around the origin, poles on the y axis (+y up).

    ``p(theta, phi) = r (sin theta cos phi, cos theta, -sin theta sin phi)`` with
    ``theta = pi j / rings`` (0 at the north pole) and ``phi = 2 pi i / segments``; the minus
    sign makes ``+phi`` run to the right for a viewer outside. UVs: ``u = u_tiles i /
    segments``, ``v = v_tiles j / rings``. The seam ``i = segments`` duplicates ``i = 0``; each
    pole is one vertex per segment (``u`` at the segment's middle), so pole triangles have
    non-degenerate UVs.

    Args:
        segments: quads around (``>= 3``); rings: quads from pole to pole (``>= 2``).
        u_tiles, v_tiles: texture repetitions around / from pole to pole (``>= 1``).
        radius: the sphere's radius.
    """
    segments = _count("uv_sphere", "segments", segments, 3)
    rings = _count("uv_sphere", "rings", rings, 2)
    u_tiles = _count("uv_sphere", "u_tiles", u_tiles, 1)
    v_tiles = _count("uv_sphere", "v_tiles", v_tiles, 1)
    radius = _positive("uv_sphere", "radius", radius)
    # Body vertices: rings 1 .. rings-1, columns 0 .. segments (seam duplicated).
    j = np.arange(1, rings)[:, None]
    i = np.arange(segments + 1)[None, :]
    theta, phi = np.pi * j / rings, 2.0 * np.pi * i / segments
    theta, phi = np.broadcast_arrays(theta, phi)
    body_n = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta),
                       -np.sin(theta) * np.sin(phi)], -1).reshape(-1, 3)
    body_uv = np.stack(np.broadcast_arrays(u_tiles * i / segments, v_tiles * j / rings),
                       -1).reshape(-1, 2)
    cols = segments + 1
    n_body = body_n.shape[0]
    mid = (np.arange(segments) + 0.5) / segments
    north_uv = np.stack([u_tiles * mid, np.zeros(segments)], -1)
    south_uv = np.stack([u_tiles * mid, np.full(segments, float(v_tiles))], -1)
    normals = np.concatenate([body_n, np.tile([0.0, 1.0, 0.0], (segments, 1)),
                              np.tile([0.0, -1.0, 0.0], (segments, 1))])
    uvs = np.concatenate([body_uv, north_uv, south_uv])
    north, south = n_body, n_body + segments
    faces = [grid_faces(rings - 2, segments, lambda r, c: r * cols + c)] if rings > 2 else []
    k = np.arange(segments)
    # North cap: (pole, ring 1 col k, ring 1 col k + 1); south cap: (ring col k, pole, col k+1).
    faces.append(np.stack([north + k, k, k + 1], 1))
    last = (rings - 2) * cols
    faces.append(np.stack([last + k, south + k, last + k + 1], 1))
    return TriMesh(radius * normals, np.concatenate(faces).astype(np.uint32), uvs, normals)


def torus(segments: int = 24, sides: int = 10, *, major_radius: float = 1.0,
          minor_radius: float = 0.4, u_tiles: int = 4, v_tiles: int = 1) -> TriMesh:
    """A low-poly torus around the y axis (the hole along y).

    ``p(phi, psi) = ((R + r cos psi) cos phi, -r sin psi, -(R + r cos psi) sin phi)`` with
    ``phi = 2 pi i / segments`` around the y axis and ``psi = 2 pi j / sides`` around the tube,
    starting at the outer equator and going *down* the outside first, so that ``+v`` points
    down and ``+u`` to the right for a viewer outside. UVs: ``u = u_tiles i / segments``,
    ``v = v_tiles j / sides``; both seams are duplicated vertices.

    Args:
        segments: quads around the y axis (``>= 3``); sides: quads around the tube (``>= 3``).
        major_radius: ``R``, centre of the tube; minor_radius: ``r < R``, the tube's radius.
        u_tiles, v_tiles: texture repetitions around the y axis / around the tube (``>= 1``).
    """
    segments = _count("torus", "segments", segments, 3)
    sides = _count("torus", "sides", sides, 3)
    u_tiles = _count("torus", "u_tiles", u_tiles, 1)
    v_tiles = _count("torus", "v_tiles", v_tiles, 1)
    big = _positive("torus", "major_radius", major_radius)
    small = _positive("torus", "minor_radius", minor_radius)
    if small >= big:
        raise ValueError(f"torus: minor_radius={minor_radius!r} must be smaller than "
                         f"major_radius={major_radius!r} (a ring torus)")
    j = np.arange(sides + 1)[:, None]
    i = np.arange(segments + 1)[None, :]
    phi, psi = np.broadcast_arrays(2.0 * np.pi * i / segments, 2.0 * np.pi * j / sides)
    normals = np.stack([np.cos(psi) * np.cos(phi), -np.sin(psi),
                        -np.cos(psi) * np.sin(phi)], -1).reshape(-1, 3)
    ring = (big + small * np.cos(psi))
    positions = np.stack([ring * np.cos(phi), -small * np.sin(psi),
                          -ring * np.sin(phi)], -1).reshape(-1, 3)
    uvs = np.stack(np.broadcast_arrays(u_tiles * i / segments, v_tiles * j / sides),
                   -1).reshape(-1, 2)
    cols = segments + 1
    faces = grid_faces(sides, segments, lambda r, c: r * cols + c)
    return TriMesh(positions, faces, uvs, normals)


def with_tangents(mesh: TriMesh, method: str = "mikktspace"):
    """Per-vertex tangents of ``mesh``: ``(mesh', tangents (V', 3), tsign (V',))``.

    :func:`~mi_normalmap.tangents.corner_tangents` with ``method`` (MikkTSpace by default) on
    the mesh's UVs as they are, then :func:`~mi_normalmap.meshes.split_vertices` so every
    vertex carries one frame (object space; ``bitangent = tsign * cross(n, tangent)``).
    """
    corners = corner_tangents(mesh.positions, mesh.uvs, mesh.faces, mesh.normals,
                              method=method)
    return split_vertices(mesh, corners)


def write_chapter_meshes(folder) -> list[Path]:
    """Write :data:`MESH_FILES` (with MikkTSpace tangents) into ``folder``; return the paths.

    The folder is created if missing; each file is replaced atomically
    (:func:`~mi_normalmap.meshes.write_ply`).
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, generator in MESH_FILES.items():
        mesh, tangent, tsign = with_tangents(globals()[generator]())
        written.append(write_ply(out / name, mesh, tangent, tsign))
    return written
