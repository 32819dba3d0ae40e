"""The sweep's writer process (mi_normalmap.batch.writer): the same files as the writer thread,
failures in the child reach the sweep (through the FAULT_ENV seam: a monkeypatch does not reach
an exec'd child), a killed child loses nothing, a killed sweep leaves no orphan child, Ctrl-C
stops the sweep and not the child; ``writer="auto"`` starts a child only for long sweeps in GPU variants."""
from __future__ import annotations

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
from mi_normalmap.batch import local, writer
from mi_normalmap.batch.manifest import FolderLock
from mi_normalmap.io import exr
from tests.batch.helpers import leftovers, manifest_lines, write_scene
from tests.support import default_sigint

JOBS = [{"light.intensity.value": float(k)} for k in range(1, 6)]
NAMES = [f"frame_{k:04d}" for k in range(len(JOBS))]


def sweep(scene, out, jobs=JOBS, **kw):
    kw.setdefault("spp", 4)
    return batch.render_sweep(scene, jobs, out, progress=False, **kw)


def same_files(a: Path, b: Path, names) -> None:
    """Bitwise equal pixels and equal headers (but the render time) of ``names`` in a and b."""
    for name in names:
        (ia, ma), (ib, mb) = exr.read_exr(a / f"{name}.exr"), exr.read_exr(b / f"{name}.exr")
        assert np.array_equal(ia, ib), name
        ma.pop("render_time_s"), mb.pop("render_time_s")
        assert ma == mb, name


class Spawns:
    """Counts the writer processes the sweep starts (a spy on local.WriterProcess)."""

    def __init__(self, monkeypatch):
        self.pids = []
        real = local.WriterProcess

        def make(*args, **kwargs):
            proc = real(*args, **kwargs)
            self.pids.append(proc.pid)
            return proc

        monkeypatch.setattr(local, "WriterProcess", make)


def test_process_writes_the_files_the_thread_writes(scalar, tmp_path, monkeypatch):
    scene = write_scene(tmp_path)
    spawns = Spawns(monkeypatch)
    m = sweep(scene, tmp_path / "proc", writer="process", preview=True)
    assert len(spawns.pids) == 1 and m.count("rendered") == len(JOBS)
    t = sweep(scene, tmp_path / "thread", writer="thread", preview=True)
    assert len(spawns.pids) == 1  # the thread writer starts no process
    same_files(tmp_path / "proc", tmp_path / "thread", NAMES)
    for name in NAMES:  # the child wrote the previews the headers name
        assert (tmp_path / "proc" / f"{name}.png").read_bytes() == \
            (tmp_path / "thread" / f"{name}.png").read_bytes()
    keep = ("name", "status", "params", "spp", "seed", "key", "scene_hash", "worker")
    assert [{k: r[k] for k in keep} for r in m.rows] == [{k: r[k] for k in keep}
                                                         for r in t.rows]
    assert leftovers(tmp_path / "proc") == []
    assert not any(Path(f"/proc/{pid}").exists() and _state(pid) != "Z" for pid in spawns.pids)
    again = sweep(scene, tmp_path / "proc", writer="process")
    assert again.count("skipped") == len(JOBS) and len(spawns.pids) == 1  # nothing to write


def test_auto_uses_a_process_only_for_long_gpu_sweeps():
    """On a CPU variant the render uses every core, so ``auto`` keeps the thread (measured no
    worse); a process only for long sweeps in cuda variants."""
    n = writer.MIN_JOBS
    assert writer.auto_uses_process("cuda_ad_rgb", n)
    assert not writer.auto_uses_process("cuda_ad_rgb", n - 1)
    for variant in ("llvm_ad_rgb", "scalar_rgb", "llvm_mono", ""):
        assert not writer.auto_uses_process(variant, 10 * n)


def test_auto_starts_a_process_only_where_it_pays(scalar, tmp_path, monkeypatch):
    scene = write_scene(tmp_path)
    spawns = Spawns(monkeypatch)
    monkeypatch.setattr(writer, "MIN_JOBS", 1)
    sweep(scene, tmp_path / "cpu", writer="auto")             # a CPU variant: the thread
    assert spawns.pids == []
    monkeypatch.setattr(writer, "auto_uses_process", lambda variant, jobs: True)
    sweep(scene, tmp_path / "long", writer="auto")
    assert len(spawns.pids) == 1
    same_files(tmp_path / "cpu", tmp_path / "long", NAMES)


def test_bad_writer_is_refused(scalar, tmp_path):
    with pytest.raises(ValueError,
                       match=r"writer='fork'.*'auto', 'inline', 'process', 'thread'"):
        sweep(write_scene(tmp_path), tmp_path / "out", writer="fork")
    assert not (tmp_path / "out").exists()


def test_a_failing_write_in_the_child_fails_its_job(scalar, tmp_path, monkeypatch):
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    monkeypatch.setenv(writer.FAULT_ENV, "raise:frame_0002")
    m = sweep(scene, out, writer="process", keep_going=True)
    assert [r["status"] for r in m.rows] == ["rendered"] * 2 + ["failed"] + ["rendered"] * 2
    assert "No space left on device (simulated" in m.rows[2]["failure"]
    assert not (out / "frame_0002.exr").exists() and leftovers(out) == []
    with pytest.raises(OSError, match="simulated"):
        sweep(scene, tmp_path / "stop", writer="process")
    rows = manifest_lines(tmp_path / "stop")
    assert all((tmp_path / "stop" / r["file"]).exists() for r in rows if r["status"] != "failed")
    monkeypatch.delenv(writer.FAULT_ENV)
    again = sweep(scene, out, writer="process")
    assert [r["status"] for r in again.rows] == ["skipped"] * 2 + ["rendered"] + ["skipped"] * 2


