"""render_sweep in this process: in-place updates equal fresh loads, jobs start from the loaded
scene, names and seeds, the manifest and the EXR header, resume (and what makes a job render
again), atomic files, the folder lock, a process killed outright."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from mi_normalmap import batch
from mi_normalmap.batch import frames, local
from mi_normalmap.io import exr
from tests.batch.helpers import fresh_render, leftovers, manifest_lines, write_scene


def sweep(scene, jobs, out, **kw):
    kw.setdefault("spp", 4)
    return batch.render_sweep(scene, jobs, out, progress=False, **kw)


class Counter:
    """Counts renders: render_frame calls (the writer thread and process) and launch_frame
    calls (the inline writer of LLVM variants), monkeypatched into batch.local."""

    def __init__(self, monkeypatch, fail_at=None):
        self.calls, self.fail_at = 0, fail_at
        self.real = {"render": frames.render_frame, "launch": local.launch_frame}
        monkeypatch.setattr(local, "render_frame", lambda *a, **k: self("render", *a, **k))
        monkeypatch.setattr(local, "launch_frame", lambda *a, **k: self("launch", *a, **k))

    def __call__(self, which, *args, **kwargs):
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("simulated crash")
        return self.real[which](*args, **kwargs)


def test_traverse_updates_equal_fresh_loads(scalar, tmp_path):
    """Each job's image, made by updating the loaded scene in place, equals the scene loaded
    from scratch with the same values as XML parameters (bitwise, equal seeds); the texture
    alias (.filename) equals loading the XML with that file."""
    scene = write_scene(tmp_path)
    jobs = [{"light.position": [0.1, 0.2, 1.0]},
            {"light.intensity.value": 2.5},
            {"light.position": [-0.4, 0.2, 1.0], "light.intensity.value": [4, 4, 4]},
            {"quad.bsdf.reflectance.filename": "tex_b.png"}]
    manifest = sweep(scene, jobs, tmp_path / "out")
    expected = [fresh_render(scene, px=0.1), fresh_render(scene, intensity=2.5),
                fresh_render(scene, px=-0.4, intensity=4), fresh_render(scene, tex="tex_b.png")]
    for path, want in zip(manifest.paths, expected):
        np.testing.assert_array_equal(exr.read_exr(path)[0], want)
    assert len({exr.read_exr(p)[0].tobytes() for p in manifest.paths}) == 4


def test_each_job_starts_from_the_loaded_scene(scalar, tmp_path):
    """A parameter a job does not name has its loaded value: updates do not accumulate (a
    job after one that moved the light renders with the loaded light), and the loaded scene
    given as an mi.Scene is back to its loaded values after the sweep."""
    import mitsuba as mi

    scene_file = write_scene(tmp_path)
    loaded = mi.load_file(str(scene_file))
    jobs = [{"light.position": [0.1, 0.2, 1.0]}, {}, {"light.intensity.value": 3.0}, {}]
    manifest = sweep(loaded, jobs, tmp_path / "out")
    images = [exr.read_exr(p)[0] for p in manifest.paths]
    base = fresh_render(scene_file)
    np.testing.assert_array_equal(images[1], base)
    np.testing.assert_array_equal(images[3], base)
    np.testing.assert_array_equal(images[2], fresh_render(scene_file, intensity=3))
    np.testing.assert_array_equal(fresh_render(loaded), base)
    assert manifest.rows[0]["file"] == "frame_0000.exr"


def test_names_seeds_manifest_and_header(scalar, tmp_path):
    """Default names frame_0000.. in job order, a job's own name and seed; manifest.paths in
    job order; one manifest row per job (JSON Lines); the EXR header records parameters, spp,
    seed, variant, versions, the scene's content hash and the resume key."""
    import drjit as dr
    import mitsuba as mi

    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    jobs = [{"light.intensity.value": 2}, {"name": "bright", "seed": 5,
                                           "light.intensity.value": 9}, {}]
    manifest = sweep(scene, jobs, out, seed=3)
    assert [p.name for p in manifest.paths] == ["frame_0000.exr", "bright.exr", "frame_0002.exr"]
    assert [r["seed"] for r in manifest.rows] == [3, 5, 3]
    np.testing.assert_array_equal(exr.read_exr(out / "bright.exr")[0],
                                  fresh_render(scene, seed=5, intensity=9))
    rows = manifest_lines(out)
    assert [r["name"] for r in rows] == ["frame_0000", "bright", "frame_0002"]
    assert all(set(batch.ROW_FIELDS) == set(r) and r["status"] == "rendered" for r in rows)
    assert rows[1]["params"] == {"light.intensity.value": 9}
    meta = exr.read_exr(out / "bright.exr")[1]
    assert set(batch.HEADER_FIELDS) <= set(meta)
    assert json.loads(meta["params"]) == {"light.intensity.value": 9}
    assert (meta["spp"], meta["seed"], meta["variant"]) == (4, "5", "scalar_rgb")
    assert (meta["mitsuba_version"], meta["drjit_version"]) == (mi.__version__, dr.__version__)
    assert meta["scene_hash"] == batch.scene_content_hash(scene) and meta["job_key"] == rows[1]["key"]
    assert meta["png_sha256"] == "" and not list(out.glob("*.png"))  # no preview by default


