"""The functional core of napari-vlfe: numpy, scipy, dask and numba only; no Qt, no napari, no device.

The tree is the pipeline (``../shared/DESIGN.md``), each folder a layer that imports only the
layers below it (``[tool.importlinter]`` in ``pyproject.toml``, checked by ``make lint``):

``closed_loop``   the paper's loop through Micro-Manager devices: record, reconstruct, follow the
                  targets, mask through T, project, re-record, compare with the prediction.
``simulation``    scenes that declare their optical effects, the simulator, synthetic samples and
                  the simulated microscope.
``io.session``,   sessions (set-up, calibration, z-stack, labels, masks), closed-loop sessions,
``io.loop_records``  device calibrations and NWB export.
``imaging``       raw frames, lenslet calibration, decoding to L[v, u, t, s], refocusing, the
                  focal-stack PSF and the wave-optics PSF, Richardson-Lucy (one loop, ``rl``), the
                  forward model, the one-call pipeline ``reconstruct`` and its dask twins.
``illumination``  ray traversal, ray-cast masks S1/S2/S3, the transport matrix B and its solvers
                  (SART, FISTA, dose LPs), one call per mask (``compute_mask``), mask metrics, the
                  structured-light calibration T, segmentation for E/N seeds.
``io.ome_zarr``,  OME-Zarr and OME-TIFF volumes.
``io.volume_io``
``optics``        objective, microlens arrays, camera and DMD, their sampling (o, D, S, F); the
                  rays of a side; MLA2 on the DMD; set-up files; the paper's set-ups.
``grid``, ``labels``, ``metrics``, ``progress``, ``cluster``, ``io.atomic``
                  shared by all: the volume grid, the E/N/O classes, FWHM and contrast, progress
                  and cancel, dask clusters and memory, atomic files and folders.

Every public name of every module (its ``__all__``) is importable from here and from its
subpackage, e.g. ``from napari_vlfe.core import compute_mask, reconstruct``; the modules load on
first use, so ``import napari_vlfe.core`` is instant.

Cancelling: every long function takes ``progress(done, total, message)``; raising
:class:`~napari_vlfe.core.progress.Cancelled` from it stops the work at the next chunk.
"""

from napari_vlfe._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__, recursive=True)
