"""npe2 sample data: the real GUV light field (MBL / napari-LF) and a synthetic microsphere light field."""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from napari_vlfe._layers import META, raw_layer
from napari_vlfe._paths import sample_data_dir


def guv_lightfield():
    from napari_vlfe._reader import read_raw_lightfield

    return read_raw_lightfield(str(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"))


@functools.lru_cache(maxsize=1)
def _microsphere_frames():
    """The synthetic sample, made once per process (0.2-0.5 s): napari's sample menu calls its
    provider on the GUI thread, so the workspace's warm-up worker makes it ahead of that call."""
    from napari_vlfe.core.simulation.samples import microsphere_sample

    sample = microsphere_sample()
    # the frames and the truth alone (the sample's 4D light field is not shown), read-only: shared
    # by every call, each of which hands out copies
    kept = _Frames(sample.raw, sample.white, sample.dark, sample.truth.data, sample.truth.grid)
    for array in kept[:4]:
        array.flags.writeable = False
    return kept


class _Frames(NamedTuple):
    raw: np.ndarray
    white: np.ndarray
    dark: np.ndarray
    truth: np.ndarray
    grid: object


#: the frame's layer name, which its ground truth (a sample of its own) names as its source
MICROSPHERES_RAW_NAME = "microspheres raw light field"


def microsphere_lightfield():
    """A raw frame of 10-20 um spheres through the paper's 60x camera (its ground truth volume is a
    sample of its own: napari's ``open_sample`` adds a provider's layers with no turn of the event
    loop between them, and the hidden 3D truth beside the frame made opening the frame 1.5x napari's
    cost of one layer)."""
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.sampling import OpticalSetup

    sample = _microsphere_frames()
    setup = paper_60x_setup(camera_px=sample.raw.shape)
    setup = OpticalSetup(setup.imaging, setup.illumination,
                         "synthetic microspheres (ground truth: Open Sample > Synthetic microsphere ground truth volume)")
    return [raw_layer(sample.raw.copy(), setup, MICROSPHERES_RAW_NAME, white=sample.white.copy(),
                      dark=sample.dark.copy())]


def microsphere_ground_truth():
    """The volume the synthetic microsphere frame was made from (the same spheres, made once per
    process), in the sample's world and units: what a reconstruction of that frame is held against."""
    sample = _microsphere_frames()
    return [(sample.truth.copy(), {"name": "microspheres ground truth", **sample.grid.napari_kwargs(),
                                   "metadata": {META: {"grid": sample.grid, "kind": "ground truth",
                                                       "source": MICROSPHERES_RAW_NAME}}}, "image")]
