"""The scene emitter (mi_normalmap.io.scene_xml): one plain scene, written as XML and turned
into a ``mi.load_dict`` dictionary, is the same scene to Mitsuba: same parameters after
loading, same pixels at the same seed; parameters become ``<default>`` and can be overridden."""
from __future__ import annotations

import numpy as np
import pytest

from mi_normalmap.io.scene_xml import LookAt, Matrix, Param, scene_to_xml, write_scene_xml
from mi_normalmap.render import View, mitsuba_values
from tests.support import TOL


def _plain(width=Param("width", 24)) -> dict:
    view = View((0.3, -2.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, (1.0, -1.0, 2.0), 6.0)
    checker = {"type": "checkerboard", "color0": {"type": "rgb", "value": [0.1, 0.2, 0.3]},
               "color1": {"type": "rgb", "value": [0.9, 0.8, 0.7]},
               "to_uv": Matrix([[4, 0, 0.25], [0, 2, 0.5], [0, 0, 1]])}
    return {"type": "scene", **view.plain_entries(width, Param("height", 16), Param("spp", 4)),
            "quad": {"type": "rectangle",
                     "to_world": Matrix([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1]]),
                     "flip_normals": False,
                     "bsdf": {"type": "blinnphong", "diffuse_reflectance": checker,
                              "exponent": 20.0}}}


def test_xml_and_dict_of_one_plain_scene_render_alike(llvm, tmp_path):
    """XML (loaded with its defaults) and dict render the same pixels at the same seed."""
    import mitsuba as mi

    path = write_scene_xml(tmp_path / "s.xml", _plain(), comment="a test scene\nline two")
    from_xml = mi.render(mi.load_file(str(path)), seed=5)
    from_dict = mi.render(mi.load_dict(mitsuba_values(_plain())), seed=5)
    a, b = np.asarray(from_xml), np.asarray(from_dict)
    assert a.shape == (16, 24, 3) and a.max() > 0.01
    assert np.abs(a - b).max() <= TOL.f32_pipeline


def test_parameters_become_defaults_that_load_file_overrides(llvm, tmp_path):
    import mitsuba as mi

    text = scene_to_xml(_plain())
    assert '<default name="width" value="24" />' in text and 'value="$width"' in text
    path = tmp_path / "s.xml"
    path.write_text(text)
    film = mi.load_file(str(path), width=8).sensors()[0].film()
    assert tuple(film.size()) == (8, 16)


def test_lookat_and_values_are_written_exactly():
    text = scene_to_xml({"type": "scene", "cam": {"type": "perspective",
                                                  "to_world": LookAt((0.1, 0, 1), (0, 0, 0), (0, 1, 0)),
                                                  "fov": 1 / 3, "flag": True, "n": 7, "s": "x"}})
    assert 'origin="0.1, 0.0, 1.0"' in text and f'value="{1 / 3!r}"' in text
    assert '<boolean name="flag" value="true" />' in text and '<integer name="n" value="7" />' in text
    assert '<sensor type="perspective" id="cam">' in text


@pytest.mark.parametrize("scene, error, match", [
    ({"type": "shape"}, ValueError, "type 'scene'"),
    ({"type": "scene", "x": {"value": 1}}, ValueError, "needs a 'type'"),
    ({"type": "scene", "a": {"type": "point", "p": Param("k", 1)},
      "b": {"type": "point", "p": Param("k", 2)}}, ValueError, r"\$k has two defaults"),
    ({"type": "scene", "a": {"type": "point", "p": object()}}, TypeError, "cannot write"),
])
def test_bad_scenes_are_refused(scene, error, match):
    with pytest.raises(error, match=match):
        scene_to_xml(scene)


def test_matrix_must_be_4x4_or_3x3():
    with pytest.raises(ValueError, match="4x4 or 3x3"):
        Matrix([[1, 0], [0, 1]])
