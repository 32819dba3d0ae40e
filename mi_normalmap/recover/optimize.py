"""Gradient descent on a normal map from images under known point lights.

:func:`recover_normal_map` owns the whole loop:

* **Unknown**: by default per-texel slopes ``(sx, sy)`` with ``n = normalize(-sx, -sy, 1)``
  in map space (the texel's raw ``(2 r - 1, 2 g - 1, 2 b - 1)`` frame). Every value is a
  valid, front-facing unit normal, no projection step is needed, and a flat map is ``s = 0``.
  ``parametrisation="vector"`` (an unnormalised 3-vector the forward pass normalises),
  ``"height"`` (a height per texel corner) and ``"height+slopes"`` (a height plus a residual)
  are the alternatives (:mod:`.normals`; measured in ``docs/recovery.md``); the default
  ``"auto"`` picks ``"height+slopes"`` where the start map is close to a height field and
  ``"slopes"`` otherwise (:func:`.normals.choose_parametrisation`). The texels written are
  ``rgb = n * 0.5 + 0.5``, which the plugin decodes back to ``n`` (times ``strength`` on x, y).
* **Joint unknowns** (optional, ``unknowns=``): the nested BSDF's per-texel albedo, global
  specular reflectance and exponent, optimised with the map through valid-by-construction
  transforms (sigmoid, softplus, exp: :mod:`.unknowns`), from the scene's values.
* **Coarse to fine**: the slopes live on a grid ``levels[i]`` texels wide, bilinearly
  upsampled (a fixed linear map, differentiated by Dr.Jit) to the map's resolution; each level
  starts from the previous one's result. Low levels move whole bevels at once, past the
  highlight that traps a per-texel start (``docs/recovery.md``).
* **Every light, every step**: all K images in one pass (:func:`.multilight.render_lights`).
* **Seeds**: the loss and its derivative ``dL/dI`` come from a primal render with seed
  ``2 i``, the gradient is back-propagated through an independent render with seed
  ``2 i + 1`` (``i`` the global iteration, offset by ``seed``): an unbiased gradient of the
  expected loss, fresh samples every iteration (as ``mi.render(seed=, seed_grad=)``).
* **Robust loss**: Huber on the pixel residuals (``delta`` a fraction of the mean target),
  or ``"l2"``.
* **Early stopping**: a level ends when its smoothed loss has not improved by ``tol``
  (relative) over ``patience`` iterations, or after its iteration budget; the run ends after
  the last level, or when ``time_limit`` is near (the best map so far is returned; a soft
  bound: a kernel already running is not interrupted, see :mod:`.budget` for a hard one).
* **Checkpoint**: with ``checkpoint=PATH`` (``.npz``) the state (level, iteration, slopes,
  Adam moments, best map, history) is written atomically every ``checkpoint_every``
  iterations and at the end; a later call with the same path and problem resumes from it.

Adam is implemented here in a few Dr.Jit lines so that its moments can be checkpointed.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._util import atomic_write
from ..io.exr import write_exr
from ..io.png import write_png
from ..textures.encoding import decode_normals, quantize
from .maps import angular_error_deg, rgb_channels, rgb_from_slopes, slopes_from_rgb
from .budget import WRITE_LOCK
from .multilight import render_lights
from .normals import PARAMETRISATIONS, choose_parametrisation, parametrisation as _parametrisation
from .unknowns import UNKNOWNS, resolve_unknowns

__all__ = ["Result", "recover_normal_map", "default_levels", "slopes_from_rgb",
           "rgb_from_slopes", "angular_error_deg", "PARAMETRISATIONS", "UNKNOWNS"]

LOSSES = ("huber", "l2")

#: A call's first iteration (trace + compile of the renderer's kernels) before anything is
#: measured: 4 s, or twice the last call's typical iteration in this process (Dr.Jit has
#: its kernels cached). Only its primal share must fit before the iteration starts: the
#: primal pass is then timed and the rest judged from that (:data:`BACKWARD_OVER_PRIMAL`).
_FIRST_ITERATION_S = [4.0]

#: The first iteration's differentiated pass and step are taken to cost this many times its
#: primal pass (loss included), both with their compilation. Measured (2 cores, load ~10, a
#: new light set, so every kernel compiled): the rest over the primal 2.65 (diffuse, 1.85 s
#: primal) and 3.10 (Blinn-Phong, 2.00 s); with Dr.Jit's kernel cache warm 5 (0.05 s primal,
#: where it does not matter). ``timings["first_primal_s"]``, ``["first_iteration_s"]``.
BACKWARD_OVER_PRIMAL = 4.0


# ---------------------------------------------------------------------------------------
# numpy helpers
# ---------------------------------------------------------------------------------------
def _resample(arr: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resampling of ``(h, w, C)`` to ``size`` (texel centres aligned, clamped);
    integer down-sampling factors use the box average."""
    h, w = arr.shape[:2]
    H, W = size
    if (H, W) == (h, w):
        return arr.copy()
    if h % H == 0 and w % W == 0:
        fy, fx = h // H, w // W
        return arr.reshape(H, fy, W, fx, -1).mean(axis=(1, 3))
    wy, iy = _axis_weights(h, H)
    wx, ix = _axis_weights(w, W)
    out = np.zeros((H, W, arr.shape[2]))
    for a in range(2):
        for b in range(2):
            out += (wy[a][:, None, None] * wx[b][None, :, None]) * arr[iy[a]][:, ix[b]]
    return out


