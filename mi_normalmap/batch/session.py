"""A scene loaded once and changed in place, job after job (``mi.traverse`` + ``update()``).

:class:`SceneSession` holds the loaded scene, its :class:`mitsuba.SceneParameters` and the
*loaded* value of every parameter a sweep touches. Before each job the parameters the
previous job set but this one does not are put back to their loaded values, so updates never
accumulate across jobs. Swept values are made opaque (``dr.make_opaque``) in JIT variants,
the loaded ones included, so that changing a value changes no kernel: the kernels compile
for the first job and are reused (Dr.Jit's kernel cache) for every later one.

XML ``$parameters`` (what traverse cannot reach: film size, sample count, plugin choice,
file names of meshes, ...) reload the scene, only when a job's set of them differs from the
scene currently loaded.

Frozen renders (``freeze``: ``"auto"`` by default): in JIT variants a one-pass job can be
rendered by a frozen ``mi.render`` (Dr.Jit's :func:`drjit.freeze`): the first call records the
kernel launches, every later call replays them without tracing the scene's Python and C++
code again (~3 ms of one thread per 256 x 256 frame here, ~5 % of the frame). A replay reads
the current values of the JIT variables it was recorded with, so it follows a parameter only
where the plugin keeps what it derives from it in JIT variables too; a value compiled into the
kernel as a constant (a scalar transform, a host-side precomputation) would be replayed stale.
So only sweeps of the parameters of :data:`FREEZE_SAFE`, each proven to replay like a traced
render by ``tests/batch/test_frozen.py``, render frozen: with ``"auto"`` a sweep of any other
parameter renders traced, with ``True`` it is refused, and ``False`` never freezes
(docs/batch.md, "Frozen renders").
"""
from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..variant import require_variant
from .jobs import ALIASES, SweepJob

__all__ = ["FREEZE_MODES", "FREEZE_SAFE", "SceneSession", "check_freeze", "freeze_safe",
           "target_key"]

#: Parameters a frozen render follows exactly like a traced one, as ``(plugin, name)``:
#: the plugin's class name (``Object.class_name()``, e.g. ``PointLight``, or the Python class
#: of a Python plugin) and the parameter's last name. ``tests/batch/test_frozen.py`` changes
#: each one twice in a scene that holds them all and compares the frozen render with
#: ``mi.render`` (Mitsuba 3.9.1, Dr.Jit 1.5.0). Texture plugins are matched by the start of
#: their name (``BitmapTextureImpl[uint8]`` and ``[float]``). Not in it, on purpose: every
#: sensor and film parameter (not tested: a camera's derived transforms), scalar-typed ones
#: (``to_uv``, ``sampling_weight``: a plain value is compiled into the kernel, so a replay would
#: keep the recorded one).
FREEZE_SAFE = frozenset({
    ("PointLight", "position"), ("SpotLight", "to_world"), ("SpotLight", "cutoff_angle"),
    ("SpotLight", "beam_width"),
    ("SRGBReflectanceSpectrum", "value"), ("UniformSpectrum", "value"),
    ("BitmapTextureImpl", "data"),
    ("Rectangle", "to_world"), ("Sphere", "to_world"), ("Disk", "to_world"),
    ("Cube", "vertex_positions"),
    ("RoughPlastic", "alpha"), ("RoughPlastic", "eta"),
    ("TangentNormalMap", "strength"),
})


def target_key(key: str) -> str:
    """The traverse name an update key sets (an alias's target, else the key itself)."""
    prefix, _, leaf = key.rpartition(".")
    return f"{prefix}.{ALIASES[leaf]}" if leaf in ALIASES else key


#: The values of ``freeze``: ``"auto"`` (the default: frozen where every swept parameter is
#: in :data:`FREEZE_SAFE`, else traced), ``True`` (frozen; a swept parameter outside it is an
#: error), ``False`` (never frozen).
FREEZE_MODES = ("auto", True, False)


