"""recover on a curved mesh: a render's gradient w.r.t. vertex positions through
``corner_tangents_dr`` feeding ``vertex_tangent``, and gradient descent on the torus."""
from __future__ import annotations

import drjit as dr
import numpy as np

from tests.support import TOL


def _tilted_map(size=16, seed=0):
    """A smooth, strongly tilted OpenGL map (so that the tangent frame matters)."""
    from mi_normalmap.textures import height_to_normal

    y, x = np.mgrid[0:size, 0:size] + 0.5
    h = np.sin(2 * np.pi * x / size) * np.cos(2 * np.pi * y / size) + 0.3 * x / size
    return (height_to_normal(h, strength=3.0, wrap="repeat") * 0.5 + 0.5).astype(np.float32)


def _torus_scene(mi, mesh_obj, rgb, size=32, tangents="auto", material="blinnphong"):
    from mi_normalmap.recover import synthetic as syn

    nested = {"type": "blinnphong", "diffuse_reflectance": 0.5, "specular_reflectance": 0.3,
              "exponent": 20.0} if material == "blinnphong" else \
        {"type": "diffuse", "reflectance": 0.6}
    mesh_obj.set_bsdf(mi.load_dict({
        "type": "tangentnormalmap", "tangents": tangents,
        "normalmap": {"type": "bitmap", "data": mi.TensorXf(rgb), "raw": True,
                      "wrap_mode": "repeat"},
        "bsdf": nested}))
    return syn.load({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 45, "fov_axis": "x",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 2.4, 2.8],
                                                              target=[0, -0.1, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "mesh": mesh_obj})


def test_render_gradient_wrt_positions_through_mikktspace_tangents(llvm):
    """d(sum W * images)/d(vertex positions) where the positions enter only through the
    tangents: ``corner_tangents_dr`` (MikkTSpace, a fixed topology) -> one corner per vertex
    -> the mesh's ``vertex_tangent`` -> the ``tangentnormalmap`` frames -> ``render_lights``.
    Reverse and forward mode equal central differences along a fixed random direction
    (seed 3; step ``TOL.mesh_fd_step_positions`` = 2e-4 per coordinate, |direction| ~ 1 per
    coordinate; float64 sums of float32 images; relative threshold ``TOL.tnm_fd_gradient``), and every component of the
    gradient is finite.

    Which positions: the *scene's* vertex positions (and normals) stay fixed; only the
    tangent attribute is computed from the perturbed positions. Moving the geometry itself
    would also move silhouettes and shadow boundaries, whose derivative needs a
    reparametrised integrator (``prb_reparam``) that ``render_lights`` (point lights, fixed
    mesh, plain AD) deliberately is not; the tangent pipeline's own derivative chain is what
    this test isolates, and FD of the same function checks it exactly (same seed: the same
    samples)."""
    import mitsuba as mi

    from mi_normalmap.meshes import to_mitsuba
    from mi_normalmap.recover import render_lights
    from mi_normalmap.recover.mesh import torus_lights
    from mi_normalmap.scenes.meshes import torus, with_tangents
    from mi_normalmap.tangents import TangentTopology, corner_tangents_dr

    mesh, tangent, tsign = with_tangents(torus(segments=12, sides=6))
    faces = np.asarray(mesh.faces, np.int64)
    nv = mesh.vertex_count
    first = np.full(nv, -1, np.int64)                 # one corner per (split) vertex
    for c, v in enumerate(faces.ravel()):
        if first[v] < 0:
            first[v] = c
    assert (first >= 0).all()
    mobj = to_mitsuba(mesh, tangent, tsign)
    scene = _torus_scene(mi, mobj, _tilted_map())
    lights = torus_lights(4, seed=5)
    params = mi.traverse(scene)
    key = "mesh.vertex_tangent"
    topology = TangentTopology.build(mesh.positions, mesh.uvs, faces, mesh.normals)
    uvs = mi.Float(np.ascontiguousarray(mesh.uvs, np.float32).ravel())
    normals = mi.Float(np.ascontiguousarray(mesh.normals, np.float32).ravel())
    idx = mi.UInt32(first.astype(np.uint32))
    base = np.asarray(mesh.positions, np.float64)
    rng = np.random.default_rng(3)
    weights = mi.Float(rng.uniform(0.5, 1.5, 32 * 32 * 3 * len(lights)).astype(np.float32))
    w64 = np.array(weights, np.float64)
    direction = rng.normal(size=base.shape)
    step = TOL.mesh_fd_step_positions

    def tangents_of(p_flat):
        t, _ = corner_tangents_dr(p_flat, uvs, mi.UInt32(faces.ravel().astype(np.uint32)),
                                  normals, topology=topology, validate=False)
        t = dr.gather(type(t), t, idx)
        return dr.ravel(t)

    # the pipeline reproduces the attribute the mesh was built with
    np.testing.assert_allclose(np.array(tangents_of(mi.Float(base.astype(np.float32).ravel()))),
                               np.asarray(tangent, np.float32).ravel(), atol=1e-5)

    def render(p_flat):
        params[key] = tangents_of(p_flat)
        params.update()
        return render_lights(scene, lights, spp=2, seed=11, bsdf=mobj.bsdf())

    def value_at(t):
        p = mi.Float((base + t * direction).astype(np.float32).ravel())
        img = np.array(render(p), np.float64)
        return float(np.sum(img.ravel() * w64))

    fd = (value_at(step) - value_at(-step)) / (2 * step)
    p = mi.Float(base.astype(np.float32).ravel())
    dr.enable_grad(p)
    dr.backward(dr.sum(render(p).array * weights))
    g = np.array(dr.grad(p), np.float64)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    reverse = float(np.sum(g * direction.ravel()))
    p = mi.Float(base.astype(np.float32).ravel())
    dr.enable_grad(p)
    dr.set_grad(p, mi.Float(direction.astype(np.float32).ravel()))
    loss = dr.sum(render(p).array * weights)
    dr.forward_to(loss)
    forward = float(dr.grad(loss)[0])
    assert np.isfinite(forward)
    scale = max(abs(fd), 1e-8)
    assert abs(fd) > 1e-3 * float(np.sum(np.abs(np.array(render(
        mi.Float(base.astype(np.float32).ravel()))) * w64.reshape(32, 32, -1))))
    assert abs(reverse - fd) < TOL.tnm_fd_gradient * scale, (reverse, fd)
    assert abs(forward - fd) < TOL.tnm_fd_gradient * scale, (forward, fd)


def test_gradient_descent_on_the_torus(llvm):
    """Recovery on a curved mesh (the low-poly torus, per-vertex MikkTSpace tangents through
    ``vertex_tangent``, perspective camera, 6 lights not on a ring), data by Mitsuba's
    ``direct``: from a flat start, 40 iterations cut the mean error over the texels seen by
    more than 4x (measured: 32.9 to 3.5 degrees); the error over the texels seen is what
    :func:`~mi_normalmap.recover.mesh.seen_texels` selects."""
    from mi_normalmap.recover import angular_error_deg, recover_normal_map
    from mi_normalmap.recover.mesh import seen_texels, torus_problem

    truth = _tilted_map()
    problem, _ = torus_problem(truth, size=48, material="diffuse", data_spp=32)
    seen = seen_texels(problem)
    assert 0.5 < seen.mean() <= 1.0
    start = angular_error_deg(problem.initial_rgb, truth)[seen].mean()
    result = recover_normal_map(problem, init="flat", truth=truth, levels=[problem.map_size],
                                iterations=40, lr=0.1)
    err = result.error_deg(truth)[seen].mean()
    assert start > 20 and err < start / 4, (start, err)
