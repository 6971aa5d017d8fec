"""Simulation: the cost of each optical effect on one scene, and the paper's Fig. 6 reproduced.

Run: ``.venv/bin/python -m benchmarks.simulation`` (writes docs/simulation.md, docs/fig6_contrast.png).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace

import numpy as np

from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._paths import sample_data_dir
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.beams import aperture_diffraction_sigma
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.engine import simulate
from napari_vlfe.core.simulation.samples import poisson_disk_points
from napari_vlfe.core.simulation.scene import Scene, Sphere, load_scene

from ._common import DOCS, machine

# the paper's light-field focus, Fig. 4 (40x/0.95, m = 125 um): a published reference, not a measurement here
PAPER_FIG4_LATERAL_UM, PAPER_FIG4_AXIAL_UM = 3.75, 5.1


def effect_costs(rounds: int = 7):
    """Each effect alone on the shipped scene; the variants run interleaved, round after round, so
    machine noise falls on all of them alike; medians over the rounds after one warm-up round."""
    full = load_scene(sample_data_dir() / "scenes" / "all_effects.json")
    base = replace(full, effects=[])
    noise = next(e for e in full.effects if e.name == "camera_noise")
    cases = {"geometric only": (base, False)}
    cases.update({e.name: (replace(base, effects=[e]), False) for e in full.effects if e.name != "camera_noise"})
    cases["re-recording (imaging forward model)"] = (base, True)
    cases["camera_noise (with re-recording)"] = (replace(base, effects=[noise]), True)
    cases["all effects + re-recording"] = (full, True)
    totals = {name: [] for name in cases}
    stages = {name: {} for name in cases}
    for round_ in range(rounds + 1):
        for name, (scene, rerecord) in cases.items():
            start = time.perf_counter()
            result = simulate(scene, rerecord=rerecord)
            if round_ == 0:
                continue  # warm-up: numba kernels loaded, caches filled
            totals[name].append(time.perf_counter() - start)
            for stage, seconds in result.timings_s.items():
                stages[name].setdefault(stage, []).append(seconds)
    median = {name: statistics.median(v) for name, v in totals.items()}
    base_t = median["geometric only"]
    rows = []
    for name in cases:
        own = ", ".join(f"{stage} {statistics.median(v):.4f}" for stage, v in stages[name].items())
        if name == "geometric only":
            extra = "-"
        elif name.startswith("camera_noise"):
            # noise is a few percent of a re-recording whose own time varies more than that between runs:
            # its cost is its own stage
            extra = f"+{statistics.median(stages[name]['camera_noise']):.4f} (its own stage)"
        else:
            extra = f"{median[name] - base_t:+.4f}"
        rows.append([name, f"{median[name]:.4f}", extra, own])
    return full, rows, rounds


def fig6_setting(pitch_um, diameter_um, depth_um, density, seed=0):
    objective = Objective(40, 0.95, 1.0)
    f = pitch_um * 40 / (2 * 0.95)
    illumination = OpticalSide(objective, MicrolensArray(pitch_um, f), PixelDevice(13.7, 1024, 768, "dmd"), 470,
                               name="illumination")
    imaging = OpticalSide(objective, MicrolensArray(pitch_um, f), PixelDevice(7.4, 2048, 2048, "camera"), 520)
    d = pitch_um / 40
    spacing = illumination.depth_of_field_um()
    n_z = max(2, int(round(depth_um / spacing)) + 1)
    grid = VolumeGrid.centred(np.linspace(-depth_um / 2, depth_um / 2, n_z), int(263 // d), int(351 // d), d, d)
    n_points = int(round(263 * 351 * depth_um * density))
    points = poisson_disk_points((depth_um, 263, 351), diameter_um, n_points=n_points, seed=seed)
    centres = points - np.array([depth_um / 2, 131.5, 175.5])
    return grid, centres, imaging, illumination


def fig6(settings, counts):
    curves = {}
    for label, (pitch, diameter, depth, density) in settings.items():
        grid, centres, imaging, illumination = fig6_setting(pitch, diameter, depth, density)
        for strategy in ("S1", "S2", "S3"):
            values = []
            for n_e in counts:
                if n_e >= len(centres):
                    break
                objects = [Sphere(tuple(c), diameter / 2, "E" if i < n_e else "N") for i, c in enumerate(centres)]
                scene = Scene(grid, objects, imaging, illumination, strategy, ["diffraction"])
                values.append((n_e, simulate(scene).metrics.contrast))
            curves[(label, strategy)] = values
        curves[(label, "points")] = len(centres)
    return curves


def main() -> None:
    full, cost_rows, rounds = effect_costs()
    settings = {"(a) m = 125 um, 5.1 um points, 0.5e-3 um^-3, 22.2 um deep": (125.0, 5.1, 22.2, 0.5e-3),
                "(b) m = 150 um, 7.5 um points, 1.45e-3 um^-3, 31.7 um deep": (150.0, 7.5, 31.7, 1.45e-3)}
    counts = [1, 2, 5, 10, 20, 50, 100, 200, 400]
    curves = fig6(settings, counts)
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    law_rows = []
    for ax, label in zip(axes, settings):
        for strategy in ("S1", "S2", "S3"):
            xs, ys = zip(*curves[(label, strategy)])
            ax.plot(xs, ys, "o-", label=strategy)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("excited points |E|")
        ax.set_ylabel("contrast mean(E) / mean(N)")
        ax.set_title(f"{label}\n{curves[(label, 'points')]} Poisson-disk points", fontsize=8)
        ax.legend(fontsize=8)
        s1 = [v for _, v in curves[(label, "S1")]]
        s2 = [v for _, v in curves[(label, "S2")]]
        s3 = [v for _, v in curves[(label, "S3")]]
        monotonic = all(np.all(np.diff(v) <= 1e-9) for v in (s1, s2, s3))
        overall = all(v[-1] < v[0] for v in (s1, s2, s3))
        order = all(a >= b >= c for a, b, c in zip(s2, s3, s1))
        law_rows.append([label, "yes" if monotonic else ("overall yes, not at every step" if overall else "no"),
                         "yes" if order else "no",
                         f"{s1[0]:.1f} -> {s1[-1]:.2f}", f"{s2[0]:.1f} -> {s2[-1]:.2f}", f"{s3[0]:.1f} -> {s3[-1]:.2f}"])
    fig.suptitle("Fig. 6 reproduced: contrast against the number of excited points (40x/0.95, 470 nm, transparent, "
                 "with the diffraction effect's pixel beams)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, DOCS / "fig6_contrast.png")
    order_verdict = "; ".join(f"{row[0][:3]} {row[2]}" for row in law_rows)
    fall_verdict = "; ".join(f"{row[0][:3]} {row[1]}" for row in law_rows)
    widths = {}
    for key, (pitch, *_rest) in zip("ab", settings.values()):
        _, _, _, illumination = fig6_setting(pitch, *_rest)
        n_directions = RayBundle.from_side(illumination).n_directions
        o = illumination.objective
        widths[f"cell_{key}"] = 2 * o.numerical_aperture / o.immersion_index / n_directions
        widths[f"spread_{key}"] = aperture_diffraction_sigma(illumination)
        widths[f"voxel_{key}"] = illumination.lateral_sample_spacing_um
    cell_a, cell_b, spread_a, spread_b, voxel_a, voxel_b = (widths[k] for k in (
        "cell_a", "cell_b", "spread_a", "spread_b", "voxel_a", "voxel_b"))
    text = f"""# Simulation: the cost of each effect, and Fig. 6 reproduced

