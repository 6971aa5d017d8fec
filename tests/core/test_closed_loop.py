"""The closed loop and the calibration T, run through a real UniMMCore holding the virtual DLPC900
(over pyusb) and the simulated light-field camera.

The outside reference is the simulated microscope's truth, which the loop never sees: where its
objects are (they drift), how its illumination path is misaligned, and the light each of its
voxels gets from the pattern the DMD's mirrors show (its own simulation on its own finer grid).
"""

import math

import numpy as np
import pytest

from napari_vlfe.core.closed_loop import COMPUTE_STAGES, LoopSetup, calibrate_through_devices, run_closed_loop
from napari_vlfe.core.illumination.structured_light import Misalignment, fit_misalignment

pytestmark = pytest.mark.xdist_group("loop")


def _world_classes(world, grid, labels, frame):
    """E / N class of each of the world's objects at a frame: the loop label most of its voxels
    fall on (nearest voxel of the loop's grid)."""
    axes = []
    for a in range(3):
        index = np.rint((world.grid.axis_um(a) - grid.origin_um[a]) / grid.spacing_um[a]).astype(int)
        axes.append(np.clip(index, 0, grid.shape[a] - 1))
    on_loop_grid = labels[np.ix_(*axes)]
    objects = world.objects(frame)
    classes = {}
    for k in range(1, int(objects.max()) + 1):
        counts = np.bincount(on_loop_grid[objects == k], minlength=3)
        classes[k] = int(np.argmax(counts[1:]) + 1) if counts[1:].sum() else 0
    return objects, classes


def _true_excitation(world, pattern, frame, objects, classes, cls):
    where = np.isin(objects, [k for k, c in classes.items() if c == cls])
    lit = world.true_illumination(pattern / 255.0, frame)
    wide = world.true_illumination(np.ones(pattern.shape), frame)
    return float(lit[where].sum() / wide[where].sum())


def test_ten_iterations_measured_contrast_follows_the_prediction(loop_run, loop_world):
    core, slm, camera, result = loop_run
    assert len(result.records) == 10 and result.patterns.shape == (10, 1080, 1920)
    assert camera.sample_frames == 20  # a wide-field record and a re-recording per iteration
    for record in result.records:
        # stated tolerance: contrast within 30 %, E's excitation within 0.06 of wide-field
        assert record.measured_contrast == pytest.approx(record.predicted_contrast, rel=0.30), record
        assert abs(record.measured_e - record.predicted_e) < 0.06, record
        assert 0 < record.measured_n < record.measured_e < 1
        assert record.predicted_contrast > 10  # S1 on separate vesicles: E well above N
    # and the prediction against the truth of the microscope (its finer grid, its true misalignment)
    for k in (0, 4, 9):
        record = result.records[k]
        objects, classes = _world_classes(loop_world, result.grid, result.labels[k], 2 * k + 1)
        true_e = _true_excitation(loop_world, result.patterns[k], 2 * k + 1, objects, classes, 1)
        true_n = _true_excitation(loop_world, result.patterns[k], 2 * k + 1, objects, classes, 2)
        assert record.predicted_e == pytest.approx(true_e, abs=0.05)
        assert record.predicted_n == pytest.approx(true_n, abs=0.01)
        assert record.measured_contrast == pytest.approx(true_e / true_n, rel=0.6)


def test_targets_are_followed_as_the_sample_drifts(loop_run, loop_world):
    core, slm, camera, result = loop_run
    first = _world_classes(loop_world, result.grid, result.labels[0], 0)[1]
    assert set(first.values()) == {1, 2}
    drift = loop_world.drift_um_per_frame
    assert np.any(drift != 0)
    for k, record in enumerate(result.records):
        # iteration k's wide-field record is the sample's frame 2k: it moved 2k x the drift
        np.testing.assert_allclose(record.shift_um, 2 * k * drift, atol=0.4)
        assert _world_classes(loop_world, result.grid, result.labels[k], 2 * k)[1] == first
        assert record.targeted == result.info["excite"]
    assert np.linalg.norm(2 * 9 * drift) > 2 * result.grid.spacing_um[1]  # it moved more than two voxels


def test_records_carry_what_was_projected(loop_run):
    core, slm, camera, result = loop_run
    starts = [r.start_s for r in result.records]
    assert all(b > a for a, b in zip(starts, starts[1:]))
    for record, pattern in zip(result.records, result.patterns):
        assert record.mirrors_on == np.count_nonzero(pattern)
        assert set(record.timings_s) >= set(COMPUTE_STAGES) | {"project", "record", "rerecord", "predict"}
        assert all(math.isfinite(v) and v >= 0 for v in record.timings_s.values())
    # the last pattern is still on the mirrors: the virtual controller decoded it from the USB stream
    np.testing.assert_array_equal(slm.showing(), result.patterns[-1] / 255.0)


