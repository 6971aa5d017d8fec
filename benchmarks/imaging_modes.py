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
from napari_vlfe.core.imaging.pipeline import DEFAULT_RL_ITERATIONS, DEFAULT_WAVE_ITERATIONS, open_raw_lightfield
from napari_vlfe.core.imaging.raw_io import correct_raw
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
ITERATIONS = (5, 15, 30, 60)
# (mode, supersample, anti-aliasing of the wave mode)
CONFIGS = (("fast", 1, False), ("fast", 3, False), ("wave", 1, True), ("wave", 3, True), ("wave", 3, False),
           ("wave", 5, True))
RENDER_SUPERSAMPLE = 6


def resolution(volume: np.ndarray, spacing_um) -> tuple[float, float]:
    """(thinnest-plane membrane FWHM, axial spot length) in um, measured the same way on every volume."""
    return thinnest_membrane_fwhm(volume, spacing_um), axial_spot_length(volume, spacing_um)


def _label(mode, s, antialias):
    return mode if mode == "fast" or antialias else f"{mode}, no anti-aliasing"


def _runner(lightfield: LightField, mode: str, supersample: int, antialias: bool, observed=None):
    """A function of k (iterations) that reconstructs from the light field, all set-up included."""
    if mode == "fast":
        def run(k):
            stack = focal_stack(lightfield, DEPTHS_UM, supersample=supersample)
            psf = focal_stack_psf(lightfield, stack.grid, supersample=supersample)
            return richardson_lucy(stack, psf, k)
        return run

    def run(k):
        psf = wave_lightfield_psf(lightfield.side, lightfield.data.shape[0], DEPTHS_UM, supersample)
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
            results.append(dict(mode=mode, s=s, aa=antialias, k=k, fwhm=fwhm_um, axial=axial_um, r=r,
                                lattice=lattice, seconds=seconds))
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
    """``reconstruct(mode=...)`` from the raw frame (calibration included) on the GUV frame with
    metadata.txt's planes, and on the 2048 x 2048 sea-urchin frame."""
    from napari_vlfe.core.imaging.pipeline import reconstruct

    rows, wave_seconds = [], {}
    guv = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    urchin_path = Path(__file__).resolve().parent.parent / "tests" / "data" / "napari-lf-seaurchin" / "light_field.tif"
    urchin = open_raw_lightfield(urchin_path)
    for name, sample, mode in (("GUV 436 x 436", guv, "fast"), ("GUV 436 x 436", guv, "wave"),
                               ("sea urchin 2048 x 2048", urchin, "fast"), ("sea urchin 2048 x 2048", urchin, "wave")):
        def run(sample=sample, mode=mode):
            supersample = sample.supersample if mode == "wave" else None
            return reconstruct(sample.raw, sample.setup.imaging, white=sample.white, dark=sample.dark,
                               depths_um=sample.depths_um, supersample=supersample, mode=mode,
                               allow_outside_range=True)
        result, seconds, peak_mb = measure(run, 1 if "2048" in name else 3)
        if mode == "wave":
            wave_seconds[name] = seconds
        z = result.zstack.grid
        rows.append([name, mode, f"{z.shape[0]} planes, {z.spacing_um[0]:g} um", result.supersample, result.n_iter,
                     f"{seconds:.1f}", f"{peak_mb:.0f}",
                     ", ".join(f"{k} {v:.1f}" for k, v in result.timings_s.items())])
        print(rows[-1], flush=True)
    return format_markdown_table(["frame", "mode", "planes", "supersample", "iterations", "seconds (median)",
                                  "peak traced MB", "stages (s)"], rows), wave_seconds