def test_xml_parameters_reload_only_for_what_traverse_cannot_reach(scalar, tmp_path):
    """A key without a dot is an XML $parameter (here the film size): that job reloads the
    scene; traverse updates apply on top; the next job is back to the scene as loaded."""
    scene = write_scene(tmp_path)
    manifest = sweep(scene, [{"res": 12, "light.intensity.value": 2}, {"$res": "6"}, {}],
                     tmp_path / "out")
    shapes = [exr.read_exr(p)[0].shape[:2] for p in manifest.paths]
    assert shapes == [(12, 12), (6, 6), (8, 8)]
    np.testing.assert_array_equal(exr.read_exr(manifest.paths[0])[0],
                                  fresh_render(scene, res=12, intensity=2))


def test_rerun_skips_complete_jobs_and_appends_no_rows(scalar, tmp_path, monkeypatch):
    """A finished sweep run again renders nothing (even with the keys of each job given in
    another order), leaves files untouched and the manifest as it was; the returned manifest
    reports every job skipped with its earlier render time."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    jobs = [{"light.intensity.value": 2, "light.position": [0, 0.2, 1]}, {"res": 6}]
    first = sweep(scene, jobs, out)
    stamps = [os.stat(p).st_mtime_ns for p in first.paths]
    text = (out / batch.MANIFEST_NAME).read_text()
    counter = Counter(monkeypatch)
    reordered = [{"light.position": [0, 0.2, 1], "light.intensity.value": 2.0}, {"res": "6"}]
    again = sweep(scene, reordered, out)
    assert counter.calls == 0 and again.count("skipped") == 2
    assert [os.stat(p).st_mtime_ns for p in again.paths] == stamps
    assert (out / batch.MANIFEST_NAME).read_text() == text
    assert [r["render_time_s"] for r in again.rows] == [r["render_time_s"] for r in first.rows]


@pytest.mark.parametrize("change", ["seed", "spp", "params", "variant", "scene", "texture",
                                    "alias_file"])
def test_changed_job_or_scene_renders_again(scalar, tmp_path, monkeypatch, change):
    """A job renders again when anything its image depends on changed: seed, spp, a
    parameter, the variant, the XML file's content, a texture it references, or the content
    of an image file named by a .filename alias."""
    import mitsuba as mi

    from mi_normalmap.io.png import write_png

    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    job = {"light.intensity.value": 2, "quad.bsdf.reflectance.filename": "tex_b.png"}
    sweep(scene, [job], out)
    kw = {}
    if change == "seed":
        kw["seed"] = 1
    elif change == "spp":
        kw["spp"] = 8
    elif change == "params":
        job = {**job, "light.intensity.value": 3}
    elif change == "variant":
        other = "scalar_mono" if "scalar_mono" in mi.variants() else "llvm_ad_rgb"
        from tests.support import use_variant
        import mi_normalmap

        use_variant(other)
        mi_normalmap.register()
    elif change == "scene":
        scene.write_text(scene.read_text().replace("<scene", "<!-- edited -->\n<scene"))
    elif change == "texture":
        write_png(tmp_path / "tex_a.png", np.full((4, 4, 3), 99, np.uint8))
    elif change == "alias_file":
        write_png(tmp_path / "tex_b.png", np.full((4, 4, 3), 99, np.uint8))
    counter = Counter(monkeypatch)
    again = sweep(scene, [job], out, **kw)
    assert counter.calls == 1 and again.rows[0]["status"] == "rendered"
    assert len(manifest_lines(out)) == 2


def test_failure_halfway_then_resume(scalar, tmp_path, monkeypatch):
    """A job raising halfway stops the sweep: earlier jobs are complete, the failing one has
    a 'failed' row and no file, later ones nothing; the rerun renders only what is missing.
    With keep_going the sweep records the failure and renders the rest."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    jobs = [{"light.intensity.value": v} for v in (1, 2, 3, 4)]
    Counter(monkeypatch, fail_at=3)
    with pytest.raises(RuntimeError, match="simulated crash"):
        sweep(scene, jobs, out)
    assert sorted(p.name for p in out.glob("frame_*")) == ["frame_0000.exr", "frame_0001.exr"]
    assert [(r["name"], r["status"]) for r in manifest_lines(out)] == [
        ("frame_0000", "rendered"), ("frame_0001", "rendered"), ("frame_0002", "failed")]
    counter = Counter(monkeypatch)
    again = sweep(scene, jobs, out)
    assert counter.calls == 2
    assert [r["status"] for r in again.rows] == ["skipped", "skipped", "rendered", "rendered"]
    bad = jobs + [{"light.position": [1, 2]}, {"light.intensity.value": 5}]
    report = sweep(scene, bad, out, keep_going=True)
    assert [r["status"] for r in report.rows[-2:]] == ["failed", "rendered"]
    assert "light.position" in report.rows[-2]["failure"] and not report.ok


