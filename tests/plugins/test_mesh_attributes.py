"""Direct reads of mesh vertex attributes (``plugins.mesh_attributes``): the same values as
Mitsuba's own attribute calls through the shape pointer, the same renders and gradients
through ``tangentnormalmap`` on both paths, and the limit that switches between them."""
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


@pytest.mark.parametrize("source", ["python", "ply"])
def test_direct_reads_equal_mitsubas_attribute_calls(llvm, tmp_path, source):
    """interpolate_vertex_attributes on a mesh built in Python (a ``mi.Mesh``) and on one
    loaded by the ply plugin (reaching Python as a plain ``mi.Shape``: buffers through
    mi.traverse) equals ``si.shape.eval_attribute_3/_1`` at 4000 hits within TOL.f32 (the
    same barycentric formula; float rounding only), both signs of tsign present."""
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
    got_t, got_s = mesh_attributes.interpolate_vertex_attributes(mesh, ATTRS, si, hit)
    want_t = si.shape.eval_attribute_3("vertex_tangent", si, hit)
    want_s = si.shape.eval_attribute_1("vertex_tsign", si, hit)
    np.testing.assert_allclose(np.array(got_t), np.array(want_t), rtol=TOL.f32, atol=TOL.f32)
    np.testing.assert_allclose(np.array(got_s), np.array(want_s), rtol=TOL.f32, atol=TOL.f32)
    # The buffers read are the ones mi.traverse exposes (what a gradient is taken against).
    names = ["vertex_tangent", "vertex_tsign"]
    buffers = mesh_attributes.mesh_buffers(mesh, names)
    params = mi.traverse(mesh)
    assert set(buffers) == {"faces", "vertex_positions", *names}
    for name, buffer in buffers.items():
        assert np.array_equal(np.array(buffer), np.array(params[name])), name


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
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": integrator, **({"max_depth": 3} if integrator == "prb" else {})},
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0.3, -0.4, 3.0],
                                                              target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "patch": mesh,
        "light": {"type": "point", "position": [1.0, 1.2, 2.5],
                  "intensity": {"type": "uniform", "value": 8.0}},
        "sky": {"type": "constant", "radiance": {"type": "uniform", "value": 0.2}}})


def _paths(monkeypatch):
    """Run ``fn`` with the direct reads (limit raised past any meshes alive) and with the
    pointer's attribute calls (limit 0 -> None), counting direct reads."""
    from mi_normalmap.plugins import mesh_attributes, tangentnormalmap

    calls = []
    original = mesh_attributes.interpolate_vertex_attributes

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(mesh_attributes, "interpolate_vertex_attributes", counting)

    def run(fn, direct):
        monkeypatch.setattr(tangentnormalmap, "_DIRECT_MESHES", 10 ** 6 if direct else 0)
        before = len(calls)
        out = fn()
        assert (len(calls) > before) == direct
        return out
    return run


def test_render_with_direct_reads_equals_the_pointer_path(llvm, monkeypatch):
    """The same scene (tangentnormalmap(blinnphong) on a MikkTSpace mesh, point light and
    environment: eval_pdf and sample) renders equally on both paths (TOL.f32 relative to
    the image peak), and the direct path is the one taken when the limit allows."""
    import mitsuba as mi

    run = _paths(monkeypatch)
    scene = _tnm_scene(mi)
    direct = run(lambda: np.array(mi.render(scene, seed=3)), True)
    pointer = run(lambda: np.array(mi.render(scene, seed=3)), False)
    assert direct.max() > 0.05
    np.testing.assert_allclose(direct, pointer, rtol=0, atol=TOL.f32 * 10 * direct.max())


def test_gradients_through_vertex_tangent_equal_on_both_paths_with_prb(llvm, monkeypatch):
    """prb, reverse and forward mode: d(sum image)/d(vertex_tangent) (reverse: the whole
    gradient; forward: along a fixed random direction) is the same on the direct path as
    through Mitsuba's attribute calls (relative TOL.tnm_fd_gradient of its norm), nonzero
    and finite; then a plain render in the same process still works."""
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

    rev_d, rev_p = run(reverse, True), run(reverse, False)
    assert np.all(np.isfinite(rev_d)) and np.linalg.norm(rev_p) > 0
    assert np.linalg.norm(rev_d - rev_p) < TOL.tnm_fd_gradient * np.linalg.norm(rev_p)
    fwd_d, fwd_p = run(forward, True), run(forward, False)
    assert np.isfinite(fwd_d) and fwd_p != 0
    assert abs(fwd_d - fwd_p) < TOL.tnm_fd_gradient * abs(fwd_p)
    params[key] = mi.Float(start)
    params.update()
    assert np.isfinite(np.array(mi.render(scene, seed=5))).all()
