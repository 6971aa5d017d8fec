"""Simulation: what a mask does in a sample, with only the optical effects a scene declares.

scene (spheres or drawn labels, both sides, the mask, the effects; JSON files) -> engine (transport
through the shared traversal, attenuation, diffraction, scattering, misalignment, re-recording
through the imaging forward model, camera noise) ; samples (synthetic samples with a known answer).

May import: ``core.imaging``, ``core.illumination``, ``core.io.session``, ``core.io.loop_records``,
``core.optics``, ``core.io.ome_zarr``, ``core.io.volume_io``, ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
