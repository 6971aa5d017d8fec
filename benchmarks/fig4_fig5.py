"""Fig. 4 and Fig. 5 reproduced: the PSF of a light-field focus and its dependence on the lenslet pitch.

A mask that focuses on one point (per direction, the ray passing nearest it) is simulated on a
0.5 um grid with the ray model's ``diffraction`` effect (each pixel's beam: its cell of directions
widened by the aperture's far-field spread, and the lenslet aperture) and, at fewer depths, with the
``wave_optics`` effect (scalar angular-spectrum propagation); the FWHM of the focus is measured
laterally and axially across the focusable range, with the time each model takes.
Run: ``.venv/bin/python -m benchmarks.fig4_fig5`` (writes docs/fig4_fig5.md and two PNGs).
"""

from __future__ import annotations

import statistics
import time
import warnings

import numpy as np

from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.engine import light_field_focus_psf
from napari_vlfe.core.simulation.scene import EFFECTS

from ._common import DOCS, machine

PAPER_FIG4 = {125: {"lateral": (3.75, 3.3, 4.2), "axial": (5.1, 3.5, 7.2)},
              150: {"lateral": (4.5, 4.0, 5.2), "axial": (7.5, 6.4, 10.4)}}
OBJECTIVES = {"20x/0.75": (20, 0.75, 1.0), "40x/0.95": (40, 0.95, 1.0), "60x/1.40 oil": (60, 1.40, 1.515)}
RAY_DEPTHS = 21  # "the average FWHM over all axial distances": a dense, even sampling of F
WAVE_DEPTHS = 5
FIG5_DEPTHS = 21
# the ray model's quadrature: sub-rays per axis over each pixel's cell; Fig. 4's axial FWHM moves by
# a fifth from q = 3 to q = 8 (the convergence table below), so the figures use RAY_Q
RAY_Q = 8
CONVERGENCE_Q = (3, 5, 8)
TOLERANCE_PERCENT = 15


def side_for(mag, na, n, pitch_um):
    return OpticalSide(Objective(mag, na, n), MicrolensArray(pitch_um, pitch_um * mag / (2 * na)),
                       PixelDevice(13.7, 1024, 768, "dmd"), 470, name="illumination")


def sweep(side, depths, model="rays", q=None):
    """(z, lateral FWHM, axial FWHM, seconds) per focus depth; rays at ``q`` (default RAY_Q) sub-rays
    per pixel axis, wave optics at its effect's default."""
    half = side.focusable_range_um() / 2
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the focus scenes have no labels, hence no E: expected
        for z in depths:
            start = time.perf_counter()
            _, _, lateral, axial = light_field_focus_psf(side, z, half_extent_um=max(12.0, 0.6 * half), model=model,
                                                         directions_per_pixel=(q or RAY_Q) if model == "rays" else None)
            rows.append((z, lateral, axial, time.perf_counter() - start))
    return np.array(rows)


def focus_grid_size(side) -> int:
    """Voxels per axis of the simulated volume around a focus (see :func:`sweep`)."""
    return 2 * int(round(max(12.0, 0.6 * side.focusable_range_um() / 2) / 0.5)) + 1


def even_depths(side, n):
    half = side.focusable_range_um() / 2
    return np.linspace(-half, half, n)


def multiples_of_s(side):
    """Focus depths k S (S the smallest focus shift) inside the focusable range."""
    half, step = side.focusable_range_um() / 2, side.depth_of_field_um()
    n = int(np.floor(half / step + 1e-9))
    return np.arange(-n, n + 1) * step


def _summary(values):
    return f"{values.mean():.2f} ({values.min():.2f}-{values.max():.2f})"


def _deviation(ours, paper_mean):
    return 100 * (ours.mean() / paper_mean - 1)


def convergence():
    """Mean FWHM over RAY_DEPTHS even depths at each quadrature q of the ray model, Fig. 4's set-ups."""
    rows = []
    for pitch in (125, 150):
        side = side_for(40, 0.95, 1.0, pitch)
        paper = PAPER_FIG4[pitch]
        means = {q: sweep(side, even_depths(side, RAY_DEPTHS), q=q) for q in CONVERGENCE_Q}
        for kind, column in (("lateral", 1), ("axial", 2)):
            rows.append([f"m = {pitch} um", kind, f"{paper[kind][0]}"]
                        + [f"{means[q][:, column].mean():.2f} ({_deviation(means[q][:, column], paper[kind][0]):+.0f} %)"
                           for q in CONVERGENCE_Q])
        rows.append([f"m = {pitch} um", "time per focus (s, median)", ""]
                    + [f"{statistics.median(means[q][:, 3]):.3f}" for q in CONVERGENCE_Q])
    return rows


