"""Vertex attributes of a known mesh read by direct gathers (no call through the shape pointer).

``tangentnormalmap`` reads ``vertex_tangent`` and ``vertex_tsign`` at every BSDF call. Through
the shape pointer (``si.shape.eval_attribute_3`` / ``eval_attribute_1``) each read is a call
recorded into the kernel, which in ``llvm_*`` variants costs about a tenth of a normal-mapped
render each (measured by ``benchmarks/normalmap_speed.py``), and each recomputes the face's
vertices and barycentric coordinates. For a mesh known when the BSDF is traced, the same values
are gathers from the mesh's own buffers, with the face lookup and the barycentric coordinates
shared by both attributes: :func:`interpolate_vertex_attributes`. :func:`meshes_with` lists the
meshes a shape pointer can reach that hold given attributes.

Everything here is Dr.Jit arithmetic on the mesh's buffers as ``mi.traverse`` holds them
(``vertex_positions``, ``faces``, ``<name>``), so derivatives flow to them, both ways, like
through Mitsuba's own attribute calls. The barycentric coordinates are Mitsuba 3.9.1's: a least
squares fit of ``si.p`` in the triangle's plane, so the values equal ``eval_attribute_*`` to
float rounding (tested).
"""
from __future__ import annotations

__all__ = ["interpolate_vertex_attributes", "mesh_buffers", "meshes_with"]


def interpolate_vertex_attributes(mesh, names_dims, si, active):
    """The vertex attributes ``names_dims`` (``[(name, dim), ...]``, ``dim`` 1 or 3) of
    ``mesh`` at ``si``, interpolated over the hit triangle ``si.prim_index`` at ``si.p``.

    Args:
        mesh: a ``mi.Mesh`` holding every named attribute as a vertex attribute.
        names_dims: attribute names and their channel counts.
        si: ``mi.SurfaceInteraction3f`` on ``mesh`` (world space, like the mesh's positions).
        active: ``mi.Bool`` lanes to read (others read nothing and give 0).

    Returns:
        a list: ``mi.Vector3f`` for ``dim`` 3, ``mi.Float`` for ``dim`` 1, in the given order.
    """
    import drjit as dr
    import mitsuba as mi

    buffers = mesh_buffers(mesh, [name for name, _ in names_dims])
    face = dr.gather(mi.Vector3u, buffers["faces"], si.prim_index, active)
    positions = buffers["vertex_positions"]
    p0 = dr.gather(mi.Point3f, positions, face.x, active)
    du = dr.gather(mi.Point3f, positions, face.y, active) - p0
    dv = dr.gather(mi.Point3f, positions, face.z, active) - p0
    rel = si.p - p0
    b1, b2 = dr.dot(du, rel), dr.dot(dv, rel)
    a11, a12, a22 = dr.dot(du, du), dr.dot(du, dv), dr.dot(dv, dv)
    inv_det = dr.rcp(a11 * a22 - a12 * a12)
    u = dr.fma(a22, b1, -(a12 * b2)) * inv_det
    v = dr.fma(-a12, b1, a11 * b2) * inv_det
    w = 1.0 - u - v
    out = []
    for name, dim in names_dims:
        kind = {1: mi.Float, 3: mi.Vector3f}[dim]
        buffer = buffers[name]
        v0 = dr.gather(kind, buffer, face.x, active)
        v1 = dr.gather(kind, buffer, face.y, active)
        v2 = dr.gather(kind, buffer, face.z, active)
        out.append(dr.fma(w, v0, dr.fma(u, v1, v * v2)))
    return out


def mesh_buffers(mesh, names):
    """``{"faces", "vertex_positions", *names}`` -> the mesh's flat buffers (the variables it
    holds, so AD sees them). A mesh built in Python is a ``mi.Mesh``; one loaded by a plugin
    (``ply``, ``obj``) reaches Python through a shape pointer as a plain ``mi.Shape``, whose
    buffers ``mi.traverse`` gives under the same names."""
    if hasattr(mesh, "faces_buffer"):
        out = {"faces": mesh.faces_buffer(), "vertex_positions": mesh.vertex_positions_buffer()}
        out.update((name, mesh.attribute_buffer(name)) for name in names)
        return out
    import mitsuba as mi

    params = mi.traverse(mesh)
    return {name: params[name] for name in ("faces", "vertex_positions", *names)}


def meshes_with(shape_ptr, attributes, limit):
    """The meshes reachable through ``shape_ptr`` (a JIT ``mi.ShapePtr``: every shape alive
    in the process, as Dr.Jit traces a call through it) that hold every attribute named in
    ``attributes``, or ``None`` if there are more than ``limit`` of them.

    Found while tracing, by a ``dr.dispatch`` that records nothing: it only visits the
    instances Dr.Jit would call.
    """
    import drjit as dr

    found = []

    def visit(shape, *_):
        if (shape is not None and shape.is_mesh()
                and all(shape.has_attribute(name) for name in attributes)):
            found.append(shape)

    dr.dispatch(shape_ptr, visit)
    return found if len(found) <= limit else None
