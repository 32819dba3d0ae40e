"""The analytic reference (mi_normalmap.reference) reproduces what Mitsuba 3.9.1 computes.

Piece by piece against Mitsuba itself (camera rays, the rectangle's hit and frame, bitmap
lookups, the normalmap BSDF around ``diffuse`` and our ``blinnphong``), then whole images
rendered with the ``direct`` integrator: they agree within Monte Carlo noise, and that noise
falls like ``1 / sqrt(spp)`` (no bias left to find).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from tests.support import TOL
from mi_normalmap import images
from mi_normalmap import reference as R

# ---------------------------------------------------------------------------------------
# Synthetic inputs (self-contained: no texture files needed)
# ---------------------------------------------------------------------------------------
RNG_SEED = 20240611
#: Reference supersampling (k x k per pixel) of the image tests; see
#: test_reference_integration_error_is_negligible for why it is enough.
REF_K = 16


def bumpy_normal_map(size: int = 64, tilt: float = 0.25) -> np.ndarray:
    """(size, size, 3) raw normal map in [0, 1] of a smooth periodic height field.

    Tangent-space ``+y`` is ``+v`` (image down), as the built-in normalmap reads it on a
    rectangle; ``tilt`` scales the slopes (the largest is about ``1.4 * tilt``).
    """
    v, u = (np.mgrid[0:size, 0:size] + 0.5) / size * 2 * np.pi
    dh_du = tilt * (np.cos(3 * u) * np.sin(2 * v) + 0.4 * np.cos(5 * u + 1.0))
    dh_dv = tilt * (np.sin(3 * u) * np.cos(2 * v) + 0.3 * np.sin(4 * v + 2.0))
    n = np.stack([-dh_du, -dh_dv, np.ones_like(u)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n * 0.5 + 0.5


def colour_texture(size: int = 32) -> np.ndarray:
    """(size, size, 3) smooth linear colours in [0.1, 0.8]."""
    v, u = (np.mgrid[0:size, 0:size] + 0.5) / size
    return np.stack([0.2 + 0.5 * u, 0.45 + 0.3 * np.sin(6 * v), 0.1 + 0.2 * u * v], axis=-1)


def normal_texels(rng: np.random.Generator, shape: tuple[int, ...], wild: float = 0.25):
    """Raw normal-map texels (shape + (3,)) in [0, 1]: mostly plausible normals (tilted by up to
    about 50 degrees), a fraction ``wild`` uniform in the RGB cube (many below the horizon)."""
    n = np.concatenate([rng.normal(scale=0.5, size=shape + (2,)), np.ones(shape + (1,))], -1)
    plausible = unit(n) * 0.5 + 0.5
    return np.where(rng.random(shape + (1,)) < wild, rng.random(shape + (3,)), plausible)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_quad_transform(rng: np.random.Generator) -> np.ndarray:
    """Rotation x non-uniform scale + translation: what ``rectangle`` accepts (no shear)."""
    m = np.eye(4)
    m[:3, :3] = random_rotation(rng) @ np.diag(rng.uniform(0.5, 2.0, size=3))
    m[:3, 3] = rng.normal(size=3)
    return m


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def mostly_upper(rng: np.random.Generator, n: int, below: float = 0.1) -> np.ndarray:
    """(n, 3) uniform unit directions, a fraction ``below`` under the local horizon."""
    w = unit(rng.normal(size=(n, 3)))
    w[:, 2] = np.abs(w[:, 2]) * np.where(rng.random(n) < below, -1.0, 1.0)
    return w


def close(a, b, rtol: float) -> np.ndarray:
    """Elementwise ``|a - b| <= rtol * (|b| + max|b|)``: relative, floored by the scale of ``b``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.abs(a - b) <= rtol * (np.abs(b) + np.max(np.abs(b)))


def as_np(x, n: int | None = None) -> np.ndarray:
    """A Dr.Jit (SoA) value as a numpy array with the batch first: (N, C) or (N,).

    A value of width 1 (a literal Dr.Jit did not widen) is broadcast to ``n`` rows if given.
    """
    a = np.array(x, dtype=np.float64)
    a = a.T if a.ndim == 2 else a
    if n is not None and a.shape[0] == 1:
        a = np.broadcast_to(a, (n,) + a.shape[1:])
    return a