def test_a_killed_child_loses_nothing(scalar, tmp_path, monkeypatch):
    """The child SIGKILLs itself half way through frame_0002's EXR: the sweep warns, writes
    that frame and the rest itself; every file equals the thread writer's, no temporary."""
    scene = write_scene(tmp_path)
    monkeypatch.setenv(writer.FAULT_ENV, "kill:frame_0002")
    with pytest.warns(RuntimeWarning, match=r"writer process \(pid \d+\) ended \(signal 9\) "
                                            r"while writing frame_0002"):
        m = sweep(scene, tmp_path / "proc", writer="process")
    assert m.count("rendered") == len(JOBS) and leftovers(tmp_path / "proc") == []
    assert [r["name"] for r in manifest_lines(tmp_path / "proc")] == NAMES
    monkeypatch.delenv(writer.FAULT_ENV)
    sweep(scene, tmp_path / "thread", writer="thread")
    same_files(tmp_path / "proc", tmp_path / "thread", NAMES)


# ---- real processes: a sweep killed, a sweep interrupted ---------------------------------
SCRIPT = """
import sys
import mitsuba as mi
mi.set_variant("scalar_rgb")
from mi_normalmap import batch
jobs = [{{"light.intensity.value": float(k)}} for k in range(1, 9)]
m = batch.render_sweep({scene!r}, jobs, {out!r}, spp=16, progress=False, writer="process")
print("rendered", m.count("rendered"), "skipped", m.count("skipped"))
"""


def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()  # [state, ppid, pgrp, ...]


def _state(pid: int) -> str | None:
    s = _stat(pid)
    return s[0] if s else None


def _writer_of(pid: int, deadline: float) -> int:
    """The writer child of ``pid`` (waits for it to appear)."""
    while time.monotonic() < deadline:
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                s = _stat(int(entry))
                if s and int(s[1]) == pid:
                    return int(entry)
        time.sleep(0.02)
    pytest.fail("no writer process appeared")


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if _state(pid) in (None, "Z", "X"):
            return True
        time.sleep(0.02)
    return False


def _start(tmp_path, sleep: float, **popen):
    scene = write_scene(tmp_path, res=64)
    out = tmp_path / "out"
    script = textwrap.dedent(SCRIPT.format(scene=str(scene), out=str(out)))
    env = {**os.environ, writer.FAULT_ENV: f"sleep:{sleep}"}  # the writes lag behind
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=default_sigint, **popen)
    return proc, script, out


def _wait_for(path: Path, proc, deadline: float) -> None:
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the sweep ended or stalled (rc={proc.returncode})")
        time.sleep(0.01)


def _consistent_and_resumable(out: Path, script: str) -> None:
    present = [n for n in [f"frame_{k:04d}" for k in range(8)] if (out / f"{n}.exr").exists()]
    for name in present:
        exr.read_exr(out / f"{name}.exr")  # complete, readable
    assert {r["name"] for r in manifest_lines(out)} <= set(present)
    rerun = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           timeout=120, check=True)
    assert rerun.stdout.split() == ["rendered", str(8 - len(present)), "skipped",
                                    str(len(present))]
    assert leftovers(out) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc, the death signal")
def test_a_killed_sweep_leaves_no_writer_behind(tmp_path):
    """SIGKILL of the sweep mid-run, while its writer sleeps 1 s before writing the next
    frame: the writer (which never held the folder's lock, and lives in its own process
    group) dies with the sweep at once (the parent-death signal), writes nothing more, and
    the folder can be taken at once."""
    proc, script, out = _start(tmp_path, sleep=1.0)
    deadline = time.monotonic() + 120
    try:
        child = _writer_of(proc.pid, deadline)
        assert int(_stat(child)[2]) == child != int(_stat(proc.pid)[2])  # own process group
        _wait_for(out / "frame_0000.exr", proc, deadline)
        fds = [os.readlink(p) for p in Path(f"/proc/{child}/fd").iterdir()]
        assert not any(f.endswith(batch.LOCK_NAME) for f in fds), fds
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert _gone(child, within=0.5), f"writer {child} outlived its sweep"
    with FolderLock(out):  # nobody holds the folder
        pass
    written = sorted(out.glob("*.exr"))
    time.sleep(1.0)
    assert sorted(out.glob("*.exr")) == written and len(written) < 8
    _consistent_and_resumable(out, script)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_ctrl_c_stops_the_sweep_not_its_writer(tmp_path):
    """SIGINT to the writer alone is ignored (it goes on writing); Ctrl-C at the terminal
    (SIGINT to the sweep's process group) stops the sweep, which then stops its writer;
    no partial file, no row without its file, a rerun renders the rest."""
    proc, script, out = _start(tmp_path, sleep=0.15, start_new_session=True)
    deadline = time.monotonic() + 120
    try:
        child = _writer_of(proc.pid, deadline)
        _wait_for(out / "frame_0000.exr", proc, deadline)
        os.kill(child, signal.SIGINT)
        _wait_for(out / "frame_0001.exr", proc, deadline)  # written after the SIGINT
        assert _state(child) not in (None, "Z", "X")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0 and "KeyboardInterrupt" in err, err
    assert _gone(child, within=5)
    assert len(list(out.glob("*.exr"))) < 8
    _consistent_and_resumable(out, script)