def _axis_weights(n_in: int, n_out: int):
    x = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    x0 = np.floor(x)
    f = x - x0
    i0 = np.clip(x0, 0, n_in - 1).astype(np.int64)
    i1 = np.clip(x0 + 1, 0, n_in - 1).astype(np.int64)
    return (1.0 - f, f), (i0, i1)


def default_levels(map_size: tuple[int, int], coarsest: int = 16) -> list[tuple[int, int]]:
    """Grid sizes from coarse to the map's own: halving while both sides stay >= ``coarsest``
    and divide evenly (at most 3 levels)."""
    h, w = map_size
    levels = [(h, w)]
    while len(levels) < 3 and h % 2 == 0 and w % 2 == 0 and h // 2 >= coarsest \
            and w // 2 >= coarsest:
        h, w = h // 2, w // 2
        levels.insert(0, (h, w))
    return levels


# ---------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------
@dataclass
class Result:
    """What :func:`recover_normal_map` returns.

    Attributes:
        rgb: ``(H, W, 3)`` float32 raw normal map ``n * 0.5 + 0.5`` in the scene's convention
            (the best iterate by loss).
        convention: that convention (``"opengl"`` / ``"directx"``).
        initial_rgb: the starting map (photometric stereo, flat or the user's).
        history: one dict per iteration: ``iteration``, ``level`` (grid height), ``time_s``
            (since the call began), ``loss``, and with a truth ``mean_deg``, ``p95_deg``.
        timings: ``setup_s`` (loading, compiling excluded), ``init_s``, ``optimise_s``,
            ``total_s``, ``iterations``, ``per_iteration_s`` (median, first 2 excluded),
            ``first_iteration_s`` and ``first_primal_s`` (the first iteration, compilation
            included, and its primal pass; ``nan`` when none ran).
        stopped: ``"converged"``, ``"iterations"`` or ``"time_limit"``.
        albedo: with ``"albedo"`` among the unknowns, the recovered linear albedo
            ``(H_a, W_a, C)`` float32 in (0, 1) (the albedo bitmap's resolution), else None.
        specular: with ``"specular"``, the specular reflectance ``(C,)`` (C = 1 grey or 3
            RGB, as the scene holds it), else None.
        exponent: with ``"exponent"``, the Blinn-Phong exponent (float), else None.
        parametrisation: the normals' parametrisation used (with ``"auto"``: the one chosen).
        non_integrability: with ``parametrisation="auto"``, the start map's
            :func:`~.normals.non_integrability` that chose it (``nan``: a flat start), else None.
    """

    rgb: np.ndarray
    convention: str
    initial_rgb: np.ndarray
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    stopped: str = "iterations"
    albedo: np.ndarray | None = None
    specular: np.ndarray | None = None
    exponent: float | None = None
    parametrisation: str = "slopes"
    non_integrability: float | None = None

    def scalars(self) -> dict:
        """The recovered global unknowns, JSON-ready (empty without any)."""
        out = {}
        if self.specular is not None:
            out["specular_reflectance"] = [float(v) for v in np.ravel(self.specular)]
        if self.exponent is not None:
            out["exponent"] = float(self.exponent)
        return out

    def normals(self) -> np.ndarray:
        """Unit tangent-space normals ``(H, W, 3)``, OpenGL frame (``+y`` up the picture)."""
        return decode_normals(np.clip(self.rgb, 0.0, 1.0), self.convention)

    def error_deg(self, truth_rgb) -> np.ndarray:
        """Per-texel angular error (degrees) against a raw truth map of the same convention."""
        return angular_error_deg(self.rgb, truth_rgb)

    def write(self, path, *, png_bits: int = 8) -> list[Path]:
        """Write ``path`` (``.exr``, RGB ``n * 0.5 + 0.5``) and a PNG beside it (8 or 16-bit
        raw codes, :func:`mi_normalmap.textures.quantize`); atomic. Returns the paths.

        With joint unknowns also: the albedo as ``<stem>_albedo.exr`` (linear) and
        ``<stem>_albedo.png`` (8-bit sRGB-encoded, for viewing or for a ``bitmap`` with
        ``raw=false``); the global values in the map EXR's header (``specular_reflectance``,
        ``exponent``) and, with the file names, in ``<stem>.json``."""
        path = Path(path)
        rgb = np.clip(self.rgb, 0.0, 1.0).astype(np.float32)
        meta = {"convention": self.convention, "encoding": "n * 0.5 + 0.5 (raw)"}
        scalars = self.scalars()
        for k, v in scalars.items():
            meta[k] = json.dumps(v)
        exr = write_exr(path, rgb, metadata=meta)
        png = path.with_suffix(".png")
        codes = quantize(rgb, png_bits)
        write_png(png, codes)
        written = [exr, png]
        if self.albedo is None and not scalars:
            return written
        info = {"normal_map": exr.name, "convention": self.convention,
                "parametrisation": self.parametrisation, **scalars}
        if self.albedo is not None:
            from ..images import to_srgb8

            albedo = np.clip(np.asarray(self.albedo, np.float32), 0.0, 1.0)
            a_exr = write_exr(path.with_name(path.stem + "_albedo.exr"), albedo,
                              metadata={"encoding": "linear albedo"})
            a_png = path.with_name(path.stem + "_albedo.png")
            write_png(a_png, to_srgb8(albedo if albedo.shape[2] != 1 else albedo[..., 0]))
            info["albedo"] = {"exr": a_exr.name, "exr_encoding": "linear",
                              "png": a_png.name, "png_encoding": "sRGB, 8-bit"}
            written += [a_exr, a_png]
        side = path.with_suffix(".json")
        text = json.dumps(info, indent=2) + "\n"
        atomic_write(side, lambda f: f.write(text.encode()))
        written.append(side)
        return written


