"""npe2 sample data: the real GUV light field (MBL / napari-LF) and a synthetic microsphere light field."""

from __future__ import annotations

from ._paths import sample_data_dir
from .widgets._common import META


def guv_lightfield():
    from ._reader import read_raw_lightfield

    return read_raw_lightfield(str(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"))


def microsphere_lightfield():
    """A raw frame of 10-20 um spheres through the paper's 60x camera, with its ground truth volume."""
    from .core.optics import OpticalSetup
    from .core.samples import microsphere_sample, paper_60x_setup

    sample = microsphere_sample()
    setup = paper_60x_setup(camera_px=sample.raw.shape)
    setup = OpticalSetup(setup.imaging, setup.illumination, "synthetic microspheres (ground truth attached)")
    pixel_um = setup.imaging.device.pixel_pitch_um / setup.imaging.objective.magnification
    raw = (sample.raw, {"name": "microspheres raw light field", "scale": (pixel_um, pixel_um), "units": ("um", "um"),
                        "colormap": "gray",
                        "metadata": {META: {"setup": setup, "white": sample.white, "dark": sample.dark}}}, "image")
    truth = (sample.truth.data, {"name": "microspheres ground truth", "visible": False, **sample.truth.grid.napari_kwargs(),
                                 "metadata": {META: {"grid": sample.truth.grid}}}, "image")
    return [raw, truth]
