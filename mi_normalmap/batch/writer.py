"""A sweep's frames written by a child process, so that encoding never holds the sweep's GIL.

Why (docs/batch.md, "Where the rotation sweep's 20 % goes"): OpenEXR's Python ``File.write``
holds the GIL while it encodes (~5 ms per 256 x 256 frame), and a sweep's render loop needs the
GIL between its kernels; a writer *thread* then stalls the renders. :class:`WriterProcess`
moves the encoding into another interpreter: the sweep's writer thread only sends the pixels
over a socket and waits for the reply, both of which release the GIL.

How the child is made, and why so:

* ``subprocess.Popen([sys.executable, "-c", ...])`` (an exec'd interpreter, not a
  ``multiprocessing`` fork): a fork of the sweep would copy a process whose Dr.Jit / LLVM
  threads hold locks the child could never release, and would inherit the folder lock's file
  descriptor (an orphan would keep the folder locked). ``Popen`` closes every descriptor but
  the socket (``close_fds``), and, unlike a ``multiprocessing`` spawn or forkserver context,
  does not import the user's main module in the child (an unguarded script would run again).
  The start costs ~0.25 s of wall time and ~0.3 s of CPU time (numpy and OpenEXR imports; the
  child imports neither Mitsuba nor Dr.Jit); it overlaps the first renders: until the child
  says it is ready, frames are written in this process as before (``wait=False``). So that a
  short sweep does not pay it, ``writer="auto"`` starts a child only for :data:`MIN_JOBS` or
  more jobs to render, and only in GPU variants (:func:`auto_uses_process`: on a CPU variant
  the render already uses every core, and the process measured no better than the thread).
* The child lives in its own process group (a Ctrl-C at the terminal reaches the sweep only;
  the child also ignores SIGINT), so the sweep decides when it stops: after a Ctrl-C the frame
  being written is finished and renamed, then the child is told to stop (its socket closes).
* On Linux the child asks the kernel for SIGKILL when its parent dies
  (``prctl(PR_SET_PDEATHSIG)``) and checks that its parent did not die before that: a killed
  sweep leaves no child writing into a folder a rerun may already own. (Elsewhere it stops at
  the end of the frame in hand: it sees its socket close.) The death signal follows the
  *thread* that started the child, so the sweep starts it from its own thread, which outlives
  it.
* A child that dies (killed, out of memory) is noticed on its socket (:class:`WriterDied`);
  the sweep then writes that frame and the rest itself (nothing is lost: the pixels are still
  in the sweep) and warns. A failing write in the child (disk full, ...) is sent back and
  raised in the sweep like a failing write in the sweep: the job's row says ``failed``.

Each file is written by the same code as in the sweep
(:func:`mi_normalmap.batch.frames.write_frame_files`: PNG preview first when asked, then the
EXR, each to a temporary file, ``fsync``, rename); the sweep appends a job's manifest row only
after the child has replied that its EXR is in place.

Test seam: :data:`FAULT_ENV` (an environment variable, which reaches the child where a
monkeypatch in the test process cannot): ``"raise:NAME"`` (writing job ``NAME`` raises
``OSError``), ``"kill:NAME"`` (the child writes half of ``NAME``'s EXR into its temporary
file, then SIGKILLs itself), ``"sleep:SECONDS"`` (the child sleeps before every write).
"""
from __future__ import annotations

import io
import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["FAULT_ENV", "MIN_JOBS", "WRITERS", "WriterDied", "WriterProcess", "auto_uses_process",
           "auto_writer"]

#: ``writer=`` of :func:`mi_normalmap.batch.render_sweep`: ``"auto"`` (see
#: :func:`auto_writer`), ``"inline"``, ``"process"``, ``"thread"``.
WRITERS = ("auto", "inline", "process", "thread")
#: Jobs to render from which ``writer="auto"`` starts a writer process. Its start costs ~0.3 s
#: of CPU time; the GIL it frees is worth ~5-10 ms per frame in the rotation sweep of
#: ``benchmarks/batch.py`` (47 ms frames): it pays off after some 30-60 frames.
MIN_JOBS = 32


