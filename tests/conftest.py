import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_numba_thread():
    """Numba's parallel threads collapse on a loaded 2-core machine; tests run on one."""
    import numba

    numba.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def guv_dir():
    from napari_vlfe import sample_data_dir

    return sample_data_dir() / "guv"


@pytest.fixture
def paper_40x_side():
    """The paper's Fig. 4 illumination side: 40x/0.95 NA dry, m = 125 um, 470 nm, p = 13.7 um DMD."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    def make(pitch_um=125.0):
        return OpticalSide(
            objective=Objective(40, 0.95, 1.0),
            microlens_array=MicrolensArray(pitch_um, pitch_um * 40 / (2 * 0.95)),
            device=PixelDevice(13.7, 1024, 768, "dmd"),
            wavelength_nm=470,
            name="illumination",
        )

    return make


@pytest.fixture(scope="session")
def small_side():
    """A small imaging side for synthetic tests: 40x/0.95 dry, 125 um lenslets, 7.4 um pixels."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    return OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(7.4, 2048, 2048), 470)


@pytest.fixture(scope="session")
def guv_frames(guv_dir):
    from napari_vlfe.core.imaging.raw_io import read_raw_image

    return {
        "raw": read_raw_image(guv_dir / "Lightfield_GUVExperim1.tif"),
        "white": read_raw_image(guv_dir / "Radiometry_GUVExperim1.tif"),
        "dark": read_raw_image(guv_dir / "DarkFrame_GUVExperim1.tif"),
    }


@pytest.fixture(scope="session")
def guv_lightfield(guv_dir, guv_frames):
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
    from napari_vlfe.core.imaging.lightfield import decode_lightfield
    from napari_vlfe.core.imaging.raw_io import correct_raw
    from napari_vlfe.core.optics.setup_io import load_setup

    side = load_setup(guv_dir / "setup.json").imaging
    grid = calibrate_lenslet_grid(guv_frames["white"], side.lenslet_pitch_px, dark=guv_frames["dark"])
    corrected = correct_raw(guv_frames["raw"], guv_frames["dark"], guv_frames["white"])
    return decode_lightfield(corrected, grid, side)
