"""The chapter scenes (scenes/*.xml), their Python twins and what each one proves.

* every XML renders through ``mi-normalmap render`` exactly like its twin in
  ``mi_normalmap.chapter`` (same parameters, same pixels at the same seed);
* brickwall_tangent.xml (our plugin, OpenGL map) is brickwall.xml (built-in, DirectX map);
* ground.xml converges to the analytic reference; the chapter's world-space mistake does not,
  and its shading normals point towards the map's blue (+z) instead of up (+y);
* rotating.xml agrees with the reference at every angle, and the sweep reports it;
* mirrored.xml is mirror-symmetric with our plugin, the built-in breaks the mirrored half;
* sphere.xml / torus.xml: MikkTSpace tangents leave no shading seams at triangle edges,
  per-face frames do;
* the shipped meshes are what the generator makes, with the orientation it documents.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from tests.support import TOL, traversed_arrays
from mi_normalmap import meshes, reference
from mi_normalmap.scenes import chapter
from mi_normalmap.scenes import meshes as chapter_meshes
from mi_normalmap import images
from mi_normalmap.io import exr
from mi_normalmap.reference import measure

RES = 64          # images judged against the reference (>= 1000 covered pixels)
SPP = 16
REF_K = 8         # reference supersampling per axis: its integration error stays below 0.4x the
                  # 16-spp noise even at 75 degrees of tilt (noise ratio +6% at most)


def render(scene_dict: dict, seed: int = 0) -> np.ndarray:
    from mi_normalmap.render import render as _render

    return _render(scene_dict, seed=seed, progress=False).astype(np.float64)


@functools.lru_cache(maxsize=None)
def reference_image(kind: str, angle: float = 0.0):
    """(description, image, variance) of a reference scene at RES x RES (cached)."""
    if kind == "ground":
        desc = chapter.ground_description(width=RES, height=RES)
    else:
        desc = chapter.rotating_description(angle, width=RES, height=RES)
    image, variance = reference.render(desc, samples_per_axis=REF_K, return_variance=True)
    return desc, image, variance


def judge(image, kind: str, angle: float = 0.0) -> measure.Agreement:
    desc, ref, var = reference_image(kind, angle)
    return measure.noise_ratio(image, ref, var, SPP, reference.pixel_coverage(desc))


def save_failure(artifacts_dir, name: str, image, ref) -> str:
    paths = images.write_error_map(artifacts_dir / f"{name}_error", image, ref)
    exr.write_exr(artifacts_dir / f"{name}.exr", image.astype(np.float32))
    return f"(error map: {paths[1]})"


# ---------------------------------------------------------------------------------------
# XML <-> Python twins
# ---------------------------------------------------------------------------------------
TWINS = {  # XML name -> (twin, extra -D parameters for the XML)
    "brickwall_tangent": (chapter.brickwall_tangent, {}),
    "ground": (chapter.ground, {}),
    "ground_worldspace": (functools.partial(chapter.ground, mode="worldspace"), {}),
    "rotating": (functools.partial(chapter.rotating, 75.0), {"angle": "75"}),
    "mirrored": (functools.partial(chapter.mirrored, tangents="face"), {"tangents": "face"}),
    "mirrored_builtin": (functools.partial(chapter.mirrored, plugin="normalmap"), {}),
    "sphere": (chapter.sphere, {}),
    "torus": (functools.partial(chapter.torus, tangents="face"), {"tangents": "face"}),
}


def test_every_chapter_xml_has_a_twin():
    """The table of twins covers every chapter scene file, and every file exists."""
    assert set(TWINS) == set(chapter.SCENE_FILES)
    assert all(path.is_file() for path in chapter.SCENE_FILES.values())


@pytest.mark.parametrize("name", sorted(TWINS))
def test_xml_renders_like_its_twin(llvm, tmp_path, name):
    """``mi-normalmap render`` renders the XML (small size, few spp); its image equals the
    Python twin's at the same seed, and both scenes carry the same parameters (transforms,
    camera, light, texels, material constants)."""
    import mitsuba as mi

    from mi_normalmap import cli, render as render_mod

    twin, defines = TWINS[name]
    size = dict(width=24, height=16)
    out = tmp_path / f"{name}.exr"
    argv = ["render", str(chapter.SCENE_FILES[name]), "-o", str(out), "--spp", "4",
            "--variant", llvm, "-q"]
    for key, value in {**{k: str(v) for k, v in size.items()}, **defines}.items():
        argv += ["-D", f"{key}={value}"]
    assert cli.main(argv) == 0
    from_xml, _ = exr.read_exr(out)
    twin_dict = twin(**size, spp=4, seed=0)
    np.testing.assert_allclose(from_xml, render(twin_dict), rtol=0, atol=TOL.f32)
    xml_params = traversed_arrays(mi.traverse(
        render_mod.load_scene(chapter.SCENE_FILES[name], {**size, **defines})))
    twin_params = traversed_arrays(mi.traverse(mi.load_dict(twin_dict)))
    assert xml_params.keys() == twin_params.keys()
    for key in xml_params:
        np.testing.assert_allclose(xml_params[key], twin_params[key], atol=TOL.f32,
                                   err_msg=key)


def test_brickwall_tangent_is_the_builtin_brickwall(llvm):
    """Our plugin with the OpenGL map renders brickwall.xml (built-in, DirectX map) at the
    same seed: the identity of a rectangle (h = +1), max abs difference within the bound."""
    from mi_normalmap import render as render_mod
    from mi_normalmap.scenes import brickwall as scenes

    params = {"width": RES, "height": RES, "spp": SPP}
    ours = render_mod.render(chapter.SCENE_FILES["brickwall_tangent"], params=params,
                             seed=3, progress=False)
    builtin = render_mod.render(scenes.BRICKWALL_XML, params=params, seed=3, progress=False)
    assert builtin.max() > 0.1
    assert np.abs(ours.astype(np.float64) - builtin).max() <= TOL.chapter_identity


# ---------------------------------------------------------------------------------------
# The ground: right, and the chapter's mistake
# ---------------------------------------------------------------------------------------
def test_ground_agrees_with_the_reference(llvm, artifacts_dir):
    """ground.xml's scene (tangent space) converges to the analytic reference: measured error
    over the covered pixels is Monte Carlo noise (noise ratio within the demo's band)."""
    image = render(chapter.ground(width=RES, height=RES, spp=SPP))
    result = judge(image, "ground")
    assert result.n_pixels > 1000
    assert result.agrees(measure.NOISE_RATIO), \
        f"{result} {save_failure(artifacts_dir, 'ground', image, reference_image('ground')[1])}"


def test_ground_worldspace_is_wrong_as_the_chapter_says(llvm):
    """The chapter's mistake on the ground: the render disagrees with the right scene's
    reference far beyond noise, and the mean shading normal (recovered from each plugin's BSDF
    over the ground, seen from the camera) points near +y when read in tangent space but near
    +z (the map's blue, sideways) when read as world space."""
    import mitsuba as mi

    wrong = render(chapter.ground(mode="worldspace", width=RES, height=RES, spp=SPP))
    assert judge(wrong, "ground").ratio > TOL.chapter_wrong_ratio

    scene = mi.load_dict(chapter.ground(width=8, height=8, spp=1))
    # Every 4th texel centre of the 512^2 map (the brick pattern repeats every 32 rows and 64
    # columns, so this lattice sees each part of a brick as often as the whole map does).
    # Ground point for uv: local (2u - 1, 2v - 1) rotated -90 degrees about x.
    c = (np.arange(128) + 0.5) / 128
    u, v = np.meshgrid(c, c)
    points = np.stack([2 * u.ravel() - 1, np.zeros(u.size), 1 - 2 * v.ravel()], 1)
    eye = np.array(chapter._CAMERAS["ground"][0])
    si, prim = measure.surface_interactions(scene, points, eye - points)
    assert (prim >= 0).all()
    nm = chapter.TEXTURES_DIR / chapter.NORMAL_MAP
    probes = {
        "tangent": chapter.tangent_normalmap({"type": "diffuse"}, nm,
                                             use_shadowing_function=False),
        "worldspace": {"type": "worldspacenormalmap", "normalmap": chapter.normal_map_texture(nm),
                       "bsdf": {"type": "diffuse"}},
    }
    mean = {}
    for mode, bsdf in probes.items():
        normals, valid = measure.shading_normals(mi.load_dict(bsdf), si)
        assert valid.all(), mode
        mean[mode] = normals[valid].mean(0)
    up, blue = [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    assert measure.angle_deg(mean["tangent"], up) < TOL.ground_mean_normal_deg
    assert measure.angle_deg(mean["worldspace"], blue) < TOL.ground_mean_normal_deg


# ---------------------------------------------------------------------------------------
# The rotating quad
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("frame", [1, 5, 9])
def test_rotating_frames_agree_with_the_reference(llvm, artifacts_dir, frame):
    """rotating.xml's quad at three angles of a 12-frame turn (facing, steeply tilted, turned
    past 270 degrees) converges to the analytic reference at each."""
    angle = float(chapter.frame_angles(12)[frame])
    image = render(chapter.rotating(angle, width=RES, height=RES, spp=SPP))
    result = judge(image, "rotating", angle)
    assert result.n_pixels > 500
    ref = reference_image("rotating", angle)[1]
    assert result.agrees(measure.NOISE_RATIO), \
        f"{angle} deg: {result} {save_failure(artifacts_dir, f'rotating_{frame}', image, ref)}"


def test_rotating_sweep_reports_every_frame(llvm, tmp_path):
    """The sweep renders every frame of the turn (resumable: a second run renders nothing),
    judges each against the reference and writes the report table, every frame agreeing."""
    import csv

    small = dict(width=48, height=48, spp=SPP, ref_samples=REF_K, progress=False)
    rows = chapter.rotating_sweep(tmp_path, frames=3, **small)
    assert [r.angle for r in rows] == [60.0, 180.0, 300.0]
    assert all(r.agrees for r in rows), [r.agreement for r in rows]
    with open(tmp_path / "rotating_report.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == list(chapter.REPORT_COLUMNS) and len(table) == 3
    assert [float(t["noise_ratio"]) for t in table] == \
        pytest.approx([r.agreement.ratio for r in rows], rel=1e-3)
    from mi_normalmap import batch

    before = len(batch.read_manifest(tmp_path / batch.MANIFEST_NAME))
    chapter.rotating_sweep(tmp_path, frames=3, **small)
    assert len(batch.read_manifest(tmp_path / batch.MANIFEST_NAME)) == before == 3


# ---------------------------------------------------------------------------------------
# Mirrored UVs
# ---------------------------------------------------------------------------------------
def mirror_views(scene_dict: dict) -> tuple[np.ndarray, np.ndarray]:
    """The scene, and the same scene seen by the camera mirrored about x = 0 (same seed).

    The mirrored camera traces the mirror image of every ray of the first view with the same
    random numbers, so a mirror-symmetric scene gives the same picture (no noise in the
    comparison) and any asymmetry of the shading shows in full.
    """
    import mitsuba as mi

    first = render(scene_dict)
    mirrored = dict(scene_dict, camera=dict(scene_dict["camera"]))
    eye = reference.look_at(*chapter._CAMERAS["mirrored"]) @ np.diag([-1.0, 1.0, 1.0, 1.0])
    mirrored["camera"]["to_world"] = mi.ScalarTransform4f(eye)
    return first, render(mirrored)


def rel_rmse(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b ** 2)))


@pytest.mark.parametrize("tangents", ["auto", "face"])
def test_mirrored_halves_shade_alike_with_tangentnormalmap(llvm, tangents):
    """With our plugin (UV handedness from the mesh's tsign, or per face) the mirrored plane
    looks the same from the mirrored camera: the mirrored half shades as the mirror image of
    the other, to float rounding."""
    view, mirror_view = mirror_views(chapter.mirrored(tangents=tangents, width=RES, height=RES,
                                                      spp=SPP))
    assert view.max() > 0.1
    assert rel_rmse(mirror_view, view) < TOL.mirror_symmetric


def test_mirrored_half_is_wrong_with_the_builtin(llvm):
    """Mitsuba's normalmap breaks the symmetry: the mirrored view differs by far more than
    rounding; it agrees with our plugin on the unmirrored left half (h = -1, where it reads the
    OpenGL map right) and differs on the mirrored right half."""
    builtin = chapter.mirrored(plugin="normalmap", width=RES, height=RES, spp=SPP)
    view, mirror_view = mirror_views(builtin)
    assert rel_rmse(mirror_view, view) > TOL.mirror_broken
    ours = render(chapter.mirrored(width=RES, height=RES, spp=SPP))
    left, right = slice(0, RES // 2), slice(RES // 2, RES)
    assert np.abs(view[:, left] - ours[:, left]).max() <= TOL.chapter_identity
    assert rel_rmse(view[:, right], ours[:, right]) > TOL.mirror_broken


# ---------------------------------------------------------------------------------------
# Seams on curved low-poly meshes
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_mikktspace_tangents_leave_no_seams(llvm, name):
    """The shading normal our plugin uses (recovered from its BSDF) on the two sides of every
    interior triangle edge, with the scene's brick map: with the mesh's MikkTSpace tangents
    the jump vanishes like the distance to the edge (continuous shading); with per-face
    frames it stays (a seam) and is far larger."""
    import mitsuba as mi

    path = chapter.MESHES_DIR / f"{name}.ply"
    scene = mi.load_dict({"type": "scene", "mesh": {"type": "ply", "filename": str(path)}})
    mesh = meshes.read_ply(path)
    nm = chapter.TEXTURES_DIR / chapter.NORMAL_MAP
    p95 = {}
    for mode in ("auto", "face"):
        bsdf = mi.load_dict(chapter.tangent_normalmap({"type": "diffuse"}, nm, tangents=mode,
                                                      use_shadowing_function=False))
        for eps in (TOL.seam_eps, 10 * TOL.seam_eps):
            jumps = measure.edge_jumps(scene, bsdf, measure.edge_samples(
                mesh.positions, mesh.faces, eps))
            assert np.isfinite(jumps).mean() > 0.95
            p95[mode, eps] = np.nanpercentile(jumps, 95)
    near, far = TOL.seam_eps, 10 * TOL.seam_eps
    low, high = TOL.seam_continuous
    assert low < p95["auto", near] / p95["auto", far] < high
    assert p95["face", near] / p95["face", far] > TOL.seam_discontinuous
    assert p95["face", near] > TOL.seam_ratio * p95["auto", near]


# ---------------------------------------------------------------------------------------
# The shipped meshes
# ---------------------------------------------------------------------------------------
def test_shipped_meshes_are_current(tmp_path):
    """scenes/meshes/*.ply are what the generation command writes now: positions, faces, UVs
    and signs exactly; normals and tangents to float32 rounding (TOL.f32: they are sums whose
    last bit depends on the CPU's FMA use)."""
    written = chapter_meshes.write_chapter_meshes(tmp_path)
    assert [p.name for p in written] == list(chapter_meshes.MESH_FILES)
    for path in written:
        fresh, fresh_attr = meshes.read_ply(path, return_attributes=True)
        shipped, shipped_attr = meshes.read_ply(chapter.MESHES_DIR / path.name,
                                                return_attributes=True)
        for field in ("positions", "faces", "uvs"):
            np.testing.assert_array_equal(getattr(shipped, field), getattr(fresh, field),
                                          err_msg=f"{path.name}: {field}")
        np.testing.assert_allclose(shipped.normals, fresh.normals, atol=TOL.f32,
                                   err_msg=f"{path.name}: normals")
        assert shipped_attr.keys() == fresh_attr.keys() == {"vertex_tangent", "vertex_tsign"}
        np.testing.assert_array_equal(shipped_attr["vertex_tsign"], fresh_attr["vertex_tsign"])
        np.testing.assert_allclose(shipped_attr["vertex_tangent"], fresh_attr["vertex_tangent"],
                                   atol=TOL.f32, err_msg=f"{path.name}: vertex_tangent")


def uv_handedness(mesh) -> np.ndarray:
    """(F,) sign(dot(cross(n, dp_du), dp_dv)) per face, n the face normal (float64)."""
    p = mesh.positions.astype(np.float64)[mesh.faces]
    uv = mesh.uvs.astype(np.float64)[mesh.faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    dp_du = (d2[:, 1, None] * e1 - d1[:, 1, None] * e2) / det[:, None]
    dp_dv = (-d2[:, 0, None] * e1 + d1[:, 0, None] * e2) / det[:, None]
    n = np.cross(e1, e2)
    return np.sign(np.einsum("ij,ij->i", np.cross(n, dp_du), dp_dv))


@pytest.mark.parametrize("generator", ["mirrored_plane", "uv_sphere", "torus"])
def test_generated_meshes_face_outwards_with_upright_uvs(generator):
    """Faces wind counter-clockwise seen from outside (face normals agree with the vertex
    normals), vertex normals are unit, and the texture is upright and unmirrored (h = -1)
    everywhere except the mirrored plane's right half (h = +1)."""
    mesh = getattr(chapter_meshes, generator)()
    p = mesh.positions.astype(np.float64)[mesh.faces]
    face_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert (np.einsum("ij,ij->i", face_n, mesh.normals[mesh.faces].mean(1)) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=TOL.f32)
    h = uv_handedness(mesh)
    if generator == "mirrored_plane":
        right = p[:, :, 0].mean(1) > 0
        assert (h[right] == 1).all() and (h[~right] == -1).all() and right.sum() * 2 == len(h)
    else:
        assert (h == -1).all()


def test_mirrored_plane_is_its_own_mirror_image():
    """Mirroring the plane about x = 0 maps its set of triangles (with their UVs) onto itself."""
    mesh = chapter_meshes.mirrored_plane()
    corners = np.concatenate([mesh.positions, mesh.uvs], 1)[mesh.faces]   # (F, 3, 5)
    mirrored = corners * np.array([-1.0, 1.0, 1.0, 1.0, 1.0])
    canon = lambda c: sorted(tuple(sorted(map(tuple, np.round(f, 6)))) for f in c)  # noqa: E731
    assert canon(corners) == canon(mirrored)


@pytest.mark.parametrize("call,match", [
    (lambda: chapter_meshes.uv_sphere(segments=2), "segments must be an integer >= 3; got 2"),
    (lambda: chapter_meshes.torus(minor_radius=1.5), "minor_radius"),
    (lambda: chapter_meshes.mirrored_plane(rows=0), "rows must be an integer >= 1; got 0"),
    (lambda: chapter.frame_angles(0), "frames must be an integer >= 1; got 0"),
    (lambda: chapter.ground(mode="object"), "mode must be one of .*; got 'object'"),
    (lambda: chapter.mirrored(plugin="bumpmap"), "plugin must be one of .*; got 'bumpmap'"),
])
def test_bad_arguments_are_refused(call, match):
    """Generators and twins refuse bad arguments, naming the parameter and the value."""
    with pytest.raises(ValueError, match=match):
        call()


def test_missing_mesh_says_how_to_make_it(tmp_path):
    """A twin whose mesh file is missing raises FileNotFoundError naming the command."""
    with pytest.raises(FileNotFoundError, match="mi-normalmap meshes scenes/meshes"):
        chapter.sphere(meshes_dir=tmp_path)


def test_rotation_matrix_is_mitsubas(scalar):
    """rotation_matrix reproduces Mitsuba's Transform4f.rotate (the XML <rotate>), including
    its unnormalised axis, and rotating.xml's axis is unit to float32 precision."""
    import mitsuba as mi

    for axis, angle in (((1.0, 0.0, 0.0), -90.0), (chapter.ROTATION_AXIS, 75.0),
                        ((1.0, 1.0, 2.0), 30.0)):
        theirs = np.array(mi.ScalarTransform4f().rotate(axis, angle).matrix, np.float64)
        np.testing.assert_allclose(chapter.rotation_matrix(axis, angle), theirs, atol=TOL.f32)
    assert abs(np.linalg.norm(chapter.ROTATION_AXIS) - 1.0) < TOL.f32
