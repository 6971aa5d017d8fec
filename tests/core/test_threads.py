"""napari_vlfe.core.threads: one thread setting for numba, BLAS, FFTs and dask, and defaults that do not
oversubscribe a busy machine or a dask worker."""

from __future__ import annotations

import subprocess
import sys
import time

import numba
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from napari_vlfe.core.threads import (
    THREADS_ENV,
    available_cpus,
    busy_cpus,
    check_threads,
    current_threads,
    default_threads,
    one_thread_per_task,
    split_rows,
    thread_limits,
)


def _blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


def test_thread_limits_bound_numba_blas_and_dask_and_restore_them():
    import dask

    before_numba, before_blas = numba.get_num_threads(), _blas_threads()
    with thread_limits(1) as threads:
        assert threads == 1
        assert numba.get_num_threads() == 1
        assert _blas_threads() == {1}  # read from the libraries themselves (threadpoolctl)
        assert current_threads() == 1
        assert dask.config.get("num_workers") == 1
    assert numba.get_num_threads() == before_numba
    assert _blas_threads() == before_blas


def test_nested_limits_inherit_and_blas_can_be_set_apart():
    with thread_limits(2, blas=1):
        assert _blas_threads() == {1}
        assert current_threads() == 2
        with thread_limits():  # no number: the enclosing call's
            assert current_threads() == 2


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_bad_thread_counts_name_the_parameter(bad):
    with pytest.raises(ValueError, match="threads must be a positive whole number"):
        check_threads(bad)
    with pytest.raises(ValueError, match="threads must be a positive whole number"), thread_limits(bad):
        pass


def test_environment_variable_sets_the_default(monkeypatch):
    monkeypatch.setenv(THREADS_ENV, "3")
    assert default_threads() == 3
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ValueError, match=THREADS_ENV):
        default_threads()


def test_a_busy_neighbour_is_counted_and_left_its_core(monkeypatch):
    """A CPU-bound process beside us: the kernel counts it runnable, and the default leaves its core."""
    monkeypatch.delenv(THREADS_ENV, raising=False)
    neighbour = subprocess.Popen([sys.executable, "-c", "while True:\n    pass\n"])
    try:
        time.sleep(0.3)
        seen = max(busy_cpus() for _ in range(5))
        threads = min(default_threads() for _ in range(5))
    finally:
        neighbour.kill()
        neighbour.wait()
    assert seen >= 1
    if available_cpus() >= 2:
        assert threads <= available_cpus() - 1
    assert threads >= 1


def test_inside_a_dask_worker_the_default_is_one_thread(monkeypatch):
    distributed = pytest.importorskip("distributed")
    monkeypatch.delenv(THREADS_ENV, raising=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0",
                                  scheduler_kwargs={"dashboard": False}) as cluster, distributed.Client(cluster) as client:
        assert client.submit(default_threads, pure=False).result() == 1
    assert default_threads() >= 1  # and outside it, not forced to 1 by having been in one


def test_a_task_runs_with_one_thread_whatever_its_caller_set():
    @one_thread_per_task
    def task():
        return numba.get_num_threads(), current_threads()

    with thread_limits(2):
        assert task() == (1, 1)
        assert numba.get_num_threads() == min(2, numba.config.NUMBA_NUM_THREADS)


@pytest.mark.parametrize("threads", [1, 2, 5])
def test_split_rows_covers_every_row_once(threads):
    seen = np.zeros(23, np.int64)

    def part(a, b):
        seen[a:b] += 1

    split_rows(part, 23, threads)
    assert np.array_equal(seen, np.ones(23))


def test_the_wave_model_gives_the_same_light_field_on_any_number_of_threads():
    """Its per-frequency products split over threads: against a brute-force sum over the PSF."""
    from napari_vlfe.core import paper_60x_setup
    from napari_vlfe.core.imaging.wave_deconvolution import WaveLightFieldModel
    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
    from napari_vlfe.core.optics.rays import pupil_mask

    side = paper_60x_setup().imaging
    n = 9
    psf = wave_lightfield_psf(side, n, np.array([-4.0, 0.0, 4.0]), 1)
    observed = pupil_mask(n, n)
    model = WaveLightFieldModel(psf, (6, 7), observed, white_corrected=False)
    rng = np.random.default_rng(3)
    volume = rng.random(model.volume_shape).astype(np.float32)
    results = []
    for threads in (1, 2, 3):
        with thread_limits(threads):
            results.append((model.forward(volume), model.adjoint(np.ones((model.n_obs, 6, 7), np.float32))))
    for forward, adjoint in results[1:]:
        np.testing.assert_allclose(forward, results[0][0], rtol=1e-5, atol=1e-6 * float(np.abs(results[0][0]).max()))
        np.testing.assert_allclose(adjoint, results[0][1], rtol=1e-5, atol=1e-6 * float(np.abs(results[0][1]).max()))
    # brute force: the light field of one voxel is the PSF of its depth, placed at its lenslet
    k, m = psf.n_lenslets, model.margin
    one = np.zeros(model.volume_shape, np.float32)
    z, t, s = 1, m + 3, m + 3
    one[z, t, s] = 1.0
    with thread_limits(2):
        got = model.forward(one)
    kernel = psf.data[z, 0, 0].reshape(k, n, k, n)  # (lenslet dt, pixel v, lenslet ds, pixel u)
    expected = np.zeros((n, n, 6, 7), np.float32)
    for dt in range(k):
        for ds in range(k):
            tt, ss = 3 + dt - k // 2, 3 + ds - k // 2
            if 0 <= tt < 6 and 0 <= ss < 7:
                expected[:, :, tt, ss] = kernel[dt, :, ds, :]
    np.testing.assert_allclose(got, expected[observed], atol=1e-5 * float(expected.max()))


def test_this_processs_own_busy_threads_are_not_somebody_elses():
    """A thread of ours computing (numpy without the GIL) is runnable, and is not counted as another
    user's work: the default must not shrink because our own pools are still spinning."""
    import threading

    from napari_vlfe.core.threads import _own_running

    stop = threading.Event()

    def spin():
        a = np.ones((400, 400))
        while not stop.is_set():
            a = np.sqrt(a * 1.0001)  # releases the GIL

    worker = threading.Thread(target=spin, daemon=True)
    worker.start()
    try:
        time.sleep(0.1)
        counts = sorted(_own_running() for _ in range(9))
    finally:
        stop.set()
        worker.join()
    assert counts[4] >= 2  # the reader and the spinning thread, most of the time
