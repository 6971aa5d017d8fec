"""Files: sessions (set-up, calibration, labels, masks), OME-TIFF volumes with physical sizes,
OME-Zarr volumes and time series (NGFF axes, units and pyramids; written beside their name and
renamed into place), and atomic writing (a temporary file, then a rename: an interrupted write
loses nothing).

``session`` and ``loop_records`` (records of the pipeline's objects) may import: ``core.imaging``,
``core.illumination``, ``core.optics``, ``core.io.ome_zarr``, ``core.io.volume_io``, ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
``ome_zarr`` and ``volume_io`` (formats) may import: ``core.optics``, ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
``atomic`` may import nothing of the project.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
