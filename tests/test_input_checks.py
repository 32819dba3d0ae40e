"""Checks at the edges: previews in bounded memory, exposure bounds, compare with non-finite
pixels, normal-map channels at plugin load, texture sizes, DRJIT_LIBLLVM_PATH in doctor."""
from __future__ import annotations

import os
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest

from mi_normalmap import images
from mi_normalmap.images import compare, srgb_encode, to_srgb8
from tests import bad_files as bf


def test_chunked_preview_equals_the_formula(monkeypatch):
    """to_srgb8 in chunks of a few pixels gives exactly the formula's codes (the module
    docstring's) for every channel layout, with NaN black and alpha linear."""
    rng = np.random.default_rng(3)
    for shape in [(7, 5), (7, 5, 1), (7, 5, 3), (7, 5, 4)]:
        img = (rng.random(shape) * 1.5 - 0.2).astype(np.float32)
        img.flat[3] = np.nan
        whole = to_srgb8(img, 0.5)
        monkeypatch.setattr(images, "PREVIEW_CHUNK_PIXELS", 3)
        chunked = to_srgb8(img, 0.5)
        monkeypatch.undo()
        x = np.asarray(img, np.float64)
        colour = x[..., :3] * 2 ** 0.5 if x.ndim == 3 else x * 2 ** 0.5
        expect = np.rint(np.clip(np.nan_to_num(srgb_encode(colour)), 0, 1) * 255)
        if x.ndim == 3 and x.shape[2] == 4:
            alpha = np.rint(np.clip(np.nan_to_num(x[..., 3:]), 0, 1) * 255)
            expect = np.concatenate([expect, alpha], axis=2)
        np.testing.assert_array_equal(chunked, whole)
        np.testing.assert_array_equal(whole, expect.reshape(whole.shape).astype(np.uint8))


def test_preview_memory_is_bounded():
    """A 2048^2 RGB float32 preview allocates little beyond its uint8 output (it used to
    copy the image to float64 with temporaries, ~10x the input)."""
    img = np.ones((2048, 2048, 3), np.float32)
    tracemalloc.start()
    out = to_srgb8(img)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < out.nbytes + (64 << 20), peak / 2 ** 20


@pytest.mark.parametrize("exposure", [1e6, -1e6, 65.0, float("nan"), float("inf")])
def test_exposure_outside_the_bounds_is_refused(exposure):
    """No OverflowError: an exposure beyond +-MAX_EXPOSURE stops is a ValueError naming it."""
    with pytest.raises(ValueError, match="exposure"):
        to_srgb8(np.ones((2, 2, 3)), exposure)
    assert to_srgb8(np.full((1, 1, 3), 1e-18), 64.0).max() == 255  # the bound itself works


def test_compare_leaves_out_and_counts_nonfinite_pixels():
    """A pixel with NaN or Inf in either image is excluded from every metric and counted;
    the metrics equal those of the finite pixels alone; no pixel finite: ValueError."""
    rng = np.random.default_rng(0)
    a = rng.random((6, 6, 3))
    b = rng.random((6, 6, 3))
    a[0, 0, 1] = np.nan
    b[2, 3, 0] = np.inf
    b[5, 5, 2] = -np.inf
    res = compare(a, b)
    keep = np.ones((6, 6), bool)
    keep[0, 0] = keep[2, 3] = keep[5, 5] = False
    ref = compare(a[keep][None], b[keep][None])
    assert res.n_nonfinite == 3 and res.n_pixels == 33
    assert (res.rmse, res.max_abs, res.psnr) == (ref.rmse, ref.max_abs, ref.psnr)
    assert "3 non-finite pixel(s) excluded" in res.summary()
    with pytest.raises(ValueError, match="no pixel is finite"):
        compare(np.full((2, 2), np.nan), np.ones((2, 2)))


@pytest.mark.parametrize("plugin", ["tangentnormalmap", "worldspacenormalmap"])
def test_plugins_refuse_one_channel_maps_and_warn_about_raw_false(scalar, tmp_path, plugin):
    """At load time: a 1-channel (8- or 16-bit) bitmap is refused naming the file and the
    accepted channels; raw=false gives a UserWarning; a raw RGB map loads silently."""
    import mitsuba as mi

    def load(path, raw=True):
        return mi.load_dict({"type": plugin, "bsdf": {"type": "diffuse"},
                             "normalmap": {"type": "bitmap", "filename": str(path),
                                           "raw": raw}})

    for bits in (8, 16):
        grey = bf.png(tmp_path, f"g{bits}.png", channels=1, bits=bits)
        with pytest.raises(RuntimeError, match=rf"g{bits}.png\) has 1 channel.*3 or 4"):
            load(grey)
    rgb = bf.png(tmp_path)
    with pytest.warns(UserWarning, match="raw=false"):
        load(rgb, raw=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load(rgb)


def test_texture_size_is_bounded_before_any_work(tmp_path, monkeypatch):
    """write_texture_set refuses a size above MAX_TEXTURE_SIZE, or one whose set would not
    fit in the memory available, before allocating anything."""
    from mi_normalmap.textures import bricks

    with pytest.raises(ValueError, match="at most 16384"):
        bricks.write_texture_set(tmp_path / "t", size=100000)
    monkeypatch.setattr(bricks, "available_memory", lambda: 1 << 20)
    with pytest.raises(ValueError, match="GiB"):
        bricks.write_texture_set(tmp_path / "t", size=512)
    assert not (tmp_path / "t").exists()


LLVM15 = Path("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1")


@pytest.mark.skipif(not LLVM15.exists(), reason="needs libLLVM 15 (the library that aborts)")
def test_doctor_names_drjit_libllvm_path_when_it_is_the_cause(monkeypatch):
    """With DRJIT_LIBLLVM_PATH forcing libLLVM 15, the diagnosis names the variable and its
    value, not the installation of a library that is already there."""
    from mi_normalmap import variant

    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(LLVM15))
    status = variant.probe_backends(refresh=True)
    try:
        assert not status.llvm_ok
        assert f"DRJIT_LIBLLVM_PATH={LLVM15}" in status.message
        assert "unset DRJIT_LIBLLVM_PATH" in status.message
    finally:
        monkeypatch.delenv("DRJIT_LIBLLVM_PATH")
        variant.probe_backends(refresh=True)
    assert "DRJIT_LIBLLVM_PATH" not in os.environ


@pytest.mark.parametrize("make, match", [(bf.png_corrupt, "corrupt"),
                                         (lambda d: bf.png(d, channels=1), "1 channel")])
def test_obj_models_with_bad_normal_maps_are_refused_at_load(tmp_path, make, match):
    """load_obj and write_scene_xml decode the model's textures: a corrupt normal map or a
    1-channel one is refused naming the MTL statement and the image, before any render."""
    from mi_normalmap.assets import obj as models

    make(tmp_path)
    (tmp_path / "m.mtl").write_text("newmtl m\nmap_Bump normal.png\n")
    bf.obj(tmp_path, "mtllib m.mtl\nusemtl m\n" + bf.GOOD_OBJ, "m.obj")
    for call in (lambda: models.load_obj(tmp_path / "m.obj"),
                 lambda: models.write_scene_xml(tmp_path / "m.obj", tmp_path / "s.xml")):
        with pytest.raises(ValueError, match=rf"m.mtl:2: .*normal.png.*{match}"):
            call()
    assert not (tmp_path / "s.xml").exists()
