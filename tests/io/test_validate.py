"""mi_normalmap.io.validate: the cheap checks find what Mitsuba's loaders would trust."""
from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from mi_normalmap.io import validate as V
from tests import bad_files as bf


def test_good_meshes_pass_with_their_counts(tmp_path):
    """A valid PLY (binary and ASCII, triangles and a quad), OBJ and serialized file pass and
    report the vertex and face counts."""
    assert V.check_ply(bf.ply(tmp_path)) == V.MeshSummary(str(tmp_path / "mesh.ply"), 3, 1)
    quad = bf.ascii_ply(tmp_path, "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n", "q.ply", 4, 1)
    assert (V.check_ply(quad).vertices, V.check_ply(quad).faces) == (4, 1)
    assert V.check_obj(bf.obj(tmp_path, bf.GOOD_OBJ)).faces == 1
    assert V.check_serialized(bf.serialized(tmp_path)).vertices == 3
    assert V.check_mesh(tmp_path / "mesh.serialized").faces == 1


@pytest.mark.parametrize("index", [3, 99, 10 ** 9, -1, -(2 ** 31)])
def test_ply_face_index_out_of_range_is_refused_naming_it(tmp_path, index):
    """Every index outside [0, vertex count) is refused; the message names the file, the
    index and the accepted range."""
    path = bf.ply_bad_index(tmp_path, index)
    with pytest.raises(ValueError) as info:
        V.check_ply(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and str(index) in msg and "0 to 2" in msg


@pytest.mark.parametrize("body, vertices, faces, match", [
    ("0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", 3, 1, "out of range"),
    ("0 0 0\n1 0 0\n0 1 0\n2 0 1\n", 3, 1, "at least 3"),
    ("0 0 0\n1 0 0\n", 3, 1, "file ends inside element"),
    ("", 0, 0, "0 vertices"),
])
def test_ascii_ply_problems(tmp_path, body, vertices, faces, match):
    """ASCII PLY: out-of-range index, a 2-corner face, truncated data, no vertices."""
    with pytest.raises(ValueError, match=match):
        V.check_ply(bf.ascii_ply(tmp_path, body, vertices=vertices, faces=faces))


def test_ply_not_ply_and_truncated_binary(tmp_path):
    """A file that is not PLY, and a binary PLY cut short, are refused by name."""
    with pytest.raises(ValueError, match="not a PLY file"):
        V.check_ply(bf.raw(tmp_path, "x.ply", b"solid stl\n"))
    path = bf.truncated(bf.ply(tmp_path, faces=((0, 1, 2), (0, 2, 1))), 0.9)
    with pytest.raises(ValueError, match=str(path)):
        V.check_ply(path)
    with pytest.raises(FileNotFoundError):
        V.check_ply(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="directory"):
        V.check_ply(tmp_path)


@pytest.mark.parametrize("text, match", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "4"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "0|index"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n", "-4|range|index"),
    ("v 0 0 0\n", "no faces"),
])
def test_obj_problems(tmp_path, text, match):
    """OBJ: an index past the pool, 0 (OBJ is 1-based), a negative index reaching before the
    first vertex, no faces."""
    with pytest.raises(ValueError, match=match):
        V.check_obj(bf.obj(tmp_path, text))


def test_obj_negative_indices_are_valid(tmp_path):
    """Relative (negative) indices that stay inside the pool pass."""
    assert V.check_obj(bf.obj(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")).faces == 1


def test_serialized_files_our_checker_accepts_load_in_mitsuba(scalar, tmp_path):
    """The format the checker reads is Mitsuba's: a file it accepts (versions 3 and 4) loads
    in Mitsuba's ``serialized`` plugin with the same counts."""
    import mitsuba as mi

    for version in (3, 4):
        pos = np.random.default_rng(version).random((5, 3)).astype(np.float32)
        path = bf.serialized(tmp_path, ((0, 1, 2), (2, 3, 4)), f"v{version}.serialized", pos,
                             version)
        summary = V.check_serialized(path)
        mesh = mi.load_dict({"type": "serialized", "filename": str(path)})
        assert (summary.vertices, summary.faces) == (mesh.vertex_count(), mesh.face_count())
        np.testing.assert_array_equal(
            np.asarray(mi.traverse(mesh)["faces"]).reshape(-1, 3), [[0, 1, 2], [2, 3, 4]])


def test_serialized_problems(tmp_path):
    """Wrong identifier, unknown version, bad index, a shape_index past the dictionary,
    corrupt compressed data, truncation."""
    with pytest.raises(ValueError, match="not a Mitsuba serialized"):
        V.check_serialized(bf.raw(tmp_path, "a.serialized", b"\0" * 32))
    with pytest.raises(ValueError, match="version 9"):
        V.check_serialized(bf.raw(tmp_path, "b.serialized", struct.pack("<HH", 0x041C, 9)))
    with pytest.raises(ValueError, match="40"):
        V.check_serialized(bf.serialized(tmp_path, ((0, 1, 40),)))
    with pytest.raises(ValueError, match="shape_index=2"):
        V.check_serialized(bf.serialized(tmp_path), shape_index=2)
    good = bf.serialized(tmp_path, name="g.serialized").read_bytes()
    with pytest.raises(ValueError, match="corrupt|truncated"):
        V.check_serialized(bf.raw(tmp_path, "c.serialized", good[:6] + b"\xff" * 20 + good[26:]))
    with pytest.raises(ValueError, match="truncated"):
        V.check_serialized(bf.raw(tmp_path, "d.serialized", good[:20]))
    body = struct.pack("<I", 0x1000) + b"m\0" + struct.pack("<QQ", 10 ** 12, 10 ** 12)
    huge = struct.pack("<HH", 0x041C, 4) + zlib.compress(body)
    with pytest.raises(ValueError, match="far more"):
        V.check_serialized(bf.raw(tmp_path, "e.serialized", huge))


def test_images(tmp_path):
    """check_image decodes all pixels: good files give (H, W, C); corrupt, truncated, non-image
    files and refused channel counts raise ValueError naming the file."""
    assert V.check_image(bf.png(tmp_path, "rgb.png")) == (8, 8, 3)
    assert V.check_image(bf.png(tmp_path, "g16.png", channels=1, bits=16)) == (8, 8, 1)
    assert V.check_image(bf.exr(tmp_path)) == (8, 8, 3)
    with pytest.raises(ValueError, match=r"g16.png: image has 1 channel\(s\); accepted: 3 or 4"):
        V.check_image(tmp_path / "g16.png", (3, 4))
    for path in (bf.png_corrupt(tmp_path, "c.png"), bf.truncated(bf.png(tmp_path, "t.png",
                                                                        size=64), 0.5),
                 bf.raw(tmp_path, "x.png", "text")):
        with pytest.raises(ValueError, match=path.name):
            V.check_image(path)
    with pytest.raises(ValueError, match="b.exr"):
        V.check_image(bf.truncated(bf.exr(tmp_path, "b.exr"), 0.6))
