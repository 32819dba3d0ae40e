"""Direct reads of mesh vertex attributes (``plugins.mesh_attributes``): the vertex gathers and
the per-triangle affine table give the same values as Mitsuba's own attribute calls through
the shape pointer; ``tangentnormalmap`` renders the same on the three paths, the table follows
``mi.traverse`` updates without a new kernel, it is never used where the buffers are being
differentiated (gradients equal to the pointer path's), and the limit that switches to the
pointer path."""
from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from mi_normalmap import meshes, tangents
from tests.support import TOL

ATTRS = (("vertex_tangent", 3), ("vertex_tsign", 1))


def _patch(n=6):
    """A curved n x n grid with warped UVs and a mirrored right half (tsign both signs)."""
    xs, ys = np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1))
    x, y = xs.ravel(), ys.ravel()
    u = np.where(x < 0, x, -x) * 0.5 + 0.5 + 0.05 * np.sin(3 * y)
    uv = np.stack([u, 0.5 + 0.5 * y + 0.05 * np.sin(2 * x)], 1)
    positions = np.stack([x, y, 0.2 * (x * x - y * y)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    p = (j * (n + 1) + i).ravel()
    faces = np.concatenate([np.stack([p, p + 1, p + n + 2], 1),
                            np.stack([p, p + n + 2, p + n + 1], 1)])
    mesh = meshes.TriMesh(positions, faces, uv)
    corner = tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces, method="mikktspace")
    split, t, w = meshes.split_vertices(mesh, corner)
    return split, t, w


def _hits(mi, scene, n=4000, seed=5):
    rng = np.random.default_rng(seed)
    o = mi.Point3f(0.0, 0.0, 3.0)
    d = dr.normalize(mi.Vector3f(mi.Float(rng.uniform(-0.9, 0.9, n)),
                                 mi.Float(rng.uniform(-0.9, 0.9, n)), 0.0) - o)
    si = scene.ray_intersect(mi.Ray3f(o, d))
    return si, si.is_valid()


def _reads(mi, mesh, si, hit):
    """The attributes at ``si`` three ways: vertex gathers, face table, Mitsuba's calls."""
    from mi_normalmap.plugins import mesh_attributes

    table = mesh_attributes.face_table(mesh, ATTRS)
    assert table is not None
    return {
        "gathers": mesh_attributes.interpolate_vertex_attributes(mesh, ATTRS, si, hit),
        "table": mesh_attributes.interpolate_face_table(table, ATTRS, si, hit),
        "mitsuba": [si.shape.eval_attribute_3("vertex_tangent", si, hit),
                    si.shape.eval_attribute_1("vertex_tsign", si, hit)],
    }


@pytest.mark.parametrize("source", ["python", "ply"])
def test_direct_reads_equal_mitsubas_attribute_calls(llvm, tmp_path, source):
    """interpolate_vertex_attributes and interpolate_face_table on a mesh built in Python (a
    ``mi.Mesh``) and on one loaded by the ply plugin (reaching Python as a plain
    ``mi.Shape``: buffers through mi.traverse) equal ``si.shape.eval_attribute_3/_1`` at
    4000 hits within TOL.f32 (the same interpolation; float rounding only), both signs of
    tsign present."""
    import mitsuba as mi

    from mi_normalmap.plugins import mesh_attributes

    split, t, w = _patch()
    assert set(np.unique(w)) == {-1.0, 1.0}
    if source == "python":
        shape = meshes.to_mitsuba(split, t, w, name="patch")
    else:
        path = tmp_path / "patch.ply"
        meshes.write_ply(path, split, t, w)
        shape = {"type": "ply", "filename": str(path)}
    scene = mi.load_dict({"type": "scene", "patch": shape})
    si, hit = _hits(mi, scene)
    assert dr.count(hit)[0] > 3000
    mesh = scene.shapes()[0]
    reads = _reads(mi, mesh, si, hit)
    want_t, want_s = (np.array(x) for x in reads["mitsuba"])
    assert np.any(want_s < 0) and np.any(want_s > 0)
    for path in ("gathers", "table"):
        got_t, got_s = reads[path]
        np.testing.assert_allclose(np.array(got_t), want_t, rtol=TOL.f32, atol=TOL.f32,
                                   err_msg=path)
        np.testing.assert_allclose(np.array(got_s), want_s, rtol=TOL.f32, atol=TOL.f32,
                                   err_msg=path)
    # The buffers read are the ones mi.traverse exposes (what a gradient is taken against).
    names = ["vertex_tangent", "vertex_tsign"]
    buffers = mesh_attributes.mesh_buffers(mesh, names)
    params = mi.traverse(mesh)
    assert set(buffers) == {"faces", "vertex_positions", *names}
    for name, buffer in buffers.items():
        assert np.array_equal(np.array(buffer), np.array(params[name])), name


@pytest.mark.parametrize("offset, scale", [(50.0, 1.0), (3.0, 0.01), (-200.0, 0.5)])
def test_face_table_is_as_accurate_as_mitsuba_far_from_the_origin(llvm, offset, scale):
    """The table stores each triangle's first corner and evaluates ``x0 + a . (p - P0)``, so a
    mesh far from the origin (relative to its triangles' size) loses no digits: its tangents
    equal ``eval_attribute_3`` within TOL.f32 and are no farther than Mitsuba's own from a
    float64 interpolation at the same ``si.p`` (plus one float32 ulp of a unit tangent)."""
    import mitsuba as mi

    split, t, w = _patch()
    moved = meshes.TriMesh(split.positions * scale + offset, split.faces, split.uvs)
    scene = mi.load_dict({"type": "scene", "patch": meshes.to_mitsuba(moved, t, w, name="m")})
    rng = np.random.default_rng(3)
    n = 2000
    o = mi.Point3f(offset, offset, offset + 3.0 * scale)
    target = mi.Vector3f(mi.Float(rng.uniform(-0.9, 0.9, n) * scale + offset),
                         mi.Float(rng.uniform(-0.9, 0.9, n) * scale + offset), offset)
    si = scene.ray_intersect(mi.Ray3f(o, dr.normalize(target - o)))
    hit = si.is_valid()
    assert dr.count(hit)[0] > 1500
    mesh = scene.shapes()[0]
    reads = _reads(mi, mesh, si, hit)
    h = np.array(hit)
    faces = np.array(mesh.faces_buffer()).reshape(-1, 3)[np.array(si.prim_index)[h]]
    pos = np.array(mesh.vertex_positions_buffer(), np.float64).reshape(-1, 3)
    tan = np.array(mesh.attribute_buffer("vertex_tangent"), np.float64).reshape(-1, 3)
    p0, e1, e2 = pos[faces[:, 0]], pos[faces[:, 1]] - pos[faces[:, 0]], \
        pos[faces[:, 2]] - pos[faces[:, 0]]
    rel = np.array(si.p, np.float64).T[h] - p0
    a11, a12, a22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    b1, b2 = (e1 * rel).sum(1), (e2 * rel).sum(1)
    det = a11 * a22 - a12 * a12
    u, v = (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
    ref = ((1 - u - v)[:, None] * tan[faces[:, 0]] + u[:, None] * tan[faces[:, 1]]
           + v[:, None] * tan[faces[:, 2]])

    def error(x):
        return np.abs(np.array(x[0]).T[h] - ref).max()

    assert error(reads["table"]) <= error(reads["mitsuba"]) + 2.0 ** -23
    np.testing.assert_allclose(np.array(reads["table"][0]), np.array(reads["mitsuba"][0]),
                               rtol=TOL.f32, atol=TOL.f32)


def test_face_table_is_cached_rebuilt_on_update_and_refused_for_ad(llvm, monkeypatch):
    """face_table: the same buffers give the same table without rebuilding; a new
    ``vertex_tangent`` through mi.traverse gives a new table holding the new values; a
    buffer with a gradient, and a mesh over TABLE_MAX_FACES triangles, get none;
    face_tables keeps only the tables of the meshes it is given."""
    import mitsuba as mi

    from mi_normalmap.plugins import mesh_attributes

    built = []
    original = mesh_attributes._build_face_table
    monkeypatch.setattr(mesh_attributes, "_build_face_table",
                        lambda *a: built.append(1) or original(*a))
    split, t, w = _patch(3)
    scene = mi.load_dict({"type": "scene", "m": meshes.to_mitsuba(split, t, w, name="m")})
    mesh = scene.shapes()[0]
    first = mesh_attributes.face_table(mesh, ATTRS)
    again = mesh_attributes.face_table(mesh, ATTRS)
    assert len(built) == 1 and again.index == first.index
    params = mi.traverse(scene)
    key = "m.vertex_tangent"
    params[key] = -params[key]
    params.update()
    flipped = mesh_attributes.face_table(mesh, ATTRS)
    assert len(built) == 2
    rows_a = np.array(first).reshape(-1, 5, 4)
    rows_b = np.array(flipped).reshape(-1, 5, 4)
    np.testing.assert_array_equal(rows_b[:, 1:4], -rows_a[:, 1:4])     # tangent channels
    np.testing.assert_array_equal(rows_b[:, [0, 4]], rows_a[:, [0, 4]])  # P0 and the sign
    dr.enable_grad(params[key])
    params.update()
    assert mesh_attributes.face_table(mesh, ATTRS) is None
    dr.disable_grad(params[key])
    params.update()
    assert mesh_attributes.face_table(mesh, ATTRS) is not None
    assert len(built) == 2          # same values as before the gradient: the cached table
    other = mi.load_dict({"type": "scene", "o": meshes.to_mitsuba(split, t, w, name="o")})
    assert mesh_attributes.face_tables([other.shapes()[0]], ATTRS)[0] is not None
    assert len(built) == 3
    mesh_attributes.face_table(mesh, ATTRS)                 # dropped above: built again
    assert len(built) == 4
    monkeypatch.setattr(mesh_attributes, "TABLE_MAX_FACES", 2 * 3 * 3 - 1)
    assert mesh_attributes.face_table(mesh, ATTRS) is None


def test_meshes_with_lists_meshes_holding_the_attributes_and_respects_the_limit(llvm):
    """meshes_with finds every mesh with both attributes that the pointer reaches (two here,
    among any others alive in the process), not a mesh without them nor a sphere, and
    returns None once their number exceeds the limit."""
    import mitsuba as mi

    from mi_normalmap.plugins import mesh_attributes

    split, t, w = _patch(3)
    scene = mi.load_dict({
        "type": "scene",
        "a": meshes.to_mitsuba(split, t, w, name="a"),
        "b": meshes.to_mitsuba(split, t, w, name="b"),
        "plain": meshes.to_mitsuba(split, name="plain"),
        "ball": {"type": "sphere", "center": [5, 0, 0]},
    })
    si, hit = _hits(mi, scene, n=16)
    names = [name for name, _ in ATTRS]
    found = mesh_attributes.meshes_with(si.shape, names, 10 ** 6)
    ours = {s.id() for s in scene.shapes()}
    assert ours == {"a", "b", "plain", "ball"}
    ids = {m.id() for m in found} & ours
    assert ids == {"a", "b"}
    assert mesh_attributes.meshes_with(si.shape, names, len(found) - 1) is None
    assert mesh_attributes.meshes_with(si.shape, names, len(found)) is not None


def test_the_helper_thread_returns_raises_and_serves_itself(llvm):
    """_outside_the_trace: one thread for every call, its result or its exception back on
    the caller, and a call made from the helper itself runs there (no deadlock)."""
    import threading

    from mi_normalmap.plugins import mesh_attributes

    names = {mesh_attributes._outside_the_trace(lambda: threading.current_thread().name,
                                                evaluate=False) for _ in range(3)}
    assert names == {mesh_attributes._HelperThread.NAME}
    with pytest.raises(ZeroDivisionError):
        mesh_attributes._outside_the_trace(lambda: 1 / 0, evaluate=False)
    nested = mesh_attributes._outside_the_trace(
        lambda: mesh_attributes._outside_the_trace(lambda: 42, evaluate=False),
        evaluate=False)
    assert nested == 42


_FOREIGN_MESH_THEN_FREEZE = """
import numpy as np
import mi_normalmap
mi_normalmap.set_variant("llvm_ad_rgb")
mi_normalmap.register()
import drjit as dr
import mitsuba as mi
other = mi.load_file({sphere!r}, width=16, height=16)
np.array(mi.render(other, spp=2))       # reads the PLY's tangents inside a traced call
scene = mi.load_file({rotating!r}, width=16, height=16)
params = mi.traverse(scene)
frozen = dr.freeze(lambda sc, seed: mi.render(sc, spp=2, seed=seed))
for angle in (10.0, 20.0, 30.0):
    params["quad.to_world"] = mi.ScalarTransform4f().rotate([0, 0, 1], angle)
    params.update()
    seed = mi.UInt32(0)
    dr.make_opaque(seed)
    image = np.array(frozen(scene, seed))
    assert np.array_equal(image, np.array(mi.render(scene, spp=2, seed=0)))
print("recorded and replayed")
"""


def test_a_tangent_mesh_read_in_a_traced_call_leaves_frozen_recordings_working(llvm):
    """Regression (Dr.Jit 1.5.0 abort): mi.traverse of a plugin-loaded mesh inside a traced
    BSDF call left something behind that a later dr.freeze recording of any scene compiled
    with the call's mask undefined, aborting the process ("use of undefined value '%mask'").
    mesh_buffers now traverses on the helper thread there. In a new process, since a
    regression aborts it."""
    import subprocess
    import sys

    from mi_normalmap.scenes.chapter import SCENE_FILES

    code = _FOREIGN_MESH_THEN_FREEZE.format(sphere=str(SCENE_FILES["sphere"]),
                                            rotating=str(SCENE_FILES["rotating"]))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "recorded and replayed" in done.stdout


def _tnm_scene(mi, integrator="direct"):
    from mi_normalmap.textures import height_to_normal

    split, t, w = _patch()
    yy, xx = np.mgrid[0:16, 0:16] + 0.5
    h = np.sin(2 * np.pi * xx / 16) * np.cos(2 * np.pi * yy / 16)
    rgb = (height_to_normal(h, strength=3.0, wrap="repeat") * 0.5 + 0.5).astype(np.float32)
    mesh = meshes.to_mitsuba(split, t, w, name="patch")
    mesh.set_bsdf(mi.load_dict({
        "type": "tangentnormalmap",
        "normalmap": {"type": "bitmap", "data": mi.TensorXf(rgb), "raw": True},
        "bsdf": {"type": "blinnphong", "specular_reflectance": 0.3, "exponent": 20.0}}))
    return _lit_scene(mi, {"patch": mesh}, integrator={
        "type": integrator, **({"max_depth": 3} if integrator == "prb" else {})},
        fov=45, origin=[0.3, -0.4, 3.0], size=(16, 16), light=[1.0, 1.2, 2.5])


def _lit_scene(mi, shapes, *, integrator, fov, origin, size, light):
    """``shapes`` seen by a perspective camera at ``origin`` looking at the origin (box filter,
    4 spp, film ``size`` = (width, height)), lit by a point light at ``light`` and a dim sky."""
    return mi.load_dict({
        "type": "scene", "integrator": integrator,
        "sensor": {"type": "perspective", "fov": fov,
                   "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size[0], "height": size[1],
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        **shapes,
        "light": {"type": "point", "position": light,
                  "intensity": {"type": "uniform", "value": 8.0}},
        "sky": {"type": "constant", "radiance": {"type": "uniform", "value": 0.2}}})


PATHS = ("table", "gathers", "pointer")


def _paths(monkeypatch):
    """``run(fn, path)``: ``fn()`` with the attributes read by ``path`` (``"table"``: the face
    table where allowed; ``"gathers"``: the vertex gathers only; ``"pointer"``: limit 0, the
    shape pointer's calls), returning ``(fn(), {"table": n, "gathers": n})``, the number of
    times each direct read was traced."""
    from mi_normalmap.plugins import mesh_attributes, tangentnormalmap

    calls = {"table": 0, "gathers": 0}

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(mesh_attributes, "interpolate_vertex_attributes",
                        counting("gathers", mesh_attributes.interpolate_vertex_attributes))
    monkeypatch.setattr(mesh_attributes, "interpolate_face_table",
                        counting("table", mesh_attributes.interpolate_face_table))

    def run(fn, path):
        assert path in PATHS
        monkeypatch.setattr(tangentnormalmap, "_DIRECT_MESHES",
                            0 if path == "pointer" else 10 ** 6)
        monkeypatch.setattr(tangentnormalmap, "_FACE_TABLES", path == "table")
        before = dict(calls)
        out = fn()
        return out, {k: calls[k] - before[k] for k in calls}
    return run


def test_render_with_direct_reads_equals_the_pointer_path(llvm, monkeypatch):
    """The same scene (tangentnormalmap(blinnphong) on a MikkTSpace mesh, point light and
    environment: eval_pdf and sample) renders equally on the three paths (TOL.f32 relative
    to the image peak), and each path is the one taken."""
    import mitsuba as mi

    run = _paths(monkeypatch)
    scene = _tnm_scene(mi)
    images = {}
    for path in PATHS:
        images[path], counts = run(lambda: np.array(mi.render(scene, seed=3)), path)
        assert counts == {"table": int(path == "table") * counts["table"],
                          "gathers": int(path == "gathers") * counts["gathers"]}
        assert path == "pointer" or counts[path] > 0
    assert images["pointer"].max() > 0.05
    for path in ("table", "gathers"):
        np.testing.assert_allclose(images[path], images["pointer"], rtol=0,
                                   atol=TOL.f32 * 10 * images["pointer"].max(), err_msg=path)


def test_two_meshes_each_read_from_their_own_table(llvm, monkeypatch):
    """Two tangent meshes side by side (different tessellations, one BSDF): on the table path
    every traced read covers both meshes (a table each, lanes chosen by shape), and the
    image equals the pointer path's (TOL.f32 relative to the peak)."""
    import mitsuba as mi

    from mi_normalmap.textures import height_to_normal

    run = _paths(monkeypatch)
    yy, xx = np.mgrid[0:16, 0:16] + 0.5
    rgb = (height_to_normal(np.sin(2 * np.pi * xx / 16) * np.sin(2 * np.pi * yy / 8),
                            strength=3.0, wrap="repeat") * 0.5 + 0.5).astype(np.float32)
    bsdf = mi.load_dict({"type": "tangentnormalmap",
                         "normalmap": {"type": "bitmap", "data": mi.TensorXf(rgb), "raw": True},
                         "bsdf": {"type": "blinnphong", "exponent": 30.0}})
    shapes = {}
    for name, n, dx in (("left", 6, -1.05), ("right", 3, 1.05)):
        split, t, w = _patch(n)
        moved = meshes.TriMesh(split.positions + [dx, 0.0, 0.0], split.faces, split.uvs)
        shapes[name] = meshes.to_mitsuba(moved, t, w, name=name)
        shapes[name].set_bsdf(bsdf)
    scene = _lit_scene(mi, shapes, integrator={"type": "direct"}, fov=60,
                       origin=[0.0, -0.5, 2.6], size=(32, 16), light=[0.0, 1.0, 2.5])
    table, counts = run(lambda: np.array(mi.render(scene, seed=2)), "table")
    pointer, _ = run(lambda: np.array(mi.render(scene, seed=2)), "pointer")
    assert counts["gathers"] == 0 and counts["table"] >= 4      # 2 calls x 2 meshes
    assert pointer[:, :16].max() > 0.05 and pointer[:, 16:].max() > 0.05
    np.testing.assert_allclose(table, pointer, rtol=0, atol=TOL.f32 * 10 * pointer.max())


def test_the_table_follows_a_traverse_update_without_compiling(llvm, monkeypatch):
    """After a render on the table path, a new ``vertex_tangent`` set through mi.traverse
    (the tangents turned by 90 degrees about the normal: a different image) is seen by the
    next render: it equals the pointer path's render of the updated mesh, and it compiles
    no kernel (the new table is a new buffer read by the same kernel)."""
    import mitsuba as mi

    sys_path_benchmarks()
    import _harness as harness

    run = _paths(monkeypatch)
    scene = _tnm_scene(mi)
    before, _ = run(lambda: np.array(mi.render(scene, seed=3)), "table")
    params = mi.traverse(scene)
    key = "patch.vertex_tangent"
    tangent = np.array(params[key]).reshape(-1, 3)
    normal = np.array(params["patch.vertex_normals"]).reshape(-1, 3)
    params[key] = mi.Float(np.cross(normal, tangent).astype(np.float32).ravel())
    params.update()

    def counted():
        dr.kernel_history_clear()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            image = np.array(mi.render(scene, seed=3))
            return image, harness.compiled_kernels(dr, dr.kernel_history())

    (after, kernels), counts = run(counted, "table")
    assert counts["table"] > 0 and kernels["compiled"] == 0, kernels
    (pointer, _), _ = run(counted, "pointer")
    assert np.abs(after - before).max() > 0.01 * before.max()
    np.testing.assert_allclose(after, pointer, rtol=0, atol=TOL.f32 * 10 * pointer.max())


def sys_path_benchmarks():
    """Put ``benchmarks/`` on ``sys.path`` (for its ``_harness`` kernel counter)."""
    import sys

    from tests.support import REPO

    if str(REPO / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO / "benchmarks"))


def test_gradients_through_vertex_tangent_equal_on_both_paths_with_prb(llvm, monkeypatch):
    """prb, reverse and forward mode: d(sum image)/d(vertex_tangent) (reverse: the whole
    gradient; forward: along a fixed random direction) is the same on the direct path as
    through Mitsuba's attribute calls (relative TOL.tnm_fd_gradient of its norm), nonzero
    and finite; the differentiated pass reads the vertex gathers (the face table, a copy,
    serves at most prb's primal pass, where AD is suspended and no buffer shows a
    gradient); then a plain render in the same process reads the table again."""
    import mitsuba as mi

    run = _paths(monkeypatch)
    scene = _tnm_scene(mi, "prb")
    params = mi.traverse(scene)
    key = "patch.vertex_tangent"
    start = mi.Float(params[key])
    direction = mi.Float(np.random.default_rng(2).normal(
        size=dr.width(start)).astype(np.float32))

    def reverse():
        params[key] = mi.Float(start)
        dr.enable_grad(params[key])
        params.update()
        image = mi.render(scene, params, seed=4, spp=4)
        dr.backward(dr.sum(image.array))
        return np.array(dr.grad(params[key]), np.float64)

    def forward():
        params[key] = mi.Float(start)
        dr.enable_grad(params[key])
        params.update()
        dr.set_grad(params[key], direction)
        image = mi.render(scene, params, seed=4, spp=4)
        return float(dr.sum(dr.forward_to(image).array)[0])

    (rev_d, counts), (rev_p, _) = run(reverse, "table"), run(reverse, "pointer")
    assert counts["gathers"] > 0
    assert np.all(np.isfinite(rev_d)) and np.linalg.norm(rev_p) > 0
    assert np.linalg.norm(rev_d - rev_p) < TOL.tnm_fd_gradient * np.linalg.norm(rev_p)
    (fwd_d, counts), (fwd_p, _) = run(forward, "table"), run(forward, "pointer")
    assert counts["gathers"] > 0
    assert np.isfinite(fwd_d) and fwd_p != 0
    assert abs(fwd_d - fwd_p) < TOL.tnm_fd_gradient * abs(fwd_p)
    params[key] = mi.Float(start)
    params.update()
    image, counts = run(lambda: np.array(mi.render(scene, seed=5)), "table")
    assert np.isfinite(image).all() and counts["table"] > 0
