"""Scaling: time series to OME-Zarr on workers, and memory against frame size and depth, in and out of core.

Part 1, series: N GUV frames (napari-LF's frame, shifted by a lenslet per frame) reconstructed with
one calibration into one (T, Z, Y, X) OME-Zarr store by ``reconstruct_series``, on the threaded
scheduler and on a LocalCluster of 1 and 2 worker processes (one thread each), both modes.

Part 2, out of core: the wave mode's deconvolution (its model grows with pixels x depths x
supersample^2) on synthetic light fields of 1024^2, 2048^2 and 4096^2 pixels (GUV optics, 15 x 15
pixels per lenslet) and 31, 61, 121 planes, whole in one fresh worker process against
``wave_richardson_lucy_dask`` tiles on two worker processes; and the fast mode's pipeline
(``reconstruct`` against ``reconstruct_chunked``) on frames shaped like the paper's camera. Memory
is each process's peak resident set above its resident set at rest (Linux ``VmHWM``, reset after a
warm-up): the working set a ``memory_limit`` must hold on top of the interpreter. The exponents are
least-squares fits of log memory and log time against log pixels and log planes.

Writes docs/scaling.md and docs/scaling.png, and the measurements to docs/scaling.json. Run:
``.venv/bin/python -m benchmarks.scaling`` (``--render``: the doc again from docs/scaling.json).
"""

from __future__ import annotations

import gc
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import tifffile

from napari_vlfe import sample_data_dir
from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.cluster import process_memory_mib, reset_peak_memory, worker_memory_mib
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
from napari_vlfe.core.imaging.chunked import PLANES_PER_CHUNK
from napari_vlfe.core.imaging.pipeline import open_raw_lightfield
from napari_vlfe.core.imaging.series import reconstruct_series
from napari_vlfe.core.io.atomic import write_text_atomic

from ._common import DOCS, machine

N_FRAMES, REPEATS = 12, 3
WAVE_ITERATIONS, FAST_ITERATIONS = 2, 10
TILE = (32, 32)
# the cases also run with each worker limited to its rest plus a quarter of the whole frame's working set
LIMITED = {"wave": [(2048, 31)], "fast": [(2048, 61), (4096, 61)]}
MACHINE_MIB = 24 * 1024


def _rest():
    gc.collect()
    reset_peak_memory()
    return process_memory_mib()[0]


def _above_rest(function, *args):
    """Run ``function`` in this process: (result, seconds, peak resident set above rest, MiB)."""
    rest = _rest()
    start = time.perf_counter()
    result = function(*args)
    seconds = time.perf_counter() - start
    return result, seconds, process_memory_mib()[1] - rest


# ---------------------------------------------------------------------------------------------
# part 1: series


def series_rows():
    import distributed

    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    grid = calibrate_lenslet_grid(sample.white, side.lenslet_pitch_px, dark=sample.dark)
    frames = np.stack([np.roll(sample.raw, 15 * (k % 6), axis=1) for k in range(N_FRAMES)])
    folder = Path(tempfile.mkdtemp(prefix="vlfe-series-"))
    rows = []
    try:
        for mode in ("fast", "wave"):
            for setting in ("threads", 1, 2):
                def run(client=None, mode=mode):
                    target = folder / f"{mode}.ome.zarr"
                    start = time.perf_counter()
                    reconstruct_series(frames, side, grid, target, white=sample.white, dark=sample.dark,
                                       depths_um=sample.depths_um, mode=mode, client=client, overwrite=True)
                    return time.perf_counter() - start

                if setting == "threads":
                    run()
                    rest = _rest()
                    seconds = statistics.median(run() for _ in range(REPEATS))
                    peak, label = process_memory_mib()[1] - rest, "local threads (2), one process"
                else:
                    with distributed.LocalCluster(n_workers=setting, threads_per_worker=1, processes=True,
                                                  dashboard_address=None) as cluster:
                        with distributed.Client(cluster) as client:
                            run(client)
                            rests = client.run(_rest)
                            seconds = statistics.median(run(client) for _ in range(REPEATS))
                            peak = max(memory[1] - rests[address]
                                       for address, memory in worker_memory_mib(client).items())
                    label = f"LocalCluster, {setting} worker process{'es' if setting > 1 else ''} x 1 thread"
                rows.append([mode, label, f"{N_FRAMES / seconds:.2f}", f"{seconds:.2f}", f"{peak:.0f}"])
                print(rows[-1], flush=True)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows


