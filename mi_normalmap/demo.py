"""The brick-wall demo (``make demo``): Mitsuba vs the analytic reference.

``python -m mi_normalmap.demo [--out out] [--spp 256] [--res 256] [--ref-samples 8]``

1. makes the procedural brick textures if ``scenes/textures/`` lacks them;
2. renders ``scenes/brickwall.xml`` (our ``blinnphong`` inside Mitsuba's ``normalmap``) and the
   same wall without the normal map, writing EXR + PNG previews and a side-by-side PNG;
3. computes the same image with the analytic numpy reference (:mod:`mi_normalmap.reference`)
   and prints the comparison over the pixels fully covered by the wall, with an error map.

Everything lands in ``--out``: ``brickwall.exr/.png``, ``brickwall_flat.exr/.png``,
``brickwall_side_by_side.png``, ``brickwall_reference.exr/.png``, ``brickwall_error.exr/.png``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _ensure_textures(folder: Path) -> None:
    from . import maps, scenes

    missing = [n for n in scenes.BRICKWALL_TEXTURES.values() if not (folder / n).is_file()]
    if missing:
        print(f"making textures in {folder} (missing: {', '.join(missing)})")
        maps.write_texture_set(folder)


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns 0, or 1 when the render disagrees with the reference."""
    ap = argparse.ArgumentParser(prog="python -m mi_normalmap.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out", help="output folder (default: out)")
    ap.add_argument("--spp", type=int, default=256, help="samples per pixel (default 256)")
    ap.add_argument("--res", type=int, default=256, help="image width and height (default 256)")
    ap.add_argument("--ref-samples", type=int, default=8,
                    help="reference supersampling per pixel axis (default 8)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: automatic)")
    args = ap.parse_args(argv)

    from . import exr, measure, plugins, reference, render, scenes, variant

    name = variant.set_variant(args.variant)
    plugins.register()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _ensure_textures(scenes.SCENES_DIR / "textures")
    params = {"spp": str(args.spp), "width": str(args.res), "height": str(args.res)}

    print(f"variant {name}; {args.res}x{args.res}, {args.spp} spp")
    wall = render.render_to_files(scenes.BRICKWALL_XML, out / "brickwall.exr", spp=args.spp,
                                  params=params)
    print(f"  with normal map     {wall.render_time_s:7.2f} s  -> {wall.exr_path}")
    flat_desc = scenes.brickwall_description(width=args.res, height=args.res, normal_map=False)
    flat = render.render_to_files(scenes.scene_dict(flat_desc, spp=args.spp),
                                  out / "brickwall_flat.exr", spp=args.spp)
    print(f"  without normal map  {flat.render_time_s:7.2f} s  -> {flat.exr_path}")
    side = exr.side_by_side([flat.image, wall.image], labels=["without normal map", "with normal map"])
    exr.write_png(out / "brickwall_side_by_side.png", side)

    desc = scenes.brickwall_description(width=args.res, height=args.res)
    t0 = time.perf_counter()
    ref, var = reference.render(desc, samples_per_axis=args.ref_samples, return_variance=True)
    ref = ref.astype("float32")
    t_ref = time.perf_counter() - t0
    exr.write_exr(out / "brickwall_reference.exr", ref,
                  metadata={"scene": "brickwall (analytic reference)",
                            "samples_per_axis": args.ref_samples})
    exr.write_png_preview(out / "brickwall_reference.png", ref)
    print(f"  analytic reference  {t_ref:7.2f} s  -> {out / 'brickwall_reference.exr'}")

    covered = reference.pixel_coverage(desc)
    result = exr.compare(wall.image, ref, mask=covered)
    exr.write_error_map(out / "brickwall_error.exr", wall.image, ref)
    print(f"Mitsuba vs reference over {covered.sum()} fully covered pixels:")
    print(f"  {result.summary()}")
    # The render's only randomness is the sample position in each pixel (point light, direct
    # integrator), so its expected error is the pixel-area variance over spp: an unbiased
    # render lands at ratio ~1; a wrong convention or a biased plugin lands far above it.
    agreement = measure.noise_ratio(wall.image, ref, var, args.spp, mask=covered)
    ok = agreement.agrees(measure.NOISE_RATIO)
    print(f"  Monte Carlo noise predicted by the reference: rel_rmse {agreement.predicted:.4g}; "
          f"measured/predicted = {agreement.ratio:.3f} -> "
          f"{'agrees (pure noise)' if ok else 'DISAGREES'}")
    print(f"pictures: {out / 'brickwall_side_by_side.png'}, {out / 'brickwall_error.png'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
