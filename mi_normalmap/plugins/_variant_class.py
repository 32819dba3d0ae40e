"""Per-variant class cache shared by the plugin modules.

A Python Mitsuba plugin must subclass the *active variant's* ``mi.BSDF``, so a plugin class
cannot be defined at import time (that would need a variant and be a side effect). Each plugin
module writes a ``_build(mi, dr)`` function returning the class, and exposes
``plugin_class = per_variant(_build)``.
"""
from __future__ import annotations

from typing import Callable


def per_variant(build: Callable) -> Callable[[], type]:
    """Wrap ``build(mi, dr) -> class`` into a cached ``plugin_class()`` for the active variant."""
    cache: dict[str, type] = {}

    def plugin_class() -> type:
        import drjit as dr

        from ..variant import require_variant

        mi = require_variant(f"{build.__module__}.plugin_class()")
        variant = mi.variant()
        if variant not in cache:
            cache[variant] = build(mi, dr)
        return cache[variant]

    plugin_class.__doc__ = f"The plugin class built by ``{build.__module__}`` for the active variant."
    return plugin_class
