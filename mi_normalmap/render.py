"""Load scenes with one-line errors, render them in passes, write EXR + PNG.

Everything here works in the *active* Mitsuba variant (``scalar_rgb``, ``llvm_ad_rgb``,
``cuda_ad_rgb``, ...); this module never calls ``mi.set_variant`` and never registers
plugins (see :func:`mi_normalmap.set_variant` and :func:`mi_normalmap.register`).

Passes
------
``render(scene, spp, passes=k)`` renders ``k`` images of ``spp // k`` samples per pixel each,
pass ``i`` with seed ``seed * k + i``, and returns their mean, each pass weighted equally.
With a **box** reconstruction filter (radius 0.5, as in the chapter's scenes) every sample
lands in exactly one pixel with weight 1, so a pixel's value is the mean of its samples and
the mean of ``k`` passes is distributed exactly like one render of ``spp`` samples. With a
wider filter (Mitsuba's default ``gaussian``) each pass is a weighted-ratio estimate
``sum(w f) / sum(w)``; the mean of the passes converges to the same image, but differs from
a single render by an O(1 / (spp / k)) ratio-estimator term.

The automatic choice (``passes=None``) is the fewest passes ``k0`` that keep each launch
within :data:`MAX_SAMPLES_PER_PASS` samples, raised to a divisor of ``spp`` when one lies in
``[k0, 2 k0]`` (found in O(sqrt(spp))); otherwise (a prime ``spp``, say) the ``k0`` passes
take ``spp // k0`` or ``spp // k0 + 1`` samples and the mean weights each pass by its sample
count, which with a box filter is again distributed exactly like one render. A pass never
has fewer samples than it needs to: a prime ``spp`` costs as many launches as its neighbours.
"""
from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from ._util import check_integer, check_writable
from .images import check_exposure, to_srgb8
from .io.exr import write_exr
from .io.png import write_png
from .io.scene_xml import LookAt, Matrix, Param
from .scene_checks import check_film_memory, check_scene_file
from .variant import require_variant

__all__ = [
    "View",
    "mitsuba_values",
    "MAX_SAMPLES_PER_PASS",
    "RenderResult",
    "SceneError",
    "SceneNotFoundError",
    "load_scene",
    "render",
    "render_to_files",
]

#: Automatic pass splitting (``passes=None``) keeps ``width * height * spp_per_pass`` at or
#: below this many samples per launch (bounds the memory of a JIT wavefront).
MAX_SAMPLES_PER_PASS = 2 ** 24

_SEED_LIMIT = 2 ** 32  # Mitsuba seeds are UInt32
_PARAM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# ---------------------------------------------------------------------------------------
# A view: camera and point light
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class View:
    """A perspective camera and a point light (world space), for scenes built in Python.

    Attributes:
        origin, target, up: the camera's look-at.
        fov: field of view in degrees along the film's smaller side.
        light_position: the point light; ``light_intensity`` its grey radiant intensity (W/sr).
        name, note: optional label and what the view shows.
    """

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float
    light_position: tuple[float, float, float]
    light_intensity: float
    name: str = ""
    note: str = ""

    def plain_entries(self, width, height, spp, seed=0) -> dict:
        """The ``integrator`` (``direct``), ``camera`` (box-filtered float32 ``hdrfilm``,
        ``independent`` sampler) and ``light`` entries of a plain scene
        (:mod:`mi_normalmap.io.scene_xml`) for this view. ``width``, ``height``, ``spp`` may be
        ints or :class:`~mi_normalmap.io.scene_xml.Param`."""
        return {
            "integrator": {"type": "direct"},
            "camera": {"type": "perspective", "fov": float(self.fov), "fov_axis": "smaller",
                       "near_clip": 0.01, "far_clip": 10000.0,
                       "to_world": LookAt(tuple(self.origin), tuple(self.target), tuple(self.up)),
                       "sampler": {"type": "independent", "sample_count": _int_or_param(spp),
                                   "seed": int(seed)},
                       "film": {"type": "hdrfilm", "width": _int_or_param(width),
                                "height": _int_or_param(height), "pixel_format": "rgb",
                                "component_format": "float32", "rfilter": {"type": "box"}}},
            "light": {"type": "point", "position": [float(c) for c in self.light_position],
                      "intensity": {"type": "rgb", "value": [float(self.light_intensity)] * 3}},
        }

    def scene_entries(self, width: int, height: int, spp: int, seed: int = 0) -> dict:
        """:meth:`plain_entries` as ``mi.load_dict`` takes them (:func:`mitsuba_values`)."""
        return mitsuba_values(self.plain_entries(width, height, spp, seed))


