"""What accuracy costs in time for the two imaging modes: fast (focal stack + 3D RL, the paper) and
wave (light-field deconvolution with the wave-optics PSF, Broxton et al. 2013).

* GUV (real data, napari-LF's sample): both modes on napari-LF's planes (10 slices, 1 um, z = -4.5 ...
  4.5 um) over iterations and supersampling: the membrane's FWHM in its thinnest plane, the axial
  FWHM of the brightest spot, the correlation of the xy maximum projection with napari-LF's own
  reconstruction (registered by phase correlation after resampling to its 0.417 um voxels), and the
  seconds from decoded light field to volume (PSF included; median of 3, after a warm-up run).
  The same measures on napari-LF's volume are the reference line.
* Synthetic microspheres rendered with the wave PSF at 6 voxels per lenslet (finer than any
  reconstruction, so no mode inverts the operator that made its data), Poisson noise: the error
  against the truth (relative L2 after the best scale) on each mode's grid.

Writes docs/imaging_modes.md and docs/imaging_modes.png. Run: ``.venv/bin/python -m benchmarks.imaging_modes``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from napari_vlfe import sample_data_dir
from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy
from napari_vlfe.core.imaging.forward import microsphere_volume
from napari_vlfe.core.imaging.lightfield import LightField, decode_lightfield
from napari_vlfe.core.imaging.pipeline import (
    DEFAULT_MODE,
    DEFAULT_SUPERSAMPLE,
    MODES,
    default_iterations,
    open_raw_lightfield,
)
from napari_vlfe.core.imaging.raw_io import correct_raw
from napari_vlfe.core.imaging.ray_deconvolution import ray_richardson_lucy
from napari_vlfe.core.imaging.refocus import focal_stack
from napari_vlfe.core.imaging.wave_deconvolution import WaveLightFieldModel, lit_pixels, wave_richardson_lucy
from napari_vlfe.core.imaging.wave_psf import wave_lightfield_psf
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.metrics import (
    axial_spot_length,
    lattice_artefact,
    projection_correlation,
    scaled_relative_error,
    thinnest_membrane_fwhm,
)
from napari_vlfe.core.optics.rays import pupil_mask

from ._common import DOCS, machine, measure

REFERENCE = Path(__file__).resolve().parent.parent / "tests" / "data" / "napari-lf-guv-reference" / "napari_lf_rl15_z10.tif"
REFERENCE_VOXEL_UM = 100.0 / 60.0 / 4.0
DEPTHS_UM = np.arange(-4.5, 5.0, 1.0)
ITERATIONS = (5, 15, 20, 30, 60)
# (mode, supersample, the wave mode's per-iteration anti-aliasing)
CONFIGS = (("rays", 1, False), ("fast", 1, False), ("fast", 3, False), ("wave", 1, False), ("wave", 3, False),
           ("wave", 3, True), ("wave", 5, False))
# the planes beside the native plane in napari-LF's 10 (z = -0.5 and +0.5 um)
NATIVE_PLANES = (4, 5)
RENDER_SUPERSAMPLE = 6


def resolution(volume: np.ndarray, spacing_um) -> tuple[float, float]:
    """(thinnest-plane membrane FWHM, axial spot length) in um, measured the same way on every volume."""
    return thinnest_membrane_fwhm(volume, spacing_um), axial_spot_length(volume, spacing_um)


def _label(mode, s, antialias):
    return f"{mode}, anti-aliasing every iteration" if antialias else mode


def peak_shares(volume: np.ndarray) -> np.ndarray:
    """Each plane's peak as a share of the stack's peak."""
    peaks = volume.reshape(volume.shape[0], -1).max(axis=1)
    return peaks / max(float(peaks.max()), 1e-30)


def depth_separation(volume: np.ndarray, border: float = 0.1) -> float:
    """Mean correlation of the planes two or more apart, a ``border`` share cut from each side (lower: the
    planes differ more, depth is shown)."""
    z, y, x = volume.shape
    cy, cx = int(y * border), int(x * border)
    flat = volume[:, cy:y - cy, cx:x - cx].reshape(z, -1)
    return float(np.mean([np.corrcoef(flat[i], flat[j])[0, 1] for i in range(z) for j in range(i + 2, z)]))


def _runner(lightfield: LightField, mode: str, supersample: int, antialias: bool, observed=None):
    """A function of k (iterations) that reconstructs from the light field, all set-up included."""
    if mode == "rays":
        def run(k):
            return ray_richardson_lucy(lightfield, DEPTHS_UM, k)
        return run
    if mode == "fast":
        def run(k):
            stack = focal_stack(lightfield, DEPTHS_UM, supersample=supersample)
            psf = focal_stack_psf(lightfield, stack.grid, supersample=supersample)
            return richardson_lucy(stack, psf, k)
        return run

    def run(k):
        # computed each time (cache=False): the seconds include the PSF, as on a set-up's first frame
        psf = wave_lightfield_psf(lightfield.side, lightfield.data.shape[0], DEPTHS_UM, supersample, cache=False)
        mask = lightfield.aperture if observed is None else observed
        model = WaveLightFieldModel(psf, lightfield.data.shape[2:], mask)
        return wave_richardson_lucy(lightfield, psf, k, observed=mask, model=model, antialias=antialias)
    return run


def guv_rows(reference):
    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    grid = calibrate_lenslet_grid(sample.white, side.lenslet_pitch_px, dark=sample.dark)
    lightfield = decode_lightfield(correct_raw(sample.raw, sample.dark, sample.white), grid, side)
    observed = lit_pixels(decode_lightfield(correct_raw(sample.white, sample.dark), grid, side))
    results = []
    for mode, s, antialias in CONFIGS:
        run = _runner(lightfield, mode, s, antialias, observed)
        for k in ITERATIONS:
            volume, seconds, _ = measure(lambda run=run, k=k: run(k), 3)
            fwhm_um, axial_um = resolution(volume.data, volume.grid.spacing_um)
            r = projection_correlation(volume.data, volume.grid.spacing_um[1], reference, REFERENCE_VOXEL_UM)
            lattice = max(lattice_artefact(p, s) for p in volume.data) if s > 1 else float("nan")
            share = peak_shares(volume.data)
            results.append(dict(mode=mode, s=s, aa=antialias, k=k, fwhm=fwhm_um, axial=axial_um, r=r,
                                lattice=lattice, seconds=seconds, share=[float(share[i]) for i in NATIVE_PLANES]))
            print(results[-1], flush=True)
    return side, results


def synthetic_rows(side):
    n_pixels, lenslets = 15, (20, 20)
    rng = np.random.default_rng(7)
    d = side.lateral_sample_spacing_um
    half = (lenslets[0] / 2 - 3) * d
    centres = np.column_stack([rng.uniform(-3.5, 3.5, 8), rng.uniform(-half, half, 8), rng.uniform(-half, half, 8)])
    radii = rng.uniform(0.6, 1.5, 8)
    render_psf = wave_lightfield_psf(side, n_pixels, DEPTHS_UM, RENDER_SUPERSAMPLE)
    observed = pupil_mask(n_pixels, n_pixels)
    render = WaveLightFieldModel(render_psf, lenslets, observed)
    fine = render.grid()
    # the truth fills the extended volume too: spheres near the edge shine in from outside
    ext = VolumeGrid.centred(DEPTHS_UM, render.volume_shape[1], render.volume_shape[2], fine.spacing_um[1],
                             fine.spacing_um[2])
    truth_fine = microsphere_volume(ext, centres, radii).data
    clean = np.clip(render.forward(truth_fine), 0.0, None)  # FFT round-off leaves -1e-9s
    photons = 2000.0 / clean.max()
    noisy = rng.poisson(clean * photons).astype(np.float32) / np.float32(photons)
    data = np.zeros((n_pixels, n_pixels, *lenslets), dtype=np.float32)
    data[observed] = noisy
    lightfield = LightField(data=data, side=side, aperture=observed)
    results = []
    for mode, s, antialias in CONFIGS:
        run = _runner(lightfield, mode, s, antialias)
        for k in ITERATIONS:
            volume, seconds, _ = measure(lambda run=run, k=k: run(k), 3)
            truth = microsphere_volume(volume.grid, centres, radii).data
            results.append(dict(mode=mode, s=s, aa=antialias, k=k, error=scaled_relative_error(volume.data, truth),
                                seconds=seconds))
            print(results[-1], flush=True)
    return results


def end_to_end_rows():
    """Each mode at its defaults (as ``napari-vlfe reconstruct`` runs it: the metadata's supersampling
    for fast and wave, its max_iter for wave) from the raw frame, calibration included, on napari-LF's
    GUV and sea-urchin frames: seconds, traced peak, threads, and the depth separation of the z-stack."""
    from napari_vlfe.core.imaging.pipeline import reconstruct
    from napari_vlfe.core.imaging.wave_psf import clear_psf_cache
    from napari_vlfe.core.threads import default_threads

    rows, summary = [], {}
    guv = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    urchin_path = Path(__file__).resolve().parent.parent / "tests" / "data" / "napari-lf-seaurchin" / "light_field.tif"
    urchin = open_raw_lightfield(urchin_path)
    for name, sample in (("GUV 436 x 436", guv), ("sea urchin 2048 x 2048", urchin)):
        for mode in MODES:
            supersample = 1 if mode == "rays" else (sample.supersample or DEFAULT_SUPERSAMPLE[mode])
            n_iter = (sample.iterations if mode == "wave" and sample.iterations else default_iterations(mode))

            def run(sample=sample, mode=mode, supersample=supersample, n_iter=n_iter):
                clear_psf_cache()  # the wave PSF computed in every run, as for a set-up's first frame
                return reconstruct(sample.raw, sample.setup.imaging, white=sample.white, dark=sample.dark,
                                   depths_um=sample.depths_um, supersample=supersample, n_iter=n_iter, mode=mode,
                                   allow_outside_range=True)
            threads = default_threads()
            result, seconds, peak_mb = measure(run, 1 if "2048" in name else 3)
            z = result.zstack.grid
            separation = depth_separation(np.asarray(result.zstack.data))
            summary[(name, mode)] = dict(seconds=seconds, peak=peak_mb, separation=separation, threads=threads)
            rows.append([name, mode + (" (default)" if mode == DEFAULT_MODE else ""),
                         f"{z.shape[0]} planes, {z.spacing_um[0]:g} um", result.supersample, result.n_iter,
                         f"{seconds:.1f}", f"{peak_mb:.0f}", threads, f"{separation:.3f}",
                         ", ".join(f"{k} {v:.1f}" for k, v in result.timings_s.items())])
            print(rows[-1], flush=True)
    table = format_markdown_table(["frame", "mode", "planes", "supersample", "iterations", "seconds (median)",
                                   "peak traced MB", "threads", "depth separation", "stages (s)"], rows)
    return table, summary


def main() -> None:
    reference = tifffile.imread(REFERENCE)
    ref_fwhm, ref_axial = resolution(reference, (1.0, REFERENCE_VOXEL_UM, REFERENCE_VOXEL_UM))
    ref_lattice = max(lattice_artefact(p, 4) for p in reference)
    ref_share = peak_shares(reference)[list(NATIVE_PLANES)]
    side, guv = guv_rows(reference)
    synthetic = synthetic_rows(side)
    by_key = {(r["mode"], r["s"], r["aa"], r["k"]): r for r in synthetic}

    def is_default(r):
        return (r["k"] == default_iterations(r["mode"]) and r["s"] == DEFAULT_SUPERSAMPLE[r["mode"]]
                and not r["aa"])

    rows = []
    for r in guv:
        e = by_key[(r["mode"], r["s"], r["aa"], r["k"])]
        lattice = "-" if np.isnan(r["lattice"]) else f"{r['lattice']:.4f}"
        rows.append([_label(r["mode"], r["s"], r["aa"]) + (" (default)" if is_default(r) else ""), r["s"], r["k"],
                     f"{r['fwhm']:.2f}", f"{r['share'][0]:.2f} / {r['share'][1]:.2f}", f"{r['axial']:.2f}", lattice,
                     f"{r['r']:.3f}", f"{r['seconds']:.2f}", f"{e['error']:.3f}", f"{e['seconds']:.2f}"])
    rows.append(["napari-LF 0.1.7 (reference)", 4, 15, f"{ref_fwhm:.2f}", f"{ref_share[0]:.2f} / {ref_share[1]:.2f}",
                 f"{ref_axial:.2f}", f"{ref_lattice:.4f}", "1", "59-109 (its README)", "-", "-"])
    table = format_markdown_table(
        ["mode", "supersample", "iterations", "membrane FWHM (um)", "peak share z = -0.5 / +0.5", "axial spot (um)",
         "lattice artefact", "r with napari-LF", "GUV seconds", "synthetic error", "synthetic seconds"], rows)
    end_to_end, summary = end_to_end_rows()

    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for mode, s, antialias in CONFIGS:
        g = [r for r in guv if r["mode"] == mode and r["s"] == s and r["aa"] == antialias]
        e = [r for r in synthetic if r["mode"] == mode and r["s"] == s and r["aa"] == antialias]
        style = {"rays": "D-", "fast": "s--"}.get(mode, "^:" if antialias else "o-")
        label = f"{_label(mode, s, antialias)}, s = {s}"
        axes[0].plot([r["seconds"] for r in g], [r["fwhm"] for r in g], style, label=label)
        axes[1].plot([r["seconds"] for r in g], [r["share"][0] for r in g], style, label=label)
        axes[2].plot([r["seconds"] for r in e], [r["error"] for r in e], style, label=label)
    axes[0].axhline(ref_fwhm, color="gray", ls=":", label="napari-LF (15 it)")
    axes[1].axhline(ref_share[0], color="gray", ls=":", label="napari-LF (15 it)")
    for ax, title in zip(axes, ("GUV membrane FWHM (um)", "GUV peak share of the plane at z = -0.5 um",
                                "synthetic: error against the truth")):
        ax.set_xscale("log")
        ax.set_xlabel("seconds, light field to volume (median of 3)")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=6)
    fig.suptitle(f"Imaging modes: accuracy against time (points: {', '.join(map(str, ITERATIONS))} iterations)",
                 fontsize=10)
    save_figure(fig, DOCS / "imaging_modes.png")

    def guv_default(mode):
        return next(r for r in guv if r["mode"] == mode and is_default(r))

    per_mode = []
    for mode in MODES:
        g, u = guv_default(mode), summary[("sea urchin 2048 x 2048", mode)]
        within = all(abs(a / b - 1) <= 0.25 for a, b in zip(g["share"], ref_share))
        per_mode.append([mode + (" (default)" if mode == DEFAULT_MODE else ""), f"{g['fwhm']:.2f}",
                         f"{g['share'][0]:.2f} / {g['share'][1]:.2f}" + (" (within 25 %)" if within else ""),
                         f"{u['separation']:.3f}", f"{summary[('GUV 436 x 436', mode)]['seconds']:.1f}",
                         f"{u['seconds']:.1f}", f"{u['peak']:.0f}", str(u["threads"])])
    per_mode.append(["napari-LF 0.1.7", f"{ref_fwhm:.2f}", f"{ref_share[0]:.2f} / {ref_share[1]:.2f}", "-",
                     "59-109 (its README)", "-", "659 (ant leg, quoted by the imaging issue)", "-"])
    per_mode_table = format_markdown_table(
        ["mode", "GUV membrane FWHM (um)", "GUV peak share z = -0.5 / +0.5", "sea urchin depth separation",
         "GUV seconds", "sea urchin seconds", "sea urchin peak traced MB", "threads"], per_mode)
    wave_aa = next(r for r in guv if r["mode"] == "wave" and r["s"] == 3 and r["aa"]
                   and r["k"] == default_iterations("wave"))
    wave = guv_default("wave")
    text = f"""# Imaging modes: what accuracy costs in time

