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

A faster read for renders that do not differentiate the mesh: :func:`face_table` turns the
attributes into one row of ``4 (C + 1)`` floats per triangle (``C`` channels): the triangle's
first corner ``P0`` and, per channel, its value there and its gradient over the triangle, so
that ``value = x0 + a . (p - P0)``, which is what barycentric interpolation over a flat
triangle is. :func:`interpolate_face_table` reads a row by ``si.prim_index`` (``C + 1``
packet gathers of 4 floats: no face lookup, no vertex lookups, no barycentric solve) and
evaluates it with ``3 C`` fused multiply-adds. The rows are computed by Dr.Jit in float64
from the mesh's buffers (one kernel, on a thread of its own: Mitsuba calls the BSDF while
tracing, where no kernel can run) and rounded once to float32, so they equal Mitsuba's
``eval_attribute_*`` to float rounding (tested, also far from the origin); they are a copy, so
the table is used only where no buffer it is built from is attached to the AD graph (there
the gathers above are, and derivatives reach the buffers), and it is rebuilt when a buffer is
replaced (``mi.traverse`` updates replace the variable; the cache compares Dr.Jit variable
indices, holding the buffers it was built from, so an index cannot be recycled under it).
"""
from __future__ import annotations

from collections import OrderedDict

__all__ = ["interpolate_vertex_attributes", "mesh_buffers", "meshes_with", "face_table",
           "face_tables", "interpolate_face_table", "TABLE_MAX_FACES", "TABLES_KEPT"]

#: Meshes with more triangles get no :func:`face_table` (it holds 20 floats a triangle for a
#: tangent and its sign: 160 MiB at this size); they keep the vertex gathers.
TABLE_MAX_FACES = 1 << 21
#: :func:`face_table` keeps the tables of this many (mesh buffers, attributes) combinations,
#: the least recently used dropped first.
TABLES_KEPT = 8
_TABLES: OrderedDict = OrderedDict()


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
    params = _traverse(mesh)
    return {name: params[name] for name in ("faces", "vertex_positions", *names)}


def _traverse(obj):
    """``mi.traverse(obj)``, taken on the helper thread (:func:`_outside_the_trace`) when
    called while Dr.Jit traces symbolic code (a BSDF method called by Mitsuba) or records a
    ``dr.freeze`` function.

    Traversing a plugin-loaded mesh there (it reaches the mesh's BSDF and textures) leaves
    something behind that the next ``dr.freeze`` recording, of any scene, compiles with a
    reference to the traced call's mask: Dr.Jit 1.5.0 then aborts the whole process (``use
    of undefined value '%mask'``; docs/batch.md, "Frozen renders"). A thread has its own
    Dr.Jit state, outside the trace; the parameters it returns hold the same buffers."""
    import drjit as dr
    import mitsuba as mi

    if dr.flag(dr.JitFlag.SymbolicScope) or dr.flag(dr.JitFlag.FreezingScope):
        return _outside_the_trace(lambda: mi.traverse(obj), evaluate=False)
    return mi.traverse(obj)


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


def face_table(mesh, names_dims):
    """Per-triangle affine rows of the vertex attributes ``names_dims`` of ``mesh``, for
    :func:`interpolate_face_table`, or ``None`` where the table must not or cannot be used.

    For triangle ``f`` with corners ``i0, i1, i2`` at ``P0, P1, P2`` and Mitsuba's barycentric
    coordinates ``u = r_u . (p - P0)``, ``v = r_v . (p - P0)`` (the least-squares fit of
    ``p`` in the triangle's plane: ``r_u = (a22 e1 - a12 e2) / det``, ``r_v = (a11 e2 - a12
    e1) / det``, ``e1 = P1 - P0``, ``e2 = P2 - P0``, ``a_jk = e_j . e_k``), a channel with corner
    values ``x0, x1, x2`` is ``x0 + u (x1 - x0) + v (x2 - x0) = x0 + a . (p - P0)`` with
    ``a = (x1 - x0) r_u + (x2 - x0) r_v``. Row ``f`` holds ``(P0, 0)`` and then
    ``(a.x, a.y, a.z, x0)`` of every channel in order (``dim`` channels per attribute):
    ``4 (C + 1)`` floats, ``C = sum(dim)``. Computed by one Dr.Jit kernel in float64, rounded
    to float32 (``P0`` exactly: it is a float32 vertex). A degenerate triangle (``det = 0``)
    gets NaN gradients, as Mitsuba's formula gives NaN there.

    Args:
        mesh: a ``mi.Mesh`` (or a plugin-loaded mesh reaching Python as ``mi.Shape``) holding
            every named attribute as a vertex attribute.
        names_dims: ``[(name, dim), ...]``, ``dim`` 1 or 3.

    Returns:
        ``mi.Float`` of ``4 (C + 1) F`` values (``F`` triangles; row-major, cached, see
        :data:`TABLES_KEPT`), or ``None`` where a buffer (faces, positions, an attribute)
        is attached to the AD graph (has a gradient or derives from one: the table is a
        copy, so derivatives would not reach the buffers), is not evaluated (reading it
        would launch a kernel while Mitsuba traces a call), the call is being recorded by
        ``dr.freeze`` (a replay would not see a rebuilt table), or the mesh has no triangle
        or more than :data:`TABLE_MAX_FACES`.
    """
    return _face_table(mesh, names_dims)[0]


def face_tables(meshes, names_dims):
    """``[face_table(mesh, names_dims) for mesh in meshes]``, and the cache keeps, of the
    tables for ``names_dims``, only these: a caller passing every mesh it can reach (as
    ``tangentnormalmap`` does with :func:`meshes_with`'s list: every mesh alive holding the
    attributes) frees the tables, and the buffers they hold, of meshes deleted or updated
    since."""
    names_dims = tuple(names_dims)
    found = [_face_table(mesh, names_dims) for mesh in meshes]
    keep = {key for _, key in found}
    for key in [k for k in _TABLES if k[0] == names_dims and k not in keep]:
        del _TABLES[key]
    return [table for table, _ in found]


def _face_table(mesh, names_dims):
    """``(table or None, cache key or None)`` of :func:`face_table`."""
    import drjit as dr

    names_dims = tuple(names_dims)
    names = [name for name, _ in names_dims]
    buffers = mesh_buffers(mesh, names)
    sources = (buffers["faces"], buffers["vertex_positions"], *(buffers[n] for n in names))
    if any(b.index_ad != 0 or b.state != dr.VarState.Evaluated for b in sources):
        return None, None
    if dr.flag(dr.JitFlag.FreezingScope):
        return None, None       # a frozen function would replay a stale table
    if not 0 < dr.width(sources[0]) <= 3 * TABLE_MAX_FACES:
        return None, None
    key = (names_dims, tuple(b.index for b in sources))
    hit = _TABLES.get(key)
    if hit is not None:
        _TABLES.move_to_end(key)
        return hit[1], key
    table = _build_face_table(*sources, [dim for _, dim in names_dims])
    # The entry holds the source buffers, so that their variable indices (the key) stay
    # theirs while it lives.
    _TABLES[key] = (sources, table)
    while len(_TABLES) > TABLES_KEPT:
        _TABLES.popitem(last=False)
    return table, key


def _build_face_table(faces, positions, *attributes_and_dims):
    """:func:`face_table`'s rows as a ``mi.Float``, computed by Dr.Jit in float64 on another
    thread (see :func:`_outside_the_trace`)."""
    import drjit as dr
    import mitsuba as mi

    *attributes, dims = attributes_and_dims
    sources = [dr.detach(b) for b in (faces, positions, *attributes)]

    def build():
        faces, positions, *attributes = sources
        count = dr.width(faces) // 3
        index = dr.arange(mi.UInt32, count)
        f = dr.gather(mi.Vector3u, faces, index)
        p0 = dr.gather(mi.Vector3f, positions, f.x)
        q0 = mi.Vector3d(p0)
        e1 = mi.Vector3d(dr.gather(mi.Vector3f, positions, f.y)) - q0
        e2 = mi.Vector3d(dr.gather(mi.Vector3f, positions, f.z)) - q0
        a11, a12, a22 = dr.dot(e1, e1), dr.dot(e1, e2), dr.dot(e2, e2)
        inv_det = 1.0 / (a11 * a22 - a12 * a12)
        r_u = (a22 * e1 - a12 * e2) * inv_det
        r_v = (a11 * e2 - a12 * e1) * inv_det
        values = [p0.x, p0.y, p0.z, mi.Float(0.0)]
        for buffer, dim in zip(attributes, dims):
            for c in range(dim):
                x0, x1, x2 = (dr.float64_array_t(mi.Float)(
                    dr.gather(mi.Float, buffer, corner * dim + c)) for corner in f)
                a = mi.Vector3f((x1 - x0) * r_u + (x2 - x0) * r_v)
                values += [a.x, a.y, a.z, mi.Float(x0)]
        # One scatter of whole rows (a single kernel; packet stores).
        row = _array_x(mi.Float)(values)
        table = dr.empty(mi.Float, len(values) * count)
        dr.scatter(table, row, index)
        return table

    return _outside_the_trace(build)


def _array_x(float_type):
    """The dynamic-size array of ``float_type``'s backend (e.g. ``drjit.llvm.ad.ArrayXf``)."""
    import importlib

    return importlib.import_module(float_type.__module__).ArrayXf


