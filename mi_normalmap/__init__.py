"""mi-normalmap: tangent-space normal mapping for Mitsuba 3, right, fast and differentiable.

Importing this package does no work: it neither sets a Mitsuba variant nor registers plugins.
Typical use::

    import mi_normalmap as mn
    mn.set_variant()          # cuda_ad_rgb > llvm_ad_rgb > scalar_rgb, probing LLVM safely
    mn.register()             # our plugins (blinnphong, ...) for that variant
    import mitsuba as mi
    scene = mi.load_file("scenes/brickwall.xml")
    model = mi.load_dict(mn.load_obj("scenes/models/barrel.obj"))   # OBJ + MTL with normal maps
    asset = mi.load_dict(mn.load_gltf("model.glb"))                  # glTF 2.0 (.gltf / .glb)
"""
from __future__ import annotations

from .plugins import register
from .variant import probe_backends, set_variant

__version__ = "0.1.0"

__all__ = ["__version__", "load_gltf", "load_obj", "probe_backends", "register", "set_variant"]


def __getattr__(name: str):
    # Lazy re-exports: keep `import mi_normalmap` light (assets pull in meshes, tangents).
    if name == "load_obj":
        from .assets import load_obj

        return load_obj
    if name == "load_gltf":
        from .assets import load_gltf

        return load_gltf
    raise AttributeError(f"module 'mi_normalmap' has no attribute {name!r}")
