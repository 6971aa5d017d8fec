import hashlib
import pickle

import numpy as np
import pytest
import tifffile

from napari_vlfe.core.imaging.raw_io import correct_raw, read_lfc, read_raw_image


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_tiff_round_trip_keeps_dtype(tmp_path, dtype):
    image = (np.arange(64 * 48).reshape(48, 64) % 200).astype(dtype)
    tifffile.imwrite(tmp_path / "f.tif", image)
    out = read_raw_image(tmp_path / "f.tif")
    assert out.dtype == dtype and np.array_equal(out, image)


def test_png_uint8_and_uint16(tmp_path):
    import imageio.v3 as iio

    for dtype in (np.uint8, np.uint16):
        image = (np.arange(40 * 30).reshape(30, 40) % 250).astype(dtype)
        iio.imwrite(tmp_path / "f.png", image)
        assert np.array_equal(read_raw_image(tmp_path / "f.png"), image)


def test_reading_guv_does_not_modify_the_file(guv_dir):
    path = guv_dir / "Lightfield_GUVExperim1.tif"
    before = _digest(path)
    image = read_raw_image(path)
    assert image.shape == (436, 436) and image.dtype == np.uint16
    assert _digest(path) == before


def test_dark_subtraction_clips_instead_of_wrapping():
    raw = np.array([[5, 100]], dtype=np.uint16)
    dark = np.array([[10, 10]], dtype=np.uint16)
    out = correct_raw(raw, dark)
    assert out.tolist() == [[0.0, 90.0]]
    assert raw.tolist() == [[5, 100]] and dark.tolist() == [[10, 10]]  # inputs untouched


def test_white_normalisation_flattens_a_flat_scene():
    rng = np.random.default_rng(0)
    white = rng.uniform(1000, 3000, (50, 50))
    white[::10] = 0  # gaps between lenslets
    raw = 0.5 * white
    out = correct_raw(raw, white=white)
    lit = white > 0
    assert np.allclose(out[lit], out[lit].mean(), rtol=1e-5)
    assert np.all(out[~lit] == 0) and np.isfinite(out).all()


def test_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="NaN or inf"):
        correct_raw(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="dark frame has shape"):
        correct_raw(np.ones((4, 4)), dark=np.ones((3, 3)))
    with pytest.raises(ValueError, match="white frame has shape"):
        correct_raw(np.ones((4, 4)), white=np.ones((3, 3)))
    with pytest.raises(ValueError, match="dark everywhere"):
        correct_raw(np.ones((4, 4)), white=np.zeros((4, 4)))


def test_truncated_and_unknown_files(tmp_path, guv_dir):
    data = (guv_dir / "Lightfield_GUVExperim1.tif").read_bytes()
    (tmp_path / "cut.tif").write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="truncated or corrupt") as caught:
        read_raw_image(tmp_path / "cut.tif")
    # the reader's own error stays attached as the cause: the one line names the file, the
    # traceback still shows what tifffile found
    assert "failed to read" in str(caught.value.__cause__)
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match="truncated or corrupt") as caught:
        read_raw_image(tmp_path / "junk.png")
    assert caught.value.__cause__ is not None
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(ValueError, match="unknown raw image type"):
        read_raw_image(tmp_path / "x.bmp")
    with pytest.raises(FileNotFoundError):
        read_raw_image(tmp_path / "missing.tif")
    tifffile.imwrite(tmp_path / "stack.tif", np.zeros((3, 8, 8), np.uint16), photometric="minisblack")
    with pytest.raises(ValueError, match="2D sensor frame"):
        read_raw_image(tmp_path / "stack.tif")


def test_lfc_reads_geometry_without_unpickling(guv_dir, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a reader must never unpickle")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    lfc = read_lfc(guv_dir / "Calibration_GUVExperim1-10.lfc")
    assert (lfc.n_s, lfc.n_t, lfc.n_u, lfc.n_v) == (28, 27, 16, 16)
    assert lfc.pitch_x_px == pytest.approx(15.40, abs=0.01)
    assert lfc.rotation_deg == pytest.approx(-0.116, abs=0.005)
    assert lfc.setup.imaging.objective.numerical_aperture == 1.2
    assert lfc.setup.imaging.device.width_px == 436
    assert lfc.num_z_slices == 10


def test_lfc_corrupt_or_incomplete(tmp_path):
    import h5py

    (tmp_path / "bad.lfc").write_bytes(b"\x89HDF garbage")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        read_lfc(tmp_path / "bad.lfc")
    with h5py.File(tmp_path / "partial.lfc", "w") as h5:
        h5.create_group("geometry").attrs["ns"] = 3
    with pytest.raises(ValueError, match="/optics: missing group"):
        read_lfc(tmp_path / "partial.lfc")


@pytest.mark.parametrize("layout", [{}, {"compression": "zlib", "rowsperstrip": 16}, {"tile": (32, 32)}])
def test_lazy_frames_read_by_rows_equal_the_file(tmp_path, layout):
    """Uncompressed (memory-mapped), compressed strips and tiles (tifffile's zarr view): any band
    of rows equals what tifffile reads of the whole file, and the file is left as it was."""
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image

    image = (np.arange(300 * 200).reshape(300, 200) * 7 % 4093).astype(np.uint16)
    path = tmp_path / "frame.tif"
    tifffile.imwrite(path, image, **layout)
    before = _digest(path)
    frame = lazy_raw_image(path, rows_per_chunk=50)
    assert frame.shape == (300, 200) and frame.dtype == np.uint16 and frame.chunks[0] == (50,) * 6
    reference = tifffile.imread(path)
    for first, stop in ((0, 300), (37, 151), (299, 300), (120, 121)):
        assert np.array_equal(frame[first:stop].compute(), reference[first:stop])
    assert _digest(path) == before


def test_lazy_guv_frame_equals_the_eager_reader(guv_dir):
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image

    path = guv_dir / "Lightfield_GUVExperim1.tif"
    assert np.array_equal(lazy_raw_image(path, rows_per_chunk=64).compute(), read_raw_image(path))


def test_lazy_frames_refuse_what_is_not_one_frame(tmp_path):
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image

    tifffile.imwrite(tmp_path / "stack.tif", np.zeros((3, 20, 20), np.uint16))
    with pytest.raises(ValueError, match="one page"):
        lazy_raw_image(tmp_path / "stack.tif")
    with pytest.raises(FileNotFoundError):
        lazy_raw_image(tmp_path / "missing.tif")
    tifffile.imwrite(tmp_path / "frame.tif", np.zeros((20, 20), np.uint16))
    with pytest.raises(ValueError, match="rows_per_chunk"):
        lazy_raw_image(tmp_path / "frame.tif", rows_per_chunk=0)
    (tmp_path / "broken.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(ValueError, match="cannot read"):
        lazy_raw_image(tmp_path / "broken.tif")