# ---------------------------------------------------------------------------------------
# Pure numpy properties (no Mitsuba)
# ---------------------------------------------------------------------------------------
def test_quad_frame_is_orthonormal_and_follows_dp_du():
    """The TBN of any rotated, scaled quad is a rotation whose s lies along dp_du and n along
    the transformed normal."""
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        m = random_quad_transform(rng)
        tbn = R.quad_frame(m)
        np.testing.assert_allclose(tbn.T @ tbn, np.eye(3), atol=TOL.ref_f64)
        assert np.linalg.det(tbn) == pytest.approx(1.0)
        assert np.dot(tbn[:, 0], unit(m[:3, 0])) == pytest.approx(1.0)
        normal = np.cross(m[:3, 0], m[:3, 1])
        assert np.dot(tbn[:, 2], unit(normal)) == pytest.approx(1.0)


@pytest.mark.parametrize("flip", [True, False])
@pytest.mark.parametrize("shadowing", [True, False])
def test_formulations_agree_on_random_configurations(flip, shadowing):
    """TBN (normal to world space) and TBN^T (directions to tangent space) give the same BSDF
    value, with and without the flip and the shadowing term, for random frames, texels
    (including ones below the horizon, which the flip handles) and direction pairs."""
    rng = np.random.default_rng(RNG_SEED + 1)
    n = 20000
    texels = normal_texels(rng, (n,))
    nm = R.NormalMap(R.ImageTexture(texels[:, None, :], filter_type="nearest"), flip, shadowing)
    uv = np.stack([np.full(n, 0.5), (np.arange(n) + 0.5) / n], axis=-1)
    tbn = random_rotation(rng)
    wi = mostly_upper(rng, n) @ tbn.T
    wo = mostly_upper(rng, n) @ tbn.T
    for material in (R.BlinnPhong(R.ImageTexture(rng.random((7, 5, 3))), 0.3, 24.0),
                     R.Lambertian([0.2, 0.5, 0.9])):
        world = R.bsdf_eval(material, nm, tbn, uv, wi, wo, "world")
        tangent = R.bsdf_eval(material, nm, tbn, uv, wi, wo, "tangent")
        assert np.count_nonzero(world.any(axis=-1)) > n // 3  # many pairs are lit
        ok = close(world, tangent, TOL.ref_formulations)
        assert ok.all(), f"{np.count_nonzero(~ok)} values differ, e.g. {world[~ok][:3]} vs " \
                         f"{tangent[~ok][:3]}"


def bumpy_scene(orientation: str = "facing", light: int = 0, camera: str = "perspective",
                material: str = "blinnphong", size=(64, 64), **normal_map) -> R.QuadScene:
    """The image-level test scenes: a normal-mapped quad facing the camera or lying on the
    ground (normal +y, seen at about 20 degrees elevation), one of two point lights."""
    width, height = size
    if orientation == "facing":
        quad = np.eye(4)
        origin, target = [0.15, 0.1, 2.3], [0.0, 0.0, 0.0]
    elif orientation == "ground":
        quad = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
        origin, target = [0.1, 0.7, 1.9], [0.0, 0.0, 0.25]
    else:
        raise ValueError(orientation)
    to_world = R.look_at(origin, target, [0.0, 1.0, 0.0])
    if camera == "perspective":
        cam = R.PerspectiveCamera(to_world, width, height, fov=50.0)
    else:
        cam = R.OrthographicCamera(to_world @ np.diag([0.8, 0.8, 1.0, 1.0]), width, height)
    # Two lights, placed relative to the quad (its local frame: z = normal): steep and
    # near-frontal, or low (about 30 degrees elevation) from one side.
    local = [([0.5, 0.6, 1.6], 5.0), ([-1.3, -0.4, 0.9], [3.0, 4.0, 5.0])][light]
    lamp = R.PointLight((quad @ np.r_[local[0], 1.0])[:3], local[1])
    if material == "blinnphong":
        mat = R.BlinnPhong(R.ImageTexture(colour_texture()), ks=0.15, exponent=24.0)
    else:
        mat = R.Lambertian(R.ImageTexture(colour_texture()))
    nm = R.NormalMap(R.ImageTexture(bumpy_normal_map()), **normal_map)
    return R.QuadScene(quad, cam, lamp, mat, nm)


def test_formulations_agree_over_an_image():
    """Rendering with formulation 1 and formulation 2 gives the same image."""
    scene = bumpy_scene("ground", 1, size=(40, 24))
    world = R.render(scene, 4, formulation="world")
    tangent = R.render(scene, 4, formulation="tangent")
    assert np.count_nonzero(world) > world.size // 3
    assert close(tangent, world, TOL.ref_formulations).all()


