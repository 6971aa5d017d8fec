"""Illumination: which rays of the illumination light field to switch on.

rays through the volume (traversal) -> ray-cast masks S1/S2/S3 (raycast) or the transport matrix B
(transport) solved by SART or projected FISTA (solvers) -> what a mask does (metrics); the
structured-light calibration T between imaging and illumination rays (structured_light); E/N seeds
from a z-stack (segmentation).

May import: ``core.optics``, ``core.io.ome_zarr``, ``core.io.volume_io``, ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
