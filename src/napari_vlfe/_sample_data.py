"""npe2 sample data: the real GUV light field (MBL / napari-LF) and a synthetic microsphere light field."""

from __future__ import annotations

from napari_vlfe._layers import META, raw_layer
from napari_vlfe._paths import sample_data_dir


def guv_lightfield():
    from napari_vlfe._reader import read_raw_lightfield

    return read_raw_lightfield(str(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"))


def microsphere_lightfield():
    """A raw frame of 10-20 um spheres through the paper's 60x camera, with its ground truth volume."""
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.sampling import OpticalSetup
    from napari_vlfe.core.simulation.samples import microsphere_sample

    sample = microsphere_sample()
    setup = paper_60x_setup(camera_px=sample.raw.shape)
    setup = OpticalSetup(setup.imaging, setup.illumination, "synthetic microspheres (ground truth attached)")
    raw = raw_layer(sample.raw, setup, "microspheres raw light field", white=sample.white, dark=sample.dark)
    truth = (sample.truth.data, {"name": "microspheres ground truth", "visible": False, **sample.truth.grid.napari_kwargs(),
                                 "metadata": {META: {"grid": sample.truth.grid, "kind": "ground truth",
                                                       "source": "microspheres raw light field"}}}, "image")
    return [raw, truth]
