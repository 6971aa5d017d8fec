"""The functional core of napari-vlfe: numpy/dask/numba only, no Qt and no napari.

The public surface, one function per algorithm; each module's docstring gives the model.
"""

from .calibration import LensletGrid, calibrate_lenslet_grid, load_lenslet_grid, save_lenslet_grid
from .chunked import reconstruct_chunked
from .deconvolution import focal_stack_psf, richardson_lucy, richardson_lucy_dask
from .forward import microsphere_volume, project_volume, synthetic_microsphere_sample
from .grid import Volume, VolumeGrid
from .lightfield import LightField, decode_lightfield, perspective_views
from .optics import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice, ray_direction_sines
from .pipeline import DEFAULT_RL_ITERATIONS, open_raw_lightfield, reconstruct
from .raw_io import correct_raw, read_lfc, read_raw_image
from .raycast import raycast_mask, raycast_masks, ray_states
from .rays import RayBundle
from .refocus import focal_stack, focal_stack_dask
from .segmentation import classify_objects, segment_objects
from .session import load_session, save_session
from .setup_io import SetupError, load_setup, read_napari_lf_metadata, save_setup
from .simulation import Effect, Scene, Sphere, load_scene, poisson_disk_points, save_scene, simulate
from .structured_light import decode_calibration, gray_code_patterns, imaging_to_illumination
from .transport import mask_metrics, projected_fista, sart, transport_matrix
from .volume_io import read_ome_tiff, write_ome_tiff

__all__ = [
    "DEFAULT_RL_ITERATIONS", "Effect", "LensletGrid", "LightField", "MicrolensArray", "Objective", "OpticalSetup",
    "OpticalSide", "PixelDevice", "RayBundle", "Scene", "SetupError", "Sphere", "Volume", "VolumeGrid",
    "calibrate_lenslet_grid", "classify_objects", "correct_raw", "decode_calibration", "decode_lightfield",
    "focal_stack", "focal_stack_dask", "focal_stack_psf", "gray_code_patterns", "imaging_to_illumination",
    "load_lenslet_grid", "load_scene", "load_session", "load_setup", "mask_metrics", "microsphere_volume",
    "open_raw_lightfield", "perspective_views", "poisson_disk_points", "project_volume", "projected_fista",
    "ray_direction_sines", "ray_states", "raycast_mask", "raycast_masks", "read_lfc", "read_napari_lf_metadata",
    "read_ome_tiff", "read_raw_image", "reconstruct", "reconstruct_chunked", "richardson_lucy",
    "richardson_lucy_dask", "sart", "save_lenslet_grid", "save_scene", "save_session", "save_setup",
    "segment_objects", "simulate", "synthetic_microsphere_sample", "transport_matrix", "write_ome_tiff",
]