# ---------------------------------------------------------------------------------------------
# part 2: out of core


def _guv_side():
    from napari_vlfe.core.optics.setup_io import load_setup

    return load_setup(sample_data_dir() / "guv" / "setup.json").imaging


def _wave_problem(pixels: int, n_planes: int, supersample: int = 2):
    """A synthetic light field of ``pixels``^2 sensor pixels (GUV optics) and its PSF at ``n_planes``
    planes over +-15 um: bright points on a dim background (the data's content does not change the
    memory or the time of a Richardson-Lucy iteration)."""
    from napari_vlfe.core.imaging.lightfield import LightField
    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
    from napari_vlfe.core.optics.rays import pupil_mask

    side = _guv_side()
    n = 15
    n_lenslets = int(pixels // side.lenslet_pitch_px)
    psf = wave_lightfield_psf(side, n, np.linspace(-15.0, 15.0, n_planes), supersample=supersample)
    rng = np.random.default_rng(0)
    data = rng.gamma(2.0, 0.05, (n, n, n_lenslets, n_lenslets)).astype(np.float32)
    data *= pupil_mask(n, n)[:, :, None, None]
    return LightField(data, side, pupil_mask(n, n)), psf


def _wave_whole(lightfield, psf):
    from napari_vlfe.core.imaging.wave_deconvolution import wave_richardson_lucy

    return wave_richardson_lucy(lightfield, psf, WAVE_ITERATIONS).data


def _fast_problem(pixels: int, n_planes: int):
    """A synthetic frame of the paper's camera (60x/1.2 NA, 250 um lenslets of 33.8 px): spheres in
    ``n_planes`` planes over F, with its white and dark frames and lenslet grid."""
    from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
    from napari_vlfe.core.optics.presets import paper_60x_setup

    cam = paper_60x_setup((pixels, pixels)).imaging
    n_lenslets = int((pixels - 8) // cam.lenslet_pitch_px)
    depths = np.linspace(-cam.focusable_range_um() / 2, cam.focusable_range_um() / 2, n_planes)
    rng = np.random.default_rng(1)
    half = n_lenslets * cam.lateral_sample_spacing_um / 2
    centres = np.column_stack([rng.uniform(depths[0], depths[-1], 12), rng.uniform(-half, half, (12, 2))])
    frame = synthetic_microsphere_sample(cam, (n_lenslets, n_lenslets), centres_um=centres, radii_um=6.0,
                                         depths_um=depths, image_shape=(pixels, pixels), seed=0)
    # the frames as a camera leaves them, in TIFF files: the bands read their rows from the files
    folder = Path(tempfile.mkdtemp(prefix="vlfe-fast-frames-"))
    files = {}
    for name in ("raw", "white", "dark"):
        files[name] = str(folder / f"{name}.tif")
        tifffile.imwrite(files[name], getattr(frame, name))
    return frame, depths, files


def _fast_whole(frame, depths, files=None):
    from napari_vlfe.core.imaging.pipeline import reconstruct

    # the fast mode by name: the in-memory default is the rays mode, a different reconstruction
    return reconstruct(frame.raw, frame.side, white=frame.white, dark=frame.dark, lenslet_grid=frame.lenslet_grid,
                       depths_um=depths, n_iter=FAST_ITERATIONS, mode="fast").zstack.data


def _warm(kind):
    """Load what a run needs (imports, kernels) in a worker before its rest is measured (on the
    threaded scheduler: inside a task dask's default would be the worker's own cluster)."""
    import dask

    with dask.config.set(scheduler="threads"):
        return _warm_here(kind)


def _warm_here(kind):
    if kind == "wave":
        lightfield, psf = _wave_problem(200, 3)
        _wave_whole(lightfield, psf)
    else:
        from napari_vlfe.core.imaging.chunked import reconstruct_chunked
        from napari_vlfe.core.imaging.raw_io import lazy_raw_image

        frame, depths, files = _fast_problem(300, 5)
        _fast_whole(frame, depths)
        # the band kernels compile (numba) on first use, the file readers import: not part of any
        # run's working set
        raw, white, dark = (lazy_raw_image(files[name]) for name in ("raw", "white", "dark"))
        reconstruct_chunked(raw, frame.side, frame.lenslet_grid, white=white, dark=dark, depths_um=depths, n_iter=1)
        shutil.rmtree(Path(files["raw"]).parent, ignore_errors=True)
    return _rest()


def _in_fresh_worker(kind, problem):
    """The whole frame in a fresh worker process (no memory limit): (result, seconds, MiB above rest)."""
    import distributed

    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True, memory_limit=0,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        client.submit(_warm, kind, pure=False).result()
        args = [client.scatter(a) for a in problem]
        function = _wave_whole if kind == "wave" else _fast_whole
        return client.submit(_above_rest, function, *args, pure=False).result()


def _on_two_workers(kind, problem, limit_mib=None):
    """Tiles (wave) or bands (fast) on two worker processes: (result, seconds, largest MiB above rest,
    the largest resident set at rest, what went wrong or ""). ``limit_mib`` limits each worker."""
    import dask
    import distributed

    from napari_vlfe.core.cluster import WORKER_MEMORY_POLICY  # the CLI's workers: no spilling, no pausing

    limit = 0 if limit_mib is None else f"{limit_mib:.0f}MiB"
    with dask.config.set(WORKER_MEMORY_POLICY), distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                                            memory_limit=limit, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        client.wait_for_workers(2)
        rests = {}
        start = time.perf_counter()
        try:
            client.run(_warm, kind)
            rests = client.run(_rest)
            workers = set(client.scheduler_info()["workers"])
            start = time.perf_counter()
            result = _split_run(kind, problem, client)
        except Exception as exc:  # a killed worker under a limit is a result, reported
            return (None, time.perf_counter() - start, float("nan"), max(rests.values(), default=float("nan")),
                    type(exc).__name__ + ("" if rests else " during the warm-up") + f": {exc}"[:200])
        seconds = time.perf_counter() - start
        lost = workers - set(client.scheduler_info()["workers"])
        peak = max(memory[1] - rests.get(address, memory[0])
                   for address, memory in worker_memory_mib(client).items())
    return result, seconds, peak, max(rests.values()), f"{len(lost)} worker(s) lost" if lost else ""


def _split_run(kind, problem, client):
    from napari_vlfe.core.imaging.chunked import reconstruct_chunked
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image, white_statistics
    from napari_vlfe.core.imaging.wave_deconvolution import wave_richardson_lucy_dask

    if kind == "wave":
        lightfield, psf = problem
        volume = wave_richardson_lucy_dask(lightfield, psf, WAVE_ITERATIONS, tile_lenslets=TILE, client=client)
        return client.compute(volume.data).result()
    frame, depths, files = problem
    raw, white, dark = (lazy_raw_image(files[name]) for name in ("raw", "white", "dark"))
    # the white frame's statistics are calibration data, saved with the lenslet grid
    _, zstack = reconstruct_chunked(raw, frame.side, frame.lenslet_grid, white=white, dark=dark, depths_um=depths,
                                    n_iter=FAST_ITERATIONS, white_stats=white_statistics(frame.white, frame.dark),
                                    client=client)
    return zstack.data


def _fit(x, y):
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def out_of_core_rows():
    records = []
    cases = [("wave", 1024, 31), ("wave", 2048, 31), ("wave", 4096, 31), ("wave", 1024, 61), ("wave", 1024, 121),
             ("fast", 1024, 61), ("fast", 2048, 61), ("fast", 4096, 61), ("fast", 2048, 31), ("fast", 2048, 121)]
    for kind, pixels, planes in cases:
        problem = _wave_problem(pixels, planes) if kind == "wave" else _fast_problem(pixels, planes)
        record = {"kind": kind, "pixels": pixels, "planes": planes}
        # the whole frame runs where this machine holds it (predicted from the smaller frames' fit)
        whole_fits = kind == "fast" or (pixels, planes) != (4096, 31)
        if whole_fits:
            whole, record["whole_s"], record["whole_mib"] = _in_fresh_worker(kind, problem)
        split, record["split_s"], record["split_mib"], rest, failure = _on_two_workers(kind, problem)
        if split is None:  # said, and tried once more on a fresh cluster
            print(f"{kind} {pixels} {planes}: two workers failed: {failure}; again", flush=True)
            split, record["split_s"], record["split_mib"], rest, failure = _on_two_workers(kind, problem)
            if split is None:
                raise RuntimeError(f"{kind} {pixels}^2 {planes} planes on two workers: {failure}")
        if whole_fits:
            record["difference"] = float(np.abs(np.asarray(split) - whole).max() / max(float(whole.max()), 1e-30))
        if (pixels, planes) in LIMITED.get(kind, ()):
            # issue 14's run: each worker its resident set at rest plus a quarter of the whole frame's
            limit = rest + record["whole_mib"] / 4
            limited, seconds, peak, _, failure = _on_two_workers(kind, problem, limit)
            same = limited is not None and float(np.abs(np.asarray(limited) - whole).max()) <= 1e-5 * float(whole.max())
            record["limited"] = {"limit_mib": limit, "rest_mib": rest, "seconds": seconds, "peak_mib": peak,
                                 "failure": failure, "equal": same}
        records.append(record)
        print(record, flush=True)
        if kind == "fast":
            shutil.rmtree(Path(problem[2]["raw"]).parent, ignore_errors=True)
        del problem
        gc.collect()
    return records


def _plot(records, path):
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for kind, marker in (("wave", "o"), ("fast", "s")):
        planes = 31 if kind == "wave" else 61
        sizes = [r for r in records if r["kind"] == kind and r["planes"] == planes]
        for key, label, style in (("whole_mib", "whole frame, one process", "-"),
                                  ("split_mib", "tiles/bands, per worker (2)", "--")):
            xs = [r["pixels"] ** 2 / 1e6 for r in sizes if key in r]
            ys = [r[key] for r in sizes if key in r]
            axes[0].loglog(xs, ys, style, marker=marker, label=f"{kind} ({planes} planes): {label}")
        depth_pixels = 1024 if kind == "wave" else 2048
        depth = sorted((r for r in records if r["kind"] == kind and r["pixels"] == depth_pixels),
                       key=lambda r: r["planes"])
        for key, label, style in (("whole_mib", "whole frame", "-"), ("split_mib", "per worker", "--")):
            axes[1].loglog([r["planes"] for r in depth if key in r], [r[key] for r in depth if key in r], style,
                           marker=marker, label=f"{kind} ({depth_pixels}^2): {label}")
    axes[0].set_xlabel("frame size (megapixels)")
    axes[1].set_xlabel("planes")
    for ax in axes:
        ax.set_ylabel("peak memory above rest (MiB)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0].set_title("memory against frame size")
    axes[1].set_title("memory against depth")
    fig.tight_layout()
    save_figure(fig, path)


def _model_mib(pixels: int, n_lenslets_psf: int, n_obs: int, n_columns: int) -> float:
    """The whole-frame wave model's spectra (MiB): one complex64 (n_obs x Z s^2) matrix per frequency
    of the lattice extended by K // 2 each side (:class:`WaveLightFieldModel`)."""
    from scipy import fft

    from napari_vlfe.core.imaging.wave_deconvolution import WaveLightFieldModel  # noqa: F401  (the layout)

    side = _guv_side()
    lattice = int(pixels // side.lenslet_pitch_px) + 2 * (n_lenslets_psf // 2)
    p = fft.next_fast_len(lattice)
    return p * (p // 2 + 1) * n_obs * n_columns * 8 / 2**20


RECORDS = DOCS / "scaling.json"


SLOWDOWN_TARGET = 3.0  # issue 35: out of core within 3x of in memory


def main() -> None:
    """Measure, keep the measurements (``docs/scaling.json``) and write the doc; ``--render``
    rewrites the doc from the kept measurements (after a change of its text)."""
    import json
    import sys

    if "--render" in sys.argv[1:]:
        kept = json.loads(RECORDS.read_text())
    else:
        kept = {"series": series_rows(), "records": out_of_core_rows()}
        write_text_atomic(RECORDS, json.dumps(kept, indent=1) + "\n")
    render(kept["series"], kept["records"])


def render(series, records) -> None:
    """Write docs/scaling.md and scaling.png from the measured rows."""
    series_table = format_markdown_table(["mode", "scheduler", "frames per second", f"seconds for {N_FRAMES} frames",
                                          "peak memory per process above rest (MiB)"], series)
    rows = []
    for r in records:
        whole = (f"{r['whole_s']:.1f}", f"{r['whole_mib']:.0f}") if "whole_s" in r else ("not run", "-")
        ratio = f"{r['split_mib'] / r['whole_mib']:.2f}" if "whole_mib" in r else "-"
        speed = f"{r['split_s'] / r['whole_s']:.2f}" if "whole_s" in r else "-"
        rows.append([r["kind"], f"{r['pixels']} x {r['pixels']}", r["planes"], *whole, f"{r['split_s']:.1f}",
                     f"{r['split_mib']:.0f}", ratio, speed,
                     f"{r['difference']:.1e}" if "difference" in r else "-"])
    table = format_markdown_table(["mode", "frame", "planes", "whole: s", "whole: MiB", "2 workers: s",
                                   "2 workers: MiB per worker", "memory ratio", "time ratio",
                                   "max difference / max"], rows)
    limited_rows = []
    for r in records:
        if "limited" in r:
            q = r["limited"]
            # one line: the exception and its reason (a worker over its limit is terminated, and what
            # only it held is then lost or forgotten)
            reason = " ".join(q["failure"].split())
            outcome = "finished" if not q["failure"] else f"failed: {reason[:160]}"
            limited_rows.append([r["kind"], f"{r['pixels']} x {r['pixels']}", r["planes"], f"{r['whole_mib']:.0f}",
                                 f"{q['rest_mib']:.0f}", f"{q['limit_mib']:.0f}", outcome,
                                 "-" if q["failure"] else f"{q['rest_mib'] + q['peak_mib']:.0f}",
                                 "-" if q["failure"] else f"{q['seconds']:.1f}",
                                 "yes" if q["equal"] else "no"])
    limited_table = format_markdown_table(["mode", "frame", "planes", "whole frame above rest (MiB)",
                                           "worker at rest (MiB)", "limit per worker (MiB)", "outcome",
                                           "peak worker resident set (MiB)", "seconds",
                                           "equal to whole within 1e-5 of max"], limited_rows)
    fits = []
    for kind, planes, depth_pixels in (("wave", 31, 1024), ("fast", 61, 2048)):
        sizes = [r for r in records if r["kind"] == kind and r["planes"] == planes]
        depth = [r for r in records if r["kind"] == kind and r["pixels"] == depth_pixels]
        for key, label in (("whole_mib", "whole frame memory"), ("split_mib", "memory per worker"),
                           ("whole_s", "whole frame time"), ("split_s", "2-worker time")):
            size_points = [(r["pixels"] ** 2, r[key]) for r in sizes if key in r]
            depth_points = [(r["planes"], r[key]) for r in depth if key in r]
            fits.append([kind, label, f"{_fit(*zip(*size_points)):.2f}" if len(size_points) > 1 else "-",
                         f"{_fit(*zip(*depth_points)):.2f}" if len(depth_points) > 1 else "-"])
    fit_table = format_markdown_table(["mode", "quantity", "exponent in pixels", "exponent in planes"], fits)
    # where the whole frame stops fitting: the fitted law of the whole-frame memory against pixels
    wave = [r for r in records if r["kind"] == "wave" and r["planes"] == 31 and "whole_mib" in r]
    slope = _fit([r["pixels"] ** 2 for r in wave], [r["whole_mib"] for r in wave])
    anchor = wave[-1]
    # beyond the measured sizes: the measured working set scaled by the model's own size law (its
    # spectra grow with the extended lattice's frequencies; a power fit of two sizes would bend early)
    lightfield, psf = _wave_problem(256, 31)
    layout = (psf.n_lenslets, int(lightfield.aperture.sum()), psf.data.shape[0] * psf.supersample ** 2)
    per_model = anchor["whole_mib"] / _model_mib(anchor["pixels"], *layout)
    predicted_4096 = per_model * _model_mib(4096, *layout)
    limit_pixels = next(px for px in range(anchor["pixels"], 65536, 64)
                        if per_model * _model_mib(px, *layout) > MACHINE_MIB) ** 2
    # in time: the first frame size at which two workers beat the whole frame in one process
    timed = sorted((r for r in records if r["kind"] == "wave" and r["planes"] == 31 and "whole_s" in r),
                   key=lambda r: r["pixels"])
    faster = [r for r in timed if r["split_s"] < r["whole_s"]]
    if faster:
        first = faster[0]
        crossover = (f"two workers beat the whole frame in one process from {first['pixels']} x {first['pixels']} "
                     f"({first['split_s']:.1f} s against {first['whole_s']:.1f} s): below it the tiles' halo work "
                     "and the scheduler's round trips per iteration cost more than the two processes gain; above "
                     "it the whole frame's products over the full lattice dominate.")
    else:
        crossover = ("the whole frame in one process stays faster at every size it fits (the tiles redo the halo's "
                     "work, and the scheduler's round trips cost per iteration): out of core wins where the whole "
                     "frame no longer fits a worker, or where more workers than one machine's cores join.")
    fast_2048 = next(r for r in records if r["kind"] == "fast" and r["pixels"] == 2048 and r["planes"] == 61)
    fast_whole = f"{fast_2048['whole_mib']:.0f}"
    fast_ratio = f"{fast_2048['split_mib'] / fast_2048['whole_mib']:.2f}"
    fast_sizes = [r for r in records if r["kind"] == "fast" and r["planes"] == 61]
    fast_time = (f"{min(r['split_s'] / r['whole_s'] for r in fast_sizes):.1f} to "
                 f"{max(r['split_s'] / r['whole_s'] for r in fast_sizes):.1f}")
    slow_rows = [r for r in records if "split_s" in r and "whole_s" in r and r["whole_s"]]
    slowdown = "; ".join(f"{r['kind']} {r['pixels']} x {r['pixels']}, {r['planes']} planes: "
                         f"{r['split_s'] / r['whole_s']:.2f}x ({'met' if r['split_s'] / r['whole_s'] <= SLOWDOWN_TARGET else 'not met'})"
                         for r in slow_rows)
    _plot(records, DOCS / "scaling.png")
    text = f"""# Scaling: series on workers, and memory in and out of core

Generated by `python -m benchmarks.scaling` on {machine()}.

## Time series to OME-Zarr

{N_FRAMES} GUV frames (436 x 436, 28 x 28 lenslets) reconstructed with one calibration into one
(T, Z, Y, X) OME-Zarr store (`reconstruct_series`, `napari-vlfe reconstruct FOLDER|STACK`): each frame
is a task that reads its frame, reconstructs it and is written into the store frame by frame. Median
of {REPEATS} runs after a warm-up. Memory is the peak resident set above the process's resident set at
rest (Linux `VmHWM`, reset after the warm-up): what a `memory_limit` must hold on top of the
interpreter, which is about 120-220 MiB per worker process here (Python, numpy, scipy, numba, dask).

{series_table}

## Memory against frame size and depth, in and out of core

Each case whole in one fresh worker process (2 threads), and split over two worker processes (one
thread each): the wave mode's deconvolution in tiles of {TILE[0]} x {TILE[1]} lenslets that exchange
their halos every iteration (`wave_richardson_lucy_dask`), the fast mode's pipeline in bands of
lenslet rows read from the frames' TIFF files (`lazy_raw_image`) and its deconvolution in blocks of
{PLANES_PER_CHUNK} planes (`reconstruct_chunked`). Wave: synthetic light fields with GUV optics (15 x 15 pixels
per lenslet), planes over +-15 um, supersample 2, {WAVE_ITERATIONS} iterations (an iteration's memory
does not grow with the iterations; its time does, linearly). Fast: synthetic frames of the paper's
camera (33.8 px lenslets), planes over F, {FAST_ITERATIONS} iterations. MiB above rest as above; the
memory ratio is per worker against the whole frame, the time ratio two workers against one process.

{table}

Slowdown out of core against in memory (the time ratio; target <= {SLOWDOWN_TARGET:g}x): {slowdown}.
The two worker processes run with the CLI's memory policy (`core.cluster.WORKER_MEMORY_POLICY`: no spilling,
no pausing; `napari-vlfe reconstruct --workers N --memory-limit M` refuses a limit below a worker's
resting set plus its first tasks' kernels and buffers, naming the minimum).

![memory against frame size and depth](scaling.png)

Fitted exponents (memory or time ~ pixels^a, ~ planes^b):

{fit_table}

**Where out of core wins.** The wave mode's whole-frame working set grows as pixels^{slope:.2f} between
the two sizes measured (the PSF and build buffers are fixed costs) and as the model's spectra beyond:
scaling the 2048 x 2048 working set by the model's size (its frequencies of the lattice extended by
K // 2), 4096 x 4096 would need about {predicted_4096 / 1024:.1f} GiB (not run), and the whole frame stops
fitting this {MACHINE_MIB // 1024} GiB machine at about {np.sqrt(limit_pixels):.0f} x {np.sqrt(limit_pixels):.0f}
pixels at 31 planes, while a worker needs what one tile needs at any frame size (its exponent above). In time, {crossover} The fast mode's volume has one voxel per lenslet, so its
whole frame stays small ({fast_whole} MiB above rest at 2048 x 2048, 61 planes, less than one worker's
interpreter); split over workers, with the frames read from their TIFF files band by band and the focal
stack deconvolved in blocks of planes, a worker holds {fast_ratio} of it (what stays is the interpreter's
own growth during a run, a band's rows and buffers, the estimate's blocks a task reads). In time the
fast mode's blocks lose: two workers take {fast_time} times the whole frame's time, because a block
convolves plane by plane (Z^2 lateral products per convolution) where the whole frame makes one 3D
FFT, and each iteration waits for the cluster twice. Out of core, the fast mode buys memory with
time; a long series gains from workers frame by frame (above), not from splitting a frame.

**Under a quarter of the working set, at full size**: two worker processes, each limited to its
resident set at rest plus a quarter of the whole frame's working set (above), spilling and pausing off:

{limited_table}

**Memory-limited runs** (tests, `tests/core/imaging/test_out_of_core.py`, two worker processes):
each worker limited to its resident set at rest plus a quarter of the whole frame's working set,
measured in the same test: a wave-mode frame of 96 x 96 lenslets (tiled: peak well under the limit,
equal to the whole frame within 1e-5 of the maximum), a fast-mode frame of 3072 x 3072 pixels at 61
planes (read from TIFF files band by band, equal within 1e-5; at 2048 x 2048, above, the peak sits too
near the nanny's 95 % for a test that must not flake) and a 120-frame series of 1235 x 1235 frames
(frame by frame into OME-Zarr, equal within 1e-5); no worker lost, nothing spilled. Spilling and
pausing are off there: distributed spills from 70 % of the limit, which at such limits is barely above
the interpreter, and then wrote 2.5 GB for 16 MB of blocks (measured) - the storm the tiles avoid.

**On a multi-node cluster** the same calls take `client=distributed.Client("tcp://scheduler:8786")`:
`reconstruct_series(..., client=)`, `reconstruct_chunked(..., client=, out=)`,
`wave_richardson_lucy_dask(..., client=)` and `blocked_transport_matrix(..., client=)` (B in blocks of
voxel rows, masks by map-reduce products). Frames must be readable and stores writable by every
worker (a shared file system or an object store zarr reaches); numpy frames are scattered in blocks of
rows, never embedded in the graph. The tests run these paths on LocalClusters of worker processes, which talk to
their scheduler over TCP exactly as remote workers do.
"""
    write_text_atomic(DOCS / "scaling.md", text)
    print(text)


if __name__ == "__main__":
    main()
