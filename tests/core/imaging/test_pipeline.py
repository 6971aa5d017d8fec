import numpy as np
import pytest

from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
from napari_vlfe.core.metrics import fwhm, scaled_relative_error
from napari_vlfe.core.simulation.samples import microsphere_sample


def test_guv_end_to_end(guv_dir):
    sample = open_raw_lightfield(guv_dir / "Lightfield_GUVExperim1.tif")
    result = reconstruct(sample.raw, sample.setup.imaging, white=sample.white, dark=sample.dark)
    assert result.zstack.data.shape == result.focal_stack.data.shape
    assert np.isfinite(result.zstack.data).all() and result.zstack.data.min() >= 0
    assert set(result.timings_s) == {"calibrate", "decode", "refocus", "deconvolve"}


def test_deconvolution_brings_microspheres_closer_to_the_truth():
    sample = microsphere_sample(n_lenslets=(16, 16), n_spheres=3)
    result = reconstruct(sample.raw, sample.side, white=sample.white, dark=sample.dark)
    assert result.lenslet_grid.pitch_px == pytest.approx(sample.lenslet_grid.pitch_px, abs=0.01)
    before = scaled_relative_error(result.focal_stack.data, sample.truth.data)
    after = scaled_relative_error(result.zstack.data, sample.truth.data)
    assert after < 0.8 * before


def test_needs_white_or_grid(guv_frames, guv_dir):
    from napari_vlfe.core.optics.setup_io import load_setup

    with pytest.raises(ValueError, match="white"):
        reconstruct(guv_frames["raw"], load_setup(guv_dir / "setup.json").imaging)


def test_fwhm_of_a_gaussian():
    x = np.arange(-50, 51) * 0.1
    sigma = 1.3
    assert fwhm(np.exp(-x**2 / (2 * sigma**2)), 0.1) == pytest.approx(2.3548 * sigma, rel=0.01)


def test_scaled_error_ignores_scale_only():
    t = np.random.default_rng(0).random(100)
    assert scaled_relative_error(7 * t, t) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="all zero"):
        scaled_relative_error(t, np.zeros(100))


def test_corrupt_session_and_volume_files(tmp_path):
    from napari_vlfe.core.io.session import load_session
    from napari_vlfe.core.io.volume_io import read_ome_tiff

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_session(tmp_path / "s")
    (tmp_path / "s" / "session.json").write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="napari-vlfe/session"):
        load_session(tmp_path / "s")
    with pytest.raises(FileNotFoundError):
        load_session(tmp_path / "nothing")
    (tmp_path / "v.ome.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(ValueError, match=r"cannot read OME-TIFF|expected a \(Z, Y, X\) volume"):
        read_ome_tiff(tmp_path / "v.ome.tif")
    import tifffile

    tifffile.imwrite(tmp_path / "plain.tif", np.zeros((2, 3, 4), np.float32), photometric="minisblack")
    with pytest.raises(ValueError, match="OME"):
        read_ome_tiff(tmp_path / "plain.tif")
