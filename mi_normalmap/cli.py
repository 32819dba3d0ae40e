"""The ``mi-normalmap`` command line.

Verbs::

    mi-normalmap render SCENE.xml -o OUT.exr [--spp N] [--variant V] [-D name=value ...]
    mi-normalmap sweep SCENE.xml -o OUT_DIR (--param NAME --values 0:360:12 | --jobs FILE)
    mi-normalmap compare A.exr B.exr [-o err.exr]
    mi-normalmap tangents MESH -o OUT [--method mikktspace|average|per_face|mitsuba]
    mi-normalmap convert MODEL.obj -o SCENE.xml [--mesh-dir DIR]
    mi-normalmap textures OUTDIR [--size N] [--seed S]
    mi-normalmap meshes OUTDIR              # the chapter's PLY meshes (MikkTSpace tangents)
    mi-normalmap sample-model OUTDIR        # the sample barrel (OBJ + MTL + textures)
    mi-normalmap demo [--out DIR]           # the brick wall against the analytic reference
    mi-normalmap doctor [--check]

A user's mistake (missing file, malformed XML, unknown plugin parameter, unreadable texture,
bad option value) prints one line on stderr, ``mi-normalmap: error: ...``, and exits with
status 2; never a traceback. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._util import one_line as _one_line

__all__ = ["main", "build_parser"]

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
    params = _parse_defines(args.define)
    variant = _activate(args.variant)
    from . import render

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
                                      reference=args.reference, progress=not args.quiet)
    except KeyError as exc:  # an unknown traverse name
        raise UserError(exc.args[0] if exc.args else str(exc)) from None
    if not args.quiet:
        print(manifest.table())
    print(manifest.summary())
    return 0 if manifest.ok else 1


def _cmd_compare(args: argparse.Namespace) -> int:
    from . import images
    from .io.exr import read_exr

    a, _ = read_exr(args.a)
    b, _ = read_exr(args.b)
    res = images.compare(a, b)
    print(f"{res.summary()}  (reference: {args.b})")
    if args.output:
        paths = images.write_error_map(args.output, a, b)
        print("error map: " + ", ".join(str(p) for p in paths))
    return 0


def _cmd_tangents(args: argparse.Namespace) -> int:
    from . import meshes

    meshes.compute_tangents_file(args.mesh, args.output, method=args.method,
                                 flip_v=args.flip_v)
    print(f"{args.output}: {args.method} tangents for {args.mesh}")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    import warnings

    out = Path(args.output)
    if out.suffix.lower() != ".xml":
        raise UserError(f"-o {out}: the output must be a .xml scene file")
    if args.spp < 1 or args.width < 1 or args.height < 1:
        raise UserError(f"--spp/--width/--height must be positive; got {args.spp}, "
                        f"{args.width}, {args.height}")
    _activate(args.variant)
    from .assets import obj as models

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = models.write_scene_xml(args.model, out, split_objects=args.split_objects,
                                        width=args.width, height=args.height, spp=args.spp,
                                        mesh_dir=args.mesh_dir)
    for w in caught:
        print(f"mi-normalmap: warning: {_one_line(w.message)}", file=sys.stderr)
    print(result.summary())
    return 0


def _cmd_textures(args: argparse.Namespace) -> int:
    from .textures import write_texture_set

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

    status = probe_backends()
    ver = ".".join(map(str, status.llvm_version)) if status.llvm_version else "none"
    print(f"libLLVM: {ver}; llvm backend: {'ok' if status.llvm_ok else 'BROKEN'}; "
          f"cuda: {'ok' if status.cuda_ok else 'unavailable'}")
    if not status.llvm_ok:
        print(status.message, file=sys.stderr)
        return 1 if args.check else 0
    return 0


def _tangent_methods() -> tuple[str, ...]:
    from .tangents import METHODS

    return METHODS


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
                       description="Render SCENE once per job into OUT_DIR (NAME.exr + NAME.png, "
                                   "manifest.jsonl). The scene loads once; a job sets parameters "
                                   "named as mi.traverse names them (light.position, "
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
    w.add_argument("--reference", default=None, metavar="REF.exr",
                   help="record each frame's relative RMSE against this image")
    w.add_argument("--force", action="store_true", help="re-render complete outputs too")
    w.add_argument("--keep-going", dest="keep_going", action="store_true",
                   help="record a failing job and continue")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table")
    w.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("compare", help="compare two EXR images (B is the reference)")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("-o", "--output", default=None, help="write an error map (EXR + PNG)")
    c.set_defaults(func=_cmd_compare)

    from .meshes.files import TANGENTS_HELP
    t = sub.add_parser("tangents", help="compute tangents for a mesh (.obj, .ply, .npz)",
                       description=TANGENTS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("mesh", help="input mesh: .obj, .ply or .npz")
    t.add_argument("-o", "--output", required=True, help="output mesh: .ply or .npz")
    t.add_argument("--method", default="mikktspace", choices=_tangent_methods())
    t.add_argument("--flip-v", dest="flip_v", action=argparse.BooleanOptionalAction,
                   default=None, help="flip v (v -> 1-v) on reading; default: as Mitsuba "
                                      "loads the format (OBJ: flipped, PLY/npz: not)")
    t.set_defaults(func=_cmd_tangents)

    v = sub.add_parser("convert", help="OBJ + MTL model (with normal maps) -> Mitsuba scene XML",
                       description="Convert an OBJ + MTL model into a scene: one PLY per "
                                   "material with MikkTSpace tangents, blinnphong inside "
                                   "tangentnormalmap (OpenGL convention) where the MTL has a "
                                   "normal map (map_Bump / bump / norm, -bm strength), a camera "
                                   "framing the model and a point light. See docs/models.md.")
    v.add_argument("model", help="input .obj (its mtllib is read from the OBJ's folder)")
    v.add_argument("-o", "--output", required=True, help="output scene .xml")
    v.add_argument("--mesh-dir", dest="mesh_dir", default=None,
                   help="folder for the PLY meshes (default: the XML's folder)")
    v.add_argument("--split-objects", dest="split_objects", action="store_true",
                   help="one shape per OBJ o/g group and material (default: per material)")
    v.add_argument("--width", type=int, default=256)
    v.add_argument("--height", type=int, default=256)
    v.add_argument("--spp", type=int, default=16)
    v.add_argument("--variant", default=None)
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

    d = sub.add_parser("doctor", help="report the Dr.Jit backends (LLVM, CUDA) that work here")
    d.add_argument("--check", action="store_true",
                   help="exit 1 when the LLVM backend does not work (for set-up scripts)")
    d.set_defaults(func=_cmd_doctor)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mi-normalmap`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
    print(f"mi-normalmap: error: {message}", file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
