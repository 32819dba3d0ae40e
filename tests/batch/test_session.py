"""The loaded scene updated in place (mi_normalmap.batch.session) in llvm_ad_rgb: the
rotation alias builds the transform the XML builds, and updates change no kernel: after a
sweep's first job, every kernel Dr.Jit launches is one it launched for the first job."""
from __future__ import annotations

import numpy as np
import pytest

from mi_normalmap import batch
from mi_normalmap.scenes.chapter import ROTATION_AXIS, SCENE_FILES
from tests.support import TOL

SMALL = {"width": 16, "height": 16}


@pytest.mark.parametrize("angle", [0.0, 75.0, 290.0])
def test_rotate_alias_is_the_xml_rotation(llvm, angle):
    """quad.rotate = [axis, angle] on rotating.xml loaded at $angle = 0 gives the to_world
    matrix that loading it with $angle = angle gives."""
    import mitsuba as mi

    session = batch.SceneSession(SCENE_FILES["rotating"], {"angle": 0, **SMALL})
    job, = batch.normalize_jobs([{"quad.rotate": [*ROTATION_AXIS, angle]}], spp=1)
    session.prepare(job.updates)
    session.apply(job)
    xml = mi.traverse(mi.load_file(str(SCENE_FILES["rotating"]), angle=str(angle), **{
        k: str(v) for k, v in SMALL.items()}))
    np.testing.assert_allclose(np.array(session.params["quad.to_world"].matrix),
                               np.array(xml["quad.to_world"].matrix), atol=TOL.f32)


def _kernel_hashes(session, job) -> set:
    import drjit as dr

    dr.kernel_history()  # clears it
    session.render(job)
    return {k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT}


@pytest.mark.parametrize("key,values", [
    ("light.position", [[0.5, 1, 1.2], [0.2, 1, 1.0], [-0.5, 0.3, 1.4]]),
    ("quad.rotate", [[*ROTATION_AXIS, a] for a in (15.0, 135.0, 255.0)]),
    ("quad.bsdf.strength", [1.0, 0.5, 0.0]),
])
def test_no_new_kernel_after_the_first_job(llvm, key, values):
    """In-place updates of a light, a transform and our Python BSDF's strength launch only
    kernels the first job launched (Dr.Jit's kernel history): nothing compiles per job."""
    import drjit as dr

    session = batch.SceneSession(SCENE_FILES["rotating"], SMALL)
    jobs = batch.normalize_jobs([{key: v} for v in values], spp=2)
    session.prepare({key})
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        first = _kernel_hashes(session, jobs[0])
        later = [_kernel_hashes(session, j) for j in jobs[1:]]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert first and all(h <= first for h in later), [h - first for h in later]
