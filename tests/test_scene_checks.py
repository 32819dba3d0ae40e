"""mi_normalmap.scene_checks: the XML walk finds every mesh, image and film a scene uses, as
Mitsuba would resolve them, without loading the scene."""
from __future__ import annotations

import warnings

import pytest

from mi_normalmap import scene_checks as S
from tests import bad_files as bf


def test_good_scene_passes_without_warnings(tmp_path):
    """A scene with a valid mesh and a raw RGB normal map raises and warns nothing."""
    bf.ply(tmp_path)
    shape = (bf.MESH_SHAPE.format(kind="ply", file="mesh.ply")
             + bf.NORMALMAP_SHAPE.format(bsdf="normalmap", file=bf.png(tmp_path).name, extra=""))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        S.check_scene_file(bf.scene(tmp_path, shape))


def test_bad_mesh_is_named_with_the_scene_location(tmp_path):
    """The message is SCENE:LINE:COL: TYPE shape MESH: problem."""
    mesh = bf.ply_bad_index(tmp_path, 10 ** 9)
    scene = bf.mesh_scene(tmp_path, mesh)
    with pytest.raises(ValueError) as info:
        S.check_scene_file(scene)
    msg = str(info.value)
    line = 1 + scene.read_text().splitlines().index(
        next(ln for ln in scene.read_text().splitlines() if '<shape type="ply"' in ln))
    assert msg.startswith(f"{scene}:{line}:") and f"ply shape {mesh}" in msg and "1000000000" in msg


def test_parameters_defaults_includes_refs_and_paths_are_followed(tmp_path):
    """``$name`` from params overrides <default>; <include> files are walked; a normal map
    given by <ref id> is found; <path> folders resolve file names."""
    (tmp_path / "meshes").mkdir()
    bf.ply_bad_index(tmp_path / "meshes", 5, "bad.ply")
    bf.ply(tmp_path / "meshes", "good.ply")
    (tmp_path / "part.xml").write_text(
        '<scene version="3.0.0"><default name="mesh" value="good"/>'
        '<shape type="ply"><string name="filename" value="$mesh.ply"/></shape></scene>')
    scene = bf.scene(tmp_path, '<path value="meshes"/><include filename="part.xml"/>')
    S.check_scene_file(scene)                                  # the default: good.ply
    with pytest.raises(ValueError, match="bad.ply"):
        S.check_scene_file(scene, {"mesh": "bad"})             # the parameter wins
    bf.png(tmp_path, "grey.png", channels=1)
    refd = bf.scene(tmp_path, '<texture type="bitmap" id="nm"><string name="filename" '
                              'value="grey.png"/></texture><shape type="rectangle">'
                              '<bsdf type="tangentnormalmap"><ref name="normalmap" id="nm"/>'
                              '<bsdf type="diffuse"/></bsdf></shape>', "ref.xml")
    with pytest.raises(ValueError, match="grey.png: image has 1 channel"):
        S.check_scene_file(refd)


def test_builtin_normalmap_with_raw_false_warns(tmp_path):
    """Mitsuba's own normalmap with raw=false: a UserWarning naming the file."""
    scene = bf.normalmap_scene(tmp_path, bf.png(tmp_path), bsdf="normalmap")
    scene.write_text(scene.read_text().replace('value="true"', 'value="false"'))
    with pytest.warns(UserWarning, match="normal.png.*raw=false"):
        S.check_scene_file(scene)


@pytest.mark.parametrize("params, match", [({"width": "0"}, "width=0"),
                                           ({"height": "-3"}, "height=-3")])
def test_film_size_below_one_is_refused(tmp_path, params, match):
    with pytest.raises(ValueError, match=match):
        S.check_scene_file(bf.mesh_scene(tmp_path, bf.ply(tmp_path)), params)


def test_what_is_left_to_mitsuba(tmp_path):
    """Unparsable XML and files that cannot be found are Mitsuba's to report (its messages
    carry the line and its resolver may know more folders): no error here."""
    S.check_scene_file(bf.raw(tmp_path, "bad.xml", "<scene><shape"))
    S.check_scene_file(bf.scene(tmp_path, bf.MESH_SHAPE.format(kind="ply", file="nope.ply")))


def test_film_memory():
    """A film needing more than the memory available is refused with both figures."""
    S.check_film_memory(1024, 1024, 3, available=1 << 30)
    with pytest.raises(ValueError, match=r"20000x20000 film .* GiB.*1\.0 GiB"):
        S.check_film_memory(20000, 20000, 3, available=1 << 30)
    with pytest.raises(ValueError, match="0x4"):
        S.check_film_memory(0, 4, 3, available=1 << 30)
