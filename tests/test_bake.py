"""Tests of mi_normalmap.bake: height field, displaced grid, texel layout, the analytic and
the ray-cast bakers, and the high-poly vs normal-map comparison scenes."""
from __future__ import annotations

import numpy as np
import pytest

from mi_normalmap import bake

from mi_normalmap.textures import encoding

from mi_normalmap import textures as maps
from mi_normalmap.bake import HeightField

from tests.support import TOL

FIELD = HeightField.bumps()


def angles_deg(a, b) -> np.ndarray:
    return np.degrees(encoding.angle_between(a, b))


def noise_free(scene: dict) -> dict:
    """One jitter-free stratified sample per pixel: with a point light and ``direct`` the
    render is deterministic (see tests/assets/test_obj.py)."""
    scene["camera"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return scene


# ---------------------------------------------------------------------------------------
# Height field and meshes
# ---------------------------------------------------------------------------------------
def test_gradient_and_normal_match_finite_differences():
    """HeightField.gradient is the derivative of height (float64 central differences), and
    normal is the unit normalize(-grad, 1)."""
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, (2, 200))
    h = TOL.bake_fd_step
    gx, gy = FIELD.gradient(x, y)
    fx = (FIELD.height(x + h, y) - FIELD.height(x - h, y)) / (2 * h)
    fy = (FIELD.height(x, y + h) - FIELD.height(x, y - h)) / (2 * h)
    scale = max(np.abs(gx).max(), np.abs(gy).max())
    np.testing.assert_allclose(gx, fx, atol=TOL.bake_fd_gradient * scale)
    np.testing.assert_allclose(gy, fy, atol=TOL.bake_fd_gradient * scale)
    n = FIELD.normal(x, y)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1, atol=TOL.ref_f64)
    np.testing.assert_allclose(n[:, :2] / n[:, 2:], -np.stack([gx, gy], 1), atol=TOL.ref_f64)


@pytest.mark.parametrize("kwargs, message", [
    (dict(centres=[[0, 0]], sigmas=[0.0], amplitudes=[1]), "sigmas must be > 0"),
    (dict(centres=[[0, 0]], sigmas=[0.1, 0.2], amplitudes=[1]), "same length"),
    (dict(centres=[[0, np.nan]], sigmas=[0.1], amplitudes=[1]), "must be finite"),
])
def test_height_field_rejects_bad_bumps(kwargs, message):
    """Invalid bumps raise ValueError naming the problem."""
    with pytest.raises(ValueError, match=message):
        HeightField(**kwargs)


@pytest.mark.parametrize("n", [1, 3, 16])
def test_displaced_grid_lies_on_the_surface_with_its_normals(n):
    """The grid has (n + 1)^2 vertices on z = h(x, y), the field's normals, the quad's UVs
    (u = (x + 1) / 2, v = (1 - y) / 2) and 2 n^2 triangles facing +z."""
    mesh = bake.displaced_grid(FIELD, n)
    p = mesh.positions.astype(np.float64)
    assert (mesh.vertex_count, mesh.face_count) == ((n + 1) ** 2, 2 * n * n)
    np.testing.assert_allclose(p[:, 2], FIELD.height(p[:, 0], p[:, 1]), atol=TOL.f32)
    np.testing.assert_allclose(mesh.normals, FIELD.normal(p[:, 0], p[:, 1]), atol=TOL.f32)
    np.testing.assert_allclose(mesh.uvs, np.c_[(p[:, 0] + 1) / 2, (1 - p[:, 1]) / 2],
                               atol=TOL.f32)
    tri = p[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(face_n[:, 2] > 0)
    np.testing.assert_allclose(np.abs(face_n).sum(axis=1).min() > 0, True)
    assert set(np.unique(mesh.faces)) == set(range(mesh.vertex_count))


def test_mesh_bytes_counts_mitsubas_buffers():
    """mesh_bytes = 32 bytes per vertex (positions, normals, UVs) + 12 per triangle."""
    assert bake.mesh_bytes(bake.quad_mesh()) == 4 * 32 + 2 * 12
    assert bake.mesh_bytes(bake.displaced_grid(FIELD, 10)) == 121 * 32 + 200 * 12


def test_texel_centres_are_where_mitsuba_looks_each_texel_up(llvm):
    """A ray through texel (r, c)'s centre position hits the quad where its UVs, looked up in a
    nearest-filtered bitmap, read texel (r, c): the map layout matches Mitsuba's."""
    import mitsuba as mi

    from mi_normalmap.meshes import to_mitsuba

    res = 8
    ids = np.arange(res * res, dtype=np.float32).reshape(res, res, 1)
    texture = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(ids), "raw": True,
                            "filter_type": "nearest"})
    scene = mi.load_dict({"type": "scene", "quad": to_mitsuba(bake.quad_mesh(0.25))})
    x, y = bake.texel_centres(res)
    o = mi.Point3f(mi.Float(x.ravel()), mi.Float(y.ravel()), 1.0)
    si = scene.ray_intersect(mi.Ray3f(o, mi.Vector3f(0, 0, -1)))
    assert np.all(np.asarray(si.is_valid()))
    np.testing.assert_array_equal(np.asarray(texture.eval_1(si)), ids.ravel())
    # k x k samples are centred in their texel
    xs, ys = bake.texel_centres(res, samples_per_axis=3)
    np.testing.assert_allclose(xs.mean(axis=(2, 3)), x[..., 0, 0], atol=TOL.ref_f64)
    np.testing.assert_allclose(ys.mean(axis=(2, 3)), y[..., 0, 0], atol=TOL.ref_f64)