Generated by `python -m benchmarks.imaging_modes` on {machine()}.

**rays** (the default): the light field deconvolved with the ray model's projector
(`core/imaging/ray_deconvolution.py`): the views' parallax puts each structure in its plane.
**fast**: the paper's focal stack deconvolved in 3D with the ray model's shift-invariant PSF, a quick
preview: on a thick sample it shows nearly the same picture on every plane. **wave**: the light field
deconvolved with the wave-optics light-field PSF (Broxton et al. 2013; `wave_psf.py`,
`wave_deconvolution.py`), sharpest, slowest. `reconstruct(mode=...)`, `napari-vlfe reconstruct --mode ...`.

## Each mode at its defaults

{per_mode_table}

Depth separation: the mean correlation of the z-stack's planes two or more apart (a tenth cut from
each border; lower: the planes differ more). Sea urchin: its metadata's 10 planes 5 um apart, each
mode as `napari-vlfe reconstruct` runs it (table at the end). Peak share: each plane's peak over the
stack's, for the planes beside the native plane (napari-LF's planes, below); napari-LF's own volume
gives the reference. Threads: `core.threads.default_threads()` when the run started (the CPUs not busy;
`docs/threads.md`).

## On GUV, over iterations and supersampling

**GUV** (napari-LF's real sample, 28 x 28 lenslets, 60x/1.2): napari-LF's planes, 10 slices 1 um apart
from -4.5 to 4.5 um. Membrane FWHM: median over 72 radial lines of the FWHM across the ring (above each
line's minimum), in the thinnest plane. Axial spot: FWHM along z through the brightest spot (after a
1-voxel lateral Gaussian). r: Pearson correlation of the xy maximum projection with napari-LF 0.1.7's own
reconstruction (15 iterations, supersample 4; `tests/data/napari-lf-guv-reference/`), registered by phase
correlation. Seconds run from the decoded light field to the volume and include each mode's PSF (median
of 3 after a warm-up). The same measures on napari-LF's volume are the last row.

