"""The ``mi-normalmap`` command line.

Verbs::

    mi-normalmap render SCENE.xml -o OUT.exr [--spp N] [--variant V] [-D name=value ...]
    mi-normalmap sweep SCENE.xml -o OUT_DIR (--param NAME --values 0:360:12 | --jobs FILE)
    mi-normalmap compare A.exr B.exr [-o err.exr]
    mi-normalmap tangents MESH -o OUT [--method mikktspace|average|per_face|mitsuba]
    mi-normalmap convert MODEL.obj|MODEL.gltf|MODEL.glb -o SCENE.xml [--mesh-dir DIR]
    mi-normalmap textures OUTDIR [--size N] [--seed S]
    mi-normalmap meshes OUTDIR              # the chapter's PLY meshes (MikkTSpace tangents)
    mi-normalmap sample-model OUTDIR        # the sample barrel (OBJ + MTL + textures)
    mi-normalmap demo [--out DIR]           # the brick wall against the analytic reference
    mi-normalmap recover SCENE.xml --images DIR --lights lights.json -o map.exr [--truth map.png]
                 [--time-limit S] [--checkpoint state.npz]
    mi-normalmap doctor [--check]

A user's mistake (missing file, malformed XML, unknown plugin parameter, unreadable texture,
bad option value, an output that cannot be written, a film too large for memory) prints one
line on stderr, ``mi-normalmap: error: ...``, and exits with status 2; never a traceback
(Mitsuba's and Dr.Jit's ``RuntimeError`` and an ``OverflowError`` or ``MemoryError`` count as
such mistakes). Ctrl-C prints one line and exits with status 130. What is checked before any
work is listed in docs/validation.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser"]


def _one_line(exc, **kwargs) -> str:
    # imported on use: ``_util`` imports numpy, which must not be loaded before main() has
    # chosen the BLAS threads (:func:`_one_blas_thread`)
    from ._util import one_line

    return one_line(exc, **kwargs)


#: Commands that do no linear algebra on large matrices (their numpy work is element-wise).
_NO_BLAS_COMMANDS = ("tangents", "convert")


def _one_blas_thread(argv: list[str]) -> None:
    """For ``tangents`` and ``convert``, start numpy's OpenBLAS with one thread.

    OpenBLAS starts a thread per core when numpy is imported, and each one spins for about
    0.1 s before it sleeps: on a 2-core machine that is a core taken from the command's
    start (imports, the backend probe, the parse) for nothing, since these commands make no
    BLAS call (measured: benchmarks/tangents_cli.py, docs/tangents.md). Only before numpy is
    imported and only where the user has not chosen (``$OPENBLAS_NUM_THREADS`` set wins);
    the backend probe's child process inherits it.
    """
    if "numpy" in sys.modules or not argv or argv[0] not in _NO_BLAS_COMMANDS:
        return
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if var in os.environ:
            return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def _probe_at_start(argv: list[str]) -> None:
    """Start the backend probe (:func:`_probe_early`) as the first thing ``tangents`` and
    ``convert`` of an OBJ (without a chosen variant) do, before the parser and its imports: the probe
    is a child process of ~0.3 s that the tangents wait for, and with a PLY input the parse
    ends before it does. The command's own :func:`_probe_early` then finds it running."""
    if not argv or argv[0] not in _NO_BLAS_COMMANDS or {"-h", "--help"} & set(argv):
        return
    from .variant import ENV_VAR

    if argv[0] == "convert" and (os.environ.get(ENV_VAR) or any(
            a == "--variant" or a.startswith("--variant=") for a in argv)
            or not any(a.lower().endswith(".obj") for a in argv[1:])):
        return                     # (glTF: tangents only when the file has none)
    _probe_early()

EXIT_USAGE = 2


class UserError(Exception):
    """An error caused by the command's input; reported as one line, exit status 2."""


def _parse_defines(items: list[str]) -> dict[str, str]:
    params: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"-D {item!r}: expected name=value (e.g. -D spp=64)")
        params[name.strip()] = value
    return params


def _scene_file(name: str) -> Path:
    """The scene file ``name``; failing that, the shipped scene of that name (``brickwall`` or
    ``brickwall.xml``, from :func:`mi_normalmap._util.shipped_scenes_dir`), so that an installed
    package renders its scenes from any directory."""
    from ._util import shipped_scenes_dir

    path = Path(name)
    if path.is_file():
        return path
    shipped = shipped_scenes_dir()
    candidate = shipped / (path.name if path.suffix.lower() == ".xml" else f"{path.name}.xml")
    if path.parent == Path(".") and candidate.is_file():
        return candidate
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not a scene file")
    names = ", ".join(sorted(p.stem for p in shipped.glob("*.xml")))
    raise UserError(f"scene file not found: {path} (shipped scenes: {names})")


def _writable(path: Path, option: str) -> None:
    """Refuse an output path that cannot be written, before any work."""
    from ._util import check_writable

    try:
        check_writable(path, option)
    except ValueError as exc:
        raise UserError(_one_line(exc)) from None