def _int_or_param(value):
    return value if isinstance(value, Param) else int(value)


def mitsuba_values(plain):
    """A plain scene (:mod:`mi_normalmap.io.scene_xml`) as ``mi.load_dict`` takes it:
    :class:`~mi_normalmap.io.scene_xml.LookAt` and ``Matrix`` become Mitsuba transforms, a
    ``Param`` its default; everything else is kept (nested dicts and lists are copied)."""
    import mitsuba as mi

    if isinstance(plain, dict):
        return {k: mitsuba_values(v) for k, v in plain.items()}
    if isinstance(plain, LookAt):
        return mi.ScalarTransform4f().look_at(origin=list(plain.origin),
                                               target=list(plain.target), up=list(plain.up))
    if isinstance(plain, Matrix):
        kind = mi.ScalarTransform4f if len(plain.values) == 4 else mi.ScalarTransform3f
        return kind([list(row) for row in plain.values])
    if isinstance(plain, Param):
        return plain.default
    if isinstance(plain, list):
        return [mitsuba_values(v) for v in plain]
    if isinstance(plain, os.PathLike):
        return os.fspath(plain)
    return plain


# ---------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------
class SceneError(ValueError):
    """A scene could not be loaded; ``str()`` is one line naming the file and the problem.

    Attributes:
        path: the scene file given to :func:`load_scene`.
        detail: Mitsuba's original (multi-line) message, or ``None``.
    """

    def __init__(self, message: str, path=None, detail: str | None = None):
        super().__init__(message)
        self.message = message
        self.path = None if path is None else str(path)
        self.detail = detail

    def __str__(self) -> str:
        return self.message


class SceneNotFoundError(SceneError, FileNotFoundError):
    """The scene file itself does not exist (also a :class:`FileNotFoundError`)."""

    def __init__(self, message: str, path):
        super().__init__(message, path)
        self.errno = 2  # ENOENT
        self.strerror = "No such file or directory"
        self.filename = str(path)


# Mitsuba prefixes messages with "[parser.cpp:444] " and nested ones with "[FileStream] ".
_TAG = re.compile(r"\[[A-Za-z_][\w.]*(?::\d+)?\]\s*")
_LOCATED = [
    # While loading F (line L, col C): msg / Error while loading F (...): msg / At F (...): msg
    re.compile(r'^(?:Error while loading|While loading|At)\s+"?(?P<file>.+?)"?\s+'
               r"\(line (?P<line>\d+), col (?P<col>\d+)\):\s*(?P<msg>.*)$"),
    # Parsing of XML file "F" failed: msg (line L, col C)
    re.compile(r'^Parsing of XML file "(?P<file>.+?)" failed:\s*(?P<msg>.*?)\s*'
               r"\(line (?P<line>\d+), col (?P<col>\d+)\)$"),
    # "F": file does not exist!
    re.compile(r'^"(?P<file>.+?)":\s*(?P<msg>file does not exist!?)$'),
]


_OUR_PLUGINS = ("tangentnormalmap", "worldspacenormalmap", "blinnphong")
_NOT_FOUND = re.compile(r'Plugin "(?P<name>\w+)" not found')


def _register_hint(text: str) -> str:
    """A hint appended to "Plugin ... not found" for one of our plugins: plugins are
    registered per variant, so a switch of variant needs another ``register()``."""
    m = _NOT_FOUND.search(text)
    if m and m["name"] in _OUR_PLUGINS:
        import mitsuba as mi

        return (f" (hint: {m['name']} is a mi_normalmap plugin; call mi_normalmap.register() "
                f"after mi_normalmap.set_variant(), again after every switch of variant; "
                f"active variant: {mi.variant()})")
    return ""


def _condense_mitsuba_error(message: str, path) -> str:
    """Condense a Mitsuba load error into ``FILE[:LINE:COL]: problem`` on one line."""
    return _condense(message, path) + _register_hint(message)


