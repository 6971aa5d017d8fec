"""Public API and device parameters: wrong shapes, dtypes, ranges and non-finite numbers are clear
errors naming the parameter; device parameters are refused before any USB traffic."""

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid, sphere_coverage
from napari_vlfe.core.illumination.dose import dose_mask, scale_to_budgets
from napari_vlfe.core.illumination.feasibility import target_feasibility
from napari_vlfe.core.illumination.metrics import mask_metrics
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.solvers import projected_fista, sart
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.metrics import contrast_ratio
from napari_vlfe.core.optics.mla2 import Mla2Geometry, mask_to_frame, slm_image
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.device import DLPC900Driver, VirtualBackend, VirtualDLPC900
from napari_vlfe.device.frames import mask_to_dmd_frames, quantise, save_frames
from napari_vlfe.device.protocol import pack_patterns

SETUP = paper_60x_setup()
RAYS = RayBundle(SETUP.illumination, 6, 8, 8)
GRID = VolumeGrid((5, 8, 8), (2.0, 5.0, 5.0), (-4.0, -17.5, -17.5))


def _labels():
    labels = np.zeros(GRID.shape, np.uint8)
    labels[2, 3:5, 3:5] = 1
    labels[1, 3:5, 3:5] = 2
    return labels


API_CASES = [
    (lambda: raycast_masks(np.zeros((2, 2, 2), np.uint8), GRID, RAYS), ValueError, "labels have shape"),
    (lambda: raycast_masks(np.full(GRID.shape, 3, np.uint8), GRID, RAYS), ValueError, r"found \[3\]"),
    (lambda: raycast_masks(np.zeros(GRID.shape, np.float32), GRID, RAYS), ValueError, "dtype"),
    (lambda: raycast_masks(_labels(), GRID, RAYS, ("S9",)), ValueError, "strategy must be one of"),
    (lambda: transport_matrix(_labels(), GRID, RAYS, alpha=float("nan")), ValueError, "alpha must be a transmission"),
    (lambda: transport_matrix(_labels(), GRID, RAYS, alpha=1.5), ValueError, "alpha must be a transmission"),
    (lambda: transport_matrix(_labels(), GRID, RAYS, alpha_n=-0.1), ValueError, "alpha_n must be a transmission"),
    (lambda: sart(transport_matrix(_labels(), GRID, RAYS), relaxation=2.0), ValueError, "relaxation"),
    (lambda: sart(transport_matrix(_labels(), GRID, RAYS), n_iter=-1), ValueError, "n_iter"),
    (lambda: sart(transport_matrix(_labels(), GRID, RAYS), x0=np.full(RAYS.n_rays, np.nan)), ValueError, "x0 must be finite"),
    (lambda: projected_fista(transport_matrix(_labels(), GRID, RAYS), n_iter=1.5), ValueError, "n_iter"),
    (lambda: projected_fista(transport_matrix(_labels(), GRID, RAYS), target=np.zeros(3)), ValueError, "target must have one value"),
    (lambda: mask_metrics(transport_matrix(_labels(), GRID, RAYS), np.full(RAYS.shape, np.nan)), ValueError, "mask must be finite"),
    (lambda: mask_metrics(transport_matrix(_labels(), GRID, RAYS), np.zeros(5)), ValueError, "mask has 5 rays"),
    (lambda: contrast_ratio(float("nan"), 1.0), ValueError, "finite and >= 0"),
    (lambda: VolumeGrid((5, 8), (1, 1, 1)), ValueError, "grid.shape"),
    (lambda: VolumeGrid((5, 8, 8), (1, 0, 1)), ValueError, "grid.spacing_um"),
    (lambda: VolumeGrid((5, 8, 8), (1, 1, 1), (0, float("inf"), 0)), ValueError, "grid.origin_um"),
    (lambda: RayBundle(SETUP.illumination, 0, 8, 8), ValueError, "n_directions"),
    (lambda: RayBundle(SETUP.illumination, 6, 8.5, 8), ValueError, "n_t"),
    (lambda: sphere_coverage(GRID, (0, 0, float("nan")), 1.0), ValueError, "centre_um"),
    (lambda: mask_to_frame(np.zeros(RAYS.shape), Mla2Geometry.nominal(RAYS), threshold=float("nan")), ValueError, "threshold"),
    (lambda: mask_to_frame(np.zeros(RAYS.shape), Mla2Geometry.nominal(RAYS), threshold="0.5"), ValueError, "threshold"),
    (lambda: mask_to_frame(np.zeros((2, 2)), Mla2Geometry.nominal(RAYS)), ValueError, "mask has shape"),
    (lambda: mask_to_dmd_frames(np.full(RAYS.shape, 0.5), RAYS, exposure_us=0), ValueError, "exposure_us"),
    (lambda: mask_to_dmd_frames(np.full(RAYS.shape, 0.5), RAYS, exposure_us=10_000, bit_depth=9), ValueError, "bit_depth"),
    (lambda: Mla2Geometry(RAYS, (768, 1024), float("nan")), ValueError, "pitch_px"),
    # values the mirrors cannot show, refused before any cast or threshold (issue 34, item 5)
    (lambda: mask_to_frame(np.full(RAYS.shape, 3.0), Mla2Geometry.nominal(RAYS)), ValueError, r"in \[0, 1\]"),
    (lambda: mask_to_frame(np.full(RAYS.shape, -0.2), Mla2Geometry.nominal(RAYS)), ValueError, r"in \[0, 1\]"),
    (lambda: pack_patterns(np.full((1, 4, 4), np.nan)), ValueError, "patterns must be binary"),
    (lambda: pack_patterns(np.full((1, 4, 4), 0.3)), ValueError, "patterns must be binary"),
    (lambda: pack_patterns(np.full((1, 4, 4), 7.5)), ValueError, "patterns must be binary"),
    (lambda: pack_patterns(np.full((1, 4, 4), -1)), ValueError, "patterns must be binary"),
    (lambda: slm_image(np.full((4, 4), np.nan)), ValueError, "NaN or inf"),
    (lambda: slm_image(np.full((4, 4), 300, np.uint16)), ValueError, "0-255"),
    (lambda: slm_image(np.full((4, 4), -3)), ValueError, "0-255"),
    (lambda: slm_image(np.full((4, 4), 0.5)), ValueError, "whole grey levels"),
    (lambda: slm_image(np.zeros((4, 4)), shape=(8, 8)), ValueError, r"\(8, 8\)"),
    (lambda: slm_image(np.zeros((4, 4), complex)), ValueError, "numbers"),
    (lambda: scale_to_budgets(transport_matrix(_labels(), GRID, RAYS), np.full(RAYS.shape, np.nan), 0.1), ValueError,
     "mask must be finite"),
    (lambda: target_feasibility(transport_matrix(_labels(), GRID, RAYS), s2_mask=np.full(RAYS.shape, np.nan)),
     ValueError, "s2_mask must be finite"),
    (lambda: target_feasibility(transport_matrix(_labels(), GRID, RAYS), s2_mask=np.zeros(7)), ValueError,
     "s2_mask has 7 rays"),
    (lambda: quantise(np.full(4, np.nan), 63), ValueError, "finite values in \\[0, 1\\]"),
    (lambda: quantise(np.full(4, 1.5), 63), ValueError, "finite values in \\[0, 1\\]"),
    (lambda: save_frames(np.full((1, 4, 4), np.nan), "unused"), ValueError, "frames must be binary"),
    (lambda: save_frames(np.zeros((4, 4)), "unused"), ValueError, r"\(N, H, W\)"),
    (lambda: dose_mask(transport_matrix(_labels(), GRID, RAYS), max_iter=float("inf")), ValueError, "max_iter"),
    (lambda: dose_mask(transport_matrix(_labels(), GRID, RAYS), time_limit_s=-1), ValueError, "time_limit_s"),
    (lambda: dose_mask(transport_matrix(_labels(), GRID, RAYS), time_limit_s=float("nan")), ValueError, "time_limit_s"),
]


