"""Mitsuba plugins implemented in Python, one module per XML type.

Nothing is registered on import. Call :func:`register` (re-exported as
``mi_normalmap.register``) after choosing a variant; it registers every plugin below for the
*active* variant and is idempotent (a second call for the same variant does nothing).

========================  ================================================  ====================
XML type                  module                                            kind
========================  ================================================  ====================
``blinnphong``            :mod:`mi_normalmap.plugins.blinnphong`            BSDF
``tangentnormalmap``      :mod:`mi_normalmap.plugins.tangentnormalmap`      BSDF (wraps a BSDF)
``worldspacenormalmap``   :mod:`mi_normalmap.plugins.worldspacenormalmap`   BSDF (teaching aid)
========================  ================================================  ====================
"""
from __future__ import annotations

import importlib

__all__ = ["PLUGINS", "register", "registered_variants"]

#: XML type -> module name (inside this package). Each module provides ``plugin_class()``.
PLUGINS: dict[str, str] = {
    "blinnphong": "blinnphong",
    "tangentnormalmap": "tangentnormalmap",
    "worldspacenormalmap": "worldspacenormalmap",  # the chapter's mistake (teaching aid)
}

_done: set[str] = set()


def registered_variants() -> frozenset[str]:
    """Variants for which :func:`register` has run."""
    return frozenset(_done)


def register() -> list[str]:
    """Register all plugins with Mitsuba for the active variant; return their XML types.

    Raises:
        RuntimeError: no Mitsuba variant is active (call ``mi_normalmap.set_variant()``).
    """
    from ..variant import require_variant

    mi = require_variant("mi_normalmap.register()")
    variant = mi.variant()
    if variant not in _done:
        for xml_type, module in PLUGINS.items():
            mod = importlib.import_module(f"{__name__}.{module}")
            mi.register_bsdf(xml_type, mod.plugin_class())
        _done.add(variant)
    return list(PLUGINS)
