"""Batches and sweeps (mi_normalmap.batch): resumable, atomic, skip only what is complete.

The scene is a tiny XML (8 x 8 pixels, a diffuse rectangle under a point light) rendered in
``scalar_rgb``; what is under test is the bookkeeping around the renders.
"""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mi_normalmap import batch


from mi_normalmap.io import exr

SCENE = """\
<scene version="3.0.0">
    <default name="intensity" value="1"/>
    <default name="spp" value="4"/>
    <integrator type="direct"/>
    <sensor type="orthographic">
        <transform name="to_world">
            <lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="{res}"/><integer name="height" value="{res}"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <emitter type="point">
        <point name="position" value="0.3, 0.2, 1"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
    <shape type="rectangle"><bsdf type="diffuse"/></shape>
</scene>
"""


def write_scene(folder: Path, res: int = 8) -> Path:
    path = folder / "tiny.xml"
    path.write_text(SCENE.format(res=res))
    return path


class CountingRenderer:
    """render_to_files, counting calls; optionally raising on the call numbered ``fail_at``."""

    def __init__(self, fail_at: int | None = None, exc: BaseException | None = None):
        from mi_normalmap.render import render_to_files

        self.render = render_to_files
        self.calls = 0
        self.fail_at = fail_at
        self.exc = exc or RuntimeError("simulated crash")

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == self.fail_at:
            raise self.exc
        return self.render(*args, **kwargs)


def leftovers(folder: Path) -> list[str]:
    """Temporary files of atomic writes left in ``folder``."""
    return sorted(p.name for p in folder.rglob("*") if p.name.endswith(".tmp"))