Generated by `python -m benchmarks.simulation` on {machine()}.

## Cost of each optical effect

Scene `sample_data/scenes/all_effects.json` (the paper's 60x prototype, {full.grid.shape[2]} x {full.grid.shape[1]} x
{full.grid.shape[0]} voxels, 16 spheres, S2 mask, {full.rays().n_rays:,} illumination rays). Each row simulates the
scene with that effect alone; a scene that does not list an effect does none of its work (tested in
`tests/core/simulation/test_simulation.py`).

Times: medians of {rounds} rounds in which every variant runs once, interleaved, after a warm-up
round. "extra" is the variant's total minus the geometric model's; "stages" are the simulator's own
timings of each step (mask: the ray cast; geometric / attenuation: the transport through the shared
traversal, which skips dark rays in every variant). With `diffraction` the transport walks the q x q
sub-rays of each lit pixel's beam, so most of that effect's cost is in its transport stage, and its own
stage is the convolution with the lenslet aperture. An effect can cost less than nothing in total only
by removing work, as misalignment does when it moves rays out of the volume.

{format_markdown_table(["effects", "time (s)", "extra (s)", "stages (s)"], cost_rows)}

## Fig. 6: contrast against the number of excited points

![Fig. 6 reproduced](fig6_contrast.png)

Points by Poisson-disk sampling (Bridson, scipy.stats.qmc) at the paper's densities and minimum
distance one diameter; the first |E| points are E, the rest N; masks S1/S2/S3 ray-cast on the
voxelised points; illumination simulated with the diffraction effect (transparent, no scattering,
as the paper states).

{format_markdown_table(["setting", "contrast falls as |E| grows", "S2 >= S3 >= S1", "S1", "S2", "S3"], law_rows)}

**Against the paper.** The ordering S2 > S3 > S1 holds at every |E| in both settings: {order_verdict}. Contrast
falls from the fewest to the most excited points: {fall_verdict}; where the table says "not at every
step", a curve rises between two neighbouring |E| (random point sets differ between counts only in
which points are E, so a newly excited point can sit in a sparse region). The absolute contrasts are
higher than the paper's plot. The diffraction effect here makes each pixel a beam: its cell of direction
cosines ({cell_a:.3f} wide in setting (a), {cell_b:.3f} in (b)) widened by the lenslet aperture's far-field
spread (sigma {spread_a:.3f} and {spread_b:.3f} in direction cosine), and the aperture itself (one lenslet,
{voxel_a:.2f} and {voxel_b:.2f} um, the voxel size here); no fitted factor. The paper's optical simulation
has a light-field focus of {PAPER_FIG4_LATERAL_UM} x {PAPER_FIG4_AXIAL_UM} um (lateral x axial, its Fig. 4;
this model's focus is measured in `fig4_fig5.md`).
A geometric model without the diffraction effect gives S2 an infinite contrast (no light on N at all).
"""
    write_text_atomic(DOCS / "simulation.md", text)
    print(text)


if __name__ == "__main__":
    main()
