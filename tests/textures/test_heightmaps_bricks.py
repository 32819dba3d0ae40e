"""Height fields and procedural textures (mi_normalmap.textures): height -> normal by central
differences with its documented orientation, the brick wall, PNG writing and the demo set."""
from __future__ import annotations

import os

import numpy as np
import pytest

from tests.support import TOL
from mi_normalmap.textures import encoding as enc
from mi_normalmap import cli, images
from mi_normalmap import textures as maps

from tests.support import REPO
TEXTURES = REPO / "scenes" / "textures"
BOUND8 = enc.quantization_error_bound(8)


def _ramp(a: float, b: float, shape=(9, 11)) -> np.ndarray:
    """h[r, c] = a * c + b * r (row r counted from the top)."""
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    return a * c + b * r


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _read_png(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im)


# ---------------------------------------------------------------------------------------
# height_to_normal
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", enc.CONVENTIONS)
@pytest.mark.parametrize("a, b", [(0.3, 0.0), (0.0, -0.2), (0.5, 0.7), (-1.5, 2.0)])
@pytest.mark.parametrize("strength, texel_size", [(1.0, 1.0), (2.5, 1.0), (1.0, 0.25)])
def test_linear_ramp_gives_the_exact_normal(convention, a, b, strength, texel_size):
    """For h = a * column + b * row, every interior texel gets exactly
    normalize(-s a / t, +-s b / t, 1): slope along +x = image right, and +y = image up
    ("opengl", so dh/dy = -b / t) or image down ("directx")."""
    n = maps.height_to_normal(_ramp(a, b), strength=strength, convention=convention,
                              texel_size=texel_size)
    s, t = strength, texel_size
    ny = s * b / t if convention == "opengl" else -s * b / t
    expected = _unit([-s * a / t, ny, 1.0])
    np.testing.assert_allclose(n[1:-1, 1:-1], np.broadcast_to(expected, n[1:-1, 1:-1].shape),
                               atol=TOL.f32)


@pytest.mark.parametrize("convention, sign_g", [("opengl", -1), ("directx", +1)])
def test_slope_towards_top_row_tilts_normal_to_bottom(convention, sign_g):
    """A height rising towards the top row leans the normal towards the bottom: negative y
    in the OpenGL frame, positive y in the DirectX frame (y is what the map stores as green);
    a height rising to the right leans it left (negative x) in both."""
    up = maps.height_to_normal(_ramp(0.0, -0.4), convention=convention, wrap="clamp")
    right = maps.height_to_normal(_ramp(0.4, 0.0), convention=convention, wrap="clamp")
    assert np.all(np.sign(up[..., 1]) == sign_g)
    assert np.all(right[..., 0] < 0)


def test_convention_only_flips_y_and_matches_encoding():
    """The "directx" result is the "opengl" one with y negated, and storing it without a flip
    gives the DirectX map that encode_normals writes from the OpenGL-frame normals."""
    h = np.random.default_rng(1).random((16, 20))
    gl = maps.height_to_normal(h, convention="opengl")
    dx = maps.height_to_normal(h, convention="directx")
    np.testing.assert_array_equal(dx, gl * np.array([1, -1, 1], np.float32))
    for convention, n in (("opengl", gl), ("directx", dx)):
        np.testing.assert_allclose(enc.encode_normals(gl, convention), n * 0.5 + 0.5,
                                   atol=TOL.f32)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("wrap", maps.WRAP_MODES)
def test_border_texels_follow_the_wrap_mode(axis, wrap):
    """On a ramp h = k (k = column or row index, n texels), "clamp" repeats the border texel
    (border slope 1/2) and "repeat" wraps around (border slope (2 - n) / 2)."""
    shape = (7, 9)
    h = _ramp(1.0, 0.0, shape) if axis == 1 else _ramp(0.0, 1.0, shape)
    n = maps.height_to_normal(h, wrap=wrap).astype(np.float64)
    length = shape[axis]
    border_slope = 0.5 if wrap == "clamp" else (2 - length) / 2
    # slope along the image axis: d/dx = -n_x / n_z; rows count downwards while +y is up.
    slope = -n[..., 0] / n[..., 2] if axis == 1 else n[..., 1] / n[..., 2]
    slope = np.moveaxis(slope, axis, 0)
    np.testing.assert_allclose(slope[[0, -1]], border_slope, atol=TOL.f32 * length)
    np.testing.assert_allclose(slope[1:-1], 1.0, atol=TOL.f32)