def _condense(message: str, path) -> str:
    text = _TAG.sub("", message)
    head, tb_marker, tail = text.partition("Traceback (most recent call last):")
    if tb_marker:  # a Python plugin raised: keep its final "Type: message" line
        tail_lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
        text = head.rstrip() + " " + (tail_lines[-1] if tail_lines else "")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return f"{path}: could not be loaded"
    text = " ".join([lines[0]] + ["; ".join(ln.lstrip("- ").strip() for ln in lines[1:])])
    text = text.strip()
    for pattern in _LOCATED:
        m = pattern.match(text)
        if m:
            where = m["file"]
            if m.groupdict().get("line"):
                where += f":{m['line']}:{m['col']}"
            return f"{where}: {m['msg']}"
    return f"{path}: {text}"


# ---------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------


def _param_strings(params: Mapping | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for name, value in (params or {}).items():
        if not isinstance(name, str) or not _PARAM_NAME.match(name):
            raise ValueError(f"load_scene: parameter name {name!r} is not a valid XML "
                             "$parameter name (letters, digits, '_'; not starting with a digit)")
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif not isinstance(value, (str, int, float)):
            raise TypeError(f"load_scene: parameter {name}={value!r} has type "
                            f"{type(value).__name__}; accepted: str, int, float, bool")
        out[name] = str(value)
    return out


def load_scene(path, params: Mapping[str, str] | None = None):
    """Load a Mitsuba XML scene in the active variant, substituting ``$name`` parameters.

    Args:
        path: the XML file.
        params: ``{name: value}`` for the XML's ``$name`` references (the CLI's
            ``-D name=value``); values are passed to ``mi.load_file`` as strings (bools as
            ``true``/``false``), overriding ``<default name=... value=.../>``.

    Returns:
        The ``mi.Scene``.

    Raises:
        SceneNotFoundError: ``path`` does not exist (a :class:`FileNotFoundError`).
        SceneError: a mesh, image or film the scene refers to failed the checks of
            :func:`mi_normalmap.scene_checks.check_scene_file` (before Mitsuba reads it: an
            out-of-range PLY index would crash Mitsuba); or Mitsuba refused the scene
            (malformed XML, unknown plugin or property,
            undefined or unused ``$parameter``, unreadable texture, an error raised by a
            plugin, ...); ``str()`` is one line, ``FILE:LINE:COL: problem`` where Mitsuba
            gives a location.
        ValueError / TypeError: a parameter name or value is malformed.
        RuntimeError: no Mitsuba variant is active.
    """
    mi = require_variant("load_scene")
    kwargs = _param_strings(params)
    p = Path(path)
    if not p.exists():
        raise SceneNotFoundError(f"{path}: scene file does not exist", path)
    if p.is_dir():
        raise SceneError(f"{path}: is a directory, not a scene file", path)
    if not p.is_file():
        raise SceneError(f"{path}: not a file", path)
    try:
        check_scene_file(p, kwargs)
    except ValueError as exc:
        raise SceneError(" ".join(str(exc).split()), path, str(exc)) from None
    try:
        return mi.load_file(str(p), **kwargs)
    except RuntimeError as exc:
        raise SceneError(_condense_mitsuba_error(str(exc), path), path, str(exc)) from None


def _as_scene(scene, params):
    """Accept ``mi.Scene``, a scene dict, or an XML path; return ``(mi.Scene, label)``."""
    import mitsuba as mi

    if isinstance(scene, mi.Scene):
        if params:
            raise ValueError("render: params apply to an XML file; got an already loaded "
                             "mi.Scene with params")
        return scene, "<mi.Scene>"
    if isinstance(scene, dict):
        if params:
            raise ValueError("render: params apply to an XML file; got a scene dict with params")
        try:
            return mi.load_dict(scene), "<dict>"
        except RuntimeError as exc:
            raise SceneError(_condense_mitsuba_error(str(exc), "<dict>"), None, str(exc)) from None
    if isinstance(scene, (str, os.PathLike)):
        return load_scene(scene, params), str(scene)
    raise TypeError(f"render: scene must be an mi.Scene, a scene dict or a path to an XML "
                    f"file; got {type(scene).__name__}")


# ---------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------
def _positive_int(value, name: str) -> int:
    return check_integer("mi_normalmap.render.render()", name, value, low=1)


def _divisors_between(n: int, low: int, high: int) -> list[int]:
    """Divisors ``d`` of ``n`` with ``low <= d <= high``, ascending; O(sqrt(n))."""
    found = set()
    for i in range(1, math.isqrt(n) + 1):
        if n % i == 0:
            for d in (i, n // i):
                if low <= d <= high:
                    found.add(d)
    return sorted(found)


@dataclass(frozen=True)
class _Plan:
    """``passes`` passes; the first ``extra`` take ``base + 1`` samples per pixel, the rest
    ``base`` (so ``passes * base + extra == spp``). Iterates over the per-pass counts."""

    passes: int
    base: int
    extra: int = 0

    def __len__(self) -> int:
        return self.passes

    def __iter__(self):
        for i in range(self.passes):
            yield self.base + (1 if i < self.extra else 0)


def _pass_plan(spp: int, n_pixels: int, passes: int | None) -> _Plan:
    """Samples per pixel of each pass (see the module docstring, "Passes"); O(sqrt(spp))."""
    if passes is not None:
        passes = _positive_int(passes, "passes")
        if spp % passes:
            raise ValueError(f"render: spp={spp} is not divisible by passes={passes}; each pass "
                             "renders spp // passes samples per pixel with equal weight")
        return _Plan(passes, spp // passes)
    per_launch = max(1, MAX_SAMPLES_PER_PASS // max(n_pixels, 1))
    k0 = min(spp, -(-spp // per_launch))
    divisors = _divisors_between(spp, k0, 2 * k0)
    if divisors:
        return _Plan(divisors[0], spp // divisors[0])
    base, extra = divmod(spp, k0)
    return _Plan(k0, base, extra)


def _film_channels(film) -> int:
    """Channels of a film's developed image (RGB, RGBA, AOVs...); 4 when unknown."""
    try:
        return max(1, int(film.base_channels_count()))
    except (AttributeError, TypeError, RuntimeError):
        return 4


def _show_progress(progress: bool) -> bool:
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(progress) and callable(isatty) and bool(isatty())


def _render_passes(scene, spp, seed, passes, progress, sensor, check_memory=True):
    """Render, returning ``(image float32 (H, W, C), spp, passes, seconds)``."""
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    sensors = scene.sensors()
    if not isinstance(sensor, int) or not 0 <= sensor < len(sensors):
        raise ValueError(f"render: sensor={sensor!r} is not an index of the scene's "
                         f"{len(sensors)} sensor(s)")
    if spp is None:
        spp = int(sensors[sensor].sampler().sample_count())
    spp = _positive_int(spp, "spp")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"render: seed must be a non-negative int; got {seed!r}")
    film = sensors[sensor].film()
    size = film.crop_size()
    plan = _pass_plan(spp, int(size[0]) * int(size[1]), passes)
    passes = len(plan)
    if check_memory:
        check_film_memory(int(size[0]), int(size[1]), _film_channels(film), passes,
                          label="render")
    if (int(seed) + 1) * passes > _SEED_LIMIT:
        raise ValueError(f"render: seed={seed} with passes={passes} exceeds Mitsuba's 32-bit "
                         f"seeds (need (seed + 1) * passes <= 2**32)")
    total = None
    dr.sync_thread()
    start = time.perf_counter()
    bar = tqdm(total=passes, unit="pass", desc=f"render {spp} spp", file=sys.stderr,
               disable=not _show_progress(progress), leave=False)
    try:
        for i, per_pass in enumerate(plan):
            img = mi.render(scene, sensor=sensor, spp=per_pass, seed=int(seed) * passes + i)
            arr = np.array(img, dtype=np.float32)
            if passes == 1:
                total = arr
            else:
                weighted = arr.astype(np.float64) * per_pass
                total = weighted if total is None else total + weighted
            del img
            bar.update(1)
    finally:
        bar.close()
    dr.sync_thread()
    seconds = time.perf_counter() - start
    image = total if passes == 1 else (total / spp).astype(np.float32)
    return image, spp, passes, seconds


def render(scene, spp: int | None = None, seed: int = 0, passes: int | None = None,
           progress: bool = True, *, params: Mapping[str, str] | None = None,
           sensor: int = 0, check_memory: bool = True) -> np.ndarray:
    """Render a scene in the active variant; optionally as several equally weighted passes.

    Args:
        scene: an ``mi.Scene``, a scene dict (``mi.load_dict``) or an XML path
            (:func:`load_scene` with ``params``).
        spp: total samples per pixel; ``None`` uses the scene's sampler ``sample_count``.
        seed: non-negative int; pass ``i`` of ``k`` uses Mitsuba seed ``seed * k + i``.
        passes: number of passes ``k`` (must divide ``spp``); ``None`` picks the fewest that
            keep each launch within :data:`MAX_SAMPLES_PER_PASS` samples. See the module
            docstring for when a multi-pass mean equals a single render.
        progress: show a tqdm bar over passes on stderr (only when stderr is a terminal).
        params: XML ``$name`` parameters, only with a path.
        sensor: index of the sensor to render.
        check_memory: check that the film's buffers fit the available memory first
            (:func:`check_film_memory`, ~0.5 ms); ``False`` for a caller that already did
            for this film, such as a sweep rendering one loaded scene many times.

    Returns:
        float32 (H, W, C) linear image (C from the film: 3 for ``rgb``, 4 for ``rgba``);
        with one pass, exactly ``mi.render(scene, spp=spp, seed=seed)``.
    """
    require_variant("render")
    loaded, _ = _as_scene(scene, params)
    return _render_passes(loaded, spp, seed, passes, progress, sensor, check_memory)[0]


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_to_files` produced.

    Attributes:
        image: float32 (H, W, C) linear render.
        exr_path, png_path: files written.
        spp, seed, passes: as rendered (``spp`` is the total per pixel).
        render_time_s: wall time of the passes (``dr.sync_thread()`` before and after).
        variant: the Mitsuba variant used.
        metadata: the header attributes written to the EXR.
    """

    image: np.ndarray = field(repr=False)
    exr_path: Path
    png_path: Path
    spp: int
    seed: int
    passes: int
    render_time_s: float
    variant: str
    metadata: dict = field(repr=False)


def render_to_files(scene_or_path, out_exr, spp: int | None = None, seed: int = 0,
                    params: Mapping[str, str] | None = None, exposure: float = 0.0, *,
                    passes: int | None = None, progress: bool = True,
                    sensor: int = 0) -> RenderResult:
    """Render (see :func:`render`) and write ``out_exr`` plus its PNG preview (same stem).

    The EXR (float32, atomic write) carries the metadata ``scene`` (path, ``<dict>`` or
    ``<mi.Scene>``), ``params`` (``name=value;...``, only when given), ``spp``, ``seed``,
    ``passes``, ``variant``, ``render_time_s``, ``mitsuba_version``, ``drjit_version``.
    The PNG is :func:`mi_normalmap.images.write_png_preview` with ``exposure`` (stops).
    Missing parent directories of ``out_exr`` are created. Both outputs are checked to be
    writable (:func:`mi_normalmap._util.check_writable`) before the scene is loaded, and the
    preview is made before either file is written; if writing the PNG fails (or is
    interrupted), the EXR just written is removed, so the pair is written whole or not at all.

    Raises:
        ValueError: ``out_exr`` does not end in ``.exr``; the film has a channel count other
            than 1, 3 or 4 (AOVs: use :func:`render` and ``write_exr(channels=...)``);
            plus everything :func:`render` raises.
    """
    import drjit as dr
    import mitsuba as mi

    require_variant("render_to_files")
    out_exr = Path(out_exr)
    if out_exr.suffix.lower() != ".exr":
        raise ValueError(f"render_to_files: out_exr={str(out_exr)!r} must end in .exr")
    exposure = check_exposure(exposure, "render_to_files")
    png_path = out_exr.with_suffix(".png")
    for target in (out_exr, png_path):  # before any work: a bad output loses no render
        check_writable(target, "render_to_files: output")
    scene, label = _as_scene(scene_or_path, params)
    image, spp, passes, seconds = _render_passes(scene, spp, seed, passes, progress, sensor)
    if image.shape[2] not in (1, 3, 4):
        raise ValueError(f"render_to_files: the render has {image.shape[2]} channels (AOVs?); "
                         "only 1, 3 or 4 are written here; use render() and write_exr(channels=)")
    metadata = {
        "scene": label, "spp": spp, "seed": int(seed), "passes": passes,
        "variant": mi.variant(), "render_time_s": float(seconds),
        "mitsuba_version": mi.__version__, "drjit_version": dr.__version__,
    }
    if params:
        metadata["params"] = ";".join(f"{k}={v}" for k, v in _param_strings(params).items())
    preview = to_srgb8(image, exposure)  # before writing: a failure here leaves no files
    out_exr.parent.mkdir(parents=True, exist_ok=True)
    write_exr(out_exr, image, metadata=metadata)
    try:
        png = write_png(png_path, preview)
    except BaseException:  # an EXR without its preview is a partial output: take it back
        with contextlib.suppress(OSError):
            out_exr.unlink()
        raise
    return RenderResult(image=image, exr_path=out_exr, png_path=png, spp=spp, seed=int(seed),
                        passes=passes, render_time_s=float(seconds), variant=mi.variant(),
                        metadata=metadata)
