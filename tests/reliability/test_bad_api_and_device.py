"""Public API and device parameters: wrong shapes, dtypes, ranges and non-finite numbers are clear
errors naming the parameter; device parameters are refused before any USB traffic."""

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid, sphere_coverage
from napari_vlfe.core.illumination.metrics import mask_metrics
from napari_vlfe.core.illumination.raycast import raycast_masks
from napari_vlfe.core.illumination.solvers import projected_fista, sart
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.metrics import contrast_ratio
from napari_vlfe.core.optics.mla2 import Mla2Geometry, mask_to_frame
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.device import DLPC900Driver, VirtualBackend, VirtualDLPC900
from napari_vlfe.device.frames import mask_to_dmd_frames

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