def test_repeat_commutes_with_translation_and_clamp_does_not():
    """With "repeat" the image is periodic: shifting the height shifts the normals exactly
    (borders included). "clamp" breaks this at the borders (a negative control)."""
    h = np.random.default_rng(2).random((12, 15))
    shift = (5, -4)
    rolled = maps.height_to_normal(np.roll(h, shift, axis=(0, 1)), wrap="repeat")
    np.testing.assert_array_equal(rolled, np.roll(maps.height_to_normal(h), shift, axis=(0, 1)))
    clamped = maps.height_to_normal(np.roll(h, shift, axis=(0, 1)), wrap="clamp")
    assert not np.allclose(clamped, np.roll(maps.height_to_normal(h, wrap="clamp"), shift,
                                            axis=(0, 1)))


@pytest.mark.parametrize("s", [0.5, 3.0])
def test_strength_scales_height(s):
    """strength s equals scaling the height by s or the texel size by 1/s; the slopes
    -n_x/n_z, n_y/n_z scale linearly with s; negative s mirrors x and y."""
    h = np.random.default_rng(3).random((10, 10))
    n_s = maps.height_to_normal(h, strength=s).astype(np.float64)
    np.testing.assert_allclose(n_s, maps.height_to_normal(s * h), atol=TOL.f32)
    np.testing.assert_allclose(n_s, maps.height_to_normal(h, texel_size=1 / s), atol=TOL.f32)
    n_1 = maps.height_to_normal(h).astype(np.float64)
    np.testing.assert_allclose(n_s[..., :2] / n_s[..., 2:], s * n_1[..., :2] / n_1[..., 2:],
                               rtol=10 * TOL.f32, atol=TOL.f32)
    mirrored = maps.height_to_normal(h, strength=-s)
    np.testing.assert_allclose(mirrored, n_s * [-1, -1, 1], atol=TOL.f32)


def test_zero_strength_is_flat():
    """strength 0 gives (0, 0, 1) everywhere, whatever the height."""
    n = maps.height_to_normal(np.random.default_rng(4).random((5, 6)) * 100, strength=0.0)
    np.testing.assert_array_equal(n, np.broadcast_to([0, 0, 1], n.shape))


@pytest.mark.parametrize("wrap", maps.WRAP_MODES)
@pytest.mark.parametrize("shape", [(3, 3), (8, 5), (33, 64)])
def test_normals_are_unit_and_face_outwards(wrap, shape):
    """Any finite height field gives (H, W, 3) float32 unit normals with z > 0."""
    h = np.random.default_rng(5).standard_normal(shape) * 10
    n = maps.height_to_normal(h, wrap=wrap)
    assert n.shape == shape + (3,) and n.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=TOL.f32)
    assert np.all(n[..., 2] > 0)


# ---------------------------------------------------------------------------------------
# Brick wall
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wall() -> maps.BrickMaps:
    return maps.brick_wall(128, seed=7)


def test_brick_wall_maps_are_well_formed(wall):
    """Shapes and dtypes as documented; height and diffuse in [0, 1]; normals unit and
    equal to height_to_normal of the height with the wall's relief (depth 4, repeat)."""
    assert wall.height.shape == (128, 128) and wall.height.dtype == np.float32
    assert wall.normal.shape == wall.diffuse.shape == (128, 128, 3)
    assert wall.normal.dtype == wall.diffuse.dtype == np.float32
    assert 0 <= wall.height.min() and wall.height.max() <= 1
    assert 0 <= wall.diffuse.min() and wall.diffuse.max() <= 1
    np.testing.assert_allclose(np.linalg.norm(wall.normal, axis=-1), 1.0, atol=TOL.f32)
    np.testing.assert_allclose(wall.normal, maps.height_to_normal(wall.height, strength=4.0),
                               atol=TOL.f32)
    np.testing.assert_array_equal(wall.normal_rgb("directx"),
                                  enc.encode_normals(wall.normal, "directx"))


def test_brick_wall_is_deterministic(wall):
    """The same seed gives identical maps; another seed gives different noise and colours
    but the same layout."""
    again = maps.brick_wall(128, seed=7)
    other = maps.brick_wall(128, seed=8)
    for name in ("height", "normal", "diffuse"):
        np.testing.assert_array_equal(getattr(again, name), getattr(wall, name))
        assert not np.array_equal(getattr(other, name), getattr(wall, name))
    flat = dict(noise=0.0)
    np.testing.assert_array_equal(maps.brick_wall(128, seed=7, **flat).height,
                                  maps.brick_wall(128, seed=8, **flat).height)