# ---------------------------------------------------------------------------------------
# Bakers
# ---------------------------------------------------------------------------------------
def test_analytic_bake_is_the_limit_of_height_to_normal():
    """maps.height_to_normal of the sampled field (texel size 2 / R, OpenGL) converges to
    bake_analytic at second order: the two agree on orientation (+y = the image's top row)."""
    errors = []
    for res in (128, 256):
        x, y = bake.texel_centres(res)
        height = FIELD.height(x, y)[..., 0, 0]
        numeric = maps.height_to_normal(height, wrap="clamp", texel_size=2.0 / res)
        errors.append(angles_deg(numeric, bake.bake_analytic(FIELD, res))[2:-2, 2:-2].max())
    assert errors[1] < TOL.bake_max_deg_h2n
    assert TOL.second_order[0] <= errors[0] / errors[1] <= TOL.second_order[1]


def _interpolated_normals(mesh, n: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """numpy: the barycentric blend of ``displaced_grid(.., n)``'s vertex normals at (x, y),
    normalised (the grid's cells are split along their (i, j)-(i+1, j+1) diagonal)."""
    s, t = (x + 1) / 2 * n, (y + 1) / 2 * n
    i = np.clip(np.floor(s).astype(int), 0, n - 1)
    j = np.clip(np.floor(t).astype(int), 0, n - 1)
    a, b = s - i, t - j
    v = lambda di, dj: mesh.normals[(j + dj) * (n + 1) + i + di].astype(np.float64)
    lower = (a >= b)[..., None]                    # triangle (i,j), (i+1,j), (i+1,j+1)
    a_, b_ = a[..., None], b[..., None]
    blend = np.where(lower, (1 - a_) * v(0, 0) + (a_ - b_) * v(1, 0) + b_ * v(1, 1),
                     (1 - b_) * v(0, 0) + (b_ - a_) * v(0, 1) + a_ * v(1, 1))
    return blend / np.linalg.norm(blend, axis=-1, keepdims=True)


def test_raycast_bake_returns_the_interpolated_high_poly_normal(variant):
    """Each baked texel is the high-poly mesh's interpolated shading normal under the texel
    centre (an independent numpy interpolation), in every variant, with no misses."""
    n, res = 6, 8
    mesh = bake.displaced_grid(FIELD.scaled(3.0), n)
    baked = bake.bake_raycast(mesh, res)
    x, y = bake.texel_centres(res)
    expected = _interpolated_normals(mesh, n, x[..., 0, 0], y[..., 0, 0])
    assert baked.misses == 0
    assert angles_deg(baked.normals, expected).max() <= TOL.bake_interp_deg


def test_raycast_bake_converges_to_the_analytic_normals_at_second_order(llvm):
    """Ray casting against finer grids converges to the analytic gradient normals (and hit
    heights to h) at second order in the cell size, also where texel centres fall on grid
    vertices (R = 48 on 160 cells: those rays are cast again aside, none is lost); k x k
    supersampled bakes converge to the supersampled analytic map."""
    res = 48
    analytic = bake.bake_analytic(FIELD, res)
    x, y = bake.texel_centres(res)
    height = FIELD.height(x, y)[..., 0, 0]
    err_n, err_h = [], []
    for n in (160, 320):
        baked = bake.bake_raycast(bake.displaced_grid(FIELD, n), res)
        assert baked.misses == 0 and np.isfinite(baked.heights).all()
        err_n.append(angles_deg(baked.normals, analytic).max())
        err_h.append(np.abs(baked.heights - height).max())
    assert err_n[1] < TOL.bake_max_deg_320
    for e in (err_n, err_h):
        assert TOL.second_order[0] <= e[0] / e[1] <= TOL.second_order[1]
    coarse = bake.bake_raycast(bake.displaced_grid(FIELD, 320), 16, samples_per_axis=3)
    assert angles_deg(coarse.normals, bake.bake_analytic(FIELD, 16, 3)).max() < err_n[1]


def test_raycast_bake_reports_rays_that_miss(llvm):
    """Rays outside the high-poly mesh are counted as misses, their texels get (0, 0, 1) and
    height nan (never a made-up value)."""
    small = bake.displaced_grid(FIELD, 4)
    half = type(small)(small.positions * [0.5, 0.5, 1], small.faces, small.uvs, small.normals)
    baked = bake.bake_raycast(half, 8)
    x, y = bake.texel_centres(8)
    outside = (np.abs(x[..., 0, 0]) > 0.5) | (np.abs(y[..., 0, 0]) > 0.5)
    assert baked.misses == outside.sum()
    np.testing.assert_array_equal(baked.normals[outside], np.tile([0, 0, 1], (outside.sum(), 1)))
    assert np.isnan(baked.heights[outside]).all() and np.isfinite(baked.heights[~outside]).all()


@pytest.mark.parametrize("kwargs, message", [
    (dict(resolution=0), "resolution must be an integer >= 1"),
    (dict(resolution=4, samples_per_axis=0), "samples_per_axis must be an integer >= 1"),
    (dict(resolution=4, margin=0.0), "margin must be > 0"),
])
def test_raycast_bake_rejects_bad_arguments(llvm, kwargs, message):
    """Bad arguments raise ValueError naming them."""
    with pytest.raises(ValueError, match=message):
        bake.bake_raycast(bake.displaced_grid(FIELD, 2), **kwargs)


# ---------------------------------------------------------------------------------------
# The comparison
# ---------------------------------------------------------------------------------------
def _render(mesh, view, normal_map=None):
    import mitsuba as mi

    scene = bake.comparison_scene(mesh, view, normal_map=normal_map, width=48, height=48)
    return np.asarray(mi.render(mi.load_dict(noise_free(scene))))


def _rel(a, ref) -> float:
    return float(np.sqrt(np.mean((a - ref) ** 2) / np.mean(ref ** 2)))


def test_normal_map_stands_in_for_geometry_only_in_the_fair_view(llvm):
    """Same camera and light for all (noise-free renders): in the fair view the quad with the
    baked map is as close to the high-poly reference as the reference's own normals on flat
    geometry (the floor any map can reach) and far closer than the bare quad; in the grazing
    view (silhouette, shadows) it stays far from the reference."""
    reference = bake.displaced_grid(FIELD, 256)
    z0 = float(reference.positions[:, 2].mean())
    flat = type(reference)(np.c_[reference.positions[:, :2],
                                 np.full(reference.vertex_count, z0)],
                           reference.faces, reference.uvs, reference.normals)
    image = encoding.quantize(encoding.encode_normals(bake.bake_raycast(reference, 128).normals),
                              8)
    quad = bake.quad_mesh(z0)
    err = {}
    for name, view in bake.VIEWS.items():
        ref = _render(reference, view)
        err[name] = {"map": _rel(_render(quad, view, image), ref),
                     "floor": _rel(_render(flat, view), ref),
                     "bare": _rel(_render(quad, view), ref)}
    fair, grazing = err["fair"], err["grazing"]
    assert fair["map"] <= TOL.bake_floor_ratio * fair["floor"]
    assert fair["map"] <= TOL.bake_fair_gain * fair["bare"]
    assert grazing["map"] >= TOL.bake_grazing_loss * grazing["bare"]


def test_comparison_scene_rejects_a_float_map(llvm):
    """The normal map must be 8-bit (as an 8-bit PNG is held); a float image is refused."""
    with pytest.raises(ValueError, match="uint8 image"):
        bake.comparison_scene(bake.quad_mesh(), bake.VIEWS["fair"],
                              normal_map=np.zeros((4, 4, 3), np.float32))
