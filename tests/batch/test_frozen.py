"""Frozen sweeps (``freeze``, mi_normalmap.batch.session, "Frozen renders") in llvm_ad_rgb.

The proof behind :data:`~mi_normalmap.batch.session.FREEZE_SAFE`: one scene holds a plugin of
every class it names; each listed parameter is changed twice and the frozen render of the
session must equal ``mi.render`` of the same scene state (``TOL.f32``: the recording reorders
a few float32 operations; a parameter the replay does not follow differs by far more, as the
negative control shows). Then what a frozen sweep refuses, its fall-back when Dr.Jit will not
record a scene, what the default ``freeze="auto"`` freezes and what it renders traced, and
the abort of session 6 (another scene's tangent mesh alive), in a process of its own.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from mi_normalmap import batch
from mi_normalmap.batch import session as session_mod
from mi_normalmap.batch.session import FREEZE_SAFE, SceneSession
from mi_normalmap.scenes.chapter import SCENE_FILES
from tests.support import REPO, TOL

TEXTURES = REPO / "scenes" / "textures"
SPP = 2


def _scene(sensor: str = "perspective") -> dict:
    import mitsuba as mi

    T = mi.ScalarTransform4f
    normalmap = {"type": "bitmap", "filename": str(TEXTURES / "brick_normal_opengl.png"),
                 "raw": True}
    return {
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": sensor, "to_world": T().look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24,
                            "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": SPP}},
        "pt": {"type": "point", "position": [0.5, 1, 1.5],
               "intensity": {"type": "rgb", "value": [3, 3, 3]}},
        "spot": {"type": "spot", "to_world": T().look_at([0, 2, 2], [0, 0, 0], [0, 1, 0]),
                 "intensity": 4.0},
        "quad": {"type": "rectangle", "to_world": T().translate([-0.8, 0, 0]).scale(0.6),
                 "bsdf": {"type": "tangentnormalmap", "normalmap": normalmap,
                          "bsdf": {"type": "blinnphong", "diffuse_reflectance": {
                              "type": "bitmap",
                              "filename": str(TEXTURES / "brick_diffuse.png")}}}},
        "ball": {"type": "sphere", "to_world": T().translate([0.8, 0, 0]).scale(0.5),
                 "bsdf": {"type": "normalmap", "normalmap": dict(normalmap),
                          "bsdf": {"type": "roughplastic", "alpha": 0.2}}},
        "lamp": {"type": "disk",
                 "to_world": T().translate([0, 1.2, 0]).rotate([1, 0, 0], 90).scale(0.3),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [2, 2, 2]}}},
        "box": {"type": "cube", "to_world": T().translate([0, -0.9, 0]).scale(0.3),
                "bsdf": {"type": "diffuse"}},
    }


def _turned(matrix, degrees):
    import mitsuba as mi

    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    m = mi.ScalarTransform4f(np.array(matrix, dtype=np.float64).reshape(4, 4))
    return np.array((mi.ScalarTransform4f().rotate(axis.tolist(), degrees) @ m).matrix)


def _changed(key, value, step):
    """The loaded ``value`` of parameter ``key`` changed a visible amount (step 1 or 2)."""
    name = type(value).__name__
    if "Transform" in name:
        return _turned(value.matrix, 11.0 * step).tolist()
    if name.startswith("Tensor"):
        a = np.array(value)
        return type(value)(np.ascontiguousarray(a[::-1] if step == 1 else a[::2, ::2]))
    a = np.array(value, dtype=np.float64)
    scale = 1 + (0.05 if key.endswith("vertex_positions") else 0.15) * step
    return (a * scale + (0 if key.endswith("vertex_positions") else 0.03 * step)).tolist()


#: Set in the child process of :func:`_in_a_fresh_process`.
_FRESH = "MI_NORMALMAP_TEST_FRESH_PROCESS"


def _in_a_fresh_process(name: str) -> bool:
    """Run test ``name`` of this file in a new pytest process and check it passed; ``False``
    in that process (the test's body then runs there): for a test whose failure would be an
    abort of the process (a Dr.Jit bug), which would end the whole suite."""
    if os.environ.get(_FRESH) == "1":
        return False
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           f"{__file__}::{name}"], env={**os.environ, _FRESH: "1"},
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "1 passed" in done.stdout, done.stdout[-2000:]  # not skipped
    return True


def _plain(session, seed=0):
    import mitsuba as mi

    return np.array(mi.render(session.scene, sensor=0, spp=SPP, seed=seed))


def test_every_freeze_safe_parameter_replays_like_a_traced_render(llvm):
    """Each (plugin, name) of FREEZE_SAFE, in a scene that holds them all, set to two new
    values then back (a job that leaves it out): the frozen render equals mi.render each
    time (replays, not only recordings), and the list is exactly what this scene
    exercises."""
    s = SceneSession(_scene(), freeze=True)
    keys = [k for k in s.params.keys() if session_mod.freeze_safe(s.params, k)]
    exercised = set()
    for key in keys:
        node = s.params.properties[key][2]
        names = {type(node).__name__, node.class_name()}
        exercised |= {(n.partition("[")[0], key.rpartition(".")[2]) for n in names} & FREEZE_SAFE
    assert exercised == FREEZE_SAFE
    s.prepare(keys)
    assert s.frozen()
    loaded = {k: s.originals[k] for k in keys}
    seed = 0
    # twice over: Dr.Jit records the first call and again a later one (auto_opaque), so the
    # second round replays every change
    for key in keys * 2:
        for step in (1, 2, None):  # None: a job without this key (back to its loaded value)
            seed += 1
            updates = {} if step is None else {key: _changed(key, loaded[key], step)}
            job, = batch.normalize_jobs([{**updates, "seed": seed}], spp=SPP)
            image = s.render(job)
            np.testing.assert_allclose(image, _plain(s, seed), rtol=0, atol=TOL.f32,
                                       err_msg=f"{key} step {step}")
    assert s.freeze_failure is None
    assert s._frozen.n_recordings >= 1


def test_the_comparison_sees_a_parameter_the_replay_does_not_follow(llvm, monkeypatch):
    """Negative control: a scalar parameter (a bitmap's to_uv, compiled into the kernel)
    wrongly declared safe is replayed with its recorded value, far outside the tolerance."""
    monkeypatch.setattr(session_mod, "FREEZE_SAFE",
                        FREEZE_SAFE | {("BitmapTextureImpl", "to_uv")})
    s = SceneSession(_scene(), freeze=True)
    key = "ball.bsdf.normalmap.to_uv"
    s.prepare([key])
    jobs = batch.normalize_jobs([{key: np.diag([k, k, 1.0]).tolist()} for k in (1.0, 3.0, 2.0)],
                                spp=SPP)
    s.render(jobs[0])
    s.render(jobs[1])  # recorded again (Dr.Jit's auto_opaque, see below)
    stale = s.render(jobs[2])  # a replay: the texture still tiled 3 x 3, not 2 x 2
    assert np.abs(stale - _plain(s)).max() > 100 * TOL.f32


def test_a_frozen_sweep_refuses_other_parameters_before_rendering(llvm, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"pt\.sampling_weight.*FREEZE_SAFE.*PointLight\."
                                         r"position"):
        batch.render_sweep(_scene(), [{"pt.sampling_weight": 0.5}], out, spp=SPP,
                           freeze=True, progress=False)
    assert not list(out.glob("*.exr"))
    with pytest.raises(TypeError, match="freeze='yes'; accepted: 'auto', True or False"):
        batch.render_sweep(_scene(), [{}], out, spp=SPP, freeze="yes", progress=False)


def test_a_scene_dr_jit_cannot_record_renders_traced_with_a_warning(llvm, tmp_path):
    """Mitsuba 3.9.1's orthographic sensor is not fully traversable: Dr.Jit refuses to
    record; the sweep renders traced (with freeze=True it warns), and its images are
    mi.render's."""
    import warnings

    jobs = batch.normalize_jobs([{"pt.position": [0.2, 0.5, 1.5]},
                                 {"pt.position": [-0.3, 0.5, 1.2]}], spp=SPP)
    for mode in (True, "auto"):  # "auto" falls back the same way, without a warning
        s = SceneSession(_scene("orthographic"), freeze=mode)
        s.prepare({"pt.position"})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            first = s.render(jobs[0])
        warned = [str(w.message) for w in caught if w.category is RuntimeWarning]
        if mode is True:
            assert any("cannot be rendered frozen" in w for w in warned), warned
        else:
            assert warned == []
        # TOL.f32: in the full suite the fallback's first image differed from mi.render's by
        # one float32 step (3e-8) in 6 % of the values; alone it is bitwise equal
        np.testing.assert_allclose(first, _plain(s), rtol=0, atol=TOL.f32)
        assert "cannot be rendered frozen" in s.freeze_failure and not s.frozen()
        np.testing.assert_allclose(s.render(jobs[1]), _plain(s), rtol=0, atol=TOL.f32)


def test_auto_freezes_a_safe_sweep_and_traces_any_other(llvm, tmp_path):
    """The default, freeze="auto": a sweep of FREEZE_SAFE parameters renders frozen; one
    that also sweeps another parameter renders traced, without an error or a warning
    (SceneSession.unsafe names it); False never freezes; a sweep's setting is set on a
    caller's session for the sweep only, also when True refuses before rendering; a sweep
    with fewer than AUTO_FREEZE_MIN_JOBS jobs to render records nothing."""
    import warnings

    rotating = SCENE_FILES["rotating"]
    s = SceneSession(rotating, {"width": 8, "height": 8})
    assert s.freeze == "auto"
    s.prepare({"light.position"})
    assert s.frozen() and s.unsafe == []
    job, = batch.normalize_jobs([{"light.position": [0, 1, 1]}], spp=SPP)
    s.render(job)
    assert s._frozen is not None and s._frozen.n_recordings == 1
    s.prepare({"camera.x_fov"})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not s.frozen() and s.unsafe == ["camera.x_fov"]
        fov, = batch.normalize_jobs([{"camera.x_fov": 40.0}], spp=SPP)
        np.testing.assert_array_equal(s.render(fov), _plain(s))
    off = SceneSession(rotating, {"width": 8, "height": 8}, freeze=False)
    off.prepare({"light.position"})
    assert not off.frozen()
    m = batch.render_sweep(rotating, [{"light.position": [0, 1, 1]}], tmp_path / "a",
                           spp=SPP, session=off, freeze=True, progress=False)
    assert m.ok and off.freeze is False  # the sweep's setting, for the sweep only
    with pytest.raises(ValueError, match="camera.x_fov"):
        batch.render_sweep(rotating, [{"camera.x_fov": 40.0}], tmp_path / "b",
                           spp=SPP, session=off, freeze=True, progress=False)
    assert off.freeze is False  # also when the sweep refuses before rendering
    m = batch.render_sweep(rotating, [{"camera.x_fov": 40.0}], tmp_path / "c", spp=SPP,
                           session=off, progress=False)
    assert m.ok and off.freeze is False
    # "auto" records only for AUTO_FREEZE_MIN_JOBS jobs to render or more
    from mi_normalmap.batch.local import AUTO_FREEZE_MIN_JOBS

    light = [{"light.position": [0.3 * k, 1, 1]} for k in range(AUTO_FREEZE_MIN_JOBS)]
    few = SceneSession(rotating, {"width": 8, "height": 8})
    batch.render_sweep(rotating, light[:-1], tmp_path / "d", spp=SPP, session=few,
                       progress=False)
    assert few._frozen is None and few.freeze == "auto"
    batch.render_sweep(rotating, light, tmp_path / "e", spp=SPP, session=few, progress=False)
    assert few._frozen is not None


def test_a_change_by_hand_between_two_sweeps_is_seen(llvm, tmp_path):
    """A caller's session, two frozen sweeps of the point light, and between them the ball's
    to_uv (a constant of the recording) set by hand through mi.traverse: the second sweep
    records again (render_sweep drops the recording) and renders the changed scene."""
    from mi_normalmap.io.exr import read_exr

    s = SceneSession(_scene())
    jobs = [{"pt.position": [0.2 * k, 0.5, 1.5]} for k in range(3)]
    batch.render_sweep(_scene(), jobs, tmp_path / "a", spp=SPP, session=s, progress=False)
    first = s._frozen
    assert first is not None and s.freeze_failure is None
    key = "ball.bsdf.normalmap.to_uv"
    s.params[key] = _uv_scale(3.0)
    s.params.update()
    m = batch.render_sweep(_scene(), jobs, tmp_path / "b", spp=SPP, session=s, progress=False)
    assert s._frozen is not first
    s.apply(batch.normalize_jobs([jobs[-1]], spp=SPP)[0])
    np.testing.assert_allclose(read_exr(m.paths[-1])[0], _plain(s), rtol=0, atol=TOL.f32)


def _uv_scale(k):
    """A bitmap's ``to_uv`` tiling the texture ``k`` x ``k``."""
    import mitsuba as mi

    return mi.ScalarTransform3f(np.diag([k, k, 1.0]).tolist())


def test_a_frozen_sweep_writes_the_traced_sweeps_images(llvm, tmp_path):
    """rotating.xml, a rotation and a light sweep, frozen and not: the same images
    (TOL.f32), every job from the third on replayed."""
    from mi_normalmap.io.exr import read_exr

    jobs = ([{"quad.rotate": [0, 0, 1, float(a)]} for a in (10, 130, 250)]
            + [{"light.position": [0.8 * np.cos(a), 0.8 * np.sin(a), 1.2]} for a in (1, 2)])
    params = {"width": 16, "height": 16}
    s = SceneSession(SCENE_FILES["rotating"], params)
    frozen = batch.render_sweep(SCENE_FILES["rotating"], jobs, tmp_path / "f", spp=SPP,
                                session=s, freeze=True, progress=False)
    # Dr.Jit records the first call, and once more when the second call's inputs show which
    # recorded constants change (its auto_opaque); every later job replays
    assert s._frozen is not None and s._frozen.n_recordings <= 2
    traced = batch.render_sweep(SCENE_FILES["rotating"], jobs, tmp_path / "t", spp=SPP,
                                params=params, progress=False)
    for p, q in zip(frozen.paths, traced.paths):
        np.testing.assert_allclose(read_exr(p)[0], read_exr(q)[0], rtol=0, atol=TOL.f32)


def test_a_scalar_variant_ignores_freeze(scalar, tmp_path):
    s = SceneSession(SCENE_FILES["rotating"], {"width": 4, "height": 4}, freeze=True)
    s.prepare({"light.position"})
    assert not s.frozen()


def test_a_tangent_mesh_of_another_scene_alive_the_sweep_records_and_replays(llvm, tmp_path):
    """Regression (the Dr.Jit 1.5.0 abort of session 6): a scene with tangentnormalmap on a
    PLY mesh with vertex tangents rendered and kept alive, then frozen sweeps of other scenes
    (rotating.xml: a rectangle; torus.xml: its own tangent mesh): they record, replay, and
    write the traced sweeps' images (TOL.f32). In a new process: a regression aborts it."""
    if _in_a_fresh_process(
            "test_a_tangent_mesh_of_another_scene_alive_the_sweep_records_and_replays"):
        return
    import mitsuba as mi

    from mi_normalmap.io.exr import read_exr

    other = mi.load_file(str(SCENE_FILES["sphere"]), width="8", height="8")
    np.array(mi.render(other, spp=1))
    params = {"width": 16, "height": 16}
    for name, jobs in (
            ("rotating", [{"quad.rotate": [0, 0, 1, float(a)]} for a in (10, 20, 30)]),
            ("torus", [{"light.position": [2.0 * np.cos(a), 2.0 * np.sin(a), 3.0],
                        "mesh.bsdf.strength": k} for a, k in ((1, 0.5), (2, 1.0), (3, 1.5))])):
        s = SceneSession(SCENE_FILES[name], params)
        frozen = batch.render_sweep(SCENE_FILES[name], jobs, tmp_path / f"{name}_f", spp=SPP,
                                    session=s, freeze=True, progress=False)
        assert s.freeze_failure is None and s._frozen.n_recordings <= 2, name
        traced = batch.render_sweep(SCENE_FILES[name], jobs, tmp_path / f"{name}_t", spp=SPP,
                                    params=params, freeze=False, progress=False)
        for p, q in zip(frozen.paths, traced.paths):
            np.testing.assert_allclose(read_exr(p)[0], read_exr(q)[0], rtol=0, atol=TOL.f32,
                                       err_msg=name)
    del other
