"""Imaging pipeline benchmark: time and peak memory of calibrate, decode, refocus, deconvolve.

Cases: (a) the real GUV sample; (b) a synthetic 2048 x 2048 frame shaped like the paper's camera
(60x/1.2 NA water, 250 um lenslets, 7.4 um pixels: 60 x 60 lenslets of 33.8 px), 61 planes over the
focusable range, 30 Richardson-Lucy iterations; (c) the same frame through the chunked dask graph,
whose traced peak memory is compared with the in-memory working set.

Run: ``.venv/bin/python -m benchmarks.imaging`` (writes docs/imaging_benchmark.md).
"""

from __future__ import annotations

import inspect

import numpy as np

from napari_vlfe._paths import sample_data_dir
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
from napari_vlfe.core.imaging.chunked import reconstruct_chunked
from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy
from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.lightfield import decode_lightfield
from napari_vlfe.core.imaging.pipeline import DEFAULT_MODE, open_raw_lightfield, reconstruct
from napari_vlfe.core.imaging.raw_io import correct_raw, white_statistics
from napari_vlfe.core.imaging.ray_deconvolution import ray_richardson_lucy
from napari_vlfe.core.imaging.refocus import focal_stack
from napari_vlfe.core.imaging.wave_deconvolution import WAVE_MODEL_BUDGET_BYTES
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.presets import paper_60x_setup

from ._common import DOCS, machine, measure

# the 2048 x 2048 case: the paper's camera, 61 planes over F, the default iterations
N_PLANES, N_ITER, N_LENSLETS = 61, 30, (60, 60)
# napari-LF 0.1.7, measured outside this project (quoted by the imaging issue): references, not results
NAPARI_LF = {"guv": "7 s calibration, 10.8 s for 10 planes, 52-102 s for 15 RL iterations",
             "frame": "204 s (2160 x 2592 frame)", "memory": "659 MB"}


WAVE_PLANES, WAVE_ITERATIONS = 11, 20

_WAVE_RUN = """
import sys, time
budget = float(sys.argv[2])
if budget:
    import napari_vlfe.core.imaging.wave_deconvolution as wave
    wave.WAVE_MODEL_BUDGET_BYTES = int(budget)
    wave.wave_tile_lenslets.__defaults__ = (int(budget),)
from napari_vlfe.cli import main
start = time.perf_counter()
status = main(["reconstruct", sys.argv[1], "--mode", "wave", "--out", sys.argv[3], "--quiet", "--iterations", sys.argv[4],
               "--depths=" + sys.argv[5], "--supersample", "3"])
seconds = time.perf_counter() - start
# VmHWM: this process's own resident peak (ru_maxrss would carry the forking parent's over the exec)
with open("/proc/self/status") as status_file:
    peak = next(int(line.split()[1]) for line in status_file if line.startswith("VmHWM")) / 1024
print(status, seconds, peak)
"""