def auto_uses_process(variant: str, jobs: int) -> bool:
    """Whether ``writer="auto"`` writes the ``jobs`` frames of a sweep in ``variant`` by a
    writer process: only in GPU variants (``cuda_*``), for :data:`MIN_JOBS` jobs or more.

    A CPU variant's render keeps every core busy (Dr.Jit's thread pool has one thread per
    core), so the child's work (the socket copy and the encoding, a few ms of CPU time per
    frame) is taken from the render whatever the GIL does: on 2 cores, three quiet runs of
    ``benchmarks/batch.py`` and ``benchmarks/batch_writer.py`` showed no consistent gain from
    the process, and more CPU time in every run (docs/batch.md). A GPU render leaves the CPU free, and there the GIL an
    in-process encoder holds delays the next kernel launches: that is the case the process is
    for (reasoned, not measured here: no GPU was lent). ``writer="process"`` forces it."""
    return variant.startswith("cuda") and jobs >= MIN_JOBS


def auto_writer(variant: str, jobs: int) -> str:
    """Who writes the files of a local sweep of ``jobs`` frames in ``variant`` with
    ``writer="auto"``: ``"process"`` where :func:`auto_uses_process`; ``"inline"`` in LLVM
    variants (the sweep's own thread writes frame ``k`` while the kernels of frame ``k + 1``
    run on Dr.Jit's threads: no second Python thread, so no GIL hand-over and no thread
    wake-up on CPUs the render keeps busy; docs/batch.md, "Speed"); ``"thread"`` elsewhere
    (scalar variants render in this thread, so only another thread overlaps the writes;
    GPU variants below :data:`MIN_JOBS` keep the thread they had: not measured on a GPU)."""
    if auto_uses_process(variant, jobs):
        return "process"
    return "inline" if variant.startswith("llvm") else "thread"
#: The test seam (module docstring).
FAULT_ENV = "MI_NORMALMAP_WRITER_FAULT"

_PR_SET_PDEATHSIG = 1
_CHILD = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
          "from mi_normalmap.batch.writer import _serve; _serve()")


class WriterDied(RuntimeError):
    """The writer process ended without replying (killed, crashed)."""