def test_pixel_coverage_means_every_sample_hits():
    """A pixel marked covered sees the quad at every point of its area (checked on a dense grid
    including its border), and the quad's silhouette leaves some pixels uncovered."""
    scene = bumpy_scene("ground", size=(32, 24))
    covered = R.pixel_coverage(scene)
    assert 0.2 < covered.mean() < 0.9
    k = 9
    t = np.linspace(0.0, 1.0, k)
    w, h = scene.camera.width, scene.camera.height
    x = (np.arange(w)[:, None] + t) / w  # (W, k)
    y = (np.arange(h)[:, None] + t) / h  # (H, k)
    pos = np.stack(np.broadcast_arrays(x[None, None], y[:, :, None, None]), axis=-1)
    o, d, maxt = scene.camera.sample_rays(pos)
    all_hit = R.intersect_quad(scene.to_world, o, d, maxt).valid.all(axis=(1, 3))
    assert np.all(all_hit[covered])


def test_reference_integration_error_is_negligible():
    """The stratified reference at the tests' k is converged: doubling k moves it by far less
    than the Monte Carlo tolerance (midpoint rule, error ~ k^-2), even at a grazing view."""
    from mi_normalmap.images import compare

    scene = bumpy_scene("ground", 1, size=(32, 32))
    covered = R.pixel_coverage(scene)
    a = R.render(scene, REF_K)
    b = R.render(scene, 2 * REF_K)
    assert compare(a, b, mask=covered).rel_rmse < 0.1 * TOL.ref_image_rel_rmse


def test_scene_description_rejects_bad_values():
    """Malformed descriptions fail early, naming the parameter and what is accepted."""
    cam = R.PerspectiveCamera(np.eye(4), 8, 8, fov=40.0)
    with pytest.raises(ValueError, match=r"fov=200.*\(0, 180\)"):
        R.PerspectiveCamera(np.eye(4), 8, 8, fov=200.0)
    with pytest.raises(ValueError, match=r"width must be an integer >= 1; got 0"):
        R.OrthographicCamera(np.eye(4), 0, 8)
    with pytest.raises(ValueError, match=r"to_world must have shape \(4, 4\)"):
        R.QuadScene(np.eye(3), cam, R.PointLight([0, 0, 1]), R.Lambertian())
    with pytest.raises(ValueError, match=r"to_world is singular"):
        R.QuadScene(np.diag([1.0, 0.0, 1.0, 1.0]), cam, R.PointLight([0, 0, 1]), R.Lambertian())
    with pytest.raises(ValueError, match=r"kd=\[1.5, 1.5, 1.5\] is out of range.*\[0, 1\]"):
        R.BlinnPhong(kd=1.5)
    with pytest.raises(ValueError, match=r"exponent=-1.*>= 0"):
        R.BlinnPhong(exponent=-1.0)
    with pytest.raises(ValueError, match=r"wrap_mode must be one of \('repeat', 'mirror', 'clamp'\); got 'tile'"):
        R.ImageTexture(np.zeros((2, 2, 3)), wrap_mode="tile")
    with pytest.raises(ValueError, match=r"data must have shape \(H, W, C\)"):
        R.ImageTexture(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"texture must have 3 channels, got 1"):
        R.NormalMap(R.ImageTexture(np.zeros((2, 2, 1))))
    with pytest.raises(TypeError, match=r"material must be one of BlinnPhong, Lambertian"):
        R.QuadScene(np.eye(4), cam, R.PointLight([0, 0, 1]), "diffuse")
    with pytest.raises(ValueError, match=r"formulation must be one of \('world', 'tangent'\); got 'object'"):
        R.render(R.QuadScene(np.eye(4), cam, R.PointLight([0, 0, 1]), R.Lambertian()),
                 formulation="object")
    with pytest.raises(ValueError, match=r"up=\[0.0, 0.0, 1.0\] is parallel"):
        R.look_at([0, 0, 0], [0, 0, 1], [0, 0, 1])