**Synthetic**: 8 microspheres of 1.2-3 um diameter in a 20 x 20 lenslet field of the same optics,
rendered with the wave PSF at {RENDER_SUPERSAMPLE} voxels per lenslet (including spheres' light from
beyond the field of view), Poisson noise at 2000 photons in the brightest pixel. Error: relative L2
after the best scale against the spheres rasterised on each mode's grid (a coarser grid is an easier
truth: compare within a row family).

{table}

![accuracy against time](imaging_modes.png)

**The wave mode's anti-aliasing**, a Gaussian per plane after every iteration (down to the detail the
light field holds at that depth), compounds: k iterations blur by about sqrt(k) sigma, so the planes
beside the native plane lose their peak. At {default_iterations("wave")} iterations, supersample 3, their peak shares are
{wave_aa['share'][0]:.2f} / {wave_aa['share'][1]:.2f} with it and {wave['share'][0]:.2f} / {wave['share'][1]:.2f} without (napari-LF
{ref_share[0]:.2f} / {ref_share[1]:.2f}); the membrane {wave_aa['fwhm']:.2f} against {wave['fwhm']:.2f} um. It is off by
default (`antialias=True`, `--antialias` to use it); without it the lenslet lattice shows a little
more ({wave['lattice']:.4f} against napari-LF's {ref_lattice:.4f}; `core.metrics.lattice_artefact`).

## From the raw frame, at 2048 x 2048

`reconstruct(mode=...)` with calibration, on each data set's own metadata.txt planes, its supersampling
(fast, wave; the rays mode works on the lenslet grid) and, for the wave mode, its max_iter (napari-LF's
wave-optics iteration count). A wave model past its memory budget runs in lateral tiles with halos
(`docs/imaging_benchmark.md` (d); equal to the whole frame, `docs/scaling.md`).

{end_to_end}
"""
    write_text_atomic(DOCS / "imaging_modes.md", text)
    print(text)


if __name__ == "__main__":
    main()
