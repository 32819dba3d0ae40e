"""mi_normalmap._util: atomic writes with any valid name, stale temporaries, writable outputs,
available memory."""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import time

import pytest

from mi_normalmap import _util as U


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(proc.stdout)


@pytest.mark.parametrize("length", [1, 200, 236, 237, 250, 255])
def test_atomic_write_takes_every_valid_name_length(tmp_path, length):
    """Names up to NAME_MAX bytes work (the temporary is shortened to fit), including
    multi-byte UTF-8 names cut at a character boundary."""
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    for name in ("a" * min(length, limit), ("é" * length).encode()[:min(length, limit)]
                 .decode("utf-8", "ignore")):
        if not name:
            continue
        U.atomic_write(tmp_path / name, lambda f: f.write(b"data"))
        assert (tmp_path / name).read_bytes() == b"data"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_stale_temporaries_are_removed_only_when_their_writer_is_gone(tmp_path):
    """Only ``.NAME.PID.HEX.tmp`` files of this very NAME are removed, and only when PID is
    dead or the file is older than STALE_TMP_AGE_S; others (live writers, other names, files
    that merely look similar) are kept."""
    target = tmp_path / "out.exr"
    dead, alive = _dead_pid(), os.getppid()
    stale = tmp_path / f".out.exr.{dead}.{'a' * 12}.tmp"
    old_live = tmp_path / f".out.exr.{alive}.{'b' * 12}.tmp"
    live = tmp_path / f".out.exr.{alive}.{'c' * 12}.tmp"
    keep = [live, tmp_path / f".other.exr.{dead}.{'d' * 12}.tmp",
            tmp_path / f".out.exr.{dead}.notours.tmp", tmp_path / "out.exr.tmp"]
    for p in [stale, old_live] + keep:
        p.write_bytes(b"x")
    past = time.time() - U.STALE_TMP_AGE_S - 10
    os.utime(old_live, (past, past))
    removed = U.clean_stale_temporaries(target)
    assert sorted(removed) == sorted([stale, old_live])
    assert all(p.exists() for p in keep)


def test_stale_temporaries_of_every_name_are_removed_in_one_scan(tmp_path):
    """clean_stale_temporaries_in: the same rule for every name in the folder at once (dead
    writer or older than STALE_TMP_AGE_S); live writers' and look-alike files are kept."""
    dead, alive = _dead_pid(), os.getppid()
    stale = [tmp_path / f".a.exr.{dead}.{'a' * 12}.tmp", tmp_path / f".b.png.{dead}.{'b' * 12}.tmp"]
    old_live = tmp_path / f".c.exr.{alive}.{'c' * 12}.tmp"
    keep = [tmp_path / f".d.exr.{alive}.{'d' * 12}.tmp", tmp_path / f".e.exr.{dead}.notours.tmp",
            tmp_path / "f.exr.tmp", tmp_path / "g.exr"]
    for p in stale + [old_live] + keep:
        p.write_bytes(b"x")
    past = time.time() - U.STALE_TMP_AGE_S - 10
    os.utime(old_live, (past, past))
    assert sorted(U.clean_stale_temporaries_in(tmp_path)) == sorted(stale + [old_live])
    assert all(p.exists() for p in keep)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="zombies are read from /proc")
def test_a_zombie_writer_counts_as_gone(tmp_path):
    """A writer killed but not yet reaped (a zombie: an orphan in a container whose init does
    not reap stays one) writes nothing more, so its temporary is stale; a live one is kept."""
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        deadline = time.monotonic() + 30
        while open(f"/proc/{zombie.pid}/stat", "rb").read().rpartition(b")")[2].split()[0] \
                != b"Z":                                    # exited, not reaped (no wait yet)
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert not U._pid_alive(zombie.pid) and U._pid_alive(live.pid)
        target = tmp_path / "out.exr"
        gone = tmp_path / f".out.exr.{zombie.pid}.{'e' * 12}.tmp"
        kept = tmp_path / f".out.exr.{live.pid}.{'f' * 12}.tmp"
        for p in (gone, kept):
            p.write_bytes(b"x")
        assert U.clean_stale_temporaries(target) == [gone] and kept.exists()
    finally:
        live.kill()
        live.wait()
        zombie.wait()


def test_check_writable(tmp_path):
    """A new file in a folder (existing or to be made), or an existing file: accepted. A
    directory, a parent that is a file, a folder that cannot be written: refused, naming it."""
    assert U.check_writable(tmp_path / "a.exr") == tmp_path / "a.exr"
    assert U.check_writable(tmp_path / "new" / "deeper" / "a.exr")
    (tmp_path / "f").write_text("x")
    assert U.check_writable(tmp_path / "f")
    with pytest.raises(ValueError, match="is a directory"):
        U.check_writable(tmp_path)
    with pytest.raises(ValueError, match="is a file, not a folder"):
        U.check_writable(tmp_path / "f" / "a.exr")
    with pytest.raises(ValueError, match="not writable"):
        U.check_writable("/proc/a.exr")
    with pytest.raises(ValueError, match="file name is 300 bytes"):
        U.check_writable(tmp_path / ("a" * 300))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_available_memory_respects_the_address_space_limit():
    """available_memory() never exceeds what RLIMIT_AS still allows the process."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = U._held_memory()[0]
    assert vm is not None
    try:
        resource.setrlimit(resource.RLIMIT_AS, (vm + (256 << 20), hard))
        assert U.available_memory() <= 256 << 20
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert U.available_memory() > 0
