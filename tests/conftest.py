import os

import pytest

# Numba's parallel threads collapse on a loaded 2-core machine; tests run one thread.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def guv_dir():
    from napari_vlfe import sample_data_dir

    return sample_data_dir() / "guv"


@pytest.fixture
def paper_40x_side():
    """The paper's Fig. 4 illumination side: 40x/0.95 NA dry, m = 125 um, 470 nm, p = 13.7 um DMD."""
    from napari_vlfe.core.optics import MicrolensArray, Objective, OpticalSide, PixelDevice

    def make(pitch_um=125.0):
        return OpticalSide(
            objective=Objective(40, 0.95, 1.0),
            microlens_array=MicrolensArray(pitch_um, pitch_um * 40 / (2 * 0.95)),
            device=PixelDevice(13.7, 1024, 768, "dmd"),
            wavelength_nm=470,
            name="illumination",
        )

    return make
