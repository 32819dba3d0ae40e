"""Hostile input never crashes the command line, never shows a traceback, never leaves a
partial output: a corpus of (verb, arguments, input file made here) cases.

Every case asserts the README's promise: exit status 2 (130 for an interrupt), exactly one
line on stderr that names the bad input, no traceback, and no output or temporary file left
behind. Two kinds of cases:

* **subprocess cases** (:data:`CASES`): anything that reaches Mitsuba, Dr.Jit, OpenEXR or
  Pillow, where a bug could be a segmentation fault, an abort, a hang or an out-of-memory
  kill. Each runs alone in a child process under a memory limit (``RLIMIT_AS``) and a time
  limit, so that such a failure fails its test instead of the test run. The children run
  concurrently (a few at a time; most of a child's time is the Mitsuba import), so the corpus
  costs seconds, not one import after the other.
* **in-process cases** (:data:`ARGUMENT_CASES`): option values refused while parsing the
  command line, before any file is read or any native code runs (a crash is impossible), run
  through ``cli.main`` with ``capsys``.

The property-based test at the end writes random-but-plausible broken PLY, OBJ, PNG and EXR
files (truncations, flipped bytes, out-of-range indices) and holds the command line to the
same promise, with a success (exit 0 and complete outputs) also allowed where the damage
left a valid file.
"""
from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mi_normalmap import cli
from tests import bad_files as bf
from tests.support import default_sigint

#: Address-space limit of a child: a render of the 16x16 test scenes needs well under 1 GiB;
#: an unchecked 20000x20000 film or 100000^2 texture needs tens of GiB and fails fast.
CHILD_MEMORY = 3 << 30
#: Wall-clock limit of a child (a case normally takes 1-3 s, more on a loaded machine).
CHILD_TIMEOUT_S = 90
#: Children run at once (the machine has 2 cores; children mostly wait on imports).
CONCURRENCY = 3


def _limits() -> None:  # runs in the child, before exec
    resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY, CHILD_MEMORY))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    default_sigint()          # Ctrl-C reaches the child however the suite was started


def run_cli(args, cwd: Path, variant: str = "scalar_rgb", timeout: float = CHILD_TIMEOUT_S):
    """``mi-normalmap ARGS`` in a child process with the limits; returns CompletedProcess."""
    env = dict(os.environ, MI_NORMALMAP_VARIANT=variant, PYTHONFAULTHANDLER="")
    env.pop("PYTHONFAULTHANDLER")
    return subprocess.run([sys.executable, "-m", "mi_normalmap.cli", *map(str, args)],
                          cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=_limits)