def _outside_the_trace(fn, evaluate=True):
    """``fn()`` evaluated (unless ``evaluate`` is false) on this module's helper thread,
    which waits for its kernels.

    Mitsuba traces a BSDF inside a symbolic call, where Dr.Jit launches no kernel and adds the
    call's mask to every gather; a thread has its own Dr.Jit state, outside that scope, so
    there the table's kernel runs as at top level. One daemon thread serves every call (a new
    thread per call cost ~2 ms each in a traced render here, mostly the Dr.Jit state a new
    thread sets up; a handoff to the running one costs ~0.03 ms), started on first use and
    again in a forked child; each call starts a new Dr.Jit scope there. For JIT variants
    only. Exceptions are re-raised here.
    """
    import drjit as dr
    import mitsuba as mi

    backend = dr.backend_v(mi.Float)

    def run():
        # A basic block of its own, after everything the caller made so far: Dr.Jit orders
        # variables across threads by scope ID, and this thread's would otherwise stay the
        # one it got when it started ("the scope ID of predecessors must be lower").
        dr.detail.new_scope(backend)
        value = fn()
        if evaluate:
            dr.eval(value)
            dr.sync_thread()
        return value

    return _HELPER.call(run)


class _HelperThread:
    """A daemon thread that runs the functions handed to :meth:`call`, one at a time."""

    NAME = "mi_normalmap outside the trace"

    def __init__(self):
        import threading

        self._lock = threading.Lock()
        self._queue = self._thread = self._pid = None

    def call(self, fn):
        """``fn()`` on the helper thread; its result, or its exception re-raised here."""
        import os
        import queue
        import threading

        if threading.current_thread() is self._thread:
            return fn()  # called from the helper itself: it is outside any trace already
        with self._lock:
            if self._queue is None or self._pid != os.getpid():  # none yet, or forked
                self._queue, self._pid = queue.SimpleQueue(), os.getpid()
                self._thread = threading.Thread(target=self._serve, args=(self._queue,),
                                                daemon=True, name=self.NAME)
                self._thread.start()
            jobs = self._queue
        done, out = threading.Event(), []
        jobs.put((fn, out, done))
        done.wait()
        ok, value = out[0]
        if not ok:
            raise value
        return value

    @staticmethod
    def _serve(jobs):
        while True:
            fn, out, done = jobs.get()
            try:
                out.append((True, fn()))
            except BaseException as error:      # re-raised on the calling thread
                out.append((False, error))
            done.set()


