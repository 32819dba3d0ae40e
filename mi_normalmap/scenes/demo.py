"""The brick-wall demo (``make demo`` = ``mi-normalmap demo``): Mitsuba vs the analytic reference.

:func:`run_demo`:

1. makes the procedural brick textures if ``scenes/textures/`` lacks them;
2. renders ``scenes/brickwall.xml`` (our ``blinnphong`` inside Mitsuba's ``normalmap``) and the
   same wall without the normal map, writing EXR + PNG previews and a side-by-side PNG;
3. computes the same image with the analytic numpy reference (:mod:`mi_normalmap.reference`)
   and prints the comparison over the pixels fully covered by the wall, with an error map.

Everything lands in ``out``: ``brickwall.exr/.png``, ``brickwall_flat.exr/.png``,
``brickwall_side_by_side.png``, ``brickwall_reference.exr/.png``, ``brickwall_error.exr/.png``.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from .. import images, reference, render
from ..io import exr, png
from ..reference import measure
from ..textures import write_texture_set
from ..variant import require_variant
from . import brickwall as scenes

__all__ = ["run_demo"]


def _ensure_textures(folder: Path, log: Callable[[str], None]) -> None:
    missing = [n for n in scenes.BRICKWALL_TEXTURES.values() if not (folder / n).is_file()]
    if missing:
        log(f"making textures in {folder} (missing: {', '.join(missing)})")
        write_texture_set(folder)


def run_demo(out="out", *, spp: int = 256, res: int = 256, ref_samples: int = 8,
             log: Callable[[str], None] = print) -> bool:
    """Render the wall with and without its map, and judge it against the reference.

    Needs an active variant and :func:`mi_normalmap.register`. ``log`` receives each line of
    the report. Returns whether the render agrees with the reference (noise ratio within
    :data:`mi_normalmap.reference.measure.NOISE_RATIO`).
    """
    mi = require_variant("mi_normalmap.scenes.demo.run_demo()")
    name = mi.variant()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _ensure_textures(scenes.SCENES_DIR / "textures", log)
    params = {"spp": str(spp), "width": str(res), "height": str(res)}

    log(f"variant {name}; {res}x{res}, {spp} spp")
    wall = render.render_to_files(scenes.BRICKWALL_XML, out / "brickwall.exr", spp=spp,
                                  params=params)
    log(f"  with normal map     {wall.render_time_s:7.2f} s  -> {wall.exr_path}")
    flat_desc = scenes.brickwall_description(width=res, height=res, normal_map=False)
    flat = render.render_to_files(scenes.scene_dict(flat_desc, spp=spp),
                                  out / "brickwall_flat.exr", spp=spp)
    log(f"  without normal map  {flat.render_time_s:7.2f} s  -> {flat.exr_path}")
    side = images.side_by_side([flat.image, wall.image], labels=["without normal map", "with normal map"])
    png.write_png(out / "brickwall_side_by_side.png", side)

    desc = scenes.brickwall_description(width=res, height=res)
    t0 = time.perf_counter()
    ref, var = reference.render(desc, samples_per_axis=ref_samples, return_variance=True)
    ref = ref.astype("float32")
    t_ref = time.perf_counter() - t0
    exr.write_exr(out / "brickwall_reference.exr", ref,
                  metadata={"scene": "brickwall (analytic reference)",
                            "samples_per_axis": ref_samples})
    images.write_png_preview(out / "brickwall_reference.png", ref)
    log(f"  analytic reference  {t_ref:7.2f} s  -> {out / 'brickwall_reference.exr'}")

    covered = reference.pixel_coverage(desc)
    result = images.compare(wall.image, ref, mask=covered)
    images.write_error_map(out / "brickwall_error.exr", wall.image, ref)
    log(f"Mitsuba vs reference over {covered.sum()} fully covered pixels:")
    log(f"  {result.summary()}")
    # The render's only randomness is the sample position in each pixel (point light, direct
    # integrator), so its expected error is the pixel-area variance over spp: an unbiased
    # render lands at ratio ~1; a wrong convention or a biased plugin lands far above it.
    agreement = measure.noise_ratio(wall.image, ref, var, spp, mask=covered)
    ok = agreement.agrees(measure.NOISE_RATIO)
    log(f"  Monte Carlo noise predicted by the reference: rel_rmse {agreement.predicted:.4g}; "
          f"measured/predicted = {agreement.ratio:.3f} -> "
          f"{'agrees (pure noise)' if ok else 'DISAGREES'}")
    log(f"pictures: {out / 'brickwall_side_by_side.png'}, {out / 'brickwall_error.png'}")
    return ok