def test_load_texture_decodes_like_mitsuba_and_refuses_16_bit(tmp_path, scalar):
    """8-bit files: code/255 raw, sRGB-decoded otherwise; a 16-bit colour PNG (which Pillow
    would truncate to 8 bits) and a missing file raise."""
    import mitsuba as mi
    from PIL import Image

    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    Image.fromarray(np.stack([codes, codes.T, codes[::-1]], axis=-1)).save(tmp_path / "t.png")
    raw = R.load_texture(tmp_path / "t.png", raw=True)
    srgb = R.load_texture(tmp_path / "t.png", raw=False)
    np.testing.assert_array_equal(raw.data[..., 0], codes / 255.0)
    np.testing.assert_array_equal(srgb.data, images.srgb_decode(raw.data))
    assert srgb.data[0, 0, 0] == 0.0 and srgb.data[-1, -1, 0] == 1.0
    assert srgb.data[8, 0, 0] == pytest.approx(((128 / 255 + 0.055) / 1.055) ** 2.4)
    assert (srgb.filename, srgb.raw) == (str(tmp_path / "t.png"), False)

    wide = np.full((4, 4, 3), 40000, dtype=np.uint16)
    mi.Bitmap(wide, mi.Bitmap.PixelFormat.RGB).write(str(tmp_path / "t16.png"))
    with pytest.raises(ValueError, match=r"t16.png.*RGB;16B.*accepted: 8-bit RGB"):
        R.load_texture(tmp_path / "t16.png", raw=True)
    with pytest.raises(FileNotFoundError, match=r"path=.*nope.png"):
        R.load_texture(tmp_path / "nope.png", raw=True)


# ---------------------------------------------------------------------------------------
# Against Mitsuba, piece by piece (one vectorised call each)
# ---------------------------------------------------------------------------------------
def test_look_at_matches_mitsuba(scalar):
    """look_at builds the same matrix as Mitsuba's Transform4f.look_at."""
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(20):
        origin, target, up = rng.normal(size=(3, 3)) * 3
        ours = R.look_at(origin, target, up)
        theirs = np.array(mi.ScalarTransform4f().look_at(origin, target, up).matrix)
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=TOL.ref_geometry)


@pytest.mark.parametrize("kind", ["perspective", "orthographic"])
def test_camera_rays_match_sensor_sample_ray(llvm, kind):
    """The reference's camera rays are Sensor.sample_ray's: origin on the near plane,
    direction, and segment length, at random film positions of a non-square film."""
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 3)
    to_world = R.look_at([0.4, 1.3, 2.5], [0.1, -0.2, 0.3], [0.2, 1.0, 0.1])
    if kind == "perspective":
        camera = R.PerspectiveCamera(to_world, 96, 64, fov=55.0)
        extra = {"fov": 55.0, "fov_axis": "x"}
    else:
        camera = R.OrthographicCamera(to_world @ np.diag([1.7, 1.7, 1.0, 1.0]), 96, 64)
        extra = {}
    sensor = mi.load_dict({"type": kind, "to_world": mi.ScalarTransform4f(camera.to_world),
                           "film": {"type": "hdrfilm", "width": 96, "height": 64}, **extra})
    pos = rng.random((5000, 2))
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(pos[:, 0], pos[:, 1]), mi.Point2f(0.5, 0.5))
    o, d, maxt = camera.sample_rays(pos)
    np.testing.assert_allclose(as_np(ray.o), o, rtol=0, atol=TOL.ref_geometry)
    np.testing.assert_allclose(as_np(ray.d, len(pos)), d, rtol=0, atol=TOL.ref_geometry)
    np.testing.assert_allclose(as_np(ray.maxt, len(pos)), maxt, rtol=TOL.ref_geometry)