def test_unknown_parameter_is_refused_before_rendering(scalar, tmp_path):
    """A traverse name the scene does not have is refused before anything renders, naming
    it and the close names."""
    scene = write_scene(tmp_path)
    with pytest.raises(KeyError, match=r"light\.positon.*light\.position"):
        sweep(scene, [{"light.intensity.value": 2}, {"light.positon": [0, 0, 1]}],
              tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.exr"))


def test_interrupted_exr_write_leaves_no_partial_file(scalar, tmp_path, monkeypatch):
    """Ctrl-C while the EXR bytes are being written leaves no EXR, no temporary file and no
    manifest row; the PNG written before it is replaced when the rerun completes the job."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"

    def half_then_interrupt(f, data, sync):
        f.write(b"v/1\x01" + b"\0" * 64)
        f.flush()
        raise KeyboardInterrupt

    real = frames._write_exr_file
    monkeypatch.setattr(frames, "_write_exr_file", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        sweep(scene, [{"light.intensity.value": 2}], out, keep_going=True)
    assert not (out / "frame_0000.exr").exists() and leftovers(out) == []
    assert manifest_lines(out) == []
    monkeypatch.setattr(frames, "_write_exr_file", real)
    manifest = sweep(scene, [{"light.intensity.value": 2}], out)
    assert manifest.rows[0]["status"] == "rendered"


def test_stale_preview_beside_a_complete_exr_is_remade(scalar, tmp_path):
    """A kill between the PNG and the EXR rename of a later job can leave a PNG that is not
    the EXR's (the EXR header holds its preview's hash): a resume with previews that keeps
    the EXR remakes the PNG from it, identical to the original; a missing PNG likewise. A
    resume without previews removes a PNG that is not the EXR's and keeps one that is."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    manifest = sweep(scene, [{"light.intensity.value": 2}], out, preview=True)
    png = manifest.paths[0].with_suffix(".png")
    original = png.read_bytes()
    assert exr.read_exr(manifest.paths[0])[1]["png_sha256"] != ""
    other = sweep(scene, [{"light.intensity.value": 7}], tmp_path / "other", preview=True)
    stale = other.paths[0].with_suffix(".png").read_bytes()
    png.write_bytes(stale)  # a newer job's preview
    assert sweep(scene, [{"light.intensity.value": 2}], out, preview=True).count("skipped") == 1
    assert png.read_bytes() == original
    png.unlink()
    sweep(scene, [{"light.intensity.value": 2}], out, preview=True)
    assert png.read_bytes() == original
    assert sweep(scene, [{"light.intensity.value": 2}], out).count("skipped") == 1
    assert png.read_bytes() == original  # its own preview: kept without preview=True too
    png.write_bytes(stale)
    sweep(scene, [{"light.intensity.value": 2}], out)
    assert not png.exists()


