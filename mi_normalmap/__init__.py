"""mi-normalmap: tangent-space normal mapping for Mitsuba 3, right, fast and differentiable.

Importing this package does no work: it neither sets a Mitsuba variant nor registers plugins.
Typical use::

    import mi_normalmap as mn
    mn.set_variant()          # cuda_ad_rgb > llvm_ad_rgb > scalar_rgb, probing LLVM safely
    mn.register()             # our plugins (blinnphong, ...) for that variant
    import mitsuba as mi
    scene = mi.load_file("scenes/brickwall.xml")
"""
from __future__ import annotations

from .plugins import register
from .variant import probe_backends, set_variant

__version__ = "0.1.0"

__all__ = ["__version__", "probe_backends", "register", "set_variant"]
