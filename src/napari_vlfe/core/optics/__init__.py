"""Optics: an objective, a microlens array and a pixel device (camera or DMD) per side, the sampling the
paper derives from them (o, D, S, F, field of view), the rays of a side, where MLA2's lenslets sit on
the DMD (mask <-> mirror frame), the set-up files and the paper's set-ups.

May import: ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
