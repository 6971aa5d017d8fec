"""Files: sessions (set-up, calibration, labels, masks), OME-TIFF volumes with physical sizes, and
atomic writing (a temporary file, then a rename: an interrupted write loses nothing).

May import: ``core.grid``, ``core.optics``, ``core.imaging.calibration`` (the lenslet grid it stores).
"""
