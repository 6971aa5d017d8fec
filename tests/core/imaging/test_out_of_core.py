"""Out of core: the tiled wave deconvolution equals the whole frame on a cluster whose workers may
hold only a quarter of the whole frame's working set above their resident set at rest."""

import contextlib
import os

import numpy as np
import pytest

from napari_vlfe.core.cluster import process_memory_mib, reset_peak_memory, worker_memory_mib, worker_spilled_mib
from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.imaging.wave_deconvolution import (
    WaveLightFieldModel,
    wave_richardson_lucy,
    wave_richardson_lucy_dask,
)
from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
from napari_vlfe.core.optics.rays import pupil_mask
from napari_vlfe.core.optics.setup_io import load_setup


def _warm_up(psf):
    """Load the code paths a tile runs (imports, FFT plans), then report the resident set at rest."""
    n = psf.n_pixels
    model = WaveLightFieldModel(psf, (2 * (psf.n_lenslets // 2),) * 2, pupil_mask(n, n))
    model.adjoint(model.forward(np.ones(model.volume_shape, np.float32)))
    del model
    import gc

    gc.collect()
    return process_memory_mib()[0]


def _in_memory(lightfield, psf, n_iter):
    """The whole frame in one process: (result, its working set above the resident set before it, MiB)."""
    reset_peak_memory()
    rest, _ = process_memory_mib()
    volume = wave_richardson_lucy(lightfield, psf, n_iter)
    return volume.data, process_memory_mib()[1] - rest


@pytest.fixture(scope="module")
def large_frame(guv_dir):
    """A 96 x 96-lenslet frame (1440 x 1440 px) of points at 7 depths, supersample 3: the whole
    frame's model is about half a GB, a 16-lenslet tile's a twentieth of it."""
    side = load_setup(guv_dir / "setup.json").imaging
    n = 15
    psf = wave_lightfield_psf(side, n, np.linspace(-3.0, 3.0, 7), supersample=3)
    n_lenslets = 96
    m = psf.n_lenslets // 2
    rng = np.random.default_rng(11)
    # points in the field of view and beyond it (light from outside must be explained, not folded in)
    shape = (7, (n_lenslets + 2 * m) * 3, (n_lenslets + 2 * m) * 3)
    truth = np.zeros(shape, np.float32)
    truth[rng.integers(0, 7, 400), rng.integers(0, shape[1], 400), rng.integers(0, shape[2], 400)] = 1.0
    model = WaveLightFieldModel(psf, (n_lenslets, n_lenslets), pupil_mask(n, n))
    data = np.zeros((n, n, n_lenslets, n_lenslets), np.float32)
    data[model.observed] = model.forward(truth) + 1e-3
    del model
    return psf, LightField(data, side, pupil_mask(n, n))


# The tiles bound what a worker holds by design, so the workers neither spill nor pause; with
# distributed's defaults (spill from 70 % of the limit, which here is barely above the interpreter's
# own resident set) every block is spilled as it arrives: 2.5 GB written for 16 MB held, measured.
from napari_vlfe.core.cluster import WORKER_MEMORY_POLICY as BOUNDED  # noqa: E402  (the CLI's workers' policy)


@contextlib.contextmanager
def _limited_workers(limit_mib, warm_up, *args):
    """Two worker processes (one thread each) limited to ``limit_mib`` each, spilling and pausing
    off, warmed up by ``warm_up(*args)`` and their peaks reset. Yields ``(client, check)``;
    ``check()`` asserts that no worker was killed and replaced, that every peak stayed under the
    95 % at which a nanny terminates its worker, that nothing was spilled, and returns the peaks."""
    import dask
    import distributed

    with dask.config.set(BOUNDED), distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                                            memory_limit=f"{limit_mib}MiB",
                                                            dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        client.wait_for_workers(2)
        before = set(client.scheduler_info()["workers"])
        client.run(warm_up, *args)
        client.run(reset_peak_memory)

        def check():
            peaks = {address: memory[1] for address, memory in worker_memory_mib(client).items()}
            assert set(client.scheduler_info()["workers"]) == before, peaks  # no worker killed and replaced
            assert max(peaks.values()) <= 0.95 * limit_mib, peaks
            assert sum(worker_spilled_mib(client).values()) == 0
            return peaks

        yield client, check


@pytest.mark.cluster
@pytest.mark.slow
def test_tiles_under_a_quarter_of_the_working_set(large_frame):
    import distributed

    psf, lightfield = large_frame
    n_iter = 4  # the working set is the model's and the arrays', reached in the first iteration
    # 1. the whole frame in a fresh worker process: its working set above the process at rest
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=0,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        rest = client.submit(_warm_up, psf).result()
        whole, working_set = client.submit(_in_memory, client.scatter(lightfield), client.scatter(psf), n_iter).result()
    assert working_set > 300  # MiB: large beside the interpreter, or the limit below would test nothing
    # 2. two workers, each allowed its resident set at rest plus a quarter of that working set
    limit_mib = rest + working_set / 4
    with _limited_workers(limit_mib, _warm_up, psf) as (client, check):
        volume = wave_richardson_lucy_dask(lightfield, psf, n_iter, tile_lenslets=(16, 16), client=client)
        tiled = client.compute(volume.data).result()
        peaks = check()
    print(f"rest {rest:.0f} MiB, whole-frame working set {working_set:.0f} MiB, limit {limit_mib:.0f} MiB, "
          f"tiled peaks {peaks}")
    assert tiled.shape == whole.shape
    assert np.abs(tiled - whole).max() <= 1e-5 * whole.max()


def _in_memory_series(path, side, grid, white, dark, options):
    """The series the way one process would: every frame read, every volume kept."""
    import tifffile

    from napari_vlfe.core.imaging.pipeline import reconstruct

    reset_peak_memory()
    rest, _ = process_memory_mib()
    frames = tifffile.imread(path)
    volumes = np.stack([reconstruct(f, side, lenslet_grid=grid, white=white, dark=dark, **options).zstack.data
                        for f in frames])
    return volumes, process_memory_mib()[1] - rest


def _warm_up_fast(side, grid, white, dark, options):
    from napari_vlfe.core.imaging.pipeline import reconstruct

    reconstruct(white, side, lenslet_grid=grid, white=white, dark=dark, **options)
    import gc

    gc.collect()
    return process_memory_mib()[0]


@pytest.mark.cluster
@pytest.mark.slow
def test_a_120_frame_series_under_a_quarter_of_the_working_set(tmp_path, guv_dir):
    """120 frames of 80 x 80 lenslets (1235 x 1235 px, 3 MB each) in fast mode: one process holding
    the series needs the frames and volumes at once; a worker allowed a quarter of that above its
    resident set at rest reconstructs frame after frame into the store. (One frame's pipeline
    needs about 80 MiB above rest: with 100 frames a quarter is 89 MiB, too close to the 95 % at
    which a nanny terminates its worker for a test that must not flake.)"""
    import distributed
    import tifffile

    from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
    from napari_vlfe.core.imaging.series import reconstruct_series
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    side = load_setup(guv_dir / "setup.json").imaging
    depths = [-2.0, 0.0, 2.0]
    rng = np.random.default_rng(2)
    sample = synthetic_microsphere_sample(side, (80, 80), centres_um=rng.uniform(-150, 150, (30, 3)) * [0.01, 1, 1],
                                          radii_um=4.0, depths_um=depths, n_directions=15, seed=None)
    # a dimming, noisy series (Poisson noise drawn per frame)
    signal = sample.raw.astype(np.float32) - 100.0
    frames = np.stack([np.clip(rng.poisson(np.clip(signal * (1 - 0.004 * t), 0, None)) + 100, 0, 65535)
                       for t in range(120)]).astype(np.uint16)
    path = tmp_path / "series.tif"
    tifffile.imwrite(path, frames, photometric="minisblack")
    del frames
    options = dict(depths_um=depths, n_iter=4, mode="fast")
    calibration = (side, sample.lenslet_grid, sample.white, sample.dark)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=0,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        shared = [client.scatter(v) for v in calibration]
        rest = client.submit(_warm_up_fast, *shared, options).result()
        expected, working_set = client.submit(_in_memory_series, str(path), *shared, options).result()
    assert working_set > 250  # MiB
    limit_mib = rest + working_set / 4
    with _limited_workers(limit_mib, _warm_up_fast, *calibration, options) as (client, check):
        store, _ = reconstruct_series(path, *calibration[:2], tmp_path / "series.ome.zarr", white=sample.white,
                                      dark=sample.dark, client=client, time_interval_s=0.01, **options)
        peaks = check()
    print(f"rest {rest:.0f} MiB, in-memory series working set {working_set:.0f} MiB, limit {limit_mib:.0f} MiB, "
          f"peaks {peaks}")
    stored = read_ome_zarr(store)
    assert stored.data.shape[0] == 120 and stored.data.chunks[0][0] == 1  # frame by frame
    np.testing.assert_allclose(np.asarray(stored.data), expected, rtol=0, atol=1e-5 * expected.max())


def _fast_frame(pixels: int, n_planes: int):
    """A frame of the paper's camera (60x / 1.2 NA, 33.8 px lenslets) showing 12 spheres between
    ``n_planes`` planes over its focusable range, with its white and dark frames."""
    from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
    from napari_vlfe.core.optics.presets import paper_60x_setup

    camera = paper_60x_setup((pixels, pixels)).imaging
    n_lenslets = int((pixels - 8) // camera.lenslet_pitch_px)
    depths = np.linspace(-camera.focusable_range_um() / 2, camera.focusable_range_um() / 2, n_planes)
    rng = np.random.default_rng(1)
    half = n_lenslets * camera.lateral_sample_spacing_um / 2
    centres = np.column_stack([rng.uniform(depths[0], depths[-1], 12), rng.uniform(-half, half, (12, 2))])
    frame = synthetic_microsphere_sample(camera, (n_lenslets, n_lenslets), centres_um=centres, radii_um=6.0,
                                         depths_um=depths, image_shape=(pixels, pixels), seed=0)
    return frame, depths


def _whole_fast_frame(frame, depths, n_iter):
    """The frame's pipeline in one process: (z-stack, working set above the resident set before it, MiB)."""
    from napari_vlfe.core.imaging.pipeline import reconstruct

    reset_peak_memory()
    rest, _ = process_memory_mib()
    zstack = reconstruct(frame.raw, frame.side, white=frame.white, dark=frame.dark, lenslet_grid=frame.lenslet_grid,
                         depths_um=depths, n_iter=n_iter, mode="fast").zstack.data
    return zstack, process_memory_mib()[1] - rest


def _warm_up_bands(folder):
    """Run the whole and the banded pipelines once on a small frame (imports, numba kernels, FFT
    plans) on this worker's threads, then report its resident set at rest."""
    import gc

    import dask
    import tifffile

    from napari_vlfe.core.imaging.chunked import reconstruct_chunked
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image

    frame, depths = _fast_frame(300, 5)
    _whole_fast_frame(frame, depths, 1)
    files = []
    for name in ("raw", "white", "dark"):
        # a file of each worker's own: client.run runs this on every worker at once, and one worker
        # rewriting a file another is reading gave it an empty header
        files.append(f"{folder}/warm-{os.getpid()}-{name}.tif")
        tifffile.imwrite(files[-1], getattr(frame, name))
    raw, white, dark = (lazy_raw_image(f) for f in files)
    with dask.config.set(scheduler="threads"):  # inside a task the default would be this cluster
        reconstruct_chunked(raw, frame.side, frame.lenslet_grid, white=white, dark=dark, depths_um=depths, n_iter=1)
    del frame, raw, white, dark
    gc.collect()
    return process_memory_mib()[0]


@pytest.mark.cluster
@pytest.mark.slow
def test_a_fast_mode_frame_under_a_quarter_of_the_working_set(tmp_path):
    """A 3072 x 3072 frame of the paper's camera at 61 planes in fast mode, its frames read from
    TIFF files band by band: a worker allowed a quarter of the whole frame's working set above its
    resident set at rest decodes and refocuses bands of lenslet rows and deconvolves blocks of
    planes (the focal-stack PSF is as wide as the plane). At 2048 x 2048 (docs/scaling.md) the
    per-worker peak sits within a few MiB of the 95 % at which a nanny terminates its worker,
    too close for a test that must not flake; the margin grows with the frame."""
    import distributed
    import tifffile

    from napari_vlfe.core.imaging.chunked import reconstruct_chunked
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image, white_statistics

    frame, depths = _fast_frame(3072, 61)
    n_iter = 3
    files = {}
    for name in ("raw", "white", "dark"):
        files[name] = tmp_path / f"{name}.tif"
        tifffile.imwrite(files[name], getattr(frame, name))
    # 1. the whole frame in a fresh worker process: its working set above the process at rest
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=0,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        rest = client.submit(_warm_up_bands, str(tmp_path)).result()
        whole, working_set = client.submit(_whole_fast_frame, client.scatter(frame), depths, n_iter).result()
    assert working_set > 150  # MiB: large beside the interpreter, or the limit below would test nothing
    # 2. two workers, each allowed its resident set at rest plus a quarter of that working set
    limit_mib = rest + working_set / 4
    with _limited_workers(limit_mib, _warm_up_bands, str(tmp_path)) as (client, check):
        raw, white, dark = (lazy_raw_image(files[name]) for name in ("raw", "white", "dark"))
        _, zstack = reconstruct_chunked(raw, frame.side, frame.lenslet_grid, white=white, dark=dark, depths_um=depths,
                                        n_iter=n_iter, white_stats=white_statistics(frame.white, frame.dark),
                                        client=client)
        peaks = check()
    print(f"rest {rest:.0f} MiB, whole-frame working set {working_set:.0f} MiB, limit {limit_mib:.0f} MiB, "
          f"peaks {peaks}")
    assert zstack.data.shape == whole.shape
    assert np.abs(np.asarray(zstack.data) - whole).max() <= 1e-5 * whole.max()
