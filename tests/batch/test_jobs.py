"""Jobs as data (mi_normalmap.batch.jobs): names, seeds, canonical values, resume keys,
the scene's content hash, --values and job files. No rendering."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mi_normalmap import batch
from mi_normalmap.batch.jobs import plain
from tests.batch.helpers import write_scene


def test_names_seeds_and_spp_default_from_the_sweep():
    """Names default to frame_NNNN in job order; seed and spp default to the sweep's; a
    job's own name/seed/spp wins; keys with a dot are updates, others XML parameters."""
    jobs = batch.normalize_jobs([{}, {"name": "x", "seed": 9, "spp": 2, "a.b": 1, "res": 4},
                                 {"$res": "8"}], spp=16, seed=3)
    assert [(j.name, j.seed, j.spp) for j in jobs] == [("frame_0000", 3, 16), ("x", 9, 2),
                                                      ("frame_0002", 3, 16)]
    assert jobs[1].updates == {"a.b": 1.0} and jobs[1].xml_params == {"res": "4"}
    assert jobs[2].xml_params == {"res": "8"}


@pytest.mark.parametrize("jobs,match", [
    ([{"name": "a"}, {"name": "A"}], "same name"),
    ([{"name": "../x"}], "name="),
    ([{"name": ".hidden"}], "name="),
    ([{"seed": -1}], "seed=-1"),
    ([{"spp": 0}], "spp=0"),
    ([{"a.b": [1, float("nan")]}], "NaN"),
    ([{"a.b": True}], "booleans"),
    ([{"a.b": object()}], "not accepted"),
    ([{"1x": 2}], "1x"),
    ([{"q.rotate": 1, "q.to_world": np.eye(4)}], "twice"),
    ([3], "dict"),
    ([], "empty"),
])
def test_malformed_jobs_are_refused(jobs, match):
    """A malformed job is refused before anything renders, naming the job and the key."""
    with pytest.raises((ValueError, TypeError), match=match):
        batch.normalize_jobs(jobs, spp=4)


def test_plain_values_of_mitsuba_types(scalar):
    """Mitsuba values become plain lists: a Point3f its 3 floats, a transform its matrix;
    integers become floats (2 and 2.0 are one value)."""
    import mitsuba as mi

    assert plain(mi.Point3f(1, 2, 3)) == [1.0, 2.0, 3.0]
    t = mi.ScalarTransform4f().translate([1, 2, 3])
    assert plain(t) == np.array(t.matrix).tolist() and plain(2) == plain(2.0) == 2.0
    assert plain(np.arange(3)) == [0.0, 1.0, 2.0]


def test_resume_key_ignores_key_order_and_sees_everything_else():
    """The key is the same for a job whose updates are given in another order, and differs
    when a value, the seed, spp, variant, scene hash or load parameters differ."""
    a, b = batch.normalize_jobs([{"x.a": 1, "x.b": [1, 2]}, {"x.b": [1, 2], "x.a": 1.0}], spp=4)
    kw = dict(variant="scalar_rgb", scene_hash="h", load_params={})
    key = batch.job_key(a, **kw)
    assert batch.job_key(b, **kw) == key
    c, = batch.normalize_jobs([{"x.a": 1, "x.b": [1, 2.5]}], spp=4)
    d, = batch.normalize_jobs([{"x.a": 1, "x.b": [1, 2]}], spp=4, seed=1)
    e, = batch.normalize_jobs([{"x.a": 1, "x.b": [1, 2]}], spp=8)
    others = {batch.job_key(c, **kw), batch.job_key(d, **kw), batch.job_key(e, **kw),
              batch.job_key(a, **{**kw, "variant": "scalar_mono"}),
              batch.job_key(a, **{**kw, "scene_hash": "g"}),
              batch.job_key(a, **{**kw, "load_params": {"res": "4"}})}
    assert len(others) == 6 and key not in others


def test_scene_hash_follows_the_scene_and_its_files(tmp_path):
    """The content hash changes when the XML or a file it references changes (textures,
    with $parameters substituted), and not when nothing changed."""
    scene = write_scene(tmp_path)
    h = batch.scene_content_hash(scene)
    assert batch.scene_content_hash(scene) == h
    assert batch.scene_content_hash(scene, {"tex": "tex_b.png"}) != h
    (tmp_path / "tex_a.png").write_bytes((tmp_path / "tex_b.png").read_bytes())
    h2 = batch.scene_content_hash(scene)
    assert h2 != h
    scene.write_text(scene.read_text() + "\n")
    assert batch.scene_content_hash(scene) not in (h, h2)


@pytest.mark.parametrize("text,values", [
    ("0:360:4", ["0", "90", "180", "270"]),
    ("0:1:4", ["0", "0.25", "0.5", "0.75"]),
    ("a, b,c", ["a", "b", "c"]),
    ("7", ["7"]),
])
def test_parse_values(text, values):
    """Listed values are kept as written; a range start:stop:count is linspace without the
    endpoint, integers formatted without a decimal point."""
    assert batch.parse_values(text) == values


@pytest.mark.parametrize("text", ["0:1", "0:1:0", "a:b:3", "1,,2", "0:1:2:3", "0:1:-5"])
def test_parse_values_rejects_malformed(text):
    """Malformed value lists raise ValueError quoting the text."""
    with pytest.raises(ValueError, match="parse_values"):
        batch.parse_values(text)


def test_values_to_jobs_parse_numbers_and_vectors():
    """A traverse name takes numbers, space-separated vectors or JSON; an XML parameter and
    a file alias keep the text."""
    assert batch.values_to_jobs("light.position", ["0 1 2", "3"]) == [
        {"light.position": [0.0, 1.0, 2.0]}, {"light.position": 3.0}]
    assert batch.values_to_jobs("q.rotate", ["[0, 0, 1, 30]"]) == [{"q.rotate": [0, 0, 1, 30]}]
    assert batch.values_to_jobs("angle", ["30"]) == [{"angle": "30"}]
    assert batch.values_to_jobs("t.filename", ["a b.png"]) == [{"t.filename": "a b.png"}]
    with pytest.raises(ValueError, match="light.position"):
        batch.values_to_jobs("light.position", ["one"])


def test_job_files_json_and_csv(tmp_path):
    """A JSON list (or {"jobs": [...]}) and a CSV with a header give the same jobs; empty
    CSV cells are left out; other extensions and malformed files are refused by name."""
    jobs = [{"name": "a", "light.position": [0, 1, 2], "seed": 3}, {"angle": "30"}]
    (tmp_path / "j.json").write_text(json.dumps({"jobs": jobs}))
    (tmp_path / "j.csv").write_text("name,light.position,seed,angle\na,0 1 2,3,\n,,,30\n")
    assert batch.load_job_file(tmp_path / "j.json") == jobs
    assert batch.load_job_file(tmp_path / "j.csv") == [
        {"name": "a", "light.position": [0.0, 1.0, 2.0], "seed": 3}, {"angle": "30"}]
    (tmp_path / "bad.json").write_text("{")
    for name, match in (("bad.json", "bad.json"), ("j.txt", r"\.json or \.csv")):
        (tmp_path / "j.txt").write_text("")
        with pytest.raises(ValueError, match=match):
            batch.load_job_file(tmp_path / name)
