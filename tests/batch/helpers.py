"""The tiny scene the batch tests render: 8 x 8 pixels (or ``res``), a diffuse rectangle
under a point light, ``scalar_rgb`` (no Python plugin in the path, so renders are fast and
bitwise reproducible). What is under test is the bookkeeping around the renders."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SCENE = """\
<scene version="3.0.0">
    <default name="intensity" value="1"/>
    <default name="px" value="0.3"/>
    <default name="res" value="{res}"/>
    <default name="tex" value="tex_a.png"/>
    <integrator type="direct"/>
    <sensor type="orthographic">
        <transform name="to_world">
            <lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <emitter type="point" id="light">
        <point name="position" x="$px" y="0.2" z="1"/>
        <rgb name="intensity" value="$intensity"/>
    </emitter>
    <shape type="rectangle" id="quad">
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="$tex"/>
                <boolean name="raw" value="true"/>
                <string name="filter_type" value="nearest"/>
            </texture>
        </bsdf>
    </shape>
</scene>
"""


def write_scene(folder: Path, res: int = 8) -> Path:
    """The tiny scene and its two 4 x 4 textures (``tex_a.png``, ``tex_b.png``)."""
    from mi_normalmap.io.png import write_png

    rng = np.random.default_rng(7)
    for name in ("tex_a.png", "tex_b.png"):
        write_png(folder / name, rng.integers(40, 250, (4, 4, 3), dtype=np.uint8))
    path = folder / "tiny.xml"
    path.write_text(SCENE.format(res=res))
    return path


def fresh_render(scene: Path, spp: int = 4, seed: int = 0, **params) -> np.ndarray:
    """The scene loaded from scratch with XML parameters ``params``, rendered."""
    from mi_normalmap.render import render

    return render(scene, spp=spp, seed=seed, params=params or None, progress=False)


def leftovers(folder: Path) -> list[str]:
    """Temporary files of atomic writes left in ``folder``."""
    return sorted(p.name for p in folder.rglob("*") if p.name.endswith(".tmp"))


def manifest_lines(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "manifest.jsonl").read_text().splitlines()]