def check_freeze(mode) -> None:
    """Raise ``TypeError`` unless ``mode`` is one of :data:`FREEZE_MODES`."""
    if not (isinstance(mode, bool) or (isinstance(mode, str) and mode == "auto")):
        raise TypeError(f"render_sweep: freeze={mode!r}; accepted: 'auto', True or False")


def freeze_safe(params, target: str) -> bool:
    """Whether traverse parameter ``target`` of ``params`` (a :class:`mitsuba.SceneParameters`)
    is one of :data:`FREEZE_SAFE`."""
    node = params.properties[target][2]
    leaf = target.rpartition(".")[2]
    names = {type(node).__name__, node.class_name() if hasattr(node, "class_name") else ""}
    names |= {n.partition("[")[0] for n in names}
    return any((n, leaf) in FREEZE_SAFE for n in names)


def _is_jit(value) -> bool:
    import drjit as dr

    return dr.is_jit_v(value) if dr.is_array_v(value) else (
        _is_transform(value) and dr.is_jit_v(value.matrix))


def _is_transform(value) -> bool:
    return "Transform" in type(value).__name__ and hasattr(value, "matrix")


class SceneSession:
    """A loaded scene that jobs update in place.

    Args:
        scene: an XML path, a scene dict (``mi.load_dict``) or a loaded ``mi.Scene`` (then
            used, and changed, in place; jobs with XML parameters are refused).
        load_params: XML ``$parameters`` the scene is loaded with (XML path only).
        freeze: render one-pass jobs frozen (module docstring, "Frozen renders"): ``"auto"``
            (default) where every swept parameter is in :data:`FREEZE_SAFE`, ``True``
            (refusing any other), ``False`` (never).

    Raises:
        RuntimeError: no Mitsuba variant is active.
        TypeError: ``freeze`` is not one of :data:`FREEZE_MODES`.
        mi_normalmap.render.SceneError: the scene does not load.
    """

    def __init__(self, scene, load_params: Mapping[str, str] | None = None,
                 freeze: bool | str = "auto"):
        mi = require_variant("render_sweep")
        self._freeze = "auto"
        self.freeze = freeze
        self.source = scene
        self.load_params = {k: str(v) for k, v in (load_params or {}).items()}
        if isinstance(scene, (str, os.PathLike)):
            self.base_dir = Path(scene).resolve().parent
        else:
            self.base_dir = Path.cwd()
            if self.load_params:
                raise ValueError("render_sweep: params (XML $parameters) need the scene as "
                                 "an XML path")
        self._mi = mi
        self._swept: set[str] = set()
        self._load({})

    @property
    def freeze(self):
        """``"auto"``, ``True`` or ``False``: whether one-pass jobs render frozen where they
        can (module docstring, "Frozen renders"); settable between jobs (a sweep sets its own
        ``freeze=`` for its duration)."""
        return self._freeze

    @freeze.setter
    def freeze(self, mode) -> None:
        check_freeze(mode)
        if mode != self._freeze:
            self._swept_checked = False  # True refuses what "auto" renders traced
        self._freeze = mode

    # -- loading --------------------------------------------------------------------
    def _load(self, xml_params: Mapping[str, str]) -> None:
        from ..render import _as_scene, load_scene

        mi = self._mi
        if isinstance(self.source, (str, os.PathLike)):
            self.scene = load_scene(self.source, {**self.load_params, **xml_params})
        elif xml_params:
            raise ValueError(f"render_sweep: XML parameters {sorted(xml_params)} need the scene "
                             f"as an XML path; got {type(self.source).__name__}")
        elif isinstance(self.source, mi.Scene):
            self.scene = self.source
        else:
            self.scene = _as_scene(self.source, None)[0]
        self.xml_params = dict(xml_params)
        self.params = mi.traverse(self.scene)
        self.originals: dict = {}
        self._matrices: dict = {}  # id of a loaded transform in originals -> its scalar copy
        self._touched: set[str] = set()
        self._memory_checked: set[int] = set()  # spp values whose film memory was checked
        self._frozen = None  # the frozen mi.render of this loaded scene (made on first use)
        #: Why this loaded scene renders traced although ``freeze`` is on (Dr.Jit's refusal
        #: to record it, one line); ``None`` otherwise.
        self.freeze_failure: str | None = None
        self._swept_checked = False  # the swept targets checked against FREEZE_SAFE
        #: Swept targets outside :data:`FREEZE_SAFE` (with ``freeze="auto"`` the jobs then
        #: render traced).
        self.unsafe: list[str] = []
        self.prepare(self._swept)

    def prepare(self, keys: Iterable[str]) -> None:
        """Keep the loaded values of ``keys`` (update keys or aliases) and make them opaque.

        Raises:
            KeyError: a key the scene does not have (the message lists close names).
        """
        import drjit as dr

        changed = False
        for key in keys:
            target = target_key(key)
            if target in self.originals:  # checked and kept already (every job after the first)
                self._swept.add(key)
                continue
            target = self._check(target, key)
            self._swept.add(key)
            self._swept_checked = False  # a new swept target: checked again
            value = self.params[target]
            if not isinstance(value, (bool, int, float, str)):
                # traverse hands out references to the plugin's own members: keep a copy,
                # or the "loaded value" would follow every update.
                value = dr.copy(value)
            if _is_jit(value):
                dr.make_opaque(value)
                self.params[target] = dr.copy(value)
                changed = True
            self.originals[target] = value
        if changed:
            self.params.update()

    def _check(self, target: str, key: str) -> str:
        if target not in self.params.keys():
            close = difflib.get_close_matches(target, list(self.params.keys()), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else \
                "; list them with print(mi.traverse(scene))"
            raise KeyError(f"render_sweep: the scene has no parameter {target!r} (from job key "
                           f"{key!r}){hint}")
        return target

    # -- jobs -----------------------------------------------------------------------
    def apply(self, job: SweepJob) -> None:
        """Set the scene to its loaded state plus ``job``'s updates (reload if its XML
        parameters differ from the loaded scene's)."""
        if job.xml_params != self.xml_params:
            self._load(job.xml_params)
        self.prepare(job.updates)
        values = {target_key(k): self._convert(k, v) for k, v in job.updates.items()}
        for target in self._touched - set(values):
            self.params[target] = _copy(self.originals[target])
        for target, value in values.items():
            self.params[target] = value
        if values or self._touched:
            self.params.update()
        self._touched = set(values)

    def _convert(self, key: str, value):
        """A plain value as the type of the parameter it sets (opaque in JIT variants)."""
        import drjit as dr

        target = target_key(key)
        orig = self.originals[target]
        leaf = key.rpartition(".")[2]
        try:
            if leaf == "rotate" and target != key:
                value = self._rotated(orig, value)
            elif leaf == "filename" and target != key:
                value = self._image_file(orig, value)
            elif isinstance(orig, (float, int)) and not isinstance(orig, bool):
                value = type(orig)(np.asarray(value, dtype=np.float64).item())
            elif _is_transform(orig):
                n = np.array(orig.matrix).shape[0]
                m = np.asarray(value, dtype=np.float64)
                if m.shape != (n, n):
                    raise ValueError(f"expected a {n}x{n} matrix, got shape {m.shape}")
                value = type(orig)(type(orig.matrix)(m))
            elif "Tensor" in type(orig).__name__:
                dtype = np.array(orig).dtype
                value = type(orig)(np.asarray(value, dtype=dtype))
            else:
                flat = np.ravel(np.asarray(value, dtype=np.float64)).tolist()
                value = type(orig)(*flat) if len(flat) > 1 else type(orig)(flat[0])
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"render_sweep: {key}={_short(value)}: cannot become the "
                             f"parameter's type {type(orig).__name__} ({exc})") from None
        if _is_jit(value):
            dr.make_opaque(value)
        return value

    def _rotated(self, orig, value):
        mi = self._mi
        if isinstance(value, Mapping):
            axis, angle = value.get("axis"), value.get("angle")
        else:
            flat = list(np.ravel(np.asarray(value, dtype=np.float64)))
            if len(flat) != 4:
                raise ValueError("a rotation is [ax, ay, az, degrees] or "
                                 "{'axis': [...], 'angle': degrees}")
            axis, angle = flat[:3], flat[3]
        axis = np.asarray(axis, dtype=np.float64)
        if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
            raise ValueError(f"the axis must be 3 numbers, not all zero; got {axis.tolist()}")
        axis = axis / np.linalg.norm(axis)
        # Scalar transforms, as the XML's <rotate> and a hand-written loop compose them
        # (float32, on the host: ~0.01 ms, against ~0.2 ms through a numpy matrix and a JIT
        # matrix made from it); the JIT transform is made from the result once.
        scalar = getattr(mi, "Scalar" + type(orig).__name__.removeprefix("Scalar"))
        loaded = self._matrices.get(id(orig))
        if loaded is None:  # the loaded matrix read back once per parameter, not per job
            loaded = self._matrices[id(orig)] = scalar(
                np.array(orig.matrix, dtype=np.float64).reshape(4, 4))
        return type(orig)(scalar().rotate(axis.tolist(), float(angle)) @ loaded)

    def _image_file(self, orig, name):
        mi = self._mi
        path = Path(name)
        path = path if path.is_absolute() else self.base_dir / path
        if not path.is_file():
            raise ValueError(f"image file not found: {path}")
        bitmap = mi.Bitmap(str(path))
        as_bytes = type(orig).__name__.endswith("u8")
        if as_bytes and bitmap.component_format() != mi.Struct.Type.UInt8:
            bitmap = bitmap.convert(component_format=mi.Struct.Type.UInt8, srgb_gamma=False)
        elif not as_bytes:
            bitmap = bitmap.convert(component_format=mi.Struct.Type.Float32, srgb_gamma=False)
        arr = np.array(bitmap)
        arr = arr[:, :, None] if arr.ndim == 2 else arr
        channels = orig.shape[2] if len(orig.shape) == 3 else 1
        if arr.shape[2] != channels:
            raise ValueError(f"{path} has {arr.shape[2]} channels; the texture has {channels}")
        return type(orig)(np.ascontiguousarray(arr))

    def reset(self) -> None:
        """Put every parameter a job set back to its loaded value."""
        for target in self._touched:
            self.params[target] = _copy(self.originals[target])
        if self._touched:
            self.params.update()
        self._touched = set()

    def render(self, job: SweepJob) -> np.ndarray:
        """Apply ``job`` and render it: float32 (H, W, C) linear image."""
        return self.launch(job)()

    def launch(self, job: SweepJob):
        """Apply ``job`` and start its render without waiting for it: a function that waits
        and returns the image (float32 (H, W, C), linear).

        In JIT variants a one-pass job's kernels are launched (``dr.eval``) and run on
        Dr.Jit's threads (or the GPU) while this thread does other work (a sweep writes the
        previous frame's files) until the function is called; the render is frozen where
        :meth:`frozen` says so (module docstring). The first job of each spp has its film
        memory checked first. A job that needs several passes
        (:func:`mi_normalmap.render.render`) and scalar variants render here, before this
        returns."""
        import drjit as dr

        from ..render import _SEED_LIMIT, _film_channels, _pass_plan, check_film_memory

        self.apply(job)
        film = self.scene.sensors()[0].film()
        size = film.crop_size()
        n_pixels = int(size[0]) * int(size[1])
        if (not dr.is_jit_v(self._mi.Float) or job.seed + 1 > _SEED_LIMIT
                or len(_pass_plan(job.spp, n_pixels, None)) != 1):
            image = self._render_applied(job)
            return lambda: image
        if job.spp not in self._memory_checked:  # traverse cannot resize the film
            check_film_memory(int(size[0]), int(size[1]), _film_channels(film), 1,
                              label="render")
            self._memory_checked.add(job.spp)
        # one pass: what mi_normalmap.render.render does for it (_render_passes)
        img = self._render_frozen(job) if self.frozen() else None
        if img is None:
            img = self._mi.render(self.scene, sensor=0, spp=job.spp, seed=job.seed)
        dr.eval(img)
        return lambda: np.array(img, dtype=np.float32)

    def frozen(self) -> bool:
        """Whether one-pass jobs render frozen: ``freeze`` is not ``False``, the variant is a
        JIT one, every swept parameter is in :data:`FREEZE_SAFE` (else ``"auto"`` renders
        traced: :attr:`unsafe` lists them) and Dr.Jit has not refused to record this scene
        (:attr:`freeze_failure`).

        Raises:
            ValueError: ``freeze`` is ``True`` and a swept parameter is not one of
                :data:`FREEZE_SAFE` (a replay might keep its recorded value); also where
                this scene already renders traced, so that a sweep is refused alike whatever
                the session rendered before.
        """
        import drjit as dr

        if self._freeze is False or not dr.is_jit_v(self._mi.Float):
            return False
        if not self._swept_checked:
            targets = sorted({target_key(k) for k in self._swept})
            self.unsafe = [t for t in targets if not freeze_safe(self.params, t)]
            if self.unsafe and self._freeze is True:
                unsafe = self.unsafe
                raise ValueError(
                    f"render_sweep: freeze=True, but {', '.join(unsafe)} "
                    f"{'is' if len(unsafe) == 1 else 'are'} not known to replay exactly in a "
                    "frozen render; frozen sweeps take the parameters of "
                    "mi_normalmap.batch.session.FREEZE_SAFE (plugin, name): "
                    f"{', '.join(f'{c}.{n}' for c, n in sorted(FREEZE_SAFE))}; or use "
                    "freeze='auto' (such sweeps render traced) or False")
            self._swept_checked = True
        return not self.unsafe and self.freeze_failure is None

    def drop_recording(self) -> None:
        """Forget the frozen render recorded so far: the next frozen job records again.
        :func:`~mi_normalmap.batch.render_sweep` calls it when it starts, so that a change
        made to the scene outside the session between two sweeps (a parameter set by hand
        through ``mi.traverse``) is seen: a replay would keep a recorded constant."""
        self._frozen = None

    def _render_frozen(self, job: SweepJob):
        """``job``'s image tensor from the frozen render, or ``None`` when this scene cannot
        be frozen because Dr.Jit refuses to record it: the function reads a variable it cannot
        reach from the inputs (a plugin that is not fully traversable: in Mitsuba 3.9.1 the
        ``orthographic`` sensor, for one).

        Freezing is then off for this loaded scene (:attr:`freeze_failure` says why; with
        ``freeze=True`` a ``RuntimeWarning`` too) and the job renders traced."""
        import drjit as dr

        mi = self._mi
        if self._frozen is None:
            def render(scene, spp, seed):
                return mi.render(scene, sensor=0, spp=spp, seed=seed)

            self._frozen = dr.freeze(render)
        seed = mi.UInt32(job.seed)
        dr.make_opaque(seed)  # a variable of the recording: a new seed replays it
        try:
            return self._frozen(self.scene, job.spp, seed)
        except RuntimeError as exc:
            from .._util import one_line

            return self._stop_freezing("this scene cannot be rendered frozen ("
                                       f"{one_line(exc.__cause__ or exc)})")

    def _stop_freezing(self, why: str) -> None:
        """Freezing off for this loaded scene, for reason ``why`` (:attr:`freeze_failure`);
        with ``freeze=True`` (asked for, not ``"auto"``) a ``RuntimeWarning`` says so."""
        import warnings

        self._frozen, self.freeze_failure = None, why
        if self._freeze is True:
            warnings.warn(f"render_sweep: freeze=True, but {why}; rendering traced",
                          RuntimeWarning, stacklevel=5)

    def _render_applied(self, job: SweepJob) -> np.ndarray:
        from ..render import render

        first = job.spp not in self._memory_checked  # traverse cannot resize the film
        image = render(self.scene, spp=job.spp, seed=job.seed, progress=False,
                       check_memory=first)
        self._memory_checked.add(job.spp)
        return image


def _copy(value):
    import drjit as dr

    return value if isinstance(value, (bool, int, float, str)) else dr.copy(value)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