def test_previews_follow_their_exr(scalar, tmp_path):
    """Without previews a re-render removes the old render's PNG (before its new EXR is in
    place, so no kill leaves a stale preview beside a new EXR); a later resume with previews
    makes them from the EXRs, equal to the previews of a sweep that wrote them."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    with_png = sweep(scene, [{"light.intensity.value": 2}], out, preview=True)
    png = with_png.paths[0].with_suffix(".png")
    assert png.is_file()
    sweep(scene, [{"light.intensity.value": 2}], out, seed=3)  # re-rendered, no preview
    assert not png.exists()
    assert sweep(scene, [{"light.intensity.value": 2}], out, seed=3,
                 preview=True).count("skipped") == 1
    direct = sweep(scene, [{"light.intensity.value": 2}], tmp_path / "direct", seed=3,
                   preview=True)
    assert png.read_bytes() == direct.paths[0].with_suffix(".png").read_bytes()


@pytest.mark.parametrize("compression", ["none", "zip", "rle"])
def test_compression_is_lossless_and_recorded(scalar, tmp_path, compression):
    """Every EXR compression the sweep offers keeps the pixels bit for bit (the same seed
    rendered with none and with COMPRESSION: equal arrays), and the rerun keeps the files."""
    scene = write_scene(tmp_path)
    jobs = [{"light.intensity.value": 2}, {"light.position": [0.1, -0.2, 1.0]}]
    base = sweep(scene, jobs, tmp_path / "none")
    other = sweep(scene, jobs, tmp_path / compression, compression=compression)
    for a, b in zip(base.paths, other.paths):
        assert np.array_equal(exr.read_exr(a)[0], exr.read_exr(b)[0])
    assert sweep(scene, jobs, tmp_path / compression,
                 compression=compression).count("skipped") == 2


def test_bad_file_options_are_refused(scalar, tmp_path):
    scene = write_scene(tmp_path)
    with pytest.raises(ValueError, match=r"compression='lzma'.*accepted: zip"):
        sweep(scene, [{}], tmp_path / "out", compression="lzma")
    with pytest.raises(TypeError, match=r"preview='yes'"):
        sweep(scene, [{}], tmp_path / "out", preview="yes")
    assert not (tmp_path / "out").exists()


def test_a_folder_in_use_is_refused(scalar, tmp_path):
    """While one sweep holds a folder, another sweep into it is refused (naming the holder),
    instead of both writing and mixing files; once released, the folder is usable."""
    from mi_normalmap.batch.manifest import FolderLock

    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    with FolderLock(out):
        with pytest.raises(batch.FolderInUseError, match=f"pid {os.getpid()}"):
            sweep(scene, [{}], out, seed=1)
    assert sweep(scene, [{}], out).ok


def test_a_folder_locked_by_another_process_is_refused(scalar, tmp_path):
    """The lock holds across processes (a second sweep process started while one runs)."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from mi_normalmap.batch.manifest import FolderLock
        with FolderLock({str(out)!r}):
            print("held", flush=True)
            sys.stdin.read()
    """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(batch.FolderInUseError, match=f"pid {holder.pid}"):
            sweep(scene, [{}], out)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert sweep(scene, [{}], out).ok


def test_values_are_bounded(tmp_path, monkeypatch):
    """A range with an absurd count is refused at once (no allocation); so is a job list
    longer than MAX_JOBS (checked while reading it, so an endless iterator stops too)."""
    start = time.perf_counter()
    with pytest.raises(ValueError, match="count"):
        batch.parse_values("0:360:1000000000")
    assert time.perf_counter() - start < 1.0
    assert len(batch.parse_values(f"0:1:{batch.MAX_JOBS}")) == batch.MAX_JOBS
    import itertools

    from mi_normalmap.batch import jobs

    monkeypatch.setattr(jobs, "MAX_JOBS", 50)
    assert len(batch.normalize_jobs([{}] * 50, spp=1)) == 50
    with pytest.raises(ValueError, match="more than 50 jobs"):
        batch.normalize_jobs(itertools.repeat({}), spp=1)


@pytest.mark.parametrize("writer", ["thread", "process", "inline"])
def test_killed_process_resumes(tmp_path, writer):
    """A sweep process killed with SIGKILL mid-run (no cleanup possible) leaves only complete
    outputs and no manifest row without its file; rerunning renders exactly the missing jobs.
    With either writer (a thread of the sweep, or a writer process)."""
    scene = write_scene(tmp_path, res=64)
    out = tmp_path / "out"
    script = textwrap.dedent(f"""
        import mitsuba as mi
        mi.set_variant("scalar_rgb")
        from mi_normalmap import batch
        jobs = [{{"light.intensity.value": float(k)}} for k in range(1, 9)]
        m = batch.render_sweep({str(scene)!r}, jobs, {str(out)!r}, spp=16, progress=False,
                               writer={writer!r})
        print("rendered", m.count("rendered"), "skipped", m.count("skipped"))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "frame_0001.exr").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the sweep process ended or stalled (rc={proc.returncode})")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    names = [f"frame_{k:04d}" for k in range(8)]
    present = [(out / f"{n}.exr").exists() for n in names]
    assert present[:2] == [True, True] and not all(present)
    for name, p in zip(names, present):
        if p:
            exr.read_exr(out / f"{name}.exr")  # complete, readable
    assert {r["name"] for r in manifest_lines(out)} <= {n for n, p in zip(names, present) if p}
    done = sum(present)
    rerun = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           timeout=120, check=True)
    assert rerun.stdout.split() == ["rendered", str(8 - done), "skipped", str(done)]
    rows = manifest_lines(out)
    assert sorted(r["name"] for r in rows) == names and leftovers(out) == []


