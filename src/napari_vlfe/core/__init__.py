"""The functional core of napari-vlfe: numpy, scipy, dask and numba only; no Qt and no napari.

The tree is the pipeline (``../shared/DESIGN.md``):

``optics``        objective, microlens arrays, camera and DMD, their sampling (o, D, S, F); the
                  rays of a side; set-up files; the paper's set-ups.
``imaging``       raw frames, lenslet calibration, decoding to L[v, u, t, s], refocusing, the
                  focal-stack PSF and Richardson-Lucy, the forward model, the one-call pipeline
                  and its chunked (dask) twin.
``illumination``  ray traversal, ray-cast masks S1/S2/S3, the transport matrix B and its solvers,
                  mask metrics, the structured-light calibration T, segmentation for E/N seeds.
``simulation``    scenes that declare their optical effects, the simulator, synthetic samples.
``io``            sessions, OME-TIFF volumes, atomic file writing.

Shared by all: ``grid`` (the volume grid and the sphere rasteriser), ``progress`` (progress and
cancel), ``metrics`` (FWHM, scaled error, contrast).

Every public name below is importable from here; the modules load on first use, so
``import napari_vlfe.core`` is instant.
"""

from napari_vlfe._lazy import lazy_exports

_EXPORTS = {
    # optics
    "MicrolensArray": "optics.sampling", "Objective": "optics.sampling", "OpticalSetup": "optics.sampling",
    "OpticalSide": "optics.sampling", "PixelDevice": "optics.sampling", "ray_direction_sines": "optics.rays",
    "RayBundle": "optics.rays", "SetupError": "optics.setup_io", "load_setup": "optics.setup_io",
    "read_napari_lf_metadata": "optics.setup_io", "save_setup": "optics.setup_io",
    "paper_60x_setup": "optics.presets",
    # shared
    "Volume": "grid", "VolumeGrid": "grid", "sphere_coverage": "grid", "fwhm": "metrics",
    "scaled_relative_error": "metrics", "contrast_ratio": "metrics", "membrane_fwhm": "metrics",
    "axial_spot_length": "metrics", "lattice_artefact": "metrics", "Cancelled": "progress",
    # imaging
    "LensletGrid": "imaging.calibration", "calibrate_lenslet_grid": "imaging.calibration",
    "load_lenslet_grid": "imaging.calibration", "save_lenslet_grid": "imaging.calibration",
    "reconstruct_chunked": "imaging.chunked", "focal_stack_psf": "imaging.deconvolution",
    "richardson_lucy": "imaging.deconvolution", "richardson_lucy_dask": "imaging.deconvolution",
    "richardson_lucy_planes_dask": "imaging.deconvolution",
    "microsphere_volume": "imaging.forward", "project_volume": "imaging.forward",
    "synthetic_microsphere_sample": "imaging.forward", "LightField": "imaging.lightfield",
    "decode_lightfield": "imaging.lightfield", "perspective_views": "imaging.lightfield",
    "DEFAULT_RL_ITERATIONS": "imaging.pipeline", "open_raw_lightfield": "imaging.pipeline",
    "reconstruct": "imaging.pipeline", "correct_raw": "imaging.raw_io", "read_lfc": "imaging.raw_io",
    "read_raw_image": "imaging.raw_io", "lazy_raw_image": "imaging.raw_io", "focal_stack": "imaging.refocus", "focal_stack_dask": "imaging.refocus",
    "LightFieldPSF": "imaging.wave_psf", "wave_lightfield_psf": "imaging.wave_psf", "debye_field": "imaging.wave_psf",
    "WaveLightFieldModel": "imaging.wave_deconvolution", "wave_richardson_lucy": "imaging.wave_deconvolution",
    "wave_richardson_lucy_dask": "imaging.wave_deconvolution", "reconstruct_series": "imaging.series",
    "open_frames": "imaging.series",
    # illumination
    "ray_states": "illumination.raycast", "raycast_mask": "illumination.raycast",
    "raycast_masks": "illumination.raycast", "transport_matrix": "illumination.transport",
    "blocked_transport_matrix": "illumination.blocked",
    "compute_mask": "illumination.masks", "compare_strategies": "illumination.masks", "MaskResult": "illumination.masks",
    "sart": "illumination.solvers", "projected_fista": "illumination.solvers", "mask_metrics": "illumination.metrics",
    "decode_calibration": "illumination.structured_light", "gray_code_patterns": "illumination.structured_light",
    "imaging_to_illumination": "illumination.structured_light", "classify_objects": "illumination.segmentation",
    "segment_objects": "illumination.segmentation",
    # simulation
    "Effect": "simulation.scene", "Scene": "simulation.scene", "Sphere": "simulation.scene",
    "load_scene": "simulation.scene", "save_scene": "simulation.scene", "simulate": "simulation.engine",
    "microsphere_sample": "simulation.samples", "poisson_disk_points": "simulation.samples",
    "random_sphere_labels": "simulation.samples",
    # io
    "load_session": "io.session", "save_session": "io.session", "read_ome_tiff": "io.volume_io",
    "write_ome_tiff": "io.volume_io", "write_ome_zarr": "io.ome_zarr", "read_ome_zarr": "io.ome_zarr",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
