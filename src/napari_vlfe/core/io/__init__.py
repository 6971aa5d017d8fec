"""Files: sessions (set-up, calibration, labels, masks), OME-TIFF volumes with physical sizes,
OME-Zarr volumes and time series (NGFF axes, units and pyramids; written beside their name and
renamed into place), and atomic writing (a temporary file, then a rename: an interrupted write
loses nothing).

May import: ``core.grid``, ``core.optics``, ``core.imaging.calibration`` (the lenslet grid it stores).
"""