def _check_exposure(exposure: float) -> None:
    from .images import MAX_EXPOSURE

    if not (abs(exposure) <= MAX_EXPOSURE):  # also catches NaN
        raise UserError(f"--exposure {exposure:g}: must be a number of stops between "
                        f"{-MAX_EXPOSURE:g} and {MAX_EXPOSURE:g}")


class _warnings_as_lines:
    """Show the warnings raised inside as ``mi-normalmap: warning: ...`` lines, once each."""

    def __enter__(self):
        import warnings

        self._catch = warnings.catch_warnings(record=True)
        self._caught = self._catch.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._catch.__exit__(*exc)
        seen = set()
        for w in self._caught:
            line = _one_line(w.message)
            if line not in seen:
                seen.add(line)
                print(f"mi-normalmap: warning: {line}", file=sys.stderr)
        return False


def _activate(variant: str | None) -> str:
    from . import plugins, variant as _variant

    try:
        name = _variant.set_variant(variant)
    except (ValueError, RuntimeError) as exc:
        # set_variant names its source: "variant..." (our --variant) or "$MI_NORMALMAP_VARIANT".
        message = _one_line(exc)
        raise UserError("--" + message if message.startswith("variant") else message) from exc
    plugins.register()
    return name


# --------------------------------------------------------------------------------------
# verbs
# --------------------------------------------------------------------------------------
def _cmd_render(args: argparse.Namespace) -> int:
    scene = _scene_file(args.scene)
    out = Path(args.output)
    if out.suffix.lower() != ".exr":
        raise UserError(f"-o {out}: the output must be an .exr file (a .png preview is written beside it)")
    if args.spp is not None and args.spp < 1:
        raise UserError(f"--spp {args.spp}: must be a positive integer")
    if args.passes is not None and args.passes < 1:
        raise UserError(f"--passes {args.passes}: must be a positive integer")
    _check_exposure(args.exposure)
    for target in (out, out.with_suffix(".png")):
        _writable(target, "-o")
    params = _parse_defines(args.define)
    from .scene_checks import check_scene_file

    with _warnings_as_lines():  # before Mitsuba is imported: a bad mesh is refused at once
        check_scene_file(scene, params)
    variant = _activate(args.variant)
    from . import render

    with _warnings_as_lines():
        result = render.render_to_files(scene, out, spp=args.spp, seed=args.seed, params=params,
                                        exposure=args.exposure, passes=args.passes,
                                        progress=not args.quiet)
    height, width = result.image.shape[:2]
    print(f"{result.exr_path}  ({width}x{height}, {result.spp} spp, {variant}, "
          f"{result.render_time_s:.2f} s); preview {result.png_path}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    scene = _scene_file(args.scene)
    if args.spp is not None and args.spp < 1:
        raise UserError(f"--spp {args.spp}: must be a positive integer")
    from . import batch

    if (args.jobs is None) == (args.param is None):
        raise UserError("sweep: give either --jobs FILE or --param NAME --values VALUES")
    if args.param is not None:
        if args.values is None:
            raise UserError(f"--param {args.param}: needs --values (e.g. 0:360:12)")
        jobs = batch.values_to_jobs(args.param, batch.parse_values(args.values))
    else:
        jobs = batch.load_job_file(args.jobs)
    params = _parse_defines(args.define)
    executor = args.scheduler
    variant = _activate(args.variant)  # the workers' variant too, part of the resume key
    spp = args.spp
    if spp is None:  # the scene's own sample count
        from .render import load_scene

        spp = int(load_scene(scene, params).sensors()[0].sampler().sample_count())
    try:
        manifest = batch.render_sweep(scene, jobs, args.output, spp=spp, seed=args.seed,
                                      params=params, executor=executor, variant=variant,
                                      force=args.force, keep_going=args.keep_going,
                                      reference=args.reference, progress=not args.quiet,
                                      preview=args.preview, compression=args.exr_compression,
                                      outputs=args.outputs, writer=args.writer,
                                      freeze="auto" if args.freeze is None else args.freeze)
    except KeyError as exc:  # an unknown traverse name
        raise UserError(exc.args[0] if exc.args else str(exc)) from None
    if not args.quiet:
        print(manifest.table())
    print(manifest.summary())
    return 0 if manifest.ok else 1


def _cmd_compare(args: argparse.Namespace) -> int:
    from . import images
    import numpy as np

    from .io.exr import read_exr_named

    if args.output:
        stem = Path(args.output)
        stem = stem.with_suffix("") if stem.suffix.lower() in (".exr", ".png") else stem
        for target in (stem.with_name(stem.name + ".exr"), stem.with_name(stem.name + ".png")):
            _writable(target, "-o")
    a, names_a, _ = read_exr_named(args.a)
    b, names_b, _ = read_exr_named(args.b)
    if set(names_a) != set(names_b):
        raise UserError(f"{args.a} has channels {','.join(names_a)} but {args.b} has "
                        f"{','.join(names_b)}; compare matches channels by name, so both files "
                        "need the same ones")
    if names_a != names_b:  # same names, another order: put b's channels in a's order
        b = b[:, :, [names_b.index(n) for n in names_a]]
    if a.shape != b.shape:
        raise UserError(f"{args.a} is {a.shape[1]}x{a.shape[0]} but {args.b} is "
                        f"{b.shape[1]}x{b.shape[0]}; compare needs images of the same size")
    try:
        res = images.compare(a, b)
    except ValueError as exc:  # e.g. no finite pixel at all
        raise UserError(f"{args.a} vs {args.b}: {_one_line(exc)}") from None
    print(f"{res.summary()}  (channels {','.join(names_a)}; reference: {args.b})")
    if args.output:
        paths = images.write_error_map(args.output, a, b)
        print("error map: " + ", ".join(str(p) for p in paths))
    if res.n_nonfinite:
        bad_a = int((~np.isfinite(a)).any(axis=2).sum())
        bad_b = int((~np.isfinite(b)).any(axis=2).sum())
        print(f"mi-normalmap: warning: {res.n_nonfinite} pixel(s) with NaN or infinite values "
              f"({bad_a} in {args.a}, {bad_b} in {args.b}) were left out of the metrics",
              file=sys.stderr)
        if args.fail_on_nonfinite:
            return 1
    return 0


def _probe_early() -> None:
    """Start the backend probe (a child process that loads Dr.Jit, ~0.2 s) on a thread, so
    that it runs while the command imports and reads its input instead of before its
    tangents. With a verdict kept on disk (``disk_cache``: a "works" verdict of an earlier
    run, checked against the libLLVM this process loads; mi_normalmap.variant) neither a
    child nor a thread runs: the tangents read it on this thread when they need it."""
    from .variant import probe_in_background

    probe_in_background(disk_cache=True)


def _cmd_tangents(args: argparse.Namespace) -> int:
    _probe_early()
    from . import meshes

    _writable(Path(args.output), "-o")
    from ._util import format_times, recording

    t0 = time.perf_counter()
    with recording() as times:
        meshes.compute_tangents_file(args.mesh, args.output, method=args.method,
                                     flip_v=args.flip_v)
    print(f"{args.output}: {args.method} tangents for {args.mesh}")
    if args.timings:
        print("timings: " + format_times(times, time.perf_counter() - t0))
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    import warnings

    out = Path(args.output)
    if out.suffix.lower() != ".xml":
        raise UserError(f"-o {out}: the output must be a .xml scene file")
    model = Path(args.model)
    if model.is_dir():
        raise UserError(f"{model}: is a directory; convert takes an .obj, .gltf or .glb file")
    if model.suffix.lower() not in (".obj", ".gltf", ".glb"):
        hint = (" (a PLY mesh needs no conversion: reference it from a scene with "
                "<shape type=\"ply\">, or add tangents with `mi-normalmap tangents`)"
                if model.suffix.lower() == ".ply" else "")
        raise UserError(f"{model}: convert takes an OBJ + MTL model (.obj) or a glTF 2.0 file "
                        f"(.gltf, .glb); got a {model.suffix or 'suffix-less'} file{hint}")
    _writable(out, "-o")
    if args.spp < 1 or args.width < 1 or args.height < 1:
        raise UserError(f"--spp/--width/--height must be positive; got {args.spp}, "
                        f"{args.width}, {args.height}")
    if Path(args.model).suffix.lower() in (".gltf", ".glb"):
        return _convert_gltf(args, out)
    # Writing the XML and PLY files needs no Mitsuba variant: the tangents run as in
    # `tangents` (Dr.Jit's LLVM backend when it works, else numpy), unless a variant is
    # asked for (--variant or $MI_NORMALMAP_VARIANT), whose backend then runs them.
    from .variant import ENV_VAR

    if args.variant is not None or os.environ.get(ENV_VAR):
        _activate(args.variant)
    else:
        _probe_early()
    from .assets import obj as models

    from ._util import format_times, recording

    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught, recording() as times:
        warnings.simplefilter("always")
        result = models.write_scene_xml(args.model, out, split_objects=args.split_objects,
                                        width=args.width, height=args.height, spp=args.spp,
                                        mesh_dir=args.mesh_dir)
    for w in caught:
        print(f"mi-normalmap: warning: {_one_line(w.message)}", file=sys.stderr)
    print(result.summary())
    if args.timings:
        print("timings: " + format_times(times, time.perf_counter() - t0))
    return 0


def _convert_gltf(args: argparse.Namespace, out: Path) -> int:
    import warnings

    from .assets import gltf

    if args.split_objects:
        raise UserError("--split-objects applies to OBJ input only (a glTF file has one "
                        "shape per node and primitive)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", gltf.GltfWarning)
        result = gltf.write_gltf_scene_xml(args.model, out, mesh_dir=args.mesh_dir,
                                           tangents=args.tangents, width=args.width,
                                           height=args.height, spp=args.spp)
    for w in caught:
        print(f"mi-normalmap: warning: {_one_line(w.message)}", file=sys.stderr)
    print(result.summary())
    return 0


def _process_age() -> float:
    """Seconds since this process started (Linux: ``/proc/self/stat``'s start time against
    ``CLOCK_BOOTTIME``, 10 ms resolution), so that a time limit counts the interpreter's start
    and the imports too; 0 where that is not available."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")     # field 22: starttime
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - started)
    except (OSError, ValueError, IndexError, AttributeError):
        return 0.0


def _cmd_recover(args: argparse.Namespace) -> int:
    # --time-limit counts from the process's start (interpreter and imports included) when
    # this command is the process (the console script); from this call when called in-process
    owns_process = getattr(args, "owns_process", False)
    start = time.monotonic() - (_process_age() if owns_process else 0.0)
    out = Path(args.output)
    if out.suffix.lower() != ".exr":
        raise UserError(f"-o {out}: the output must be an .exr file (a .png is written beside it)")
    if not out.parent.is_dir():
        raise UserError(f"-o {out}: the output folder {out.parent} does not exist")
    _writable(out, "-o")
    if args.time_limit is not None and not args.time_limit > 0:
        raise UserError(f"--time-limit {args.time_limit}: must be a positive number of seconds")
    if args.spp < 1:
        raise UserError(f"--spp {args.spp}: must be a positive integer")
    scene = _scene_file(args.scene)
    from .recover.unknowns import parse_unknowns

    try:
        unknowns = parse_unknowns(args.recover)
    except ValueError as exc:
        raise UserError(f"--recover {args.recover}: {exc}") from None
    _activate(args.variant)
    from . import recover

    deadline = None if args.time_limit is None else start + args.time_limit - 1.0
    watch = None
    if args.time_limit is not None and owns_process:     # never end a caller's process
        watch = _RecoverWatchdog(start, args, out)
    problem = recover.load_problem(scene, args.images, args.lights)
    if watch is not None:
        watch.problem = problem
    if unknowns:
        from .recover.unknowns import resolve_unknowns

        try:
            resolve_unknowns(problem.params, unknowns)
        except ValueError as exc:
            raise UserError(f"--recover {args.recover}: {exc}") from None
    truth = None
    if args.truth:
        truth = recover.read_map(args.truth, problem.map_size, "--truth")
    result = recover.recover_normal_map(problem, init=args.init, truth=truth, spp=args.spp,
                                        deadline=deadline, checkpoint=args.checkpoint,
                                        progress=not args.quiet, seed=args.seed,
                                        unknowns=unknowns,
                                        parametrisation=args.parametrisation,
                                        best=None if watch is None else watch.best)
    if watch is not None:
        watch.finish()          # from here on the watchdog does nothing
    paths = result.write(out, png_bits=args.png_bits)
    if watch is not None:
        watch.release()
    line = (f"{paths[0]} ({problem.map_size[1]}x{problem.map_size[0]}, "
            f"{result.timings['iterations']} iterations, {result.stopped}, "
            f"{time.monotonic() - start:.1f} s); png {paths[1]}; "
            f"parametrisation {result.parametrisation}")
    if result.non_integrability is not None:
        line += f" (non-integrability of the start {result.non_integrability:.3f})"
    if truth is not None:
        err = result.error_deg(truth)
        line += (f"; angular error mean {float(err.mean()):.2f} deg, "
                 f"p95 {float(sorted(err.ravel())[int(0.95 * (err.size - 1))]):.2f} deg")
    for k, v in result.scalars().items():
        line += f"; {k} {v if not isinstance(v, list) else [round(x, 4) for x in v]}"
    if result.albedo is not None:
        line += f"; albedo {paths[2]}"
    print(line)
    return 0


class _RecoverWatchdog:
    """``recover --time-limit S``: the hard end of the command.

    The loop stops between iterations at ``start + S - 1 s``; an iteration (a new light
    set's first one compiles kernels) or the start can run past that. This timer fires at
    ``start + S - HARD_MARGIN_S``: unless the command has finished, it writes the best map so
    far (:class:`~mi_normalmap.recover.budget.BestSoFar`: the start, or the placeholder if
    the start is not ready) atomically, prints the usual line and ends the process at once
    (``os._exit``: no clean-up is pending, outputs are atomic, a checkpoint write is not
    cut off: both hold ``WRITE_LOCK``)."""

    HARD_MARGIN_S = 0.5

    def __init__(self, start: float, args, out: Path):
        from .recover.budget import WRITE_LOCK, BestSoFar

        self.best, self.lock = BestSoFar(), WRITE_LOCK
        self.start, self.args, self.out = start, args, out
        self.problem, self.finished = None, False
        self.best.watchdog(start + args.time_limit - self.HARD_MARGIN_S, self._expire)

    def finish(self) -> None:
        """The command has its result: take the lock (the watchdog may be writing; then it
        exits the process and this never returns) and disarm the watchdog."""
        self.lock.acquire()
        self.finished = True
        self.best.cancel()

    def release(self) -> None:
        self.lock.release()

    def _expire(self, snap) -> None:
        with self.lock:
            if self.finished:
                return
            elapsed = time.monotonic() - self.start
            if snap is None and self.problem is not None:
                snap = {"rgb": self.problem.initial_rgb[..., :3], "unknowns": {},
                        "stage": "placeholder", "iteration": -1, "parametrisation": None}
            if snap is None:
                print(f"mi-normalmap: error: --time-limit {self.args.time_limit:g}: ran out "
                      f"({elapsed:.1f} s) before the problem was loaded; nothing written",
                      file=sys.stderr, flush=True)
                os._exit(EXIT_USAGE)
            import numpy as np

            from .recover import Result

            extra = {k: np.asarray(v, np.float32) for k, v in snap["unknowns"].items()}
            result = Result(rgb=np.asarray(snap["rgb"], np.float32),
                            convention=self.problem.convention,
                            initial_rgb=np.asarray(snap["rgb"], np.float32),
                            albedo=extra.get("albedo"), specular=extra.get("specular"),
                            exponent=float(extra["exponent"].ravel()[0])
                            if "exponent" in extra else None,
                            parametrisation=snap["parametrisation"] or "slopes")
            paths = result.write(self.out, png_bits=self.args.png_bits)
            what = {"placeholder": "the scene's placeholder map (the start was not ready)",
                    "start": "the start map", "resumed": "the checkpoint's best map",
                    "descent": f"the best iterate, iteration {snap['iteration']}"}
            print(f"\n{paths[0]} ({self.problem.map_size[1]}x{self.problem.map_size[0]}, "
                  f"time_limit: hard stop at {elapsed:.1f} s, wrote {what[snap['stage']]}); "
                  f"png {paths[1]}", flush=True)
            sys.stderr.flush()
            os._exit(0)


def _cmd_textures(args: argparse.Namespace) -> int:
    from .textures import write_texture_set
    from .textures.bricks import MAX_TEXTURE_SIZE

    if args.size > MAX_TEXTURE_SIZE:  # smaller than 3: write_texture_set says so
        raise UserError(f"--size {args.size}: must be at most {MAX_TEXTURE_SIZE}")
    _writable(Path(args.outdir) / "brick_diffuse.png", "outdir")

    written = write_texture_set(args.outdir, size=args.size, seed=args.seed)
    for p in (written.diffuse, written.normal_opengl, written.normal_directx, written.height):
        print(f"{p}  ({p.stat().st_size / 1024:.0f} KiB)")
    print(f"height map: {written.height_bits}-bit grayscale")
    return 0


def _cmd_meshes(args: argparse.Namespace) -> int:
    from .scenes.meshes import write_chapter_meshes

    for path in write_chapter_meshes(args.outdir):
        print(path)
    return 0


def _cmd_sample_model(args: argparse.Namespace) -> int:
    from .scenes.barrel import write_sample

    for path in write_sample(args.outdir).all_paths():
        print(path)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    for name, value in (("--spp", args.spp), ("--res", args.res), ("--ref-samples", args.ref_samples)):
        if value < 1:
            raise UserError(f"{name} {value}: must be a positive integer")
    _activate(args.variant)
    from .scenes.demo import run_demo

    return 0 if run_demo(args.out, spp=args.spp, res=args.res, ref_samples=args.ref_samples) else 1


def _cmd_doctor(args: argparse.Namespace) -> int:
    from .variant import probe_backends

    # always a child (a diagnosis), whose "works" verdict is kept for the commands
    # (``make setup`` runs `doctor --check`)
    status = probe_backends(refresh=True, disk_cache=True)
    ver = ".".join(map(str, status.llvm_version)) if status.llvm_version else "none"
    print(f"libLLVM: {ver}; llvm backend: {'ok' if status.llvm_ok else 'BROKEN'}; "
          f"cuda: {'ok' if status.cuda_ok else 'unavailable'}")
    if not status.llvm_ok:
        print(status.message, file=sys.stderr)
        return 1 if args.check else 0
    return 0


TANGENTS_HELP = """\
Compute per-corner tangent frames (xyz tangent + sign w, MikkTSpace's convention:
bitangent = w * cross(normal, tangent) along +dp/dv; a glTF TANGENT.w is -w) for a
triangle mesh, and write them where Mitsuba or your own code can use them.

Formats, by extension: MESH in .obj, .ply, .npz; OUT in .ply or .npz.
  .ply  binary PLY with vertices split where corner tangents differ and the vertex
        properties tangent_x/_y/_z and tsign_x, which Mitsuba's ply plugin loads as the
        mesh attributes vertex_tangent (dim 3) and vertex_tsign (dim 1). Normals are always
        written (Mitsuba's angle-weighted ones if MESH has none), so that the split vertices
        keep the smooth shading of the original.
  .npz  the mesh as read (keys positions, faces, uvs, normals if present) plus tangents
        (F, 3, 4) float32, one xyz+w per face corner.
  OBJ has no place for tangents, so OUT cannot be .obj: write .ply (for Mitsuba) or .npz.

The v flip and the sign w: Mitsuba's obj plugin flips v on load by default
(flip_tex_coords=true, v -> 1 - v); its ply plugin does not. Tangents are computed in the
UVs as Mitsuba holds them, so by default an OBJ's v is flipped before computing
(--flip-v / --no-flip-v override this for any input). Flipping v mirrors the UV layout:
the tangent (along +u) is unchanged, but the bitangent (along +v) reverses, so every w
changes sign. The UVs written to OUT are the ones the tangents were computed in: a PLY
written from an OBJ holds the flipped v and must be loaded with flip_tex_coords=false
(the default), which renders exactly as the OBJ loaded with Mitsuba's defaults.
"""


def _tangent_methods() -> tuple[str, ...]:
    from .tangents import METHODS

    return METHODS


def _exr_compressions() -> tuple[str, ...]:
    from .io.exr import COMPRESSIONS

    return COMPRESSIONS


class _LazyChoices:
    """An option's choices, from ``load()`` when argparse checks a value or lists them in the
    help (give the option a ``metavar``, else adding it lists them): building the parser
    then imports no format module (``--exr-compression``: the EXR module)."""

    def __init__(self, load):
        self._load = load

    def __contains__(self, value) -> bool:
        return value in self._load()

    def __iter__(self):
        return iter(self._load())


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit 2), like every other error."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {_one_line(message)} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    p = _Parser(prog="mi-normalmap",
                description="Tangent-space normal mapping for Mitsuba 3: render, compare, "
                            "compute tangents, make textures.")
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

    r = sub.add_parser("render", help="render a scene XML to EXR + PNG preview")
    r.add_argument("scene", help="Mitsuba scene XML (our plugins are registered), or the name "
                                 "of a shipped scene (e.g. brickwall)")
    r.add_argument("-o", "--output", required=True, help="output .exr (preview: same stem .png)")
    r.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the scene's)")
    r.add_argument("--variant", default=None,
                   help="Mitsuba variant (default: cuda_ad_rgb > llvm_ad_rgb > scalar_rgb, "
                        "or $MI_NORMALMAP_VARIANT)")
    r.add_argument("-D", dest="define", action="append", default=[], metavar="name=value",
                   help="set a scene parameter ($name in the XML); repeatable")
    r.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    r.add_argument("--passes", type=int, default=None,
                   help="split the samples into this many passes (progress per pass)")
    r.add_argument("--exposure", type=float, default=0.0, help="preview exposure in stops")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_render)

    w = sub.add_parser("sweep", help="render a scene once per job (resumable; local or Dask)",
                       description="Render SCENE once per job into OUT_DIR (NAME.exr, NAME.png "
                                   "with --preview, manifest.jsonl). The scene loads once; "
                                   "a job sets parameters named as mi.traverse names them (light.position, "
                                   "quad.to_world, quad.rotate, ...normalmap.filename) in place, "
                                   "or XML $parameters (reloading). Complete outputs are kept, so "
                                   "a killed sweep resumes. See docs/batch.md.")
    w.add_argument("scene", help="Mitsuba scene XML, or the name of a shipped scene")
    w.add_argument("-o", "--output", required=True, help="output folder")
    w.add_argument("--param", default=None,
                   help="the parameter to sweep: a traverse name (light.position), an alias "
                        "(quad.rotate) or an XML $parameter (angle)")
    w.add_argument("--values", default=None,
                   help='"a,b,c" or "start:stop:count" (stop excluded), e.g. 0:360:12; '
                        'vector components separated by spaces ("0 1 2,1 1 2")')
    w.add_argument("--jobs", default=None, metavar="FILE",
                   help="jobs.json (a list of objects) or jobs.csv (a header of keys)")
    w.add_argument("--spp", type=int, default=None, help="default: the scene's sample_count")
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--variant", default=None)
    w.add_argument("-D", dest="define", action="append", default=[], metavar="name=value",
                   help="XML $parameter the scene loads with; repeatable")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on a Dask cluster (its scheduler's address; OUT_DIR and the scene "
                        "on shared storage), or 'dask' for a local 2-worker cluster")
    w.add_argument("--outputs", default="shared", choices=("shared", "client"),
                   help="with --scheduler: the workers write OUT_DIR (shared storage, the "
                        "default) or send the pixels back and this process writes them")
    w.add_argument("--reference", default=None, metavar="REF.exr",
                   help="record each frame's relative RMSE against this image")
    w.add_argument("--preview", action="store_true",
                   help="also write an 8-bit sRGB PNG preview per job (costs CPU time)")
    w.add_argument("--exr-compression", dest="exr_compression", default="none",
                   choices=_LazyChoices(_exr_compressions), metavar="NAME",
                   help="lossless EXR compression: %(choices)s (default: none, the fastest; "
                        "zip: ~35%% smaller, ~3x the CPU time)")
    w.add_argument("--writer", default="auto", choices=("auto", "inline", "process", "thread"),
                   help="who encodes and writes the files while the next jobs render, "
                        "locally: the sweep's thread while the next kernels run (inline), a "
                        "writer process or a thread (auto: inline in llvm variants, a process "
                        "in cuda variants for 32 jobs or more, else a thread)")
    w.add_argument("--freeze", action=argparse.BooleanOptionalAction, default=None,
                   help="--freeze: render frozen (Dr.Jit's dr.freeze: ~5%% faster per frame "
                        "here), refusing a parameter outside batch.session.FREEZE_SAFE; "
                        "--no-freeze: never; default: frozen where every swept parameter is "
                        "in FREEZE_SAFE, else traced (docs/batch.md 'Frozen renders')")
    w.add_argument("--force", action="store_true", help="re-render complete outputs too")
    w.add_argument("--keep-going", dest="keep_going", action="store_true",
                   help="record a failing job and continue")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table")
    w.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("compare", help="compare two EXR images (B is the reference)")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("-o", "--output", default=None, help="write an error map (EXR + PNG)")
    c.add_argument("--fail-on-nonfinite", dest="fail_on_nonfinite", action="store_true",
                   help="exit 1 when a pixel holds NaN or Inf (such pixels are always left "
                        "out of the metrics and counted on stderr)")
    c.set_defaults(func=_cmd_compare)

    t = sub.add_parser("tangents", help="compute tangents for a mesh (.obj, .ply, .npz)",
                       description=TANGENTS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("mesh", help="input mesh: .obj, .ply or .npz")
    t.add_argument("-o", "--output", required=True, help="output mesh: .ply or .npz")
    t.add_argument("--method", default="mikktspace", choices=_tangent_methods())
    t.add_argument("--flip-v", dest="flip_v", action=argparse.BooleanOptionalAction,
                   default=None, help="flip v (v -> 1-v) on reading; default: as Mitsuba "
                                      "loads the format (OBJ: flipped, PLY/npz: not)")
    t.add_argument("--timings", action="store_true",
                   help="print the wall time of each stage (parse, tangents, split, write)")
    t.set_defaults(func=_cmd_tangents)

    v = sub.add_parser("convert", help="OBJ + MTL or glTF 2.0 model (with normal maps) -> "
                                       "Mitsuba scene XML",
                       description="Convert an OBJ + MTL model into a scene: one PLY per "
                                   "material with MikkTSpace tangents, blinnphong inside "
                                   "tangentnormalmap (OpenGL convention) where the MTL has a "
                                   "normal map (map_Bump / bump / norm, -bm strength), a camera "
                                   "framing the model and a point light. A .gltf / .glb file "
                                   "becomes one PLY per node and primitive (the file's TANGENT, "
                                   "vertex_tsign = -w, or MikkTSpace), principled inside "
                                   "tangentnormalmap, its images, cameras and lights. See "
                                   "docs/models.md.")
    v.add_argument("model", help="input .obj (its mtllib is read from the OBJ's folder), "
                                 ".gltf or .glb")
    v.add_argument("--tangents", choices=["auto", "recompute"], default="auto",
                   help="glTF only: the file's TANGENT where present (auto) or always "
                        "MikkTSpace (recompute)")
    v.add_argument("-o", "--output", required=True, help="output scene .xml")
    v.add_argument("--mesh-dir", dest="mesh_dir", default=None,
                   help="folder for the PLY meshes (default: the XML's folder)")
    v.add_argument("--split-objects", dest="split_objects", action="store_true",
                   help="one shape per OBJ o/g group and material (default: per material)")
    v.add_argument("--width", type=int, default=256)
    v.add_argument("--height", type=int, default=256)
    v.add_argument("--spp", type=int, default=16)
    v.add_argument("--variant", default=None,
                   help="OBJ: compute the tangents with this Mitsuba variant's backend "
                        "(default: Dr.Jit's LLVM backend when it works, else numpy, as "
                        "`tangents` does; $MI_NORMALMAP_VARIANT is honoured)")
    v.add_argument("--timings", action="store_true",
                   help="print the wall time of each stage (parse, tangents, split, write)")
    v.set_defaults(func=_cmd_convert)

    x = sub.add_parser("textures", help="write the procedural brick-wall textures")
    x.add_argument("outdir")
    x.add_argument("--size", type=int, default=512)
    x.add_argument("--seed", type=int, default=0)
    x.set_defaults(func=_cmd_textures)

    m = sub.add_parser("meshes", help="write the chapter's PLY meshes (MikkTSpace tangents)")
    m.add_argument("outdir", help="output folder (scenes/meshes for the shipped ones)")
    m.set_defaults(func=_cmd_meshes)

    s = sub.add_parser("sample-model", help="write the sample barrel (OBJ + MTL + textures)")
    s.add_argument("outdir", help="output folder (scenes/models for the shipped one)")
    s.set_defaults(func=_cmd_sample_model)

    e = sub.add_parser("demo", help="render the brick wall and judge it against the analytic "
                                    "reference (exit 1 if it disagrees)")
    e.add_argument("--out", default="out", help="output folder (default: out)")
    e.add_argument("--spp", type=int, default=256, help="samples per pixel (default 256)")
    e.add_argument("--res", type=int, default=256, help="image width and height (default 256)")
    e.add_argument("--ref-samples", dest="ref_samples", type=int, default=8,
                   help="reference supersampling per pixel axis (default 8)")
    e.add_argument("--variant", default=None, help="Mitsuba variant (default: automatic)")
    e.set_defaults(func=_cmd_demo)

    rc = sub.add_parser("recover", help="recover a normal map from images under known point lights",
                        description="Recover the tangent-space normal map of the scene's "
                                    "tangentnormalmap surface from one linear EXR per point light "
                                    "(DIR, sorted by name, matching lights.json). Writes the map "
                                    "as RGB n*0.5+0.5 in the scene's convention (EXR + PNG). "
                                    "See docs/recovery.md.")
    rc.add_argument("scene", help="scene XML: the camera and the surface (emitters ignored)")
    rc.add_argument("--images", required=True, help="folder of one .exr per light")
    rc.add_argument("--lights", required=True,
                    help='JSON list of {"position": [x, y, z], "intensity": v or [r, g, b]}')
    rc.add_argument("-o", "--output", required=True, help="output map .exr (+ .png beside it)")
    rc.add_argument("--truth", default=None,
                    help="the true map (.png/.exr, the scene's convention): report the error")
    rc.add_argument("--time-limit", dest="time_limit", type=float, default=None,
                    help="seconds for the whole command; the best map so far is written")
    rc.add_argument("--checkpoint", default=None,
                    help="state file (.npz): resumed from if present, written as it runs")
    rc.add_argument("--init", default="auto", choices=["auto", "search", "photometric", "flat"],
                    help="starting map (default auto: photometric stereo for a diffuse "
                         "material, else a grid search with the scene's own BSDF)")
    rc.add_argument("--spp", type=int, default=4)
    rc.add_argument("--recover", default=None, metavar="NAMES",
                    help="also recover these nested-BSDF parameters, comma-separated: albedo "
                         "(per texel: needs a float bitmap reflectance), specular, exponent "
                         "(global constants); written beside the map (_albedo.exr/.png, .json)")
    rc.add_argument("--parametrisation", default="auto",
                    choices=["auto", "slopes", "vector", "height", "height+slopes"],
                    help="the normals' variables (default auto: height+slopes where the start "
                         "map is close to a height field, else slopes; see docs/recovery.md)")
    rc.add_argument("--png-bits", dest="png_bits", type=int, default=8, choices=[8, 16])
    rc.add_argument("--seed", type=int, default=0)
    rc.add_argument("--variant", default=None)
    rc.add_argument("-q", "--quiet", action="store_true")
    rc.set_defaults(func=_cmd_recover)

    d = sub.add_parser("doctor", help="report the Dr.Jit backends (LLVM, CUDA) that work here")
    d.add_argument("--check", action="store_true",
                   help="exit 1 when the LLVM backend does not work (for set-up scripts)")
    d.set_defaults(func=_cmd_doctor)
    return p


EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mi-normalmap`` console script; returns the exit status.

    A user's mistake is one line on stderr and status 2 (:data:`EXIT_USAGE`); Ctrl-C is one
    line and status 130 (outputs are written atomically, so nothing partial is left).
    """
    args = sys.argv[1:] if argv is None else list(argv)
    _one_blas_thread(args)
    _probe_at_start(args)
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("mi-normalmap: interrupted (no output was left half-written)", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # main() with no argv is the console script: this command is the whole process (recover's
    # --time-limit then counts from the process's start and may end it: _RecoverWatchdog)
    args.owns_process = argv is None
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        message = _one_line(exc)
    except FileNotFoundError as exc:
        if exc.filename and exc.strerror:  # e.g. "No such file or directory: x.obj"
            name = str(exc.filename)
            message = exc.strerror if name in exc.strerror else f"{exc.strerror}: {name}"
        else:
            message = _one_line(exc)
    except (ValueError, OSError) as exc:
        # Our modules raise ValueError (SceneError included) for bad input, naming it.
        message = _one_line(exc)
    except MemoryError as exc:
        message = f"out of memory ({_one_line(exc)}); try a smaller film, texture or --spp"
    except (RuntimeError, OverflowError) as exc:
        # Mitsuba and Dr.Jit report what they refuse (a plugin's check, a failed kernel) as
        # RuntimeError; keep the last line of a multi-line message, which names the cause.
        lines = [ln for ln in str(exc).splitlines() if ln.strip()]
        message = _one_line(lines[-1] if lines else exc, with_type=True)
    print(f"mi-normalmap: error: {message}", file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