def _layout(size, brick=(64, 32), mortar=4.0, bevel=3.0):
    """Independent geometry of the running bond: (in_joint, on_face) masks.

    in_joint: texel centre within mortar/2 of a cell edge; on_face: at least
    mortar/2 + bevel from every cell edge. Course 0 (top) is not offset, course 1 is.
    """
    bw, bh = brick
    y, x = np.mgrid[0:size, 0:size] + 0.5
    xs = x + np.where((y // bh) % 2 == 1, bw / 2, 0)
    dx = np.minimum(xs % bw, bw - xs % bw)
    dy = np.minimum(y % bh, bh - y % bh)
    d = np.minimum(dx, dy)
    return d < mortar / 2, d >= mortar / 2 + bevel


def test_running_bond_with_sunken_mortar(wall):
    """Mortar joints (from the layout geometry, offset by half a brick every other course)
    lie at most `noise` high, brick faces at least 1 - noise: the mortar is sunken by the
    full relief."""
    joint, face = _layout(128)
    assert joint.any() and face.any()
    assert wall.height[joint].max() <= 0.12
    assert wall.height[face].min() >= 1 - 0.12
    assert np.all(wall.diffuse[joint].mean(-1) > 0)       # mortar has a colour too


@pytest.mark.parametrize("bevel", [0.0, 3.0])
def test_bevel_profile(bevel):
    """Without noise, across a vertical joint the height rises monotonically from 0 in the
    joint to 1 on the face, over `bevel` texels (a sharp step for bevel 0)."""
    w = maps.brick_wall(64, noise=0.0, bevel=bevel)
    row = w.height[16, :32].astype(np.float64)            # course 0: joint at x = 0
    assert np.all(np.diff(row) >= 0)
    assert row[0] == 0 and row[-1] == 1
    ramp = (row > 0) & (row < 1)
    assert ramp.sum() == (0 if bevel == 0 else round(bevel))


def test_each_brick_has_its_own_colour(wall):
    """Mean colours of brick faces vary across bricks much more than the grain within one."""
    joint, face = _layout(128)
    bw, bh = 64, 32
    y, x = np.mgrid[0:128, 0:128] + 0.5
    course = (y // bh).astype(int)
    column = ((x + np.where(course % 2 == 1, bw / 2, 0)) // bw).astype(int) % 2
    lum = wall.diffuse.mean(-1)
    means, spreads = [], []
    for c in range(4):
        for k in range(2):
            sel = face & (course == c) & (column == k)
            means.append(lum[sel].mean())
            spreads.append(lum[sel].std())
    assert np.std(means) > 2 * np.mean(spreads)


def _seam_jumps(img: np.ndarray, axis: int) -> tuple[float, float]:
    """(largest jump across the wrap seam, largest jump between interior neighbours)."""
    img = np.moveaxis(img.astype(np.float64), axis, 0)
    seam = np.abs(img[0] - img[-1]).max()
    interior = np.abs(np.diff(img, axis=0)).max()
    return seam, interior


@pytest.mark.parametrize("axis", [0, 1])
def test_wall_tiles_when_size_is_a_multiple_of_the_period(axis):
    """size = 2 * 64 (a multiple of the 64 x 64 running-bond period): without noise the
    height is exactly periodic with the brick period, borders included; with noise no map
    jumps more across the wrap seam than between interior neighbours. A size that is not a
    multiple (100) does jump at the seam (a negative control)."""
    flat = maps.brick_wall(128, noise=0.0).height
    period = 64                                           # 64 wide, 2 courses of 32 high
    np.testing.assert_array_equal(np.roll(flat, period, axis=axis), flat)
    tiled = maps.brick_wall(128, seed=3)
    for img in (tiled.height, tiled.normal, tiled.diffuse):
        seam, interior = _seam_jumps(img, axis)
        assert seam <= interior
    seam, interior = _seam_jumps(maps.brick_wall(100, seed=3).height, axis)
    assert seam > interior


# ---------------------------------------------------------------------------------------
# PNG output
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(6, 5, 3), (6, 5)])
def test_write_png_raw_stores_the_values(tmp_path, shape):
    """srgb=False stores rint(value * 255) unchanged (no gamma), RGB or grey."""
    x = np.random.default_rng(6).random(shape)
    path = maps.write_texture_png(tmp_path / "raw.png", x, srgb=False)
    np.testing.assert_array_equal(_read_png(path), np.rint(x * 255).astype(np.uint8))


def test_write_png_srgb_is_what_mitsuba_decodes(tmp_path, scalar):
    """srgb=True stores sRGB-encoded codes; Mitsuba's own sRGB decoding of the file gives
    back the linear input to within half an 8-bit sRGB code (TOL.maps_srgb8)."""
    import mitsuba as mi

    x = np.random.default_rng(7).random((8, 9, 3))
    x[0, :3] = [[0.0, 0.001, 0.0031308], [0.5, 0.9, 1.0], [0.2, 0.04, 0.7]]
    path = maps.write_texture_png(tmp_path / "srgb.png", x, srgb=True)
    np.testing.assert_array_equal(_read_png(path),
                                  np.rint(images.srgb_encode(np.clip(x, 0.0, 1.0)) * 255).astype(np.uint8))
    linear = np.asarray(mi.Bitmap(str(path)).convert(
        mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False))
    np.testing.assert_allclose(linear, x, atol=TOL.maps_srgb8)


def test_write_is_atomic(tmp_path, monkeypatch):
    """A write that fails midway leaves the previous file intact and no temporary file; a
    successful one replaces the file and leaves only it, readable under the umask."""
    from PIL import Image

    path = tmp_path / "img.png"
    maps.write_texture_png(path, np.zeros((4, 4, 3)), srgb=False)
    before = path.read_bytes()

    def broken_save(self, fp, *args, **kwargs):
        fp.write(b"partial")
        raise OSError("disk full")

    with monkeypatch.context() as m:
        m.setattr(Image.Image, "save", broken_save)
        with pytest.raises(OSError, match="disk full"):
            maps.write_texture_png(path, np.ones((4, 4, 3)), srgb=False)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png"]
    maps.write_texture_png(path, np.ones((4, 4, 3)), srgb=False)
    assert np.all(_read_png(path) == 255)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_height_png_is_16_bit(tmp_path):
    """write_height_png writes a 16-bit grayscale PNG holding rint(h * 65535)."""
    from PIL import Image

    h = np.random.default_rng(8).random((7, 6))
    bits = maps.write_height_png(tmp_path / "h.png", h)
    assert bits == 16
    with Image.open(tmp_path / "h.png") as im:
        assert im.mode == "I;16"
    np.testing.assert_array_equal(_read_png(tmp_path / "h.png"),
                                  np.rint(h * 65535).astype(np.uint16))


def test_texture_set_command(tmp_path, capsys):
    """`mi-normalmap textures OUTDIR --size N --seed S` writes the four files; the
    normal PNGs decode (each with its convention) to the wall's normals within the 8-bit
    bound, and the height PNG holds the wall's height."""
    out = tmp_path / "new" / "textures"
    assert cli.main(["textures", str(out), "--size", "64", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "16-bit" in printed
    wall = maps.brick_wall(64, seed=3)
    for key, name in maps.TEXTURE_FILES.items():
        assert (out / name).is_file() and name in printed
    for convention in enc.CONVENTIONS:
        codes = _read_png(out / maps.TEXTURE_FILES[f"normal_{convention}"])
        n = enc.decode_normals(enc.dequantize(codes, 8), convention)
        assert enc.angle_between(n, wall.normal).max() <= BOUND8
    height = _read_png(out / maps.TEXTURE_FILES["height"]) / 65535
    np.testing.assert_allclose(height, wall.height, atol=0.5 / 65535 + TOL.f32)


def test_texture_command_reports_bad_arguments(tmp_path, capsys):
    """A bad size gives one error line on stderr and exit status 2, no traceback."""
    assert cli.main(["textures", str(tmp_path), "--size", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "size must be an integer >= 3; got 2" in err


def test_shipped_textures_are_current(tmp_path):
    """scenes/textures/ holds exactly what `mi-normalmap textures scenes/textures`
    writes now (pixel for pixel): the demo's textures can be regenerated by one command."""
    maps.write_texture_set(tmp_path)
    for name in maps.TEXTURE_FILES.values():
        shipped = TEXTURES / name
        assert shipped.is_file(), f"{shipped} is missing: run mi-normalmap textures " \
                                  f"scenes/textures"
        np.testing.assert_array_equal(_read_png(shipped), _read_png(tmp_path / name),
                                      err_msg=f"{name} is stale: regenerate it")


@pytest.mark.parametrize("convention, tilts_to_world_y", [("directx", +1), ("opengl", -1)])
def test_builtin_normalmap_on_rectangle_wants_directx(scalar, convention, tilts_to_world_y):
    """Mitsuba's built-in `normalmap` on a `rectangle` reads +G as image-down: for a height
    rising towards the image's top row (v = 0, world y = -1), the DirectX map leans the
    shading normal towards world +y, as the geometry says; the OpenGL map leans it the
    wrong way. This is why the demo ships brick_normal_directx.png."""
    import mitsuba as mi

    rgb = enc.encode_normals(maps.height_to_normal(_ramp(0.0, -0.3, (16, 16))), convention)
    bsdf = mi.load_dict({
        "type": "normalmap",
        "normalmap": {"type": "bitmap", "bitmap": mi.Bitmap(rgb), "raw": True,
                      "filter_type": "nearest"},
        "bsdf": {"type": "diffuse"},
    })
    scene = mi.load_dict({"type": "scene", "rect": {"type": "rectangle"}})
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(0.1, 0.2, 2.0), mi.Vector3f(0, 0, -1)))
    ctx = mi.BSDFContext()
    towards = [bsdf.eval(ctx, si, si.to_local(mi.Vector3f(0, sy * 0.6, 0.8)))[0]
               for sy in (+1, -1)]
    assert np.sign(towards[0] - towards[1]) == tilts_to_world_y


# ---------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------
_H = np.zeros((4, 4))

BAD_INPUT = [
    (maps.height_to_normal, (np.zeros((4, 4, 3)),), {}, ValueError,
     r"height must have shape \(H, W\); got shape \(4, 4, 3\)"),
    (maps.height_to_normal, (np.zeros((2, 8)),), {}, ValueError,
     r"at least 3 rows and 3 columns.*\(2, 8\)"),
    (maps.height_to_normal, (np.array([[0, 1, np.nan]] * 3),), {}, ValueError,
     r"height must be finite.*nan at index \(0, 2\)"),
    (maps.height_to_normal, (_H,), {"wrap": "mirror"}, ValueError,
     r"wrap must be one of \('repeat', 'clamp'\); got 'mirror'"),
    (maps.height_to_normal, (_H,), {"convention": "gl"}, ValueError,
     r"convention must be one of \('opengl', 'directx'\); got 'gl'"),
    (maps.height_to_normal, (_H,), {"texel_size": 0.0}, ValueError, r"texel_size must be > 0"),
    (maps.height_to_normal, (_H,), {"strength": float("inf")}, ValueError,
     r"strength must be a finite real number; got inf"),
    (maps.height_to_normal, (_H,), {"strength": "1"}, TypeError, r"strength must be a real"),
    (maps.brick_wall, (2,), {}, ValueError, r"size must be an integer >= 3; got 2"),
    (maps.brick_wall, (64.0,), {}, TypeError, r"size must be an integer >= 3; got 64\.0"),
    (maps.brick_wall, (), {"brick": (64,)}, TypeError, r"brick must be a \(width, height\)"),
    (maps.brick_wall, (), {"brick": (0, 32)}, ValueError, r"brick\[0\] \(width\) must be an integer >= 1"),
    (maps.brick_wall, (), {"mortar": 32}, ValueError, r"mortar must be smaller than the brick"),
    (maps.brick_wall, (), {"noise": 1.0}, ValueError, r"noise must lie in \[0, 1\); got 1\.0"),
    (maps.brick_wall, (), {"bevel": -1}, ValueError, r"bevel must be >= 0"),
    (maps.brick_wall, (), {"seed": -1}, ValueError, r"seed must be an integer >= 0; got -1"),
    (maps.write_texture_png, ("x.png", np.zeros((4, 4, 4)), False), {}, ValueError,
     r"rgb must have shape \(H, W, 3\) or \(H, W\); got shape \(4, 4, 4\)"),
    (maps.write_texture_png, ("x.png", np.full((2, 2), 1.5), False), {}, ValueError,
     r"rgb must lie in \[0, 1\]"),
    (maps.write_texture_png, ("x.png", np.zeros((2, 2)), "yes"), {}, TypeError,
     r"srgb must be True or False"),
    (maps.write_texture_png, ("/nonexistent-dir/x.png", np.zeros((2, 2)), True), {},
     FileNotFoundError, r"directory of path '/nonexistent-dir/x.png' does not exist"),
    (maps.write_height_png, ("x.png", np.full((2, 2), -0.1)), {}, ValueError,
     r"height must lie in \[0, 1\]"),
]


@pytest.mark.parametrize("func, args, kwargs, exc, pattern", BAD_INPUT,
                         ids=[f"{c[0].__name__}-{i}" for i, c in enumerate(BAD_INPUT)])
def test_bad_input_is_refused(func, args, kwargs, exc, pattern):
    """Bad shapes, non-finite values, unknown modes and out-of-range parameters raise a typed
    error naming the function, the parameter, the value received and what is accepted."""
    with pytest.raises(exc, match=pattern) as info:
        func(*args, **kwargs)
    assert f"mi_normalmap.textures.{func.__name__}()" in str(info.value)