# ---------------------------------------------------------------------------------------
# Dr.Jit pieces
# ---------------------------------------------------------------------------------------
class _Adam:
    """Adam (Kingma & Ba) on one flat ``mi.Float`` parameter; moments exportable."""

    def __init__(self, mi, dr, x: np.ndarray, lr: float, beta1=0.9, beta2=0.99, eps=1e-8):
        self.mi, self.dr = mi, dr
        self.shape = x.shape
        self.x = mi.Float(np.ascontiguousarray(x, dtype=np.float32).ravel())
        self.m = dr.zeros(mi.Float, dr.width(self.x))
        self.v = dr.zeros(mi.Float, dr.width(self.x))
        self.t = 0
        self.lr, self.b1, self.b2, self.eps = lr, beta1, beta2, eps

    def step(self, grad, lr=None):
        dr = self.dr
        lr = self.lr if lr is None else lr
        self.t += 1
        self.m = self.b1 * self.m + (1.0 - self.b1) * grad
        self.v = self.b2 * self.v + (1.0 - self.b2) * dr.square(grad)
        c1 = 1.0 - self.b1 ** self.t
        c2 = 1.0 - self.b2 ** self.t
        step = (lr * math.sqrt(c2) / c1) * self.m / (dr.sqrt(self.v) + self.eps)
        self.x = dr.detach(self.x) - step
        dr.eval(self.x, self.m, self.v)

    def state(self) -> dict:
        return {"x": np.array(self.x).reshape(self.shape), "m": np.array(self.m),
                "v": np.array(self.v), "t": np.array(self.t)}

    def load(self, state: dict):
        mi = self.mi
        self.x = mi.Float(state["x"].astype(np.float32).ravel())
        self.m = mi.Float(state["m"].astype(np.float32))
        self.v = mi.Float(state["v"].astype(np.float32))
        self.t = int(state["t"])


class _Upsample:
    """Bilinear ``(h, w, C)`` -> ``(H, W, C)`` as gathers (differentiable), flat arrays."""

    def __init__(self, mi, dr, src: tuple[int, int], dst: tuple[int, int], channels: int = 2):
        self.mi, self.dr = mi, dr
        self.identity = src == dst
        if self.identity:
            return
        wy, iy = _axis_weights(src[0], dst[0])
        wx, ix = _axis_weights(src[1], dst[1])
        self.terms = []
        for a in range(2):
            for b in range(2):
                weight = (wy[a][:, None] * wx[b][None, :]).ravel()
                index = (iy[a][:, None] * src[1] + ix[b][None, :]).ravel()
                idx2 = np.stack([index * channels + c for c in range(channels)],
                                axis=1).ravel()
                w2 = np.repeat(weight, channels)
                self.terms.append((mi.UInt32(idx2.astype(np.uint32)),
                                   mi.Float(w2.astype(np.float32))))

    def __call__(self, x):
        if self.identity:
            return x
        out = None
        for idx, w in self.terms:
            v = self.dr.gather(self.mi.Float, x, idx) * w
            out = v if out is None else out + v
        return out


