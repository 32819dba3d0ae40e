"""Normal maps as data: encoding, height fields, the procedural brick wall.

* :mod:`.encoding`: normal <-> RGB (``n * 0.5 + 0.5``), OpenGL/DirectX green, strength,
  8/16-bit quantisation and its error bound.
* :mod:`.heightmaps`: height field -> tangent-space normals; texture arrays -> PNG files.
* :mod:`.bricks`: the demo's brick wall (height, diffuse, both normal maps).

Arrays are images (row 0 the top). May import: ``_util``, ``images``, ``io``.
"""
from .bricks import TEXTURE_FILES, BrickMaps, TextureSet, brick_wall, smoothstep, write_texture_set
from .encoding import (BIT_DEPTHS, CONVENTIONS, angle_between, convert_convention, decode_normals,
                       dequantize, encode_normals, flip_green, quantization_error_bound, quantize)
from .heightmaps import (WRAP_MODES, height_to_normal, write_height_png,
                         write_texture_png)

__all__ = [
    "BIT_DEPTHS", "CONVENTIONS", "TEXTURE_FILES", "WRAP_MODES", "BrickMaps", "TextureSet",
    "angle_between", "brick_wall", "convert_convention", "decode_normals", "dequantize",
    "encode_normals", "flip_green", "height_to_normal", "quantization_error_bound",
    "quantize", "smoothstep", "write_height_png", "write_texture_png", "write_texture_set",
]