class WriterProcess:
    """One child process that writes frames (:func:`write_frame_files`) one at a time.

    Use from one thread at a time (the sweep's writer thread). Constructing it starts the
    child: do it in a thread that outlives the child (module docstring, the death signal);
    :meth:`write` sends a frame and waits for the reply;
    :meth:`close` stops the child and reaps it. ``wait_ready=False``: :meth:`ready` says
    ``False`` until the child has started (the caller writes those frames itself); ``True``:
    it waits for the start.
    """

    def __init__(self, wait_ready: bool = False):
        parent, child = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the folder holding mi_normalmap/
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]]
                                                      if env.get("PYTHONPATH") else []))
        kw = {"process_group": 0} if sys.version_info >= (3, 11) else {"start_new_session": True}
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _CHILD, str(child.fileno()), str(os.getpid())],
                pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, env=env, **kw)
        finally:
            child.close()
        from multiprocessing.connection import Connection

        self._conn = Connection(parent.detach())
        self._ready = False
        self._wait_ready = wait_ready
        self._dead: str | None = None
        self.pid = self._proc.pid

    def ready(self, wait: bool = False) -> bool:
        """Whether the child has started (imports done) and is alive; ``wait`` (or
        ``wait_ready`` given to the constructor): wait until it is (or has died)."""
        if self._ready or self._dead:
            return self._ready
        try:
            if wait or self._wait_ready or self._conn.poll(0):
                msg = self._conn.recv()
                self._ready = msg == ("ready", self.pid)
        except (EOFError, OSError):
            self._died()
        return self._ready

    def write(self, out_dir, name: str, image, meta: dict, *, preview: bool,
              compression: str) -> dict:
        """Write job ``name``'s files in the child; its EXR header (with ``png_sha256``).

        Raises:
            WriterDied: the child ended before replying (it may have renamed this frame's
                files into place or not: the sweep writes the frame again, the same bytes).
            Exception: what the write raised in the child (re-raised here).
        """
        if not self.ready(wait=True):
            raise WriterDied(self._dead)
        arr = np.ascontiguousarray(image, dtype=np.float32)
        try:
            self._conn.send((str(out_dir), name, meta, preview, compression, arr.shape))
            self._conn.send_bytes(memoryview(arr).cast("B"))
            status, value = self._conn.recv()
        except (EOFError, OSError):
            self._died()
            raise WriterDied(self._dead) from None
        if status == "error":
            raise value
        return value

    def try_write(self, out_dir, name: str, image, meta: dict, *, preview: bool,
                  compression: str) -> bool:
        """:meth:`write` if the child is ready: ``True`` once it has written the files;
        ``False`` when it is not ready (still starting, or ended: the caller writes them; the
        end warns once, ``RuntimeWarning``). The child's write errors are raised."""
        if not self.ready():
            return False
        try:
            self.write(out_dir, name, image, meta, preview=preview, compression=compression)
        except WriterDied as exc:
            import warnings

            warnings.warn(f"{exc} while writing {name}; this frame and the rest are written "
                          "by the sweep itself", RuntimeWarning, stacklevel=2)
            return False
        return True

    def _died(self) -> None:
        self._ready = False
        self._conn.close()
        try:
            code = self._proc.wait(timeout=10)  # reaped: its temporaries count as stale
        except subprocess.TimeoutExpired:
            self._proc.kill()
            code = self._proc.wait()
        how = f"signal {-code}" if code < 0 else f"exit status {code}"
        self._dead = f"the sweep's writer process (pid {self.pid}) ended ({how})"

    def close(self) -> None:
        """Stop the child and reap it. The sweep closes it between frames (no write in
        flight): a started child exits when it reads the end of its socket; one still
        starting (it was sent nothing) is killed, not waited for."""
        if not self._ready and not self._dead:
            self._proc.kill()
        if not self._conn.closed:
            self._conn.close()  # the child reads EOF and exits
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _die_with_parent(parent: int) -> None:
    """SIGKILL this process when ``parent`` dies (Linux); exit now if it already has."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:
        os._exit(0)


def _fault():
    action, _, arg = os.environ.get(FAULT_ENV, "").partition(":")
    return action, arg


def _half_then_die(path, write, **kw):
    """The ``kill:NAME`` fault in place of :func:`~mi_normalmap._util.atomic_write` for the
    EXR: half of the encoded file into its temporary, then SIGKILL (a writer killed
    mid-write leaves a partial temporary)."""
    from .. import _util

    def half(f):
        buf = io.BytesIO()
        write(buf)
        data = buf.getbuffer()
        f.write(data[: len(data) // 2])
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    return _util.atomic_write(path, half, **kw)


def _serve() -> None:
    """The child: ``argv = [-c, FD, PARENT_PID]``; write frames until the socket closes."""
    from multiprocessing.connection import Connection

    fd, parent = int(sys.argv[1]), int(sys.argv[2])
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import OpenEXR  # noqa: F401  imported before "ready": the first write pays nothing

    from . import frames
    from .frames import write_frame_files

    conn = Connection(fd)
    try:
        conn.send(("ready", os.getpid()))
    except OSError:  # the sweep was done before this process had started
        os._exit(0)
    action, arg = _fault()
    while True:
        try:
            out_dir, name, meta, preview, compression, shape = conn.recv()
            pixels = np.frombuffer(conn.recv_bytes(), dtype=np.float32).reshape(shape)
        except (EOFError, OSError):
            os._exit(0)
        if os.getppid() != parent:  # no death signal outside Linux
            os._exit(0)
        try:
            if action == "sleep":
                time.sleep(float(arg))
            if action == "raise" and arg == name:
                raise OSError(28, f"No space left on device (simulated by {FAULT_ENV})")
            if action == "kill" and arg == name:
                frames.atomic_write = _half_then_die
            reply = ("ok", write_frame_files(out_dir, name, pixels, meta, preview=preview,
                                             compression=compression))
        except Exception as exc:  # sent back, raised in the sweep
            try:
                pickle.dumps(exc)
                reply = ("error", exc)
            except Exception:
                reply = ("error", RuntimeError(f"{type(exc).__name__}: {exc}"))
        try:
            conn.send(reply)
        except OSError:
            os._exit(0)