_HELPER = _HelperThread()


def interpolate_face_table(table, names_dims, si, active):
    """The attributes ``names_dims`` at ``si`` from a :func:`face_table` row: the same
    values as :func:`interpolate_vertex_attributes` (float rounding), no derivatives.

    Args:
        table: ``mi.Float`` from :func:`face_table` for the same ``names_dims``.
        names_dims: ``[(name, dim), ...]`` as given to :func:`face_table`.
        si: ``mi.SurfaceInteraction3f`` on the table's mesh (world space).
        active: ``mi.Bool`` lanes to read (others read nothing and give 0).

    Returns:
        a list: ``mi.Vector3f`` for ``dim`` 3, ``mi.Float`` for ``dim`` 1, in the given order.
    """
    import drjit as dr
    import mitsuba as mi

    channels = sum(dim for _, dim in names_dims)
    base = si.prim_index * (channels + 1)
    p0 = dr.gather(mi.Vector4f, table, base, active)           # one 16-byte packet per row
    rel = mi.Vector3f(si.p.x - p0.x, si.p.y - p0.y, si.p.z - p0.z)
    values = []
    for k in range(channels):
        row = dr.gather(mi.Vector4f, table, base + (k + 1), active)
        values.append(dr.fma(row.x, rel.x, dr.fma(row.y, rel.y, dr.fma(row.z, rel.z, row.w))))
    out, k = [], 0
    for _, dim in names_dims:
        out.append(mi.Vector3f(*values[k:k + 3]) if dim == 3 else values[k])
        k += dim
    return out
