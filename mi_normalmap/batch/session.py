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

Works in the active Mitsuba variant; sets no variant and registers no plugins.
"""
from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..variant import require_variant
from .jobs import ALIASES, SweepJob

__all__ = ["SceneSession", "target_key"]


def target_key(key: str) -> str:
    """The traverse name an update key sets (an alias's target, else the key itself)."""
    prefix, _, leaf = key.rpartition(".")
    return f"{prefix}.{ALIASES[leaf]}" if leaf in ALIASES else key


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

    Raises:
        RuntimeError: no Mitsuba variant is active.
        mi_normalmap.render.SceneError: the scene does not load.
    """

    def __init__(self, scene, load_params: Mapping[str, str] | None = None):
        mi = require_variant("render_sweep")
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
        self._matrices: dict = {}  # id of a loaded transform in originals -> its numpy matrix
        self._touched: set[str] = set()
        self._memory_checked: set[int] = set()  # spp values whose film memory was checked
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
        rot = np.array(mi.ScalarTransform4f().rotate(axis.tolist(), float(angle)).matrix,
                       dtype=np.float64)
        loaded = self._matrices.get(id(orig))
        if loaded is None:  # the loaded matrix read back once per parameter, not per job
            loaded = self._matrices[id(orig)] = np.array(orig.matrix,
                                                         dtype=np.float64).reshape(4, 4)
        return type(orig)(type(orig.matrix)(rot @ loaded))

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
        self.apply(job)
        return self._render_applied(job)

    def launch(self, job: SweepJob):
        """Apply ``job`` and start its render without waiting for it: a function that waits
        and returns the image of :meth:`render` (the same bits).

        In JIT variants the kernels are launched (``dr.eval``) and run on Dr.Jit's threads
        (or the GPU) while this thread does other work (a sweep writes the previous frame's
        files) until the function is called. A job that :meth:`render` would render in
        several passes, the first job of each spp (its film memory is checked) and scalar
        variants render here, before this returns."""
        import drjit as dr

        from ..render import _SEED_LIMIT, _pass_plan

        self.apply(job)
        size = self.scene.sensors()[0].film().crop_size()
        if (job.spp not in self._memory_checked or not dr.is_jit_v(self._mi.Float)
                or job.seed + 1 > _SEED_LIMIT
                or len(_pass_plan(job.spp, int(size[0]) * int(size[1]), None)) != 1):
            image = self._render_applied(job)
            return lambda: image
        # one pass: exactly what render() does for it (mi_normalmap.render._render_passes)
        img = self._mi.render(self.scene, sensor=0, spp=job.spp, seed=job.seed)
        dr.eval(img)
        return lambda: np.array(img, dtype=np.float32)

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