def fig4(plt):
    rows, sampling_rows, model_rows, deviation = [], [], [], {"lateral": [], "axial": []}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, pitch in zip(axes, (125, 150)):
        side = side_for(40, 0.95, 1.0, pitch)
        sweep(side, [0.0])  # compile and warm the kernels before timing
        data = sweep(side, even_depths(side, RAY_DEPTHS))
        at_s = sweep(side, multiples_of_s(side))
        wave_z = even_depths(side, WAVE_DEPTHS)
        rays_few = sweep(side, wave_z)
        wave = sweep(side, wave_z, "wave")
        ax.plot(data[:, 0], data[:, 1], "-", color="tab:blue", label="lateral FWHM, rays")
        ax.plot(data[:, 0], data[:, 2], "-", color="tab:red", label="axial FWHM, rays")
        ax.plot(wave[:, 0], wave[:, 1], "s", color="tab:blue", mfc="none", label="lateral, wave optics")
        ax.plot(wave[:, 0], wave[:, 2], "s", color="tab:red", mfc="none", label="axial, wave optics")
        paper = PAPER_FIG4[pitch]
        ax.axhspan(paper["lateral"][1], paper["lateral"][2], color="tab:blue", alpha=0.12, label="paper lateral range")
        ax.axhspan(paper["axial"][1], paper["axial"][2], color="tab:red", alpha=0.12, label="paper axial range")
        ax.set_xlabel("focus depth z (um)")
        ax.set_ylabel("FWHM (um)")
        ax.set_title(f"40x/0.95, m = {pitch} um, 470 nm, p = 13.7 um", fontsize=9)
        ax.legend(fontsize=6)
        for kind, column in (("lateral", 1), ("axial", 2)):
            mean, low, high = paper[kind]
            ours = data[:, column]
            deviation[kind].append(_deviation(ours, mean))
            rows.append([f"m = {pitch} um", kind, f"{mean} ({low}-{high})", _summary(ours),
                         f"{_deviation(ours, mean):+.0f} %"])
            sampling_rows.append([f"m = {pitch} um", kind, f"{mean}",
                                  f"{ours.mean():.2f} ({_deviation(ours, mean):+.0f} %)",
                                  f"{at_s[:, column].mean():.2f} ({_deviation(at_s[:, column], mean):+.0f} %)",
                                  f"{rays_few[:, column].mean():.2f} ({_deviation(rays_few[:, column], mean):+.0f} %)"])
            model_rows.append([f"m = {pitch} um", kind, f"{mean}", _summary(rays_few[:, column]),
                               f"{_deviation(rays_few[:, column], mean):+.0f} %", _summary(wave[:, column]),
                               f"{_deviation(wave[:, column], mean):+.0f} %"])
        t_rays, t_wave = statistics.median(rays_few[:, 3]), statistics.median(wave[:, 3])
        model_rows.append([f"m = {pitch} um", "time per focus (s, median)", "", f"{t_rays:.3f}", "", f"{t_wave:.1f}",
                           f"{t_wave / t_rays:.0f}x the rays"])
    fig.suptitle("Fig. 4 reproduced: FWHM of a light-field focus across the focusable range "
                 "(lines: rays; squares: wave optics)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, DOCS / "fig4_psf.png")
    return rows, sampling_rows, model_rows, deviation


def fig5(plt):
    pitches = [75, 100, 125, 150, 200, 250, 300]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    rows = []
    for name, (mag, na, n) in OBJECTIVES.items():
        lateral, axial, focusable, fov = [], [], [], []
        for pitch in pitches:
            side = side_for(mag, na, n, pitch)
            data = sweep(side, even_depths(side, FIG5_DEPTHS))
            lateral.append(data[:, 1].mean())
            axial.append(data[:, 2].mean())
            focusable.append(side.focusable_range_um())
            fov.append(side.sampling().field_of_view_um[0])
            rows.append([name, str(pitch), f"{lateral[-1]:.2f}", f"{axial[-1]:.2f}", f"{focusable[-1]:.1f}",
                         f"{fov[-1]:.0f} x {side.sampling().field_of_view_um[1]:.0f}"])
        for ax, values in zip(axes, (lateral, axial, focusable, fov)):
            ax.plot(pitches, values, "o-", label=name)
    for ax, label in zip(axes, ("mean lateral FWHM (um)", "mean axial FWHM (um)", "focusable range F (um)",
                                "field of view, width (um)")):
        ax.set_xlabel("microlens pitch m (um)")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=7)
    fig.suptitle("Fig. 5 reproduced: resolution, focusable range and field of view against the lenslet pitch "
                 "(470 nm, p = 13.7 um)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, DOCS / "fig5_pitch.png")
    return rows


def main() -> None:
    plt = _pyplot()
    q_rays = RAY_Q
    q_wave = EFFECTS["wave_optics"]["directions_per_pixel"]
    fig4_rows, sampling_rows, model_rows, deviation = fig4(plt)
    fig5_rows = fig5(plt)
    convergence_rows = convergence()

    def deviation_text(kind):
        return " and ".join(f"{v:+.0f} %" for v in deviation[kind]) + " (m = 125 and 150 um)"

    volumes = ", ".join(f"{focus_grid_size(side_for(40, 0.95, 1.0, m))}^3 voxels at m = {m} um" for m in (125, 150))
    within = all(abs(v) <= TOLERANCE_PERCENT for values in deviation.values() for v in values)
    text = f"""# Fig. 4 and Fig. 5 reproduced

Generated by `python -m benchmarks.fig4_fig5` on {machine()}.

Model: a mask focusing on one point (for each of the U x U directions inside the NA, the ray
passing nearest the point), simulated on a 0.5 um grid. **Rays** (the `diffraction` effect of
`core/simulation/engine.py`): each lit pixel is a beam, its cell of direction cosines (a square of
side 2 NA / (n U), mapped to slopes by the 2D sine condition, so oblique beams are wider) widened by
the far-field spread of the lenslet aperture (sinc^2 of a square of side d = m / M, as a Gaussian of
the same FWHM), covered by {q_rays} x {q_rays} sub-rays walked with the exact traversal, and every
plane convolved with the aperture (a box of width d), integrated over voxels. **Wave optics** (the
`wave_optics` effect, `core/simulation/wave.py`): each pixel's tilted plane wave through its
lenslet's aperture, propagated by the angular spectrum through the objective's pupil, incoherent
over pixels and over {q_wave} x {q_wave} points across each pixel. No factor is fitted to the paper.
FWHM through the brightest voxel (lateral: mean of x and y).

## Fig. 4: 40x/0.95 NA, 470 nm, p = 13.7 um

![Fig. 4](fig4_psf.png)

Rays ({q_rays} x {q_rays} sub-rays per pixel), {RAY_DEPTHS} focus depths evenly over the focusable range F:

{format_markdown_table(["lenslets", "FWHM", "paper: mean (range)", "here: mean (range)", "deviation of the mean"], fig4_rows)}

**Quadrature.** The ray model's figures depend on its sub-rays per pixel axis q (the simulator's
`diffraction` default is {EFFECTS["diffraction"]["directions_per_pixel"]}, for speed); the means over the same {RAY_DEPTHS} depths at each q,
against the paper's mean:

{format_markdown_table(["lenslets", "FWHM", "paper"] + [f"q = {q}" for q in CONVERGENCE_Q], convergence_rows)}

**Deviations.** The mean lateral FWHM deviates from the paper's by {deviation_text("lateral")}, the mean
axial FWHM by {deviation_text("axial")}: {"each within" if within else "not all within"} the
{TOLERANCE_PERCENT} % the model is held to. The paper averages "over all axial distances" without
saying which; the mean depends on that sampling, because a focus is sharpest where many rays cross
(near multiples of the smallest focus shift S) and longest near the ends of F:

{format_markdown_table(["lenslets", "FWHM", "paper", f"{RAY_DEPTHS} even depths", "depths k S", f"{WAVE_DEPTHS} even depths"], sampling_rows)}

## Rays against wave optics: what accuracy costs in time

The same {WAVE_DEPTHS} focus depths with both models; time per focus is the median over the depths
of one simulated volume ({volumes}), on this machine:

{format_markdown_table(["lenslets", "FWHM", "paper", "rays: mean (range)", "rays vs paper", "wave optics: mean (range)", "wave vs paper"], model_rows)}

The ray model's beam is the geometric pixel tube plus the aperture's far-field spread as a Gaussian;
wave optics keeps the aperture's fringes and the interference within each beam. Wave optics costs one
2D FFT per direction, point of a pixel and plane, on windows that grow with the distance from the
native plane.

## Fig. 5: against the lenslet pitch (20x/0.75, 40x/0.95, 60x/1.40 oil)

![Fig. 5](fig5_pitch.png)

Rays, {FIG5_DEPTHS} focus depths evenly over F for each set-up:

{format_markdown_table(["objective", "m (um)", "mean lateral FWHM (um)", "mean axial FWHM (um)", "F (um)", "FOV (um)"], fig5_rows)}

The trends of the paper's Fig. 5 hold: a smaller pitch gives finer lateral and axial resolution and a
strongly reduced focusable range F; the field of view is set by the DMD and the magnification. The
paper gives Fig. 5's values only as plots (no numbers in its text) apart from the 40x points of
Fig. 4 above, so the comparison there is by trend.
"""
    write_text_atomic(DOCS / "fig4_fig5.md", text)
    print(text)


if __name__ == "__main__":
    main()
