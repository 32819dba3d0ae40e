"""render: pass plans for any spp, checks before the work, no half-written output pair."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mi_normalmap import render as R
from tests.test_render import _scene_dict


@pytest.mark.parametrize("n_pixels", [1, 16 * 16, 1920 * 1080, 8192 * 8192])
def test_pass_plan_bounds_launches_and_never_one_pass_per_sample(n_pixels):
    """For every spp up to 600 (and some primes): the passes sum to spp, each launch holds at
    most MAX_SAMPLES_PER_PASS samples where one sample per pixel allows it, and there are at
    most twice the fewest passes that bound the launches (a prime spp gets no more passes
    than its neighbours)."""
    per_launch = max(1, R.MAX_SAMPLES_PER_PASS // n_pixels)
    for spp in list(range(1, 601)) + [4099, 65537, 999983]:
        plan = list(R._pass_plan(spp, n_pixels, None))
        k0 = math.ceil(spp / per_launch)
        assert sum(plan) == spp and min(plan) >= 1
        assert max(plan) <= per_launch
        assert k0 <= len(plan) <= 2 * k0, (spp, len(plan), k0)
        assert max(plan) - min(plan) <= 1


def test_pass_plan_is_fast_for_huge_prime_spp():
    """The choice is O(sqrt(spp)): a prime near 1e12 is planned in well under a second."""
    start = time.perf_counter()
    plan = R._pass_plan(999_999_999_989, 1920 * 1080, None)
    assert time.perf_counter() - start < 1.0
    assert plan.passes * plan.base + plan.extra == 999_999_999_989
    assert plan.base + (plan.extra > 0) <= R.MAX_SAMPLES_PER_PASS // (1920 * 1080)


def test_uneven_passes_are_weighted_by_their_samples(llvm, monkeypatch, tmp_path):
    """A plan of unequal passes (spp 7 as 4 + 3) returns sum(spp_i * pass_i) / spp, each pass
    exactly mi.render with its seed (seed * passes + i)."""
    import mitsuba as mi

    monkeypatch.setattr(R, "MAX_SAMPLES_PER_PASS", 16 * 16 * 4)
    scene = mi.load_dict(_scene_dict(16))
    assert list(R._pass_plan(7, 256, None)) == [4, 3]
    got = R.render(scene, 7, seed=2, progress=False)
    parts = [np.array(mi.render(scene, spp=s, seed=2 * 2 + i), np.float64) * s
             for i, s in enumerate((4, 3))]
    np.testing.assert_array_equal(got, ((parts[0] + parts[1]) / 7).astype(np.float32))


def test_outputs_are_checked_before_the_render(llvm, monkeypatch, tmp_path):
    """An output that cannot be written and a bad exposure are refused before any work."""
    def no_render(*a, **k):
        raise AssertionError("rendered despite a bad output")

    monkeypatch.setattr(R, "_render_passes", no_render)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        R.render_to_files(_scene_dict(8), tmp_path / "file" / "a.exr")
    (tmp_path / "a.png").mkdir()
    with pytest.raises(ValueError, match="a.png: is a directory"):
        R.render_to_files(_scene_dict(8), tmp_path / "a.exr")
    with pytest.raises(ValueError, match="exposure"):
        R.render_to_files(_scene_dict(8), tmp_path / "b.exr", exposure=1e6)


def test_a_failed_preview_takes_the_exr_back(llvm, monkeypatch, tmp_path):
    """If the PNG cannot be written (or the write is interrupted), the EXR written just
    before is removed: the pair is written whole or not at all."""
    for error in (OSError("disk full"), KeyboardInterrupt()):
        def failing(path, codes, error=error):
            raise error

        monkeypatch.setattr(R, "write_png", failing)
        with pytest.raises(type(error)):
            R.render_to_files(_scene_dict(8), tmp_path / "a.exr", spp=1, progress=False)
        assert not list(tmp_path.iterdir())


def test_film_larger_than_memory_is_refused_before_rendering(llvm, monkeypatch):
    """With too little memory available, the render is refused, naming the film size."""
    import mi_normalmap.scene_checks as S

    monkeypatch.setattr(S, "available_memory", lambda: 1024)
    with pytest.raises(ValueError, match=r"8x8 film .* GiB"):
        R.render(_scene_dict(8), 1, progress=False)


def test_plugin_not_found_hint_names_register():
    """Our plugin missing in the active variant: the message says to call register();
    another plugin's message gets no hint."""
    ours = ('[parser.cpp:1] At dictionary node "root": failed to instantiate bsdf plugin of '
            'type "tangentnormalmap": [PluginManager] Plugin "tangentnormalmap" not found!')
    other = ours.replace("tangentnormalmap", "frobnicator")
    assert "mi_normalmap.register()" in R._condense_mitsuba_error(ours, "s.xml")
    assert "register" not in R._condense_mitsuba_error(other, "s.xml")


def test_plugin_not_found_after_switching_variant(tmp_path):
    """In a fresh process: register() in one variant, switch to another without it, load a
    scene with our plugin: a one-line SceneError with the hint."""
    import subprocess
    import sys

    code = ("import mi_normalmap, mitsuba as mi\n"
            "mi_normalmap.set_variant('scalar_rgb'); mi_normalmap.register()\n"
            "mi.set_variant('scalar_spectral')\n"
            "from mi_normalmap.render import _as_scene\n"
            "try:\n"
            "    _as_scene({'type': 'scene', 's': {'type': 'rectangle', 'bsdf': "
            "{'type': 'blinnphong'}}}, None)\n"
            "except ValueError as e:\n"
            "    print(e)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    if "scalar_spectral" in proc.stderr and "unknown" in proc.stderr.lower():
        pytest.skip("no scalar_spectral variant in this Mitsuba build")
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    assert "\n" not in line and "blinnphong" in line and "mi_normalmap.register()" in line
