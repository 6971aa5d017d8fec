"""Imaging: from a raw light-field frame to a z-stack, and back (the forward model).

raw_io (frames, dark/white correction, napari-LF ``.lfc``) -> calibration (lenslet grid from a white
image; lenslet_residuals: how well it fits, by the lenslet images' edges) -> lightfield (decoding to
L[v, u, t, s]) -> refocus (focal stack) -> ray_deconvolution (Richardson-Lucy on the light field
with the ray model): the rays mode, the default; deconvolution (focal-stack PSF, 3D Richardson-Lucy):
the fast mode; wave_psf (the light-field PSF by scalar diffraction) -> wave_deconvolution
(Richardson-Lucy on the light field, in memory or in dask tiles): the wave mode; pipeline (any, in
one call), chunked (the fast and wave modes as one dask graph), series (every frame of a time series
into one OME-Zarr store), forward (volume -> light field -> raw frame).

May import: ``core.optics``, ``core.io.ome_zarr``, ``core.io.volume_io``, ``core.grid``, ``core.labels``, ``core.metrics``, ``core.progress``, ``core.cluster``, ``core.io.atomic``, ``core.threads``.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