def _texels(mi, dr, param, x_flat, map_size, channels: int):
    """Flat parameters at the map's grid (:mod:`.normals`) -> the bitmap's flat data
    (``channels`` per texel, RGB ``n * 0.5 + 0.5``)."""
    n_texels = map_size[0] * map_size[1]
    i = dr.arange(mi.UInt32, n_texels)
    nx, ny, nz = param.normals_dr(mi, dr, x_flat, map_size)
    comps = [0.5 + 0.5 * nx, 0.5 + 0.5 * ny, 0.5 + 0.5 * nz]
    if channels == 4:
        comps.append(dr.full(mi.Float, 1.0, n_texels))
    out = dr.zeros(mi.Float, n_texels * channels)
    for c, v in enumerate(comps):
        dr.scatter(out, v, i * channels + c)
    return out


def _loss_grad(dr, mi, image, target, kind: str, delta: float, n: int):
    """``(loss, dL/dimage)`` of the mean robust loss, both detached."""
    r = image - target
    if kind == "l2":
        return dr.sum(dr.square(r)) / n, (2.0 / n) * r
    a = dr.abs(r)
    quad = a <= delta
    rho = dr.select(quad, 0.5 * dr.square(r) / delta, a - 0.5 * delta)
    return dr.sum(rho) / n, dr.clip(r / delta, -1.0, 1.0) / n


# ---------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------
def _fingerprint(problem, levels, spp, param_name="slopes", unknowns=()) -> str:
    h = hashlib.sha1()
    if param_name != "slopes" or unknowns:        # (older checkpoints stay valid)
        h.update(json.dumps([param_name, list(unknowns)]).encode())
    h.update(np.ascontiguousarray(problem.targets).tobytes())
    h.update(json.dumps([[list(l.position), list(l.intensity)] for l in problem.lights]).encode())
    h.update(json.dumps([list(problem.map_size), [list(l) for l in levels], spp]).encode())
    return h.hexdigest()


def _save_checkpoint(path: Path, payload: dict) -> None:

    buf = io.BytesIO()
    np.savez(buf, **payload)
    with WRITE_LOCK:         # a watchdog (budget.py) does not exit halfway through it
        atomic_write(path, lambda f: f.write(buf.getvalue()))


def _rescale_albedo(mi, dr, problem, u, target_np, spp, sampler_obj, seed) -> None:
    """Scale the scene's albedo (the joint unknown's start) per channel by the ratio of the
    targets' total to one render's with the scene as it is (its placeholder map): a start
    far too bright or too dark would otherwise be fitted by tilting texels away from (or
    towards) the lights faster than the albedo moves, and the map would not come back."""
    with dr.suspend_grad():
        img = np.array(render_lights(problem.scene, problem.lights, spp=spp,
                                     seed=seed * 100003 + 99991, bsdf=problem.bsdf,
                                     sampler=sampler_obj), np.float64)
    k = len(problem.lights)
    rendered = img.reshape(-1, k, 3).sum(axis=(0, 1))
    wanted = np.asarray(target_np, np.float64).reshape(-1, k, 3).sum(axis=(0, 1))
    ratio = np.where(rendered > 0, wanted / np.maximum(rendered, 1e-30), 1.0)
    albedo = u.current(problem.params)
    ratio = ratio if albedo.shape[-1] == 3 else np.full(albedo.shape[-1], ratio.mean())
    albedo = np.clip(albedo * ratio, 0.01, 0.99).astype(np.float32)
    problem.params[u.key] = mi.TensorXf(albedo)
    problem.params.update()


def _auto_init(problem) -> str:
    """``"photometric"`` for a purely diffuse nested BSDF (the Lambertian model holds and is
    fast), else ``"search"``."""
    import mitsuba as mi

    flags = int(problem.bsdf.m_flags)
    diffuse = int(mi.BSDFFlags.DiffuseReflection) | int(mi.BSDFFlags.FrontSide) \
        | int(mi.BSDFFlags.BackSide)
    return "photometric" if flags & ~diffuse == 0 else "search"