def test_quad_hit_and_frame_match_rectangle(llvm):
    """Ray-quad hits (validity, distance, point, uv) and the shading frame equal those of
    Mitsuba's rectangle for random rotated, scaled, translated quads seen from both sides."""
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 4)
    n = 4000
    for _ in range(4):
        m = random_quad_transform(rng)
        scene = mi.load_dict({"type": "scene",
                              "quad": {"type": "rectangle", "to_world": mi.ScalarTransform4f(m)}})
        local = rng.uniform(-1.3, 1.3, size=(n, 2))
        target = np.c_[local, np.zeros(n), np.ones(n)] @ m.T
        normal = R.quad_frame(m)[:, 2]
        away = unit(rng.normal(size=(n, 3)))
        # Keep away from grazing rays, whose float32 hit distance is ill-conditioned (~1/cos).
        away = np.where(np.abs(away @ normal)[:, None] < 0.2, unit(away + normal), away)
        o = target[:, :3] + away * 4.0
        d = unit(target[:, :3] - o)
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T)))
        hit = R.intersect_quad(m, o, d, np.inf)
        clear = np.all(np.abs(np.abs(local) - 1.0) > 1e-4, axis=1)  # not on an edge
        np.testing.assert_array_equal(as_np(si.is_valid())[clear].astype(bool), hit.valid[clear])
        assert 0.3 < hit.valid.mean() < 0.9
        v = hit.valid
        scale = np.max(np.abs(o))
        np.testing.assert_allclose(as_np(si.t)[v], hit.t[v], rtol=TOL.ref_geometry)
        np.testing.assert_allclose(as_np(si.p)[v], hit.p[v], rtol=0,
                                   atol=TOL.ref_geometry * scale)
        np.testing.assert_allclose(as_np(si.uv)[v], hit.uv[v], rtol=0, atol=TOL.ref_geometry)
        tbn = R.quad_frame(m)
        for axis, name in enumerate(("s", "t", "n")):
            theirs = as_np(getattr(si.sh_frame, name))[v]
            np.testing.assert_allclose(theirs, np.broadcast_to(tbn[:, axis], theirs.shape),
                                       rtol=0, atol=TOL.ref_geometry)


def mitsuba_bitmap(mi, texture: R.ImageTexture) -> dict:
    """A bitmap dict holding exactly the texture's data (float32), used raw."""
    return {"type": "bitmap", "raw": True, "filter_type": texture.filter_type,
            "wrap_mode": texture.wrap_mode,
            "bitmap": mi.Bitmap(texture.data.astype(np.float32))}


def f32_texture(data, **kwargs) -> R.ImageTexture:
    """A texture whose values are float32 numbers (so Mitsuba holds them exactly)."""
    return R.ImageTexture(np.asarray(data, dtype=np.float32).astype(np.float64), **kwargs)