def read_summary(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_sweep_renders_every_value_and_records_it(scalar, tmp_path):
    """A sweep writes one EXR + PNG per value with the value in its metadata, the parameter
    really reaches the scene (intensity 2 and 4 are 2x and 4x intensity 1 at equal seeds),
    and the summary CSV has one 'rendered' row per value, in order."""
    scene = write_scene(tmp_path)
    report = batch.sweep(scene, tmp_path / "out", "intensity", ["1", "2", "4"], spp=4,
                         progress=False)
    assert report.ok and report.count("rendered") == 3
    images = []
    for k, value in enumerate(["1", "2", "4"]):
        out = tmp_path / "out" / f"tiny_{k:04d}.exr"
        image, meta = exr.read_exr(out)
        assert meta["params"] == f"intensity={value}" and meta["spp"] == 4
        assert meta["scene"] == str(scene.resolve())
        assert out.with_suffix(".png").is_file()
        images.append(image.astype(np.float64))
    assert images[0].max() > 0
    np.testing.assert_allclose(images[1], 2 * images[0], rtol=1e-6)
    np.testing.assert_allclose(images[2], 4 * images[0], rtol=1e-6)
    rows = read_summary(tmp_path / "out" / "summary.csv")
    assert list(rows[0]) == list(batch.SUMMARY_COLUMNS)
    assert [r["status"] for r in rows] == ["rendered"] * 3
    assert [r["params"] for r in rows] == ["intensity=1", "intensity=2", "intensity=4"]
    assert all(float(r["render_time_s"]) > 0 for r in rows)


def test_rerun_skips_complete_outputs_without_rendering(scalar, tmp_path):
    """Running a finished batch again renders nothing and leaves the files untouched; the
    summary reports them as skipped with the earlier render time."""
    scene = write_scene(tmp_path)
    jobs = batch.sweep_jobs(scene, tmp_path, "intensity", [1, 2], spp=4)
    first = batch.run_batch(jobs, summary_csv=tmp_path / "s.csv", progress=False)
    stamps = [os.stat(j.output).st_mtime_ns for j in jobs]
    counter = CountingRenderer()
    again = batch.run_batch(jobs, summary_csv=tmp_path / "s.csv", progress=False,
                            render_fn=counter)
    assert counter.calls == 0 and again.count("skipped") == 2
    assert [os.stat(j.output).st_mtime_ns for j in jobs] == stamps
    assert [r.render_time_s for r in again.results] == \
        pytest.approx([r.render_time_s for r in first.results])
    assert [r["status"] for r in read_summary(tmp_path / "s.csv")] == ["skipped"] * 2
    forced = batch.run_batch(jobs, force=True, progress=False, render_fn=counter)
    assert counter.calls == 2 and forced.count("rendered") == 2


def test_failure_halfway_then_resume(scalar, tmp_path):
    """A job raising halfway stops the batch: the outputs before it are complete, nothing of
    it or after it exists (no partial or temporary files), the summary says rendered /
    failed / pending; the rerun renders only the missing jobs."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    jobs = batch.sweep_jobs(scene, out, "intensity", [1, 2, 3, 4], spp=4)
    crash = CountingRenderer(fail_at=3)
    with pytest.raises(RuntimeError, match="simulated crash"):
        batch.run_batch(jobs, summary_csv=out / "summary.csv", progress=False, render_fn=crash)
    assert [batch.is_complete(j) for j in jobs] == [True, True, False, False]
    assert sorted(p.name for p in out.iterdir()) == [
        "summary.csv", "tiny_0000.exr", "tiny_0000.png", "tiny_0001.exr", "tiny_0001.png"]
    rows = read_summary(out / "summary.csv")
    assert [r["status"] for r in rows] == ["rendered", "rendered", "failed", "pending"]
    assert "simulated crash" in rows[2]["error"]
    resume = CountingRenderer()
    report = batch.run_batch(jobs, summary_csv=out / "summary.csv", progress=False,
                             render_fn=resume)
    assert resume.calls == 2
    assert [r.status for r in report.results] == ["skipped", "skipped", "rendered", "rendered"]
    assert all(batch.is_complete(j) for j in jobs)


def test_interrupted_write_leaves_no_partial_file(scalar, tmp_path, monkeypatch):
    """Ctrl-C while the EXR bytes are being written (after some have reached the disk) leaves
    neither the output nor a temporary file; the interrupt propagates; a rerun completes."""
    import OpenEXR

    scene = write_scene(tmp_path)
    job = batch.Job(scene, tmp_path / "a.exr", {"intensity": 1}, spp=4)
    real_write = OpenEXR.File.write

    def half_then_interrupt(self, f):
        f.write(b"v/1\x01" + b"\0" * 64)  # the EXR magic number and some bytes
        f.flush()
        raise KeyboardInterrupt

    monkeypatch.setattr(OpenEXR.File, "write", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        batch.run_batch([job], keep_going=True, progress=False)
    assert not job.output.exists() and leftovers(tmp_path) == []
    monkeypatch.setattr(OpenEXR.File, "write", real_write)
    assert batch.run_batch([job], progress=False).count("rendered") == 1
    assert batch.is_complete(job)


def _corrupt(kind: str, job: batch.Job, tmp_path: Path) -> None:
    """Replace ``job.output`` by something that is not this job's complete render."""
    if kind == "truncated":
        data = job.output.read_bytes()
        job.output.write_bytes(data[: len(data) // 2])
    elif kind == "not_exr":
        job.output.write_text("not an image")
    else:
        other = {"spp": batch.Job(job.scene, tmp_path / "o.exr", job.params, spp=8),
                 "seed": batch.Job(job.scene, tmp_path / "o.exr", job.params, spp=4, seed=1),
                 "params": batch.Job(job.scene, tmp_path / "o.exr", {"intensity": 5}, spp=4),
                 }[kind]
        batch.run_batch([other], progress=False)
        os.replace(other.output, job.output)


@pytest.mark.parametrize("kind", ["truncated", "not_exr", "spp", "seed", "params"])
def test_incomplete_or_foreign_outputs_are_rendered_again(scalar, tmp_path, kind):
    """An output that is truncated, not an EXR, or rendered from another job (other spp,
    seed or parameters) is not taken as done: it is rendered again and replaced."""
    scene = write_scene(tmp_path)
    job = batch.Job(scene, tmp_path / "a.exr", {"intensity": 1}, spp=4)
    batch.run_batch([job], progress=False)
    _corrupt(kind, job, tmp_path)
    assert not batch.is_complete(job)
    counter = CountingRenderer()
    report = batch.run_batch([job], progress=False, render_fn=counter)
    assert counter.calls == 1 and report.results[0].status == "rendered"
    assert batch.is_complete(job)


def test_missing_preview_is_remade_without_rendering(scalar, tmp_path):
    """A complete EXR whose PNG preview is gone (killed between the two writes) is skipped;
    the preview is remade from the EXR, identical to the original."""
    scene = write_scene(tmp_path)
    job = batch.Job(scene, tmp_path / "a.exr", {"intensity": 1}, spp=4)
    batch.run_batch([job], progress=False)
    png = job.output.with_suffix(".png")
    original = png.read_bytes()
    png.unlink()
    counter = CountingRenderer()
    assert batch.run_batch([job], progress=False, render_fn=counter).count("skipped") == 1
    assert counter.calls == 0 and png.read_bytes() == original


def test_keep_going_records_failures_and_continues(scalar, tmp_path):
    """With keep_going a failing job (a scene that does not exist) is recorded with its
    message and the batch renders the rest."""
    scene = write_scene(tmp_path)
    jobs = [batch.Job(scene, tmp_path / "a.exr", spp=4),
            batch.Job(tmp_path / "missing.xml", tmp_path / "b.exr", spp=4),
            batch.Job(scene, tmp_path / "c.exr", spp=4)]
    report = batch.run_batch(jobs, keep_going=True, progress=False)
    assert [r.status for r in report.results] == ["rendered", "failed", "rendered"]
    assert not report.ok and "missing.xml" in report.results[1].error


def test_killed_process_resumes(tmp_path):
    """A batch process killed with SIGKILL mid-run (no cleanup possible) leaves only complete
    outputs at the output paths; rerunning it renders exactly the jobs that were missing."""
    scene = write_scene(tmp_path, res=64)
    out = tmp_path / "out"
    script = textwrap.dedent(f"""
        import sys, mitsuba as mi
        mi.set_variant("scalar_rgb")
        from mi_normalmap import batch
        report = batch.sweep({str(scene)!r}, {str(out)!r}, "intensity", list(range(1, 9)),
                             spp=16, progress=False)
        print("rendered", report.count("rendered"), "skipped", report.count("skipped"))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "tiny_0001.exr").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the batch process ended or stalled (rc={proc.returncode})")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    jobs = batch.sweep_jobs(scene, out, "intensity", list(range(1, 9)), spp=16)
    present = [j.output.exists() for j in jobs]
    assert present[:2] == [True, True] and not all(present)
    assert all(batch.is_complete(j) for j, p in zip(jobs, present) if p)
    done = sum(batch.is_complete(j) for j in jobs)
    rerun = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           timeout=120, check=True)
    assert rerun.stdout.split() == ["rendered", str(8 - done), "skipped", str(done)]
    assert all(batch.is_complete(j) for j in jobs)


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


@pytest.mark.parametrize("text", ["0:1", "0:1:0", "a:b:3", "1,,2", "0:1:2:3"])
def test_parse_values_rejects_malformed(text):
    """Malformed value lists raise ValueError quoting the text."""
    with pytest.raises(ValueError, match="parse_values"):
        batch.parse_values(text)


@pytest.mark.parametrize("kwargs,match", [
    (dict(output="a.png"), "must end in .exr"),
    (dict(spp=0), "spp=0"),
    (dict(seed=-1), "seed=-1"),
    (dict(params={"1x": 2}), "1x"),
    (dict(params={"x": [1]}), "x="),
])
def test_job_rejects_bad_fields(tmp_path, kwargs, match):
    """A malformed job is refused when it is made, naming the field and the value."""
    fields = dict(scene=tmp_path / "s.xml", output=tmp_path / "a.exr") | kwargs
    with pytest.raises((ValueError, TypeError), match=match):
        batch.Job(**fields)


def test_duplicate_outputs_are_refused(tmp_path):
    """Two jobs writing one file would overwrite each other: refused before rendering."""
    jobs = [batch.Job(tmp_path / "s.xml", tmp_path / "a.exr"),
            batch.Job(tmp_path / "s.xml", tmp_path / "./a.exr", seed=1)]
    with pytest.raises(ValueError, match=r"jobs\[0\] and jobs\[1\]"):
        batch.run_batch(jobs, progress=False)
    with pytest.raises(ValueError, match="swept parameter"):
        batch.sweep_jobs(tmp_path / "s.xml", tmp_path, "x", [1], params={"x": 2})