def main() -> None:
    reference = tifffile.imread(REFERENCE)
    ref_fwhm, ref_axial = resolution(reference, (1.0, REFERENCE_VOXEL_UM, REFERENCE_VOXEL_UM))
    ref_lattice = max(lattice_artefact(p, 4) for p in reference)
    side, guv = guv_rows(reference)
    synthetic = synthetic_rows(side)
    by_key = {(r["mode"], r["s"], r["aa"], r["k"]): r for r in synthetic}
    rows = []
    for r in guv:
        e = by_key[(r["mode"], r["s"], r["aa"], r["k"])]
        default = (r["k"] == (DEFAULT_RL_ITERATIONS if r["mode"] == "fast" else DEFAULT_WAVE_ITERATIONS)
                   and r["s"] == (1 if r["mode"] == "fast" else 3) and (r["aa"] or r["mode"] == "fast"))
        lattice = "-" if np.isnan(r["lattice"]) else f"{r['lattice']:.4f}"
        rows.append([_label(r["mode"], r["s"], r["aa"]) + (" (default)" if default else ""), r["s"], r["k"], f"{r['fwhm']:.2f}",
                     f"{r['axial']:.2f}", lattice, f"{r['r']:.3f}", f"{r['seconds']:.2f}", f"{e['error']:.3f}",
                     f"{e['seconds']:.2f}"])
    rows.append(["napari-LF 0.1.7 (reference)", 4, 15, f"{ref_fwhm:.2f}", f"{ref_axial:.2f}", f"{ref_lattice:.4f}",
                 "1", "59-109 (its README)", "-", "-"])
    table = format_markdown_table(
        ["mode", "supersample", "iterations", "membrane FWHM (um)", "axial spot (um)", "lattice artefact",
         "r with napari-LF", "GUV seconds", "synthetic error", "synthetic seconds"], rows)
    end_to_end, end_to_end_seconds = end_to_end_rows()

    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for mode, s, antialias in CONFIGS:
        g = [r for r in guv if r["mode"] == mode and r["s"] == s and r["aa"] == antialias]
        e = [r for r in synthetic if r["mode"] == mode and r["s"] == s and r["aa"] == antialias]
        style = ("o-" if antialias else "^:") if mode == "wave" else "s--"
        label = f"{_label(mode, s, antialias)}, s = {s}"
        axes[0].plot([r["seconds"] for r in g], [r["fwhm"] for r in g], style, label=label)
        axes[1].plot([r["seconds"] for r in g], [r["axial"] for r in g], style, label=label)
        axes[2].plot([r["seconds"] for r in e], [r["error"] for r in e], style, label=label)
    axes[0].axhline(ref_fwhm, color="gray", ls=":", label="napari-LF (15 it)")
    axes[1].axhline(ref_axial, color="gray", ls=":", label="napari-LF (15 it)")
    for ax, title in zip(axes, ("GUV membrane FWHM (um)", "GUV axial spot length (um)",
                                "synthetic: error against the truth")):
        ax.set_xscale("log")
        ax.set_xlabel("seconds, light field to volume (median of 3)")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Imaging modes: accuracy against time (points: {', '.join(map(str, ITERATIONS))} iterations)",
                 fontsize=10)
    save_figure(fig, DOCS / "imaging_modes.png")
    wave_default = next(r for r in guv if r["mode"] == "wave" and r["s"] == 3 and r["aa"]
                        and r["k"] == DEFAULT_WAVE_ITERATIONS)
    plain = next(r for r in guv if r["mode"] == "wave" and r["s"] == 3 and not r["aa"]
                 and r["k"] == DEFAULT_WAVE_ITERATIONS)
    aa_error = by_key[("wave", 3, True, DEFAULT_WAVE_ITERATIONS)]["error"]
    plain_error = by_key[("wave", 3, False, DEFAULT_WAVE_ITERATIONS)]["error"]
    plain_lattice = plain["lattice"]
    targets = format_markdown_table(["target (issue 13)", "figure", "napari-LF, same measure", "met"], [
        ["membrane FWHM <= 1.3 um (thinnest plane)", f"{wave_default['fwhm']:.2f} um", f"{ref_fwhm:.2f} um",
         "yes" if wave_default["fwhm"] <= 1.3 else "no"],
        ["axial spot length <= 2.0 um", f"{wave_default['axial']:.2f} um", f"{ref_axial:.2f} um",
         "yes" if wave_default["axial"] <= 2.0 else "no"],
        ["lattice artefact no stronger than napari-LF's", f"{wave_default['lattice']:.4f}", f"{ref_lattice:.4f}",
         "yes" if wave_default["lattice"] <= ref_lattice else "no"],
        ["GUV <= 5 s including the PSF", f"{end_to_end_seconds['GUV 436 x 436']:.1f} s from the raw frame", "7 s + 52-102 s",
         "yes" if end_to_end_seconds["GUV 436 x 436"] <= 5 else "no"],
        ["2048 x 2048 frame <= 60 s", f"{end_to_end_seconds['sea urchin 2048 x 2048']:.1f} s from the raw frame", "-",
         "yes" if end_to_end_seconds["sea urchin 2048 x 2048"] <= 60 else "no"],
    ])
    text = f"""# Imaging modes: what accuracy costs in time

Generated by `python -m benchmarks.imaging_modes` on {machine()}.

**fast**: the paper's focal stack deconvolved in 3D with the ray model's shift-invariant PSF
(`reconstruct(mode="fast")`). **wave**: the light field deconvolved with the wave-optics light-field PSF
(Broxton et al. 2013; `core/imaging/wave_psf.py`, `wave_deconvolution.py`; `reconstruct(mode="wave")`,
`napari-vlfe reconstruct --mode wave`). Seconds run from the decoded light field to the volume and
include each mode's PSF (median of 3 after a warm-up; calibration, 0.3 s, is common to both and left out).

**GUV** (napari-LF's real sample, 28 x 28 lenslets, 60x/1.2): napari-LF's planes, 10 slices 1 um apart
from -4.5 to 4.5 um. Membrane FWHM: median over 72 radial lines of the FWHM across the ring (above each
line's minimum), in the thinnest plane. Axial spot: FWHM along z through the brightest spot (after a
1-voxel lateral Gaussian). r: Pearson correlation of the xy maximum projection with napari-LF 0.1.7's own
reconstruction (15 iterations, supersample 4; `tests/data/napari-lf-guv-reference/`), registered by phase
correlation. The same measures on napari-LF's volume: membrane **{ref_fwhm:.2f} um**, axial spot
**{ref_axial:.2f} um** (the issue measured 1.23 and 1.8 um with its own method; the numbers here all use
the one method above). napari-LF itself took 7 s for its PSF and 52-102 s for 15 iterations on a
2-core machine (its reference README).

**Synthetic**: 8 microspheres of 1.2-3 um diameter in a 20 x 20 lenslet field of the same optics,
rendered with the wave PSF at {RENDER_SUPERSAMPLE} voxels per lenslet (including spheres' light from
beyond the field of view), Poisson noise at 2000 photons in the brightest pixel. Error: relative L2
after the best scale against the spheres rasterised on each mode's grid.

{table}

![accuracy against time](imaging_modes.png)

{targets}

The end-to-end times are from the raw frame with calibration (table below), on metadata.txt's planes
(15 for GUV); the resolution figures are on napari-LF's planes, beside its volume.

Wave mode at its defaults (supersample 3, {DEFAULT_WAVE_ITERATIONS} iterations) on GUV: membrane
{wave_default['fwhm']:.2f} um, axial spot {wave_default['axial']:.2f} um, lattice artefact
{wave_default['lattice']:.4f} (napari-LF {ref_lattice:.4f}), in {wave_default['seconds']:.2f} s.

Lattice artefact: the share of the plane's varying power at the lenslet lattice's frequency and its
harmonics (`core.metrics.lattice_artefact`), in the worst plane. Wave mode smooths each plane by what
its depth's light-field sampling cannot hold (`lateral_sampling_um`: one sample per lenslet at the
native plane, finer away from it), which keeps the lattice below napari-LF's. It has a price, and
the synthetic column shows it: against the truth, the default's error is {aa_error:.3f} with the
smoothing and {plain_error:.3f} without ({DEFAULT_WAVE_ITERATIONS} iterations, supersample 3), because
small spheres near the native plane are smoothed with the lattice; without it the lattice on GUV is
{plain_lattice:.4f}, {plain_lattice / ref_lattice:.1f}x napari-LF's. `antialias=False`
(`wave_richardson_lucy`) gives the sharper, lattice-marked volume. Errors of different supersampling
are on different grids (a coarser grid is an easier truth), so compare them within a row family.

## From the raw frame, and at 2048 x 2048

`reconstruct(mode=...)` with calibration, on each data set's own metadata.txt planes and supersampling
(wave) or the fast mode's default (1); napari-LF's GUV and sea-urchin frames. The wave mode in
lateral tiles that exchange halos every iteration (`wave_richardson_lucy_dask`, equal to the whole
frame), its memory per worker against frame size and depth, and runs under memory limits are in
`docs/scaling.md`.

{end_to_end}
"""
    write_text_atomic(DOCS / "imaging_modes.md", text)
    print(text)


if __name__ == "__main__":
    main()