@pytest.mark.parametrize("call, error, match", API_CASES, ids=[f"api-{k}" for k in range(len(API_CASES))])
def test_bad_api_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


@pytest.fixture
def driver():
    drv = DLPC900Driver(backend=VirtualBackend(VirtualDLPC900()), timeout_ms=10).connect()
    yield drv
    drv.close()


FRAMES = np.zeros((1, 1080, 1920), bool)
DEVICE_CASES = [
    (dict(frames=FRAMES, exposure_us=1 << 24), ValueError, "exposure_us of pattern 0"),
    (dict(frames=FRAMES, exposure_us=104), ValueError, "exposure_us of pattern 0"),
    (dict(frames=FRAMES, exposure_us=-5), ValueError, "exposure_us must be >= 0"),
    (dict(frames=FRAMES, exposure_us="500"), TypeError, "whole number of microseconds"),
    (dict(frames=FRAMES, exposure_us=np.float64(500.0)), TypeError, "whole number of microseconds"),
    (dict(frames=FRAMES, exposure_us=500, dark_time_us=1.5), TypeError, "dark_time_us"),
    (dict(frames=np.zeros((2, 1080, 1920), bool), exposure_us=[500]), ValueError, "one per pattern"),
    (dict(frames=np.zeros((1, 1080)), exposure_us=500), ValueError, r"\(N, 1080, 1920\)"),
    (dict(frames=np.zeros((0, 1080, 1920)), exposure_us=500), ValueError, "between 1 and 400"),
    (dict(frames=FRAMES, exposure_us=500, repeats=-2), ValueError, "repeats"),
    # float frames are not binary: NaN would upload as "on", 0.3 / 7.5 as "on" without a word
    (dict(frames=np.full((1, 1080, 1920), np.nan), exposure_us=500), ValueError, "patterns must be binary"),
    (dict(frames=np.full((1, 1080, 1920), 0.3), exposure_us=500), ValueError, "patterns must be binary"),
]


