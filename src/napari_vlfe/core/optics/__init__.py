"""Optics: an objective, a microlens array and a pixel device (camera or DMD) per side, the sampling the
paper derives from them (o, D, S, F, field of view), the rays of a side and the set-up files.

May import: numpy, and ``napari_vlfe.core.io`` for writing files. Nothing else in the core.
"""

from napari_vlfe._lazy import lazy_exports

_EXPORTS = {
    "MicrolensArray": "sampling", "Objective": "sampling", "OpticalSetup": "sampling", "OpticalSide": "sampling",
    "PixelDevice": "sampling", "SideSampling": "sampling", "RayBundle": "rays", "ray_direction_sines": "rays",
    "SetupError": "setup_io", "load_setup": "setup_io", "save_setup": "setup_io",
    "read_napari_lf_metadata": "setup_io", "paper_60x_setup": "presets",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