def wave_memory():
    """(rows, the default's peak MB, its tile): ``napari-vlfe reconstruct --mode wave`` on a 2160 x 2592
    frame in a fresh process, by default and with the whole frame's model forced."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from napari_vlfe.core.imaging.wave_deconvolution import wave_tile_lenslets
    from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
    from napari_vlfe.core.optics.rays import pupil_mask
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice
    from napari_vlfe.core.optics.setup_io import save_setup

    side = OpticalSide(objective=Objective(20, 0.5, 1.33, 200.0), microlens_array=MicrolensArray(150.0, 3000.0),
                       device=PixelDevice(150.0 / 28, 2592, 2160, "camera"), wavelength_nm=550.0, name="imaging")
    depths = np.linspace(-20, 20, WAVE_PLANES)
    d = side.lateral_sample_spacing_um
    rng = np.random.default_rng(0)
    centres = np.column_stack([rng.uniform(-18, 18, 30), rng.uniform(-35 * d, 35 * d, (30, 2))])
    frame = synthetic_microsphere_sample(side, (77, 92), centres_um=centres, radii_um=2 * d, depths_um=depths,
                                         image_shape=(2160, 2592), seed=0, lenslet_pitch_px=28.0)
    psf = wave_lightfield_psf(side, 28, depths, 3)
    tile = wave_tile_lenslets(psf, (77, 92), int(pupil_mask(28, 28).sum()))
    rows, default_mb = [], float("nan")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        import tifffile

        for name, image in (("ant_leg_like.tif", frame.raw), ("white_radiometry.tif", frame.white),
                            ("dark.tif", frame.dark)):
            tifffile.imwrite(folder / name, image)
        save_setup(OpticalSetup(imaging=side), folder / "setup.json")
        for label, budget in (("default (tiles when the model exceeds the budget)", 0.0),
                              ("the whole frame's model forced (the mode before)", 1e15)):
            done = subprocess.run([sys.executable, "-c", _WAVE_RUN, str(folder / "ant_leg_like.tif"), str(budget),
                                   str(folder / f"out{int(budget > 0)}"), str(WAVE_ITERATIONS),
                                   f"{depths[0]:g}:{depths[-1]:g}:{depths[1] - depths[0]:g}"],
                                  check=True, capture_output=True, text=True)
            status, seconds, peak_mb = done.stdout.strip().splitlines()[-1].split()
            rows.append([label, f"{float(seconds):.1f}", f"{float(peak_mb):.0f}"])
            if budget == 0.0:
                default_mb = float(peak_mb)
    return rows, default_mb, tile


def stages(raw, white, dark, side, depths, n_iter, repeats):
    rows = []
    grid, t_cal, m_cal = measure(lambda: calibrate_lenslet_grid(white, side.lenslet_pitch_px, dark=dark), repeats)
    lf, t_dec, m_dec = measure(lambda: decode_lightfield(correct_raw(raw, dark, white), grid, side), repeats)
    stack, t_ref, m_ref = measure(lambda: focal_stack(lf, depths), repeats)

    def deconvolve():
        return richardson_lucy(stack, focal_stack_psf(lf, stack.grid), n_iter)

    zstack, t_dcv, m_dcv = measure(deconvolve, repeats)
    _, t_ray, m_ray = measure(lambda: ray_richardson_lucy(lf, stack.grid.z_um, n_iter, allow_outside_range=True), repeats)
    rows += [("calibrate", t_cal, m_cal), ("correct + decode", t_dec, m_dec), ("refocus", t_ref, m_ref),
             (f"fast mode: PSF + 3D deconvolution ({n_iter} RL iterations)", t_dcv, m_dcv),
             (f"rays mode: light-field deconvolution ({n_iter} RL iterations)", t_ray, m_ray)]
    for mode in ("rays", "fast"):
        _, t_all, m_all = measure(lambda mode=mode: reconstruct(raw, side, white=white, dark=dark, depths_um=depths,
                                                                n_iter=n_iter, mode=mode), repeats)
        rows.append((f"whole pipeline, {mode} mode{' (default)' if mode == DEFAULT_MODE else ''} "
                     "(calibration to z-stack)", t_all, m_all))
    return rows, grid, lf, stack, zstack


def main() -> None:
    lines = ["# Imaging pipeline: time and memory", "",
             f"Generated by `python -m benchmarks.imaging` on {machine()}. Times are medians of 3 runs,",
             "memory is the peak of traced allocations (numpy buffers included) of the first run.", ""]
    # (a) GUV
    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    rows, grid, lf, stack, _ = stages(sample.raw, sample.white, sample.dark, side, None, 30, 5)
    lines += ["## (a) GUV sample (436 x 436 px, 28 x 28 lenslets of 15.4 px, 15 x 15 directions)", "",
              f"{stack.data.shape[0]} planes at S = {side.depth_of_field_um():.2f} um, 30 iterations.", "",
              format_markdown_table(["step", "median s", "peak MB"],
                                    [[n, f"{t:.3f}", f"{m:.1f}"] for n, t, m in rows]), ""]
    guv_total = rows[-2][1]
    # (b) 2048 x 2048 synthetic frame
    setup = paper_60x_setup()
    cam = setup.imaging
    half = cam.focusable_range_um() / 2
    depths = np.linspace(-half, half, N_PLANES)
    rng = np.random.default_rng(0)
    n_spheres = 40
    centres = np.column_stack([rng.uniform(-0.8 * half, 0.8 * half, n_spheres), rng.uniform(-110, 110, n_spheres),
                               rng.uniform(-110, 110, n_spheres)])
    frame = synthetic_microsphere_sample(cam, N_LENSLETS, centres_um=centres, radii_um=rng.uniform(5, 10, n_spheres),
                                         depths_um=depths, image_shape=(2048, 2048))
    rows, grid, lf, stack, zstack = stages(frame.raw, frame.white, frame.dark, cam, depths, N_ITER, 3)
    big_total, big_mem = rows[-2][1], rows[-2][2]  # the default mode's
    lines += ["## (b) Synthetic 2048 x 2048 frame (paper's camera: 60x/1.2 NA water, 250 um lenslets, 7.4 um pixels)", "",
              f"{grid.n_s} x {grid.n_t} lenslets of {grid.pitch_px:.2f} px, {lf.shape[0]} x {lf.shape[1]} directions, "
              f"{len(depths)} planes over F = {cam.focusable_range_um():.1f} um, {N_ITER} iterations.", "",
              format_markdown_table(["step", "median s", "peak MB"],
                                    [[n, f"{t:.3f}", f"{m:.1f}"] for n, t, m in rows]), ""]
    # (c) the chunked graph with a saved calibration, against the in-memory run with the same calibration
    in_memory, t_mem, m_mem = measure(
        lambda: reconstruct(frame.raw, cam, white=frame.white, dark=frame.dark, lenslet_grid=grid, depths_um=depths,
                            mode="fast"),
        3)
    stats = white_statistics(frame.white, frame.dark)  # saved with the calibration
    (focal_c, zstack_c), t_chunk, m_chunk = measure(
        lambda: reconstruct_chunked(frame.raw, cam, grid, white=frame.white, dark=frame.dark, depths_um=depths,
                                    n_iter=N_ITER, white_stats=stats), 3)
    band_rows = inspect.signature(reconstruct_chunked).parameters["lenslet_rows_per_chunk"].default
    diff = float(np.abs(zstack_c.data - in_memory.zstack.data).max() / in_memory.zstack.data.max())
    psf_shape = in_memory.psf.shape
    lines += ["## (c) The same frame as a chunked dask graph (saved calibration)", "",
              format_markdown_table(["run", "median s", "peak MB", "max abs. difference / max"], [
                  ["in memory (`reconstruct`, fast mode)", f"{t_mem:.3f}", f"{m_mem:.1f}", "-"],
                  [f"chunked (`reconstruct_chunked`, bands of {band_rows} lenslet rows)", f"{t_chunk:.3f}",
                   f"{m_chunk:.1f}",
                   f"{diff:.1e}"]]), "",
              f"Chunked peak / in-memory working set: **{m_chunk / m_mem:.2f}** (target <= 0.25), equal result "
              f"within {diff:.0e} of the maximum (float32 arithmetic in a different order).", "",
              "**Per worker.** The chunked graph decodes and refocuses bands of lenslet rows, and, the focal-stack "
              f"PSF being {psf_shape[1]} px wide against the {grid.n_s}-lenslet plane (lateral tiles would need halos "
              "as wide as the plane), deconvolves in chunks of planes (`richardson_lucy_planes_dask`). On the "
              "threaded scheduler all those tasks share this one process, so the peak above is the whole graph's in "
              "one process, not what one worker of a cluster holds: that, and runs with each worker limited to a "
              "quarter of the in-memory working set, are in `docs/scaling.md`.", ""]
    wave_rows, wave_default_mb, wave_tile = wave_memory()
    lines += ["## (d) Wave mode on a 2160 x 2592 frame: peak memory", "",
              "A synthetic frame of the ant leg's size and lenslets (napari-LF's 2160 x 2592 recording, 28 px pitch: "
              f"77 x 92 lenslets), 20x/0.5 NA, {WAVE_PLANES} planes, 3 voxels per lenslet, {WAVE_ITERATIONS} iterations, "
              "the white and dark frames beside it, each run alone in a fresh process; memory is the process's "
              "resident peak (`VmHWM`: the interpreter, the libraries and the frames included).", "",
              format_markdown_table(["run", "seconds", "peak resident MB"], wave_rows), "",
              f"The default holds the whole frame's model only while its spectra fit "
              f"{WAVE_MODEL_BUDGET_BYTES // 2**20} MiB; this frame's would not, so it runs in tiles of {wave_tile} x "
              f"{wave_tile} lenslets with halos (the same operator: `tests/core/imaging/test_out_of_core.py`). "
              f"Peak {wave_default_mb:.0f} MB against napari-LF's {NAPARI_LF['memory']} (its own run of the ant leg, "
              "quoted by the imaging issue) and the 1 GB target.", ""]
    lines += ["## Against the targets and napari-LF", "",
              format_markdown_table(["measure", "napari-vlfe", "target", "napari-LF 0.1.7 (2 cores)"], [
                  ["GUV, calibration to z-stack", f"{guv_total:.2f} s", "<= 1 s", NAPARI_LF["guv"]],
                  [f"2048 x 2048 frame, {len(depths)} planes, {N_ITER} iterations", f"{big_total:.2f} s", "<= 10 s",
                   NAPARI_LF["frame"]],
                  ["peak memory, 2048 x 2048 frame", f"{big_mem:.0f} MB", "<= 1500 MB", NAPARI_LF["memory"]],
                  ["chunked peak / working set, one process", f"{m_chunk / m_mem:.2f}",
                   "<= 0.25 per worker (docs/scaling.md)", "-"]]), "",
              "The napari-LF figures are not measured by this benchmark: they are the outside anchors the imaging "
              "issue quotes (napari-LF 0.1.7 on a 2-core machine like this one; the GUV times also in "
              "../shared/data/napari-lf-guv/reference/README.md); napari-LF deconvolves the light field with its wave-optics PSF database, napari-vlfe "
              "the focal stack with a ray-optics focal-stack PSF, so the comparison is of the step, not of "
              "identical arithmetic.", ""]
    path = write_text_atomic(DOCS / "imaging_benchmark.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(path)


if __name__ == "__main__":
    main()
