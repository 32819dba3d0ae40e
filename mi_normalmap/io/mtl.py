"""Wavefront MTL material libraries: the statements a Blinn-Phong model loader uses.

:func:`parse_mtl` reads the part of MTL that LearnOpenGL's Assimp model loader (and this
project's :mod:`mi_normalmap.assets.obj`) turns into materials:

==============================  ==================================================================
statement                       meaning here
==============================  ==================================================================
``newmtl NAME``                 starts material ``NAME`` (the rest of the line; unique per file)
``Kd r [g b]``                  diffuse reflectance, linear RGB in [0, 1] (one value: grey)
``Ks r [g b]``                  specular reflectance, linear RGB in [0, 1]
``Ns x``                        specular exponent, ``x >= 0``
``map_Kd [opts] FILE``          diffuse colour texture (an sRGB image)
``map_Ks [opts] FILE``          specular texture (linear data)
``map_Bump``, ``bump``,         tangent-space normal map (raw RGB data), ``-bm`` = strength.
``norm [opts] FILE``            Like Assimp in the chapter, ``map_Bump``/``bump`` are read as
                                normal maps, which is what Blender and most exporters write
                                there; a one-channel (grey) image is a height map and is
                                refused with ``ValueError``
==============================  ==================================================================

Keywords are matched case-insensitively (``map_bump``, ``MAP_KD`` and ``map_Kd`` are the same);
a ``#`` starts a comment.

Texture options (``-name args`` before the file name):

* ``-bm mult``: the bump multiplier; for a normal map, glTF's ``normalTexture.scale``
  (the tangential components are scaled by ``mult``).
* ``-s u [v [w]]``, ``-o u [v [w]]``: scale and offset of the texture coordinates,
  ``uv_tex = s * uv + o`` in the file's UVs (``w`` is ignored: 2D textures); defaults 1, 0.
* ``-clamp on|off``: ``on`` clamps lookups at the border instead of repeating the texture.
* ``-blendu``, ``-blendv``, ``-cc``, ``-mm``, ``-t``, ``-texres``, ``-boost``, ``-imfchan``,
  ``-type``: known, not supported: ignored with a :class:`MtlWarning` naming ``file:line``.

An option name not in these lists raises ``ValueError``: without knowing how many arguments it
takes, the file name cannot be told apart from them. The file name is the rest of the line
after the options (it may contain spaces); a relative name is resolved against the folder of
the MTL file (a Windows ``\\`` separator is accepted when the name with ``\\`` does not exist).

Every other statement (``Ka``, ``Ke``, ``Ni``, ``d``, ``Tr``, ``illum``, ``map_d``, ``disp``,
PBR extensions such as ``Pr``, ...) is ignored with one :class:`MtlWarning` per keyword that
names each ``file:line`` where it occurs.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "MtlMaterial",
    "MtlTexture",
    "MtlWarning",
    "NORMAL_MAP_KEYWORDS",
    "SUPPORTED_STATEMENTS",
    "parse_mtl",
]

#: Keywords (lower case) that give a material its tangent-space normal map.
NORMAL_MAP_KEYWORDS = ("map_bump", "bump", "norm")

#: Keywords (lower case) :func:`parse_mtl` uses; any other statement is warned about.
SUPPORTED_STATEMENTS = ("newmtl", "kd", "ks", "ns", "map_kd", "map_ks") + NORMAL_MAP_KEYWORDS

#: Texture options that are read but not supported, with the number of arguments each takes
#: (``(min, max)``: ``-t`` takes one to three numbers).
_IGNORED_OPTIONS = {"-blendu": (1, 1), "-blendv": (1, 1), "-cc": (1, 1), "-mm": (2, 2),
                    "-t": (1, 3), "-texres": (1, 1), "-boost": (1, 1), "-imfchan": (1, 1),
                    "-type": (1, 1)}
_SUPPORTED_OPTIONS = ("-bm", "-s", "-o", "-clamp")

#: Texture slot of each texture keyword.
_SLOTS = {"map_kd": "map_kd", "map_ks": "map_ks", **{k: "normal" for k in NORMAL_MAP_KEYWORDS}}


class MtlWarning(UserWarning):
    """An MTL statement or texture option that is ignored (the message names file:line)."""


@dataclass(frozen=True)
class MtlTexture:
    """A texture reference of a material.

    Attributes:
        path: the image file, absolute (resolved against the MTL file's folder); it exists.
        scale: ``(su, sv)`` from ``-s``; ``uv_tex = scale * uv + offset`` in the **file's**
            UVs (v up, 0 at the bottom row of the image).
        offset: ``(ou, ov)`` from ``-o``.
        clamp: ``-clamp on``: lookups outside [0, 1] clamp instead of repeating.
        bump_multiplier: ``-bm`` (1 when absent); for a normal map, its strength.
        where: ``"file:line"`` of the statement.
    """

    path: Path
    scale: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    clamp: bool = False
    bump_multiplier: float = 1.0
    where: str = ""

    @property
    def has_uv_transform(self) -> bool:
        """Whether ``-s`` or ``-o`` changes the texture coordinates."""
        return self.scale != (1.0, 1.0) or self.offset != (0.0, 0.0)


@dataclass(frozen=True)
class MtlMaterial:
    """One ``newmtl`` block. ``None`` means the statement was absent (the loader's default).

    Attributes:
        name: the material name (as ``usemtl`` refers to it).
        kd: ``Kd`` as linear RGB, each in [0, 1], or ``None``.
        ks: ``Ks`` as linear RGB, each in [0, 1], or ``None``.
        ns: ``Ns`` (specular exponent, ``>= 0``) or ``None``.
        map_kd: diffuse texture or ``None``.
        map_ks: specular texture or ``None``.
        normal: normal map (``map_Bump``, ``bump`` or ``norm``) or ``None``.
        where: ``"file:line"`` of the ``newmtl`` statement.
    """

    name: str
    kd: tuple[float, float, float] | None = None
    ks: tuple[float, float, float] | None = None
    ns: float | None = None
    map_kd: MtlTexture | None = None
    map_ks: MtlTexture | None = None
    normal: MtlTexture | None = None
    where: str = ""


@dataclass
class _Block:
    """A material being read."""

    name: str
    where: str
    values: dict = field(default_factory=dict)
    lines: dict = field(default_factory=dict)          # keyword -> where it was set


def _strip_comment(line: str) -> str:
    return line.split("#", 1)[0].strip()


def _numbers(where: str, key: str, args: list[str], lo: int, hi: int) -> list[float]:
    if not lo <= len(args) <= hi:
        count = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise ValueError(f"{where}: '{key}' takes {count} number(s); got {len(args)} "
                         f"({' '.join(args) or 'none'})")
    try:
        values = [float(a) for a in args]
    except ValueError:
        raise ValueError(f"{where}: '{key}' takes numbers; got {' '.join(args)!r}") from None
    bad = [a for a, v in zip(args, values) if not math.isfinite(v)]
    if bad:
        raise ValueError(f"{where}: '{key}' values must be finite; got {bad[0]!r}")
    return values


def _colour(where: str, key: str, args: list[str]) -> tuple[float, float, float]:
    if args and args[0].lower() in ("spectral", "xyz"):
        raise ValueError(f"{where}: '{key} {args[0]}' is not supported (accepted: "
                         f"'{key} r g b' or '{key} grey' in linear RGB)")
    values = _numbers(where, key, args, 1, 3)
    if len(values) == 2:
        raise ValueError(f"{where}: '{key}' takes 1 (grey) or 3 (r g b) numbers; got 2")
    rgb = tuple(values * 3) if len(values) == 1 else tuple(values)
    outside = [v for v in rgb if not 0.0 <= v <= 1.0]
    if outside:
        raise ValueError(f"{where}: '{key}' = {' '.join(args)}: reflectances must lie in "
                         f"[0, 1]; got {outside[0]}")
    return rgb


def _resolve(folder: Path, name: str, where: str, key: str) -> Path:
    candidates = [folder / name]
    if "\\" in name:
        candidates.append(folder / name.replace("\\", "/"))
    for path in candidates:
        if path.is_file():
            return path.resolve()
    raise FileNotFoundError(f"{where}: {key} texture {name!r} not found (looked for "
                            f"{candidates[-1].resolve()})")


def _texture(folder: Path, where: str, key: str, args: list[str], ignored: list) -> MtlTexture:
    """Parse ``[options] FILE`` of a texture statement."""
    opts: dict = {}
    i = 0
    while i < len(args) and args[i].startswith("-") and len(args[i]) > 1:
        name = args[i].lower()
        if name in _SUPPORTED_OPTIONS:
            lo, hi = {"-bm": (1, 1), "-s": (1, 3), "-o": (1, 3), "-clamp": (1, 1)}[name]
        elif name in _IGNORED_OPTIONS:
            lo, hi = _IGNORED_OPTIONS[name]
        else:
            accepted = ", ".join(_SUPPORTED_OPTIONS + tuple(_IGNORED_OPTIONS))
            raise ValueError(f"{where}: unknown texture option {args[i]!r} in '{key}' "
                             f"(accepted: {accepted})")
        j = i + 1
        values = []
        while j < len(args) and len(values) < hi:
            if name in ("-clamp", "-blendu", "-blendv", "-cc", "-imfchan", "-type"):
                values.append(args[j])
                j += 1
                continue
            try:
                float(args[j])
            except ValueError:
                break
            values.append(args[j])
            j += 1
        if len(values) < lo:
            raise ValueError(f"{where}: texture option {args[i]} in '{key}' takes {lo} "
                             f"argument(s); got {len(values)}")
        if name in _IGNORED_OPTIONS:
            ignored.append((where, f"texture option {args[i]} of '{key}'"))
        elif name == "-clamp":
            if values[0].lower() not in ("on", "off"):
                raise ValueError(f"{where}: -clamp takes 'on' or 'off'; got {values[0]!r}")
            opts["clamp"] = values[0].lower() == "on"
        elif name == "-bm":
            opts["bump_multiplier"] = _numbers(where, "-bm", values, 1, 1)[0]
        else:
            uvw = _numbers(where, name, values, 1, 3)
            default = 1.0 if name == "-s" else 0.0
            uv = (uvw[0], uvw[1] if len(uvw) > 1 else default)
            if name == "-s" and 0.0 in uv:
                raise ValueError(f"{where}: -s {' '.join(values)} in '{key}': a texture "
                                 "scale of 0 is not accepted")
            opts["scale" if name == "-s" else "offset"] = uv
        i = j
    filename = " ".join(args[i:])
    if not filename:
        raise ValueError(f"{where}: '{key}' needs a texture file name after its options")
    path = _resolve(folder, filename, where, key)
    if key.lower() in NORMAL_MAP_KEYWORDS:
        _check_normal_map_image(path, where, key)
    return MtlTexture(path=path, where=where, **opts)


def _check_normal_map_image(path: Path, where: str, key: str) -> None:
    """A normal map needs three channels; a one-channel image is a height (bump) map."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            bands = len(image.getbands())
    except (UnidentifiedImageError, OSError):
        return                     # not a format Pillow reads (e.g. EXR): Mitsuba will judge
    if bands < 3:
        raise ValueError(f"{where}: '{key}' texture {path.name!r} has {bands} channel(s): a "
                         "height (bump) map, not a tangent-space normal map (accepted: RGB); "
                         "convert it with mi_normalmap.textures.height_to_normal")


def _warn_ignored(ignored: list[tuple[str, str]]) -> None:
    by_what: dict[str, list[str]] = {}
    for where, what in ignored:
        by_what.setdefault(what, []).append(where)
    for what, places in by_what.items():
        shown = ", ".join(places[:8]) + (f" and {len(places) - 8} more" if len(places) > 8 else "")
        warnings.warn(f"{shown}: {what} ignored (not supported by mi-normalmap)",
                      MtlWarning, stacklevel=3)


def parse_mtl(path) -> dict[str, MtlMaterial]:
    """Read an MTL file (see the module docstring for the statements and options).

    Args:
        path: the ``.mtl`` file (UTF-8; undecodable bytes are replaced).

    Returns:
        Material name -> :class:`MtlMaterial`, in file order.

    Warns:
        MtlWarning: once per ignored statement keyword or texture option, naming every
            ``file:line`` where it occurs.

    Raises:
        FileNotFoundError: ``path`` or a texture it references does not exist (the message
            names the ``file:line`` and the texture).
        ValueError: a malformed statement (wrong number of values, a value that is not a
            number, a reflectance outside [0, 1], a negative ``Ns``, an unknown texture
            option), a statement before the first ``newmtl``, a statement repeated in one
            material, or a duplicate material name; the message names ``file:line``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"no such MTL file: {path}", str(path))
    folder = path.parent
    blocks: list[_Block] = []
    ignored: list[tuple[str, str]] = []
    text = path.read_text(encoding="utf-8", errors="replace")
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw)
        if not line:
            continue
        where = f"{path}:{lineno}"
        key, *tail = line.split(None, 1)
        rest = tail[0] if tail else ""
        keyword, args = key.lower(), rest.split()
        if keyword == "newmtl":
            name = rest.strip()
            if not name:
                raise ValueError(f"{where}: 'newmtl' needs a material name")
            clash = next((b for b in blocks if b.name == name), None)
            if clash is not None:
                raise ValueError(f"{where}: material {name!r} is already defined at "
                                 f"{clash.where}")
            blocks.append(_Block(name, where))
            continue
        if keyword not in SUPPORTED_STATEMENTS:
            ignored.append((where, f"statement '{key}'"))
            continue
        if not blocks:
            raise ValueError(f"{where}: '{key}' before the first 'newmtl'")
        block = blocks[-1]
        slot = _SLOTS.get(keyword, keyword)
        if slot in block.lines:
            raise ValueError(f"{where}: material {block.name!r} already has "
                             f"{'a normal map' if slot == 'normal' else repr(key)} "
                             f"(set at {block.lines[slot]})")
        if keyword in ("kd", "ks"):
            value = _colour(where, key, args)
        elif keyword == "ns":
            value = _numbers(where, key, args, 1, 1)[0]
            if value < 0:
                raise ValueError(f"{where}: 'Ns' must be >= 0 (a specular exponent); got "
                                 f"{args[0]}")
        else:
            value = _texture(folder, where, key, args, ignored)
        block.values[slot] = value
        block.lines[slot] = where
    _warn_ignored(ignored)
    return {b.name: MtlMaterial(name=b.name, where=b.where, **b.values) for b in blocks}
