"""The functional core of napari-vlfe: numpy/dask/numba only, no Qt and no napari."""

from .optics import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice, ray_direction_sines
from .setup_io import SetupError, load_setup, read_napari_lf_metadata, save_setup

__all__ = [
    "MicrolensArray",
    "Objective",
    "OpticalSetup",
    "OpticalSide",
    "PixelDevice",
    "ray_direction_sines",
    "SetupError",
    "load_setup",
    "read_napari_lf_metadata",
    "save_setup",
]