def recover_normal_map(problem, *, init="auto", truth=None, levels=None,
                       iterations=(60, 60, 400), spp: int = 4, lr: float = 0.05,
                       loss: str = "huber", huber_delta: float = 0.05, seed: int = 0,
                       lr_decay: float = 0.1, tol: float = 1e-3, patience: int = 40, time_limit: float | None = None,
                       deadline: float | None = None, checkpoint=None,
                       checkpoint_every: int = 20, progress: bool = False,
                       sampler: str = "stratified", init_share: float = 2.0 / 3.0,
                       callback=None, unknowns=(), parametrisation: str = "auto",
                       unknowns_lr: float | None = None, best=None) -> Result:
    """Recover the surface's normal map from the problem's images (see the module docstring).

    Args:
        problem: :class:`~mi_normalmap.recover.problem.Problem` (scene, lights, images).
        init: ``"auto"`` (the default: ``"photometric"`` where the nested BSDF is purely
            diffuse, else ``"search"``), ``"search"`` (the per-texel grid search with the scene's own
            BSDF, :func:`.search.search_normals`, then the neighbour-aware coordinate search
            :func:`.search.refine_with_neighbours`; given at most ``init_share`` of a time
            limit), ``"photometric"`` (robust
            Lambertian photometric stereo), ``"flat"``, or a raw RGB map ``(H, W, 3)`` in the
            scene's convention.
        truth: optional raw RGB truth map ``(H, W, 3)`` (same convention): the history then
            holds the angular error per iteration. Never used by the optimisation.
        levels: grid sizes ``[(h, w), ...]`` coarse to fine, the last the map's size
            (default: :func:`default_levels` from a flat start, else ``[map_size]``: a good
            start has detail that coarse levels would blur away).
        iterations: maximum iterations per level (an int applies to every level; a sequence
            is aligned with the *last* levels).
        spp: samples per pixel of each render. lr: Adam's step on the slopes, decayed
            exponentially to ``lr * lr_decay`` over each level's iteration budget (on the
            last level with a time limit: over the time left, if that ends first).
        loss: ``"huber"`` (``delta = huber_delta * mean(target)``) or ``"l2"``.
        seed: offset of every sampler seed.
        tol, patience: early stopping per level (relative improvement of the smoothed loss).
        time_limit: seconds from this call's start; ``deadline``: an absolute
            ``time.monotonic()``. The loop stops early enough to return by then.
        checkpoint: ``.npz`` path to resume from and write to (atomically).
        progress: show a tqdm bar with the loss (and the angular error with ``truth``).
        sampler: ``"stratified"`` (jittered strata in each pixel, ``spp`` a square: lower
            variance, still unbiased), ``"independent"`` or ``"scene"`` (the sensor's own).
        init_share: with a time limit, the largest fraction of it the ``"search"`` start may
            use (the rest is gradient descent's).
        callback: ``callback(iteration, rgb, record)`` after each iteration.
        unknowns: the nested BSDF's parameters to recover with the map, any of
            ``"albedo"`` (per texel: the scene's ``diffuse_reflectance``/``reflectance``
            must be a float ``bitmap``, whose resolution and texels are the albedo's size and
            start), ``"specular"`` (a constant ``specular_reflectance``) and ``"exponent"``
            (a constant ``exponent``), as a sequence or a comma-separated string.
            ``ValueError`` for a name the BSDF does not have. Valid by construction:
            ``sigmoid``, ``softplus``, ``exp`` of the optimised variables (:mod:`.unknowns`).
            The albedo's start is the scene's, scaled per channel so that one render with
            the scene's placeholder map has the targets' total (before the map's start is
            computed; not on a resume).
        parametrisation: the normals' variables, ``"auto"`` (the default: ``"height+slopes"``
            where the start map is close to a height field, else ``"slopes"``, chosen by
            :func:`.normals.choose_parametrisation` once the start is known), ``"slopes"``,
            ``"vector"``, ``"height"`` or ``"height+slopes"`` (:mod:`.normals`).
        unknowns_lr: Adam's step on the joint unknowns' variables (default ``lr``), decayed
            as ``lr``.
        best: a :class:`.budget.BestSoFar` to publish to: the scene's placeholder map at
            once, the start map when it is ready, then every new best iterate (for a watchdog
            that must write a result at a fixed time, whatever the loop is doing).

    Returns:
        :class:`Result`.
    """
    import drjit as dr
    import mitsuba as mi

    t0 = time.monotonic()
    if time_limit is not None:
        end = t0 + float(time_limit)
        deadline = end if deadline is None else min(deadline, end)
    if loss not in LOSSES:
        raise ValueError(f"recover_normal_map: loss={loss!r}; accepted: {LOSSES}")
    if isinstance(spp, bool) or not isinstance(spp, int) or spp < 1:
        raise ValueError(f"recover_normal_map: spp must be a positive integer; got {spp!r}")
    map_size = tuple(problem.map_size)
    auto_param = parametrisation == "auto"
    if not auto_param and parametrisation not in PARAMETRISATIONS:
        raise ValueError(f"recover_normal_map: parametrisation={parametrisation!r}; accepted: "
                         f"auto, {', '.join(PARAMETRISATIONS)}")
    param = None if auto_param else _parametrisation(parametrisation, problem.convention)
    extra = resolve_unknowns(problem.params, unknowns)
    extra_lr = lr if unknowns_lr is None else float(unknowns_lr)
    if isinstance(init, str) and init == "auto":
        init = _auto_init(problem)
    if levels is None:
        flat_start = isinstance(init, str) and init == "flat"
        levels = default_levels(map_size) if flat_start else [map_size]
    levels = [tuple(l) for l in levels]
    if levels[-1] != map_size:
        raise ValueError(f"recover_normal_map: the last level must be the map's size "
                         f"{map_size}; got levels={levels}")
    if isinstance(iterations, int):
        iters = [iterations] * len(levels)
    else:
        iters = list(iterations)[-len(levels):]
        iters = [iters[0]] * (len(levels) - len(iters)) + iters
    if truth is not None:
        truth = np.asarray(truth, dtype=np.float32)[..., :3]
        if truth.shape[:2] != map_size:
            raise ValueError(f"recover_normal_map: truth has size {truth.shape[1]}x"
                             f"{truth.shape[0]}; the map is {map_size[1]}x{map_size[0]}")

    params = problem.params
    data0 = params["normalmap.data"]
    channels = int(data0.shape[2])
    target_np = problem.stacked_targets()
    target = mi.TensorXf(target_np)
    n_values = target_np.size
    delta = huber_delta * max(float(target_np.mean()), 1e-8)
    fingerprint = _fingerprint(problem, levels, spp, parametrisation, [u.name for u in extra])
    if sampler not in ("stratified", "independent", "scene"):
        raise ValueError(f"recover_normal_map: sampler={sampler!r}; accepted: 'stratified', "
                         f"'independent', 'scene'")
    sampler_obj = None if sampler == "scene" else mi.load_dict(
        {"type": sampler, "sample_count": spp})

    # ---- start -------------------------------------------------------------------------
    state = None
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.exists():
        with np.load(ckpt, allow_pickle=False) as z:
            state = {k: z[k] for k in z.files}
        if str(state["fingerprint"]) != fingerprint:
            raise ValueError(f"{ckpt}: this checkpoint was written for another problem "
                             f"(images, lights, map size, levels or spp differ); delete it or "
                             f"choose another --checkpoint path")
    t_init = time.monotonic()
    if best is not None:
        best.publish(np.asarray(problem.initial_rgb, np.float32)[..., :3], math.inf,
                     {u.name: u.current(params) for u in extra}, -1, "placeholder")
    if state is None:
        for u in extra:
            if u.name == "albedo":
                _rescale_albedo(mi, dr, problem, u, target_np, spp, sampler_obj, seed)
    if state is not None:
        init_rgb = state["init_rgb"]
        history = json.loads(str(state["history"]))
        level_index = int(state["level_index"])
        level_iter = int(state["level_iter"])
        global_iter = int(state["global_iter"])
        best_rgb = state["best_rgb"]
        best_loss = float(state["best_loss"])
        elapsed_before = float(state["elapsed"])
        best_extra = {u.name: state[f"best_{u.name}"] for u in extra}
    else:
        if isinstance(init, str) and init == "search":
            from .photometric import pixel_geometry
            from .search import refine_with_neighbours, search_normals

            geo = pixel_geometry(problem)
            # leave the rest of the time to gradient descent
            init_deadline = None if deadline is None else t0 + (deadline - t0) * init_share
            init_rgb = search_normals(problem, geometry=geo, deadline=init_deadline)
            init_rgb = refine_with_neighbours(problem, init_rgb, geometry=geo,
                                              deadline=init_deadline)
        elif isinstance(init, str) and init == "photometric":
            from .photometric import photometric_stereo

            init_rgb, _ = photometric_stereo(problem, robust=True)
        elif isinstance(init, str) and init == "flat":
            init_rgb = np.zeros(map_size + (3,), np.float32)
            init_rgb[..., :2] = 0.5
            init_rgb[..., 2] = 1.0
        elif isinstance(init, str):
            raise ValueError(f"recover_normal_map: init={init!r}; accepted: 'auto', "
                             f"'search', 'photometric', 'flat' or an (H, W, 3) RGB map")
        else:
            init_rgb = np.asarray(init, dtype=np.float32)[..., :3]
            if init_rgb.shape != map_size + (3,):
                raise ValueError(f"recover_normal_map: init has shape {init_rgb.shape}; "
                                 f"accepted: {map_size + (3,)}")
        history = []
        level_index, level_iter, global_iter = 0, 0, 0
        best_rgb, best_loss = init_rgb, math.inf
        elapsed_before = 0.0
        best_extra = {u.name: u.current(params) for u in extra}
    ratio = None
    if auto_param:       # from the start map (on a resume: the same start, the same choice)
        name, ratio = choose_parametrisation(init_rgb, problem.convention)
        param = _parametrisation(name, problem.convention)
    if best is not None:
        best.publish(best_rgb, best_loss, best_extra, global_iter - 1,
                     "start" if state is None else "resumed", param.name)
    init_s = time.monotonic() - t_init
    # the joint unknowns: one Adam each for the whole run (all levels)
    extra_opt = {}
    for u in extra:
        extra_opt[u.name] = _Adam(mi, dr, u.z_of(u.current(params)), extra_lr)
        if state is not None:
            extra_opt[u.name].load({k: state[f"u_{u.name}_{k}"] for k in "xmvt"})

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(iters), initial=min(global_iter, sum(iters)), unit="it",
                   dynamic_ncols=True, leave=True)
    stopped = "iterations"
    per_iter: list[float] = []
    first_primal = float("nan")
    full_grid = param.grid(map_size)
    full_x = param.start(init_rgb)
    opt, li, it = None, level_index, 0
    for li in range(level_index, len(levels)):
        size = levels[li]
        grid = param.grid(size)
        up = _Upsample(mi, dr, grid, full_grid, param.channels)
        opt = _Adam(mi, dr, _resample(full_x, grid), lr)
        start_iter = 0
        level_t0 = time.monotonic()
        if state is not None and li == level_index:
            opt.load({"x": state["x"], "m": state["m"], "v": state["v"], "t": state["t"]})
            start_iter = level_iter
        smooth, best_smooth, since = None, math.inf, 0
        it = start_iter
        while it < iters[li]:
            if deadline is not None:
                # a measured iteration: 1.5x its median must fit; the first one traces and
                # compiles its kernels (seconds idle, tens of seconds on a loaded machine):
                # its primal share must fit now, the rest is judged once that is timed
                typical = float(np.median(per_iter)) if per_iter else \
                    _FIRST_ITERATION_S[0] / (1.0 + BACKWARD_OVER_PRIMAL)
                if time.monotonic() + 1.5 * typical + 0.25 > deadline:
                    stopped = "time_limit"
                    break
            t_it = time.monotonic()
            x = opt.x
            dr.enable_grad(x)
            data = _texels(mi, dr, param, up(x), map_size, channels)
            params["normalmap.data"] = mi.TensorXf(data, (map_size[0], map_size[1], channels))
            for u in extra:
                dr.enable_grad(extra_opt[u.name].x)
                u.apply(mi, dr, params, extra_opt[u.name].x)
            params.update()
            s = 2 * (global_iter + seed * 100003)
            with dr.suspend_grad():
                primal = render_lights(problem.scene, problem.lights, spp=spp, seed=s,
                                       bsdf=problem.bsdf, sampler=sampler_obj)
                value, g = _loss_grad(dr, mi, primal, target, loss, delta, n_values)
                dr.eval(value, g)
            t_primal = time.monotonic() - t_it
            if not per_iter:
                first_primal = t_primal
                if deadline is not None and \
                        time.monotonic() + BACKWARD_OVER_PRIMAL * t_primal + 0.25 > deadline:
                    dr.disable_grad(x)
                    stopped = "time_limit"
                    break
            image = render_lights(problem.scene, problem.lights, spp=spp, seed=s + 1,
                                  bsdf=problem.bsdf, sampler=sampler_obj)
            dr.backward(dr.sum(image.array * g.array))
            grad = dr.grad(x)
            grad = dr.select(dr.isfinite(grad), grad, 0.0)
            extra_grad = {}
            for u in extra:
                g_u = dr.grad(extra_opt[u.name].x)
                extra_grad[u.name] = dr.select(dr.isfinite(g_u), g_u, 0.0)
            loss_value = float(value.array[0])
            current = np.array(dr.detach(x)).reshape(grid + (param.channels,))
            extra_now = {u.name: u.value_of(np.array(extra_opt[u.name].x)).reshape(u.shape)
                         for u in extra}
            # exponential decay to lr * lr_decay over each level's budget: its iterations, or
            # on the last level the time left until the deadline, whichever ends first
            frac = it / max(iters[li] - 1, 1)
            if deadline is not None and li == len(levels) - 1:
                frac = max(frac, (time.monotonic() - level_t0) / max(deadline - level_t0, 1e-3))
            opt.step(grad, lr * lr_decay ** min(frac, 1.0))
            dr.disable_grad(x)
            for u in extra:
                o = extra_opt[u.name]
                o.step(extra_grad[u.name], extra_lr * lr_decay ** min(frac, 1.0))
                dr.disable_grad(o.x)
            per_iter.append(time.monotonic() - t_it)
            rgb_now = param.to_rgb(_resample(current, full_grid)) if size != map_size \
                else param.to_rgb(current)
            record = {"iteration": global_iter, "level": int(size[0]),
                      "time_s": elapsed_before + time.monotonic() - t0, "loss": loss_value}
            if "specular" in extra_now:
                record["specular"] = [float(v) for v in extra_now["specular"]]
            if "exponent" in extra_now:
                record["exponent"] = float(extra_now["exponent"][0])
            if truth is not None:
                err = angular_error_deg(rgb_now, truth)
                record["mean_deg"] = float(err.mean())
                record["p95_deg"] = float(np.percentile(err, 95))
            history.append(record)
            if loss_value < best_loss:
                best_loss, best_rgb, best_extra = loss_value, rgb_now, extra_now
                if best is not None:
                    best.publish(best_rgb, best_loss, best_extra, global_iter, "descent",
                                 param.name)
            if callback is not None:
                callback(global_iter, rgb_now, record)
            if bar is not None:
                post = {"loss": f"{loss_value:.3g}", "level": size[0]}
                if truth is not None:
                    post["err"] = f"{record['mean_deg']:.2f}deg"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
            global_iter += 1
            it += 1
            # early stopping on the smoothed loss
            smooth = loss_value if smooth is None else 0.8 * smooth + 0.2 * loss_value
            if smooth < best_smooth * (1.0 - tol):
                best_smooth, since = smooth, 0
            else:
                since += 1
                if since >= patience:
                    stopped = "converged"
                    break
            if ckpt is not None and global_iter % checkpoint_every == 0:
                _save_checkpoint(ckpt, _payload(fingerprint, init_rgb, history, li, it,
                                                global_iter, opt, best_rgb, best_loss,
                                                elapsed_before + time.monotonic() - t0,
                                                extra_opt, best_extra))
        full_x = _resample(np.array(opt.x).reshape(grid + (param.channels,)), full_grid)
        if stopped == "time_limit":
            break
        if li < len(levels) - 1:
            stopped = "iterations"
            # a coarser level's best loss is not comparable with the next level's: restart
            best_loss = math.inf
    if bar is not None:
        bar.close()
    if not math.isfinite(best_loss):            # no iteration ran (resumed a finished run)
        best_rgb = best_rgb if state is not None else param.to_rgb(full_x)
    if ckpt is not None and opt is not None:
        done = stopped != "time_limit"
        _save_checkpoint(ckpt, _payload(fingerprint, init_rgb, history,
                                        len(levels) if done else li, it, global_iter, opt,
                                        best_rgb, best_loss,
                                        elapsed_before + time.monotonic() - t0,
                                        extra_opt, best_extra))
    # leave the scene holding the result
    params["normalmap.data"] = mi.TensorXf(rgb_channels(best_rgb, channels))
    for u in extra:
        u.apply(mi, dr, params, mi.Float(u.z_of(best_extra[u.name]).ravel()))
    params.update()
    if len(per_iter) > 2:
        _FIRST_ITERATION_S[0] = 2.0 * float(np.median(per_iter[2:]))
    total = time.monotonic() - t0
    timings = {"init_s": init_s, "optimise_s": total - init_s, "total_s": total,
               "iterations": len(per_iter),
               "first_iteration_s": per_iter[0] if per_iter else float("nan"),
               "first_primal_s": first_primal,
               "per_iteration_s": float(np.median(per_iter[2:])) if len(per_iter) > 2
               else (float(np.median(per_iter)) if per_iter else float("nan"))}
    found = {u.name: np.asarray(best_extra[u.name], np.float32) for u in extra}
    return Result(rgb=np.asarray(best_rgb, np.float32), convention=problem.convention,
                  initial_rgb=np.asarray(init_rgb, np.float32), history=history,
                  timings=timings, stopped=stopped, albedo=found.get("albedo"),
                  specular=found.get("specular"),
                  exponent=float(found["exponent"][0]) if "exponent" in found else None,
                  parametrisation=param.name, non_integrability=ratio)


def _payload(fingerprint, init_rgb, history, level_index, level_iter, global_iter, opt,
             best_rgb, best_loss, elapsed, extra_opt=None, best_extra=None) -> dict:
    st = opt.state()
    more = {}
    for name, o in (extra_opt or {}).items():
        more.update({f"u_{name}_{k}": v for k, v in o.state().items()})
        more[f"best_{name}"] = np.asarray(best_extra[name])
    return {**more, "fingerprint": np.array(fingerprint), "init_rgb": init_rgb,
            "history": np.array(json.dumps(history)), "level_index": np.array(level_index),
            "level_iter": np.array(level_iter), "global_iter": np.array(global_iter),
            "x": st["x"], "m": st["m"], "v": st["v"], "t": st["t"],
            "best_rgb": np.asarray(best_rgb), "best_loss": np.array(best_loss),
            "elapsed": np.array(elapsed)}