@pytest.mark.parametrize("wrap_mode", R.WRAP_MODES)
@pytest.mark.parametrize("filter_type", R.FILTER_TYPES)
def test_texture_lookup_matches_bitmap(llvm, filter_type, wrap_mode):
    """ImageTexture.eval equals Mitsuba's bitmap at random uv, inside and outside [0, 1]^2
    (v = 0 is the top row; texel centres at half-integers; the wrap mode's tiling)."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 5)
    texture = f32_texture(rng.random((5, 7, 3)), filter_type=filter_type, wrap_mode=wrap_mode)
    bitmap = mi.load_dict(mitsuba_bitmap(mi, texture))
    uv = rng.uniform(-1.5, 2.5, size=(5000, 2))
    si = dr.zeros(mi.SurfaceInteraction3f, len(uv))
    si.uv = mi.Point2f(uv[:, 0], uv[:, 1])
    theirs = as_np(bitmap.eval(si))
    np.testing.assert_allclose(theirs, texture.eval(uv), rtol=0, atol=TOL.ref_texture)
    # Orientation, spelled out: the top-left texel is data[0, 0].
    corner = np.array([[0.5 / 7, 0.5 / 5]])
    np.testing.assert_allclose(texture.eval(corner)[0], texture.data[0, 0], atol=TOL.ref_f64)


def test_srgb_file_lookup_matches_bitmap(llvm, tmp_path):
    """An 8-bit sRGB PNG read with raw=false: the reference decodes per texel before
    filtering, exactly as Mitsuba's bitmap does."""
    import drjit as dr
    import mitsuba as mi
    from PIL import Image

    rng = np.random.default_rng(RNG_SEED + 6)
    Image.fromarray(rng.integers(0, 256, size=(9, 11, 3), dtype=np.uint8)).save(tmp_path / "c.png")
    texture = R.load_texture(tmp_path / "c.png", raw=False)
    bitmap = mi.load_dict({"type": "bitmap", "filename": str(tmp_path / "c.png"), "raw": False})
    uv = rng.random((5000, 2))
    si = dr.zeros(mi.SurfaceInteraction3f, len(uv))
    si.uv = mi.Point2f(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(as_np(bitmap.eval(si)), texture.eval(uv), rtol=0,
                               atol=TOL.ref_texture)


@pytest.mark.parametrize("flip,shadowing", [(True, True), (False, True), (True, False)],
                         ids=["defaults", "no-flip", "no-shadowing"])
@pytest.mark.parametrize("material", ["diffuse", "blinnphong"])
def test_normalmap_bsdf_matches_mitsuba(llvm, material, flip, shadowing):
    """Mitsuba's normalmap around diffuse / our blinnphong: eval equals the reference (both
    formulations) at 10,000 random direction pairs, texels and uv, for a random shading frame;
    the texture includes normals below the horizon, so the flip and the masks are exercised."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 7)
    n = 10000
    nm_texture = f32_texture(normal_texels(rng, (16, 16)))
    kd_texture = f32_texture(colour_texture(8))
    nm = R.NormalMap(nm_texture, flip_invalid_normals=flip, use_shadowing_function=shadowing)
    if material == "diffuse":
        ours = R.Lambertian(kd_texture)
        nested = {"type": "diffuse", "reflectance": mitsuba_bitmap(mi, kd_texture)}
    else:
        ours = R.BlinnPhong(kd_texture, ks=0.25, exponent=20.0)
        nested = {"type": "blinnphong", "diffuse_reflectance": mitsuba_bitmap(mi, kd_texture),
                  "specular_reflectance": 0.25, "exponent": 20.0}
    bsdf = mi.load_dict({"type": "normalmap", "normalmap": mitsuba_bitmap(mi, nm_texture),
                         "flip_invalid_normals": flip, "use_shadowing_function": shadowing,
                         "bsdf": nested})
    tbn = random_rotation(rng)
    uv = rng.random((n, 2))
    wi_local, wo_local = mostly_upper(rng, n), mostly_upper(rng, n)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(*(mi.Vector3f(*np.tile(tbn[:, k], (n, 1)).T) for k in range(3)))
    si.n = si.sh_frame.n
    si.uv = mi.Point2f(uv[:, 0], uv[:, 1])
    si.wi = mi.Vector3f(*wi_local.T)
    theirs = as_np(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wo_local.T)))
    assert np.count_nonzero(theirs.any(axis=1)) > n // 3
    for formulation in R.FORMULATIONS:
        ref = R.bsdf_eval(ours, nm, tbn, uv, wi_local @ tbn.T, wo_local @ tbn.T, formulation)
        ok = close(theirs, ref, TOL.ref_pointwise).all(axis=1)
        assert ok.all(), (f"{formulation}: {np.count_nonzero(~ok)} of {n} differ, e.g. "
                          f"mitsuba {theirs[~ok][:2]} vs reference {ref[~ok][:2]}")


# ---------------------------------------------------------------------------------------
# Whole images: Mitsuba's direct integrator vs the reference
# ---------------------------------------------------------------------------------------
#: Image-test cases: quad orientation x light, plus Mitsuba's own diffuse BSDF and an
#: orthographic camera. (The normalmap options are held to Mitsuba pointwise above, and
#: passed through by mi_normalmap.scenes, see tests/scenes/test_brickwall.py.)
IMAGE_CASES = {
    "facing-light0": dict(orientation="facing", light=0),
    "facing-light1": dict(orientation="facing", light=1),
    "ground-light0": dict(orientation="ground", light=0),
    "ground-light1": dict(orientation="ground", light=1),
    "facing-light1-diffuse": dict(orientation="facing", light=1, material="diffuse"),
    "ground-light0-orthographic": dict(orientation="ground", light=0, camera="orthographic"),
}


@functools.lru_cache(maxsize=None)
def reference_image(case: str) -> tuple[np.ndarray, np.ndarray]:
    """(image, covered mask) of an image case, computed once per test session."""
    scene = bumpy_scene(**IMAGE_CASES[case])
    return R.render(scene, REF_K), R.pixel_coverage(scene)


def mitsuba_render(case: str, spp: int, seed: int = 0) -> np.ndarray:
    """Mitsuba's render of an image case (the scene dict of mi_normalmap.scenes)."""
    import mitsuba as mi

    from mi_normalmap.scenes.brickwall import scene_dict

    scene = mi.load_dict(scene_dict(bumpy_scene(**IMAGE_CASES[case]), spp=spp))
    return np.array(mi.render(scene, seed=seed), dtype=np.float64)


def rel_rmse(case: str, image: np.ndarray, artifacts_dir, tol: float | None = None) -> float:
    """Relative RMSE over covered pixels; with ``tol``, write error maps if it is exceeded."""
    from mi_normalmap import images
    from mi_normalmap.io import exr

    ref, covered = reference_image(case)
    assert covered.mean() > 0.4
    err = images.compare(image, ref, mask=covered).rel_rmse
    if tol is not None and not err <= tol:
        stem = artifacts_dir / f"reference-{case}"
        exr.write_exr(f"{stem}-mitsuba.exr", image.astype(np.float32))
        exr.write_exr(f"{stem}-reference.exr", ref.astype(np.float32))
        images.write_error_map(f"{stem}-error", np.where(covered[..., None], image, 0),
                            np.where(covered[..., None], ref, 0))
    return err


@pytest.mark.parametrize("case", list(IMAGE_CASES))
def test_direct_render_matches_reference(llvm, case, artifacts_dir):
    """A normal-mapped quad rendered by Mitsuba (direct integrator, 256 spp, box filter) agrees
    with the reference over fully covered pixels: camera, hit, uv, bitmap, normalmap, BSDF,
    falloff and pixel integration all line up (a half-pixel shift or a flipped v alone would
    exceed the tolerance many times over)."""
    err = rel_rmse(case, mitsuba_render(case, 256), artifacts_dir, TOL.ref_image_rel_rmse)
    assert err <= TOL.ref_image_rel_rmse, f"{case}: rel RMSE {err:.3g}; maps in {artifacts_dir}"


def test_error_falls_like_inverse_sqrt_spp(llvm, artifacts_dir):
    """The difference to the reference is unbiased Monte Carlo noise: it halves for each 4x
    samples per pixel (16 -> 64 -> 256), at the grazing view where errors are largest."""
    case = "ground-light1"
    errors = [rel_rmse(case, mitsuba_render(case, spp, seed=7), artifacts_dir)
              for spp in (16, 64, 256)]
    ratios = [a / b for a, b in zip(errors, errors[1:])]
    low, high = TOL.ref_spp_trend
    assert all(low <= r <= high for r in ratios), f"errors {errors}, ratios {ratios}"


@pytest.mark.parametrize("wrong", ["v-flipped", "no-normal-map"])
def test_image_comparison_detects_normal_map_errors(wrong, artifacts_dir):
    """The image comparison fails the right way: a reference with the normal map read upside
    down (v -> 1 - v, the OpenGL/DirectX confusion) or left out is far outside the tolerance,
    so the matching renders above prove Mitsuba read the map as the reference does."""
    import dataclasses

    case = "facing-light1"
    scene = bumpy_scene(**IMAGE_CASES[case])
    if wrong == "v-flipped":
        flipped = R.ImageTexture(scene.normal_map.texture.data[::-1])
        scene = dataclasses.replace(scene, normal_map=R.NormalMap(flipped))
    else:
        scene = dataclasses.replace(scene, normal_map=None)
    assert rel_rmse(case, R.render(scene, 4), artifacts_dir) > 5 * TOL.ref_image_rel_rmse


def test_degenerate_texels_match_mitsuba(llvm):
    """Texels the normalmap plugin does not guard against behave as in Mitsuba: a grey texel
    (zero normal) is black; a normal along +-s leaves s', t' undefined, so only what a
    diffuse BSDF reads (cos_theta) survives, with the flip and shadowing still applied."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(RNG_SEED + 8)
    n = 4000
    texels = R.ImageTexture(np.array([[[0.5, 0.5, 0.5], [1.0, 0.5, 0.5]]]), filter_type="nearest")
    nm = R.NormalMap(texels)
    ours = R.Lambertian(0.8)
    bsdf = mi.load_dict({"type": "normalmap", "normalmap": mitsuba_bitmap(mi, texels),
                         "bsdf": {"type": "diffuse", "reflectance": 0.8}})
    uv = np.stack([np.where(np.arange(n) < n // 2, 0.25, 0.75), np.full(n, 0.5)], axis=-1)
    wi, wo = mostly_upper(rng, n, 0.0), mostly_upper(rng, n, 0.0)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.uv = mi.Point2f(uv[:, 0], uv[:, 1])
    si.wi = mi.Vector3f(*wi.T)
    theirs = as_np(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wo.T)))
    ref = R.bsdf_eval(ours, nm, np.eye(3), uv, wi, wo)
    assert not np.any(ref[: n // 2]) and not np.any(theirs[: n // 2])
    assert np.count_nonzero(ref[n // 2:, 0]) > n // 8
    assert close(theirs, ref, TOL.ref_pointwise).all()
