import numpy as np
import pytest

from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
from napari_vlfe.core.metrics import fwhm, ring_centre_radius, scaled_relative_error
from napari_vlfe.core.simulation.samples import microsphere_sample

# The GUV ring's radius in napari-LF 0.1.7's own wave-optics reconstruction of this frame
# (../shared/data/napari-lf-guv/reference/napari_lf_rl15_z10.tif, 0.417 um voxels), measured with
# core.metrics.ring_centre_radius on its maximum projection: an outside reference for the lateral scale in um.
NAPARI_LF_RING_RADIUS_UM = 12.71


def test_guv_end_to_end(guv_dir):
    sample = open_raw_lightfield(guv_dir / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark)
    assert set(result.timings_s) == {"calibrate", "decode", "refocus", "deconvolve"}
    # whole lenslets: the 436 px frame over the nominal pitch m/p = 100 / 6.5 px (metadata.txt)
    expected = int(sample.raw.shape[1] // (100 / 6.5))
    assert (result.lenslet_grid.n_s, result.lenslet_grid.n_t) == (expected, expected) == (28, 28)
    zstack = np.asarray(result.zstack.data)
    assert np.isfinite(zstack).all() and zstack.min() >= 0
    spacing = result.zstack.grid.spacing_um[1]
    assert spacing == pytest.approx(100 / 60)  # one lenslet, m / M, in um
    centre, radius = ring_centre_radius(zstack.max(axis=0), spacing)
    assert abs(radius - NAPARI_LF_RING_RADIUS_UM) <= 0.5 * spacing + 0.3
    # the membrane is sharpest near focus, not in the outermost planes: ring over interior per plane
    yy, xx = np.indices(zstack.shape[1:])
    r = np.hypot(yy - centre[0], xx - centre[1]) * spacing
    contrast = [plane[np.abs(r - radius) <= spacing].mean() / plane[r <= radius / 2].mean() for plane in zstack]
    sharpest = int(np.argmax(contrast))
    assert 0 < sharpest < len(contrast) - 1
    assert abs(result.zstack.grid.z_um[sharpest]) <= side.depth_of_field_um()
    assert max(contrast) > 1.5 * min(contrast[0], contrast[-1])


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


NAPARI_LF_REFERENCE_VOXEL_UM = 100 / 60 / 4  # supersample 4 of d = m / M


@pytest.fixture(scope="module")
def napari_lf_reference():
    from pathlib import Path

    import tifffile

    folder = Path(__file__).resolve().parents[2] / "data" / "napari-lf-guv-reference"
    return tifffile.imread(folder / "napari_lf_rl15_z10.tif")


@pytest.fixture(scope="module")
def guv_wave(guv_dir):
    sample = open_raw_lightfield(guv_dir / "Lightfield_GUVExperim1.tif")
    # napari-LF's planes for its reference: 10 slices 1 um apart centred on the native plane
    return reconstruct(sample.raw, sample.setup.imaging, white=sample.white, dark=sample.dark,
                       depths_um=np.arange(-4.5, 5.0), mode="wave")


def test_guv_wave_mode_is_as_sharp_as_napari_lf(guv_wave, napari_lf_reference):
    """Wave mode on the GUV frame beside napari-LF 0.1.7's own wave-optics reconstruction, every
    figure measured the same way on both volumes (core.metrics)."""
    from napari_vlfe.core.metrics import (
        axial_spot_length,
        lattice_artefact,
        projection_correlation,
        thinnest_membrane_fwhm,
    )

    volume, grid = np.asarray(guv_wave.zstack.data), guv_wave.zstack.grid
    assert guv_wave.mode == "wave" and guv_wave.focal_stack is None
    assert volume.shape == (10, 84, 84) and np.isfinite(volume).all() and volume.min() >= 0
    dx = grid.spacing_um[1]
    assert dx == pytest.approx(100 / 60 / 3)
    _, radius = ring_centre_radius(volume.max(axis=0), dx)
    assert abs(radius - NAPARI_LF_RING_RADIUS_UM) <= 0.5 * dx + 0.3
    thinnest = thinnest_membrane_fwhm(volume, grid.spacing_um)
    assert thinnest <= 1.3  # issue 13's target (napari-LF 1.23 by its measure)
    assert axial_spot_length(volume, grid.spacing_um) <= 2.0
    ref = napari_lf_reference
    ref_dx = NAPARI_LF_REFERENCE_VOXEL_UM
    ref_thinnest = thinnest_membrane_fwhm(ref, (1.0, ref_dx, ref_dx))
    assert thinnest <= 1.1 * ref_thinnest
    assert axial_spot_length(volume, grid.spacing_um) <= 1.1 * axial_spot_length(ref, (1.0, ref_dx, ref_dx))
    # the planes next to the native plane keep napari-LF's peak profile: each plane's peak as a share
    # of the stack's within 25 % of napari-LF's (per-iteration anti-aliasing, the old default, left
    # them at a fifth of it)
    share = volume.reshape(10, -1).max(axis=1) / volume.max()
    ref_share = ref.reshape(10, -1).max(axis=1) / ref.max()
    for plane in (4, 5):  # z = -0.5 and +0.5 um
        assert share[plane] == pytest.approx(ref_share[plane], rel=0.25), (share, ref_share)
    # without anti-aliasing the lenslet lattice shows a little more than in napari-LF's volume
    # (docs/imaging_modes.md): at its worst plane within 1.3x of napari-LF's worst
    assert max(lattice_artefact(p, 3) for p in volume) <= 1.3 * max(lattice_artefact(p, 4) for p in ref)
    assert projection_correlation(volume, dx, ref, ref_dx) > 0.95


def test_guv_wave_mode_has_no_bright_frame(guv_wave):
    """The volume's faces are not brighter than its interior (issue 13, item 4): mean of the outer
    lenslet ring of voxels against the interior's background (median)."""
    projection = np.asarray(guv_wave.zstack.data).sum(axis=0)
    s = 3
    border = np.concatenate([projection[:s].ravel(), projection[-s:].ravel(), projection[:, :s].ravel(),
                             projection[:, -s:].ravel()])
    assert np.median(border) <= 1.5 * np.median(projection[s:-s, s:-s])


def test_wave_mode_is_sharper_than_fast_mode(guv_dir, guv_wave):
    from napari_vlfe.core.metrics import thinnest_membrane_fwhm

    sample = open_raw_lightfield(guv_dir / "Lightfield_GUVExperim1.tif")
    fast = reconstruct(sample.raw, sample.setup.imaging, lenslet_grid=guv_wave.lenslet_grid, white=sample.white,
                       dark=sample.dark, depths_um=np.arange(-4.5, 5.0), supersample=3, mode="fast")
    widths = {name: thinnest_membrane_fwhm(result.zstack.data, result.zstack.grid.spacing_um)
              for name, result in (("fast", fast), ("wave", guv_wave))}
    assert widths["wave"] < 0.7 * widths["fast"]
    with pytest.raises(ValueError, match="mode"):
        reconstruct(sample.raw, sample.setup.imaging, white=sample.white, mode="sharp")


def test_wave_mode_past_its_memory_budget_runs_in_tiles_with_the_same_result(guv_dir, monkeypatch):
    """A frame whose whole model would exceed the budget is deconvolved in tiles with halos: the
    z-stack equals the whole-frame one within float32 rounding (here the budget is shrunk to force it)."""
    import napari_vlfe.core.imaging.wave_deconvolution as wave

    sample = open_raw_lightfield(guv_dir / "Lightfield_GUVExperim1.tif")
    options = dict(white=sample.white, dark=sample.dark, depths_um=[-2.0, 0.0, 2.0], supersample=2, n_iter=4,
                   mode="wave")
    whole = reconstruct(sample.raw, sample.setup.imaging, **options)
    psf, observed = whole.psf, whole.observed
    full_bytes = wave.wave_model_bytes(psf, (28, 28), int(observed.sum()))
    small = wave.wave_model_bytes(psf, (16, 16), int(observed.sum())) + 1
    assert wave.wave_tile_lenslets(psf, (28, 28), int(observed.sum()), small) == 16 and small < full_bytes
    monkeypatch.setattr(wave, "WAVE_MODEL_BUDGET_BYTES", small)
    monkeypatch.setattr(wave.wave_tile_lenslets, "__defaults__", (small,))
    tiled = reconstruct(sample.raw, sample.setup.imaging, **options)
    assert tiled.zstack.grid == whole.zstack.grid
    np.testing.assert_allclose(tiled.zstack.data, whole.zstack.data, rtol=0, atol=1e-5 * whole.zstack.data.max())