def test_calibration_through_the_devices(loop_calibration, loop_world):
    grid, white, measured = loop_calibration
    # 1 all-on + 2 x (6 + 6 + 5 + 5) Gray bits for 46 x 35 lenslets of 22 x 22 rays: the 45 patterns
    assert measured.n_patterns == 45
    fit = fit_misalignment(measured.calibration)
    truth = loop_world.misalignment  # what the camera's simulation used, not what the loop knows
    assert fit.shift_um == pytest.approx(truth.shift_um, abs=0.25)  # 0.15 of an imaging lenslet (1.67 um)
    assert fit.scale == pytest.approx(truth.scale, abs=0.01)
    assert abs(fit.rotation_deg) < 0.2
    assert measured.camera_bound_s == pytest.approx(45 * 10e-3)


@pytest.mark.slow
def test_calibration_recovers_rotation_and_the_true_mapping(guv_setup):
    """A rotated, blurred, noisy path (its own microscope; the mirror takes every part of the
    misalignment): the fit finds it, and each decoded imaging ray sees the illumination ray that
    carries most of its light in the true transport."""
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
    from napari_vlfe.core.simulation.microscope import drifting_vesicles
    from napari_vlfe.device.mm import CAMERA_LABEL, simulated_core

    truth = Misalignment(shift_um=(-2.0, 1.5), rotation_deg=0.6, scale=0.99, blur_lenslets=0.4, noise=0.01)
    world = drifting_vesicles(guv_setup.imaging, guv_setup.illumination, dmd_shape=(1080, 1920), misalignment=truth)
    core, slm, camera = simulated_core(world)
    white = world.white()
    grid = calibrate_lenslet_grid(white, guv_setup.imaging.lenslet_pitch_px)
    core.setProperty(CAMERA_LABEL, "sample", "mirror")
    measured = calibrate_through_devices(core, guv_setup.imaging, guv_setup.illumination, grid, white=white)
    fit = fit_misalignment(measured.calibration)
    assert fit.shift_um == pytest.approx(truth.shift_um, abs=0.3)
    assert fit.rotation_deg == pytest.approx(truth.rotation_deg, abs=0.2)
    assert fit.scale == pytest.approx(truth.scale, abs=0.01)
    true_transport = world.mirror_transport().tocsr()
    decoded = measured.calibration.decoded
    rows = np.flatnonzero(decoded >= 0)
    strongest, share = [], []
    for i, j in zip(rows, decoded[rows]):
        cols = true_transport.indices[true_transport.indptr[i]:true_transport.indptr[i + 1]]
        weights = true_transport.data[true_transport.indptr[i]:true_transport.indptr[i + 1]]
        strongest.append(cols[np.argmax(weights)])
        share.append(weights[cols == j].sum() / weights.max())
    assert rows.size > 0.15 * true_transport.shape[0]
    # blur spreads a ray over neighbours of nearly equal weight; the Gray bits then pick one of them
    assert np.mean(decoded[rows] == np.array(strongest)) > 0.65
    assert np.mean(np.array(share) >= 0.5) > 0.9
    core.unloadAllDevices()


def test_loop_runs_an_mda_sequence(loop_world, loop_calibration, guv_setup):
    """A useq-schema time plan: one iteration per time point, its interval and exposure honoured."""
    import useq

    from napari_vlfe.device.mm import simulated_core

    grid, white, calibration = loop_calibration
    core, slm, camera = simulated_core(loop_world)
    setup = LoopSetup(guv_setup.imaging, guv_setup.illumination, grid, calibration.calibration, white=white)
    sequence = useq.MDASequence(time_plan={"interval": 1.5, "loops": 3}, channels=[{"config": "excite", "exposure": 8}])
    result = run_closed_loop(core, setup, sequence)
    assert [r.index for r in result.records] == [0, 1, 2]
    assert all(r.exposure_ms == 8 for r in result.records)
    assert core.getExposure() == 8
    starts = np.array([r.start_s for r in result.records])
    # the plan's minimum start times count from the sequence's start (useq's min_start_time): time
    # point k begins no earlier than 1.5 k s and shows its pattern after that, however slow the
    # machine (a busy one delays an iteration; the next then waits less, never more)
    assert np.all(starts >= 1.5 * np.arange(3))
    # S2 (the default) keeps N darker than S1 does, in prediction and in measurement
    assert all(r.predicted_n < 0.01 and r.measured_n < 0.01 for r in result.records)
    core.unloadAllDevices()


def test_loop_checks_its_input(loop_world, loop_calibration, guv_setup):
    from napari_vlfe.device.mm import simulated_core

    grid, white, calibration = loop_calibration
    with pytest.raises(ValueError, match="strategy"):
        LoopSetup(guv_setup.imaging, guv_setup.illumination, grid, calibration.calibration, strategy="S9")
    with pytest.raises(ValueError, match="measure_n_iter"):
        LoopSetup(guv_setup.imaging, guv_setup.illumination, grid, calibration.calibration, measure_n_iter=-1)
    core, slm, camera = simulated_core(loop_world)
    setup = LoopSetup(guv_setup.imaging, guv_setup.illumination, grid, calibration.calibration, white=white)
    with pytest.raises(ValueError, match="objects has shape"):
        run_closed_loop(core, setup, 1, objects=np.zeros((3, 4, 5), int))
    with pytest.raises(ValueError, match="positive number of iterations"):
        run_closed_loop(core, setup, 0)
    core.unloadAllDevices()