def leftovers(folder: Path) -> list[str]:
    """Temporaries (``.*.tmp``) anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*.tmp"))


def assert_one_line_error(rc: int, stderr: str, names: str, expect_rc: int = 2) -> str:
    """The promise: status ``expect_rc``, one stderr line naming ``names``, no traceback."""
    assert rc == expect_rc, f"exit status {rc} (expected {expect_rc}); stderr:\n{stderr}"
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"{len(lines)} stderr lines:\n{stderr}"
    assert lines[0].startswith("mi-normalmap"), lines[0]  # argparse: "mi-normalmap VERB: error"
    assert names in lines[0], (names, lines[0])
    return lines[0]


# ---------------------------------------------------------------------------------------
# the corpus
# ---------------------------------------------------------------------------------------
@dataclass
class Case:
    """``make(folder)`` writes the inputs into ``folder`` and returns ``(args, named)``:
    the verb and its arguments, and the text (the bad input's name) the error must contain.
    ``outputs``: paths (relative to the folder) that must not exist afterwards; ``also``:
    more text the line must contain."""

    id: str
    make: Callable[[Path], tuple[list, str]]
    outputs: tuple[str, ...] = ("out.exr", "out.png")
    also: tuple[str, ...] = ()
    variant: str = "scalar_rgb"
    expect_rc: int = 2
    named: str | None = None  # overrides what make() says the line must name


def _render(scene_path: Path, *extra) -> list:
    name = scene_path if not scene_path.is_absolute() else scene_path.name
    return ["render", name, "-o", "out.exr", "-q", *extra]


def _mesh_case(make_mesh, kind=None):
    def make(d: Path):
        mesh = make_mesh(d)
        return _render(bf.mesh_scene(d, mesh, kind)), mesh.name
    return make


def _map_case(make_map, bsdf="tangentnormalmap", extra=""):
    def make(d: Path):
        image = make_map(d)
        return _render(bf.normalmap_scene(d, image, bsdf, extra)), image.name
    return make


def _good_scene(d: Path) -> Path:
    return bf.mesh_scene(d, bf.ply(d))


def _convert_case(mtl_extra: str, obj_text: str = bf.GOOD_OBJ, make_images=None):
    def make(d: Path):
        if make_images:
            make_images(d)
        (d / "model.mtl").write_text("newmtl m\nKd 0.5 0.5 0.5\n" + mtl_extra)
        model = bf.obj(d, "mtllib model.mtl\nusemtl m\n" + obj_text, "model.obj")
        return ["convert", model.name, "-o", "out.xml"], None
    return make


def _unicode_case(d: Path):
    """A bad mesh in a folder and files with non-ASCII names, given by a relative path."""
    sub = d / "ünïcødé ✓"
    sub.mkdir()
    mesh = bf.ply_bad_index(sub, 7, "méš ✓.ply")
    scene = bf.mesh_scene(sub, mesh, name="scène.xml")
    return _render(scene.relative_to(d)), "méš ✓.ply"


CASES = [
    # --- the scene file itself
    Case("render-missing-scene", lambda d: (_render(d / "nope.xml"), "nope.xml")),
    Case("render-empty-scene", lambda d: (_render(bf.raw(d, "empty.xml", "")), "empty.xml")),
    Case("render-malformed-xml", lambda d: (_render(bf.raw(
        d, "bad.xml", "<scene version='3.0.0'><shape type='ply'>")), "bad.xml")),
    Case("render-directory-as-scene", lambda d: ((d / "scenes").mkdir() or
                                                  ["render", "scenes", "-o", "out.exr"],
                                                  "scenes"), also=("directory",)),
    # --- meshes the scene references (a PLY index of 1e9 crashed Mitsuba 3.9.1)
    Case("render-ply-index-1e9", _mesh_case(lambda d: bf.ply_bad_index(d, 10 ** 9)),
         also=("1000000000",)),
    Case("render-ply-index-1e9-llvm", _mesh_case(lambda d: bf.ply_bad_index(d, 10 ** 9)),
         variant="llvm_ad_rgb"),
    Case("render-ply-index-99", _mesh_case(lambda d: bf.ply_bad_index(d, 99)), also=("99",)),
    Case("render-ply-index-negative", _mesh_case(lambda d: bf.ply_bad_index(d, -1)),
         also=("-1",)),
    Case("render-ply-truncated", _mesh_case(lambda d: bf.truncated(bf.ply(d), 0.9))),
    Case("render-ply-empty", _mesh_case(lambda d: bf.raw(d, "mesh.ply", b""))),
    Case("render-ply-ascii-out-of-range", _mesh_case(
        lambda d: bf.ascii_ply(d, "0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n")), also=("5",)),
    Case("render-obj-index-out-of-range", _mesh_case(
        lambda d: bf.obj(d, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"))),
    Case("render-serialized-index-out-of-range", _mesh_case(
        lambda d: bf.serialized(d, faces=((0, 1, 40),)))),
    Case("render-serialized-not-serialized", _mesh_case(
        lambda d: bf.raw(d, "mesh.serialized", b"\x00" * 64))),
    # --- normal maps
    Case("render-normalmap-1-channel-8bit", _map_case(lambda d: bf.png(d, channels=1)),
         also=("channel",)),
    Case("render-normalmap-1-channel-16bit-builtin",
         _map_case(lambda d: bf.png(d, channels=1, bits=16), bsdf="normalmap"),
         also=("channel",), variant="llvm_ad_rgb"),
    Case("render-normalmap-corrupt-png", _map_case(lambda d: bf.png_corrupt(d))),
    Case("render-normalmap-truncated-png",
         _map_case(lambda d: bf.truncated(bf.png_corrupt(d, size=64), 0.6))),
    Case("render-normalmap-not-an-image",
         _map_case(lambda d: bf.raw(d, "normal.png", "hello"))),
    Case("render-strength-nan", _map_case(lambda d: bf.png(d), extra=
                                          '<float name="strength" value="nan"/>'),
         also=("strength",), named="scene.xml"),
    # --- film and preview
    Case("render-film-width-0", lambda d: (_render(_good_scene(d), "-D", "width=0"), "width=0")),
    Case("render-film-too-large", lambda d: (_render(_good_scene(d), "-D", "width=200000",
                                                     "-D", "height=200000"), "200000x200000"),
         also=("GiB",)),
    Case("render-exposure-overflow", lambda d: (_render(_good_scene(d), "--exposure", "1e6"),
                                                "--exposure")),
    # --- outputs that cannot be written (checked before the render)
    Case("render-output-unwritable-folder",
         lambda d: (["render", _good_scene(d).name, "-o", "/proc/out.exr", "-q"], "/proc"),
         also=("not writable",)),
    Case("render-output-is-directory",
         lambda d: ((d / "out.exr").mkdir() or
                    ["render", _good_scene(d).name, "-o", "out.exr", "-q"], "out.exr"),
         outputs=("out.png",), also=("directory",)),
    Case("render-output-parent-is-file",
         lambda d: (bf.raw(d, "file", "x") and
                    ["render", _good_scene(d).name, "-o", "file/out.exr", "-q"], "file"),
         outputs=("file/out.exr",), also=("not a folder",)),
    Case("render-unicode-paths", _unicode_case),
    # --- compare
    Case("compare-missing", lambda d: (["compare", bf.exr(d).name, "nope.exr"], "nope.exr"),
         outputs=()),
    Case("compare-not-an-exr", lambda d: (["compare", bf.exr(d).name, bf.png(d).name],
                                          "normal.png"), outputs=()),
    Case("compare-truncated-exr",
         lambda d: (["compare", bf.exr(d).name, bf.truncated(bf.exr(d, "b.exr"), 0.7).name],
                    "b.exr"), outputs=()),
    Case("compare-all-nan",
         lambda d: (["compare", bf.exr(d).name,
                     bf.exr(d, "b.exr", np.full((8, 8, 3), np.nan, np.float32)).name, "-o",
                     "err"], "b.exr"), outputs=("err.exr", "err.png"), also=("finite",)),
    Case("compare-channel-names-differ",
         lambda d: (["compare", bf.exr(d).name,
                     bf.exr(d, "xyz.exr", channels=["X", "Y", "Z"]).name], "xyz.exr"),
         outputs=(), also=("X,Y,Z",)),
    Case("compare-size-differs",
         lambda d: (["compare", bf.exr(d).name,
                     bf.exr(d, "b.exr", np.ones((4, 8, 3), np.float32)).name], "b.exr"),
         outputs=()),
    # --- convert
    Case("convert-ply-input", lambda d: (["convert", bf.ply(d).name, "-o", "out.xml"],
                                         "mesh.ply"), outputs=("out.xml",), also=("OBJ",)),
    Case("convert-corrupt-normal-map",
         _convert_case("map_Bump normal.png\n", make_images=lambda d: bf.png_corrupt(d)),
         outputs=("out.xml", "out_m.ply")),
    Case("convert-1-channel-normal-map",
         _convert_case("map_Bump normal.png\n", make_images=lambda d: bf.png(d, channels=1)),
         outputs=("out.xml", "out_m.ply")),
    Case("convert-obj-index-out-of-range",
         _convert_case("", obj_text="v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n"),
         outputs=("out.xml", "out_m.ply")),
    # --- tangents
    Case("tangents-ply-index-out-of-range",
         lambda d: (["tangents", bf.ply_bad_index(d, 10 ** 9).name, "-o", "out.ply"],
                    "mesh.ply"), outputs=("out.ply",)),
    Case("tangents-obj-truncated",
         lambda d: (["tangents", bf.obj(d, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2").name, "-o",
                     "out.ply"], "mesh.obj"), outputs=("out.ply",)),
    # --- textures (the size check must come before any allocation)
    Case("textures-size-too-large", lambda d: (["textures", "tex", "--size", "100000"],
                                               "--size 100000"),
         outputs=("tex/brick_diffuse.png", "tex")),
]


def _named(case: Case, d: Path, args, named):
    """Convert cases name the file of their own (model / image); find it from the args."""
    if case.named is not None:
        return case.named
    if named is not None:
        return named
    return {"convert-corrupt-normal-map": "normal.png", "convert-1-channel-normal-map":
            "normal.png", "convert-obj-index-out-of-range": "model.obj"}[case.id]


@dataclass
class Outcome:
    rc: int
    stderr: str
    folder: Path
    named: str
    seconds: float
    extra: dict = field(default_factory=dict)


@pytest.fixture(scope="module")
def outcomes(request, tmp_path_factory) -> dict[str, Outcome]:
    """Run the selected cases' children concurrently, once per module."""
    selected = {item.callspec.params["case"].id for item in request.session.items
                if item.originalname == "test_bad_input_case" and hasattr(item, "callspec")}
    root = tmp_path_factory.mktemp("bad_input")

    def one(case: Case) -> tuple[str, Outcome]:
        d = root / case.id
        d.mkdir()
        start = time.perf_counter()
        try:
            args, named = case.make(d)
            named = _named(case, d, args, named)
        except Exception as exc:  # a broken maker fails its own case only
            return case.id, Outcome(f"maker failed: {exc!r}", "", d, "", 0.0)
        try:
            proc = run_cli(args, d, case.variant)
            rc, err = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired as exc:
            rc, err = "timeout", str(exc)
        return case.id, Outcome(rc, err, d, named, time.perf_counter() - start)

    with ThreadPoolExecutor(CONCURRENCY) as pool:
        return dict(pool.map(one, [c for c in CASES if c.id in selected]))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_case(case: Case, outcomes):
    """Exit status 2, one stderr line naming the bad input, no traceback, nothing written."""
    out = outcomes[case.id]
    print(f"{case.id}: {out.seconds:.1f} s")
    line = assert_one_line_error(out.rc, out.stderr, out.named, case.expect_rc)
    for needle in case.also:
        assert needle in line, (needle, line)
    for rel in case.outputs:
        p = out.folder / rel
        assert not (p.exists() and p.is_file()) and not (rel == "tex" and p.exists()), \
            f"{rel} was written: {line}"
    assert not leftovers(out.folder), leftovers(out.folder)


def test_corpus_covers_every_verb_that_reads_files():
    """The corpus reaches each verb that takes an input file."""
    verbs = set()
    for case in CASES:
        src = case.id.split("-")[0]
        verbs.add(src)
    assert {"render", "compare", "convert", "tangents", "textures"} <= verbs


# ---------------------------------------------------------------------------------------
# interrupt, stale temporaries, long names: one child each
# ---------------------------------------------------------------------------------------
def test_ctrl_c_is_one_line_exit_130_and_leaves_nothing(tmp_path):
    """SIGINT during a render: exit 130, one line, neither the EXR nor the PNG nor a
    temporary is left."""
    scene = bf.mesh_scene(tmp_path, bf.ply(tmp_path))
    env = dict(os.environ, MI_NORMALMAP_VARIANT="scalar_rgb")
    proc = subprocess.Popen([sys.executable, "-m", "mi_normalmap.cli", "render", scene.name,
                             "-o", "out.exr", "--spp", "100000000", "--passes", "100000000"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_limits)
    try:
        deadline = time.monotonic() + CHILD_TIMEOUT_S
        # wait until the child has imported Mitsuba and started rendering: its CPU time grows
        time.sleep(3.0)
        while time.monotonic() < deadline and proc.poll() is None:
            with open(f"/proc/{proc.pid}/stat") as f:
                utime = int(f.read().rsplit(")", 1)[1].split()[11])
            if utime > 150:  # clock ticks (1.5 s of CPU): well into the render loop
                break
            time.sleep(0.3)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=CHILD_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert_one_line_error(proc.returncode, err, "interrupted", expect_rc=130)
    assert not (tmp_path / "out.exr").exists() and not (tmp_path / "out.png").exists()
    assert not leftovers(tmp_path)


def test_stale_temporaries_of_a_killed_run_are_cleaned_and_long_names_work(tmp_path):
    """A temporary left by a dead writer is removed by the next render of that output; a
    live writer's temporary and another output's are kept; a 250-byte output name works
    (its temporary is shortened to fit NAME_MAX)."""
    scene = bf.mesh_scene(tmp_path, bf.ply(tmp_path))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    dead_pid = int(dead.stdout)
    name = "x" * 246 + ".exr"  # 250 bytes; the temporary would have been 269
    stale = tmp_path / f".{name[:200]}~.{dead_pid}.{'a' * 12}.tmp"
    live = tmp_path / f".{name[:200]}~.{os.getpid()}.{'b' * 12}.tmp"
    other = tmp_path / f".other.exr.{dead_pid}.{'c' * 12}.tmp"
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    from mi_normalmap._util import _tmp_prefix

    prefix = _tmp_prefix(name, os.pathconf(tmp_path, "PC_NAME_MAX"))
    stale = stale.with_name(f".{prefix}.{dead_pid}.{'a' * 12}.tmp")
    live = live.with_name(f".{prefix}.{os.getpid()}.{'b' * 12}.tmp")
    for p in (stale, live):
        p.write_bytes(b"partial")
    proc = run_cli(["render", scene.name, "-o", name, "-q"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / name).is_file() and (tmp_path / name).with_suffix(".png").is_file()
    assert not stale.exists()
    assert live.exists() and other.exists()


# ---------------------------------------------------------------------------------------
# in-process: refused while parsing options, before any file is read
# ---------------------------------------------------------------------------------------
ARGUMENT_CASES = [
    (["render", "s.xml", "-o", "out.exr", "--spp", "0"], "--spp 0"),
    (["render", "s.xml", "-o", "out.exr", "--passes", "0"], "--passes 0"),
    (["render", "s.xml", "-o", "out.png"], "out.png"),
    (["render", "s.xml", "-o", "out.exr", "-D", "novalue"], "novalue"),
    (["render", "s.xml", "-o", "out.exr", "--exposure", "nan"], "--exposure nan"),
    (["render", "s.xml", "-o", "out.exr", "--exposure", "inf"], "--exposure inf"),
    (["render", "s.xml", "-o", "out.exr", "--spp", "many"], "many"),
    (["convert", "m.obj", "-o", "out.txt"], "out.txt"),
    (["convert", "m.obj", "-o", "out.xml", "--width", "0"], "0"),
    (["textures", "t", "--size", "2"], "size"),
    (["tangents", "m.obj", "-o", "o.ply", "--method", "magic"], "magic"),
    (["compare", "only-one.exr"], "compare"),
    (["frobnicate"], "frobnicate"),
]


@pytest.mark.parametrize("argv, named", ARGUMENT_CASES, ids=[" ".join(a) for a, _ in
                                                              ARGUMENT_CASES])
def test_bad_option_in_process(argv, named, tmp_path, monkeypatch, capsys):
    """An option value refused before any work: one line naming it, exit 2."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.xml").write_text(bf.SCENE.format(shape=""))
    (tmp_path / "m.obj").write_text(bf.GOOD_OBJ)
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own errors exit through parser.exit
        rc = exc.code
    err = capsys.readouterr().err
    assert_one_line_error(rc, err, named)
    assert not [p for p in tmp_path.iterdir() if p.name not in ("s.xml", "m.obj")]


def test_compare_fail_on_nonfinite_exits_1_and_says_so(tmp_path, capsys):
    """compare: NaN/Inf pixels are counted and left out; --fail-on-nonfinite exits 1."""
    a = np.ones((8, 8, 3), np.float32)
    b = a.copy()
    b[0, 0, 1] = np.nan
    b[3, 3] = np.inf
    bf.exr(tmp_path, "a.exr", a)
    bf.exr(tmp_path, "b.exr", b)
    for flag, expect in (([], 0), (["--fail-on-nonfinite"], 1)):
        rc = cli.main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "b.exr"), *flag])
        out, err = capsys.readouterr()
        assert rc == expect
        assert "rmse=0 " in out and "62 pixels, 2 non-finite pixel(s) excluded" in out
        assert err.count("\n") == 1 and "2 pixel(s)" in err and "b.exr" in err


def test_compare_matches_channels_by_name(tmp_path, capsys):
    """The same channels stored in another order are compared by name, not position."""
    rgb = np.random.default_rng(0).random((4, 4, 3)).astype(np.float32)
    bf.exr(tmp_path, "a.exr", rgb)
    bf.exr(tmp_path, "b.exr", rgb[:, :, ::-1].copy(), channels=["B", "G", "R"])
    bf.exr(tmp_path, "c.exr", rgb, channels=["B", "G", "R"])
    assert cli.main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "b.exr")]) == 0
    assert "rmse=0 " in capsys.readouterr().out
    assert cli.main(["compare", str(tmp_path / "a.exr"), str(tmp_path / "c.exr")]) == 0
    assert "rmse=0 " not in capsys.readouterr().out


# ---------------------------------------------------------------------------------------
# property-based: random damage to good files
# ---------------------------------------------------------------------------------------
def _damage(data: bytes, kind: str, at: float, value: int) -> bytes:
    """Truncate at fraction ``at``, flip the byte there, or overwrite 4 bytes with ``value``."""
    i = min(len(data) - 1, int(at * len(data)))
    if kind == "truncate":
        return data[:i]
    if kind == "flip":
        return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
    return data[:i] + (value & 0xFFFFFFFF).to_bytes(4, "little") + data[i + 4:]


def _good_input(d: Path, fmt: str) -> tuple[Path, list]:
    """The good file of format ``fmt`` and the command that reads it."""
    if fmt == "ply":
        mesh = bf.ply(d, faces=((0, 1, 2), (0, 2, 1)))
        return mesh, _render(bf.mesh_scene(d, mesh))
    if fmt == "obj":
        mesh = bf.obj(d, bf.GOOD_OBJ)
        return mesh, _render(bf.mesh_scene(d, mesh))
    if fmt == "png":
        image = bf.png(d, size=16)
        return image, _render(bf.normalmap_scene(d, image))
    image = bf.exr(d, "b.exr", np.ones((8, 8, 3), np.float32))
    bf.exr(d, "a.exr")
    return image, ["compare", "a.exr", "b.exr", "-o", "out"]


@settings(max_examples=6, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(fmt=st.sampled_from(["ply", "obj", "png", "exr"]),
       kind=st.sampled_from(["truncate", "flip", "int"]),
       at=st.floats(0.0, 1.0), value=st.sampled_from([-1, 3, 99, 10 ** 9, 2 ** 31 - 1]))
def test_randomly_damaged_files_never_crash(tmp_path_factory, fmt, kind, at, value):
    """A damaged PLY/OBJ/PNG/EXR is either read (exit 0, complete outputs) or refused with
    exit 2 and one line; never a crash, a traceback or a partial output."""
    d = tmp_path_factory.mktemp(f"damaged_{fmt}")
    path, args = _good_input(d, fmt)
    path.write_bytes(_damage(path.read_bytes(), kind, at, value))
    proc = run_cli(args, d)
    outputs = [d / "out.exr", d / "out.png"]
    assert proc.returncode in (0, 2), (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    if proc.returncode == 2:
        assert_one_line_error(proc.returncode, proc.stderr, "")
        assert not any(p.exists() for p in outputs)
    else:
        assert all(p.is_file() and p.stat().st_size > 0 for p in outputs), proc.stdout
    assert not leftovers(d)
