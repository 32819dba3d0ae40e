"""The ``mi-normalmap`` command line.

Verbs::

    mi-normalmap render SCENE.xml -o OUT.exr [--spp N] [--variant V] [-D name=value ...]
    mi-normalmap sweep SCENE.xml -o OUT_DIR --param NAME --values 0:360:12 [--spp N]
    mi-normalmap compare A.exr B.exr [-o err.exr]
    mi-normalmap tangents MESH -o OUT [--method mikktspace|average|per_face|mitsuba]
    mi-normalmap convert MODEL.obj -o SCENE.xml [--mesh-dir DIR]
    mi-normalmap textures OUTDIR [--size N] [--seed S]
    mi-normalmap doctor

A user's mistake (missing file, malformed XML, unknown plugin parameter, unreadable texture,
bad option value) prints one line on stderr, ``mi-normalmap: error: ...``, and exits with
status 2; never a traceback. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2


class UserError(Exception):
    """An error caused by the command's input; reported as one line, exit status 2."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _parse_defines(items: list[str]) -> dict[str, str]:
    params: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"-D {item!r}: expected name=value (e.g. -D spp=64)")
        params[name.strip()] = value
    return params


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
    scene = Path(args.scene)
    if not scene.is_file():
        raise UserError(f"scene file not found: {scene}")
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
    scene = Path(args.scene)
    if not scene.is_file():
        raise UserError(f"scene file not found: {scene}")
    if args.spp is not None and args.spp < 1:
        raise UserError(f"--spp {args.spp}: must be a positive integer")
    from . import batch

    values = batch.parse_values(args.values)
    params = _parse_defines(args.define)
    _activate(args.variant)
    report = batch.sweep(scene, args.output, args.param, values, spp=args.spp, seed=args.seed,
                         params=params, force=args.force, keep_going=args.keep_going,
                         progress=not args.quiet)
    counts = ", ".join(f"{report.count(s)} {s}" for s in batch.STATUSES)
    print(f"{args.output}: {len(report.results)} jobs ({counts}); summary {report.summary_csv}")
    return 0 if report.ok else 1


def _cmd_compare(args: argparse.Namespace) -> int:
    from . import exr

    a, _ = exr.read_exr(args.a)
    b, _ = exr.read_exr(args.b)
    res = exr.compare(a, b)
    print(f"{res.summary()}  (reference: {args.b})")
    if args.output:
        paths = exr.write_error_map(args.output, a, b)
        print("error map: " + ", ".join(str(p) for p in paths))
    return 0


def _cmd_tangents(args: argparse.Namespace) -> int:
    from . import meshes

    from ._stages import format_times, recording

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
    if args.spp < 1 or args.width < 1 or args.height < 1:
        raise UserError(f"--spp/--width/--height must be positive; got {args.spp}, "
                        f"{args.width}, {args.height}")
    _activate(args.variant)
    from . import models

    from ._stages import format_times, recording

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


def _cmd_textures(args: argparse.Namespace) -> int:
    from . import maps

    written = maps.write_texture_set(args.outdir, size=args.size, seed=args.seed)
    for p in (written.diffuse, written.normal_opengl, written.normal_directx, written.height):
        print(p)
    return 0


def _cmd_doctor(args: argparse.Namespace) -> int:
    from .variant import _main

    return _main(["--check"])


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
    r.add_argument("scene", help="Mitsuba scene XML (our plugins are registered)")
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

    w = sub.add_parser("sweep", help="render a scene once per value of a parameter (resumable)",
                       description="Render SCENE once per value of its $PARAM into OUT_DIR "
                                   "(NAME_0000.exr, ...) with a summary.csv; outputs that are "
                                   "already complete are kept, so a killed sweep resumes.")
    w.add_argument("scene", help="Mitsuba scene XML with a $PARAM parameter")
    w.add_argument("-o", "--output", required=True, help="output folder")
    w.add_argument("--param", required=True, help="the scene parameter to sweep (e.g. angle)")
    w.add_argument("--values", required=True,
                   help='"a,b,c" or "start:stop:count" (stop excluded), e.g. 0:360:12')
    w.add_argument("--spp", type=int, default=None)
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--variant", default=None)
    w.add_argument("-D", dest="define", action="append", default=[], metavar="name=value")
    w.add_argument("--force", action="store_true", help="re-render complete outputs too")
    w.add_argument("--keep-going", dest="keep_going", action="store_true",
                   help="record a failing job and continue")
    w.add_argument("-q", "--quiet", action="store_true")
    w.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("compare", help="compare two EXR images (B is the reference)")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("-o", "--output", default=None, help="write an error map (EXR + PNG)")
    c.set_defaults(func=_cmd_compare)

    from .meshes import TANGENTS_HELP
    t = sub.add_parser("tangents", help="compute tangents for a mesh (.obj, .ply, .npz)",
                       description=TANGENTS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("mesh", help="input mesh: .obj, .ply or .npz")
    t.add_argument("-o", "--output", required=True, help="output mesh: .ply or .npz")
    t.add_argument("--method", default="mikktspace",
                   choices=["mikktspace", "average", "per_face", "mitsuba"])
    t.add_argument("--flip-v", dest="flip_v", action=argparse.BooleanOptionalAction,
                   default=None, help="flip v (v -> 1-v) on reading; default: as Mitsuba "
                                      "loads the format (OBJ: flipped, PLY/npz: not)")
    t.add_argument("--timings", action="store_true",
                   help="print the wall time of each stage (parse, tangents, split, write)")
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
    v.add_argument("--timings", action="store_true",
                   help="print the wall time of each stage (parse, tangents, split, write)")
    v.set_defaults(func=_cmd_convert)

    x = sub.add_parser("textures", help="write the procedural brick-wall textures")
    x.add_argument("outdir")
    x.add_argument("--size", type=int, default=512)
    x.add_argument("--seed", type=int, default=0)
    x.set_defaults(func=_cmd_textures)

    d = sub.add_parser("doctor", help="report the Dr.Jit backends (LLVM, CUDA) that work here")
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