def test_a_scene_dict_is_swept_like_its_xml(scalar, tmp_path):
    """A scene given as a dict (mi.load_dict) takes the same traverse updates, with the
    dict's content in the resume key (another dict renders again)."""
    import mitsuba as mi

    def scene(intensity=1.0):
        return {"type": "scene", "integrator": {"type": "direct"},
                "sensor": {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at(
                    origin=[0, 0, 2], target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": 8, "height": 8,
                             "rfilter": {"type": "box"}}},
                "light": {"type": "point", "position": [0.3, 0.2, 1],
                          "intensity": {"type": "rgb", "value": intensity}},
                "quad": {"type": "rectangle"}}

    out = tmp_path / "out"
    manifest = sweep(scene(), [{"light.intensity.value": 3.0}], out)
    from mi_normalmap.render import render

    np.testing.assert_array_equal(exr.read_exr(manifest.paths[0])[0],
                                  render(scene(3.0), spp=4, progress=False))
    assert sweep(scene(), [{"light.intensity.value": 3.0}], out).count("skipped") == 1
    assert sweep(scene(2.0), [{"light.intensity.value": 3.0}], out).count("rendered") == 1


def test_film_memory_is_checked_once_per_load_and_spp(scalar, tmp_path, monkeypatch):
    """The film memory check runs for a sweep's first render of each spp on each loaded
    scene, not per frame (traverse updates cannot resize the film); a reload checks again."""
    from mi_normalmap import render as render_module

    calls = []
    real = render_module.check_film_memory
    monkeypatch.setattr(render_module, "check_film_memory",
                        lambda *a, **k: (calls.append(a), real(*a, **k))[1])
    scene = write_scene(tmp_path)
    jobs = [{"light.intensity.value": v} for v in (1, 2, 3)] + [
        {"light.intensity.value": 4, "spp": 2}, {"light.intensity.value": 5},
        {"res": 6}, {"res": 6, "light.intensity.value": 2}]
    manifest = sweep(scene, jobs, tmp_path / "out")
    assert manifest.count("rendered") == len(jobs)
    assert [(a[0], a[1]) for a in calls] == [(8, 8), (8, 8), (6, 6)]


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(proc.stdout)


def test_stale_temporaries_are_removed_once_per_sweep_not_per_file(scalar, tmp_path,
                                                                  monkeypatch):
    """Temporaries of dead writers in the folder, of any name (also of jobs this sweep does
    not write), are gone after the sweep; a fresh one of a live writer is kept. The folder
    is scanned before the first job and after the last, never per written file."""
    from mi_normalmap import _util

    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    dead, alive = _dead_pid(), os.getppid()
    stale = [out / f".frame_0000.exr.{dead}.{'a' * 12}.tmp",
             out / f".frame_0099.exr.{dead}.{'b' * 12}.tmp",
             out / f".frame_0099.png.{dead}.{'c' * 12}.tmp"]
    live = out / f".frame_0001.exr.{alive}.{'d' * 12}.tmp"
    for p in stale + [live]:
        p.write_bytes(b"v/1\x01")
    per_file, per_folder = [], []
    real = _util.clean_stale_temporaries_in
    monkeypatch.setattr(_util, "clean_stale_temporaries",
                        lambda path: per_file.append(path) or [])
    monkeypatch.setattr(local, "clean_stale_temporaries_in",
                        lambda d: per_folder.append(d) or real(d))
    m = sweep(scene, [{"light.intensity.value": float(k)} for k in range(1, 4)], out)
    assert m.count("rendered") == 3
    assert not any(p.exists() for p in stale) and live.exists()
    assert per_file == [] and per_folder == [out, out]


def test_the_manifest_sync_syncs_the_folder_first(tmp_path, monkeypatch):
    """Every sync of the manifest fsyncs the folder (the renames of the EXRs its rows name)
    before the manifest itself; on append (when due) and on close."""
    import stat as st

    from mi_normalmap.batch.manifest import ManifestWriter

    synced = []
    real = os.fsync

    def record(fd):
        synced.append("dir" if st.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(os, "fsync", record)
    w = ManifestWriter(tmp_path / "manifest.jsonl", sync_every_s=0.0)
    time.sleep(0.01)
    w.append({"name": "a"})
    assert synced == ["dir", "file"]
    w.close()
    assert synced == ["dir", "file"] * 2
    assert [r["name"] for r in manifest_lines(tmp_path)] == ["a"]