@pytest.mark.parametrize("kwargs, error, match", DEVICE_CASES, ids=[f"device-{k}" for k in range(len(DEVICE_CASES))])
def test_bad_device_parameters_send_nothing(driver, kwargs, error, match):
    sent = driver.reports_sent
    frames = kwargs.pop("frames")
    with pytest.raises(error, match=match):
        driver.upload_sequence(frames, **kwargs)
    assert driver.reports_sent == sent


@pytest.mark.parametrize("delay", [0, 104, 70_000, -1])
def test_bad_trigger_delays_send_nothing(driver, delay):
    sent = driver.reports_sent
    with pytest.raises(ValueError, match="delay_us"):
        driver.set_trigger_in(delay_us=delay)
    assert driver.reports_sent == sent


def test_binary_frames_as_numbers_pack_as_the_same_bits():
    """0/1 and 0/255 numbers are binary patterns, packed exactly as their bool twin (DLPU018 bit order)."""
    rng = np.random.default_rng(4)
    frames = rng.random((5, 6, 7)) > 0.5
    reference = pack_patterns(frames)
    assert np.array_equal(pack_patterns(frames.astype(np.float32)), reference)
    assert np.array_equal(pack_patterns(frames.astype(np.uint8) * 255), reference)


def test_slm_images_are_checked_before_pymmcore_plus_casts_them():
    """UniMMCore's setSLMImage casts to the SLM's uint8 (NaN -> 0, uint16 300 -> 44): what the
    device receives is no longer checkable, so the closed loop checks first with slm_image."""
    pytest.importorskip("pymmcore_plus")
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_vlfe.core.closed_loop import _show
    from napari_vlfe.device.mm import load_dlpc900

    core = UniMMCore()
    device = VirtualDLPC900()
    load_dlpc900(core, backend=VirtualBackend(device), label="DMD")
    shape = (core.getSLMHeight("DMD"), core.getSLMWidth("DMD"))
    # the cast the check exists for, on the real core: 300 arrives as 44
    core.setSLMImage("DMD", np.full(shape, 300, np.uint16))
    assert int(core.getSLMImage("DMD")[0, 0]) == 300 % 256
    for bad in (np.full(shape, np.nan), np.full(shape, 300, np.uint16), np.full(shape, 0.5)):
        with pytest.raises(ValueError):
            _show(core, bad)
    _show(core, np.full(shape, 200, np.uint16))
    assert int(core.getSLMImage("DMD")[0, 0]) == 200 and device.running
    _show(core, np.ones(shape, bool))
    assert int(core.getSLMImage("DMD").min()) == 255
