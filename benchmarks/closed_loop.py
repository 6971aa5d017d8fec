"""The closed loop through Micro-Manager devices: predicted against measured contrast over the
iterations (and the simulated microscope's truth beside both), the time of every stage, the
calibration T through the devices, and the evidence for the NWB decision.

Run: ``.venv/bin/python -m benchmarks.closed_loop`` (writes docs/closed_loop.md, closed_loop.png).
"""

from __future__ import annotations

import json
import logging
import statistics
import subprocess
import sys
import time

import numpy as np

from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.closed_loop import ANALYSIS_STAGES, COMPUTE_STAGES, DEVICE_STAGES, LoopSetup, run_closed_loop
from napari_vlfe.core.illumination.structured_light import fit_misalignment
from napari_vlfe.core.io.atomic import atomic_path, write_text_atomic
from napari_vlfe.device import mm

from ._common import DOCS, machine

TARGET_COMPUTE_MS = 100.0  # the budget: the loop is camera-bound
BUSY_TARGET_MS = 60.0  # issue 35: the computation's median beside one busy neighbour process
_NEIGHBOUR = "while True:\n    pass"
REPORT_PERIOD_S = 1e-3  # full-speed USB HID: one 64-byte interrupt report per 1 ms frame


def _truth(world, result, k):
    """The microscope's own excitation of the objects the loop lit and spared at iteration k."""
    frame = 2 * k + 1  # iteration k's re-recording is the sample's frame 2k + 1
    grid = result.grid
    axes = [np.clip(np.rint((world.grid.axis_um(a) - grid.origin_um[a]) / grid.spacing_um[a]).astype(int), 0,
                    grid.shape[a] - 1) for a in range(3)]
    labels = result.labels[k][np.ix_(*axes)]
    objects = world.objects(frame)
    classes = {}
    for o in range(1, int(objects.max()) + 1):
        counts = np.bincount(labels[objects == o], minlength=3)
        classes[o] = int(np.argmax(counts[1:]) + 1) if counts[1:].sum() else 0
    lit = world.true_illumination(result.patterns[k] / 255.0, frame)
    wide = world.true_illumination(np.ones(result.patterns[k].shape), frame)
    out = []
    for cls in (1, 2):
        where = np.isin(objects, [o for o, c in classes.items() if c == cls])
        out.append(float(lit[where].sum() / wide[where].sum()) if where.any() else 0.0)
    return out


def _ndx_evidence(pip_dry_run: bool = True) -> list[str]:
    """What pip's resolver says about adding ndx-patterned-ogen to this environment (dry run)."""
    import importlib.metadata as md

    lines = []
    for package in ("pymmcore-plus", "ome-writers", "pynwb", "numpy"):
        try:
            requires = [r for r in (md.requires(package) or []) if r.lower().startswith(("numpy", "ome-writers"))
                        and "extra ==" not in r]
            lines.append(f"- installed `{package}` {md.version(package)}" + (f", requires {', '.join(f'`{r}`' for r in requires)}"
                                                                         if requires else ""))
        except md.PackageNotFoundError:
            lines.append(f"- `{package}`: not installed")
    if not pip_dry_run:
        lines.append("- pip's dry run of `ndx-patterned-ogen` was not asked for in this run")
        return lines
    try:
        report = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--quiet", "--report", "-",
                                 "ndx-patterned-ogen"], capture_output=True, text=True, timeout=300)
        data = json.loads(report.stdout)
        found = False
        for item in data.get("install", []):
            meta = item.get("metadata", {})
            name, version = meta.get("name"), meta.get("version")
            if name and name.lower() in ("ndx-patterned-ogen", "numpy"):
                pins = [r for r in meta.get("requires_dist", []) if r.lower().startswith("numpy")]
                lines.append(f"- `pip install --dry-run ndx-patterned-ogen` would install `{name}` {version}"
                             + (f" (it requires {', '.join(f'`{r}`' for r in pins)})" if pins else ""))
                found = True
        if not found:
            lines.append(f"- pip's dry run of `ndx-patterned-ogen` gave no install plan (exit {report.returncode})")
    except (OSError, ValueError, subprocess.SubprocessError) as exc:
        lines.append(f"- pip's dry run of `ndx-patterned-ogen` could not be made here ({type(exc).__name__})")
    return lines


def bench_closed_loop(docs=DOCS, iterations: int = 10, pip_dry_run: bool = True) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)
    setup, world = mm.guv_scale_microscope()
    core, slm, camera = mm.simulated_core(world)
    white = world.white()
    core.setProperty(mm.CAMERA_LABEL, "sample", "mirror")
    start = time.perf_counter()
    grid, measured = mm.calibrate_core(core, setup, white)
    calibration_wall = time.perf_counter() - start
    fit = fit_misalignment(measured.calibration)
    core.unloadAllDevices()
    runs = {}
    for strategy in ("S2", "S1"):
        core, slm, camera = mm.simulated_core(world)  # a fresh camera: the sample starts at frame 0
        loop_setup = LoopSetup(setup.imaging, setup.illumination, grid, measured.calibration, white=white,
                               strategy=strategy)
        start = time.perf_counter()
        result = run_closed_loop(core, loop_setup, iterations)
        wall = time.perf_counter() - start
        uploads = float(core.getProperty(mm.SLM_LABEL, "usb_reports"))
        truth = [_truth(world, result, k) for k in range(iterations)]
        runs[strategy] = (result, wall, truth, uploads)
        core.unloadAllDevices()
    # S2 again beside one CPU-bound neighbour process (a shared machine), with the default threads
    neighbour = subprocess.Popen([sys.executable, "-c", _NEIGHBOUR])
    try:
        time.sleep(0.5)  # running when the loop starts
        core, slm, camera = mm.simulated_core(world)
        busy = run_closed_loop(core, LoopSetup(setup.imaging, setup.illumination, grid, measured.calibration,
                                               white=white, strategy="S2"), iterations)
        core.unloadAllDevices()
    finally:
        neighbour.kill()
        neighbour.wait()
    busy_compute = [1000 * r.compute_s for r in busy.records[1:]]

    sections = []
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, strategy in zip(axes[:2], runs):
        result, _, truth, _ = runs[strategy]
        k = np.arange(iterations)
        ax.semilogy(k, [r.predicted_contrast for r in result.records], "o-", label="predicted (simulator, fitted T)")
        ax.semilogy(k, [r.measured_contrast for r in result.records], "s-", label="measured (re-recorded light field)")
        ax.semilogy(k, [e / n if n > 0 else np.nan for e, n in truth], "^--", label="truth (the microscope's own)")
        ax.set_xlabel("iteration")
        ax.set_ylabel("contrast E / N")
        ax.set_title(f"{strategy}: targets drifting {np.linalg.norm(world.drift_um_per_frame):.2f} um per frame")
        ax.legend(fontsize=8)
    stages = COMPUTE_STAGES + DEVICE_STAGES + ANALYSIS_STAGES
    result = runs["S2"][0]
    warm = result.records[1:]
    medians = [1000 * statistics.median(r.timings_s[s] for r in warm) for s in stages]
    colours = ["tab:blue"] * len(COMPUTE_STAGES) + ["tab:grey"] * len(DEVICE_STAGES) + ["tab:orange"] * len(ANALYSIS_STAGES)
    axes[2].barh(list(stages)[::-1], medians[::-1], color=colours[::-1])
    axes[2].axvline(TARGET_COMPUTE_MS, color="k", ls=":", lw=1)
    axes[2].set_xscale("log")
    axes[2].set_xlabel("median time per iteration (ms), S2, iterations 2-10")
    axes[2].set_title("before projection (blue), devices (grey), after (orange)", fontsize=10)
    fig.tight_layout()
    with atomic_path(docs / "closed_loop.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)

    for strategy, (result, wall, truth, _) in runs.items():
        header, rows = result.table()
        keep = [0, 1, 2, 3, 4, 5]
        table_rows = [[row[i] for i in keep] + [f"{e / n:.3g}" if n > 0 else "inf", f"{e:.3f}", f"{n:.4f}"]
                      for row, (e, n) in zip(rows, truth)]
        table = format_markdown_table([header[i] for i in keep] + ["truth E/N", "truth E", "truth N"], table_rows)
        ratios = [r.measured_contrast / r.predicted_contrast for r in result.records]
        n_ratio = [n / r.predicted_n for r, (_, n) in zip(result.records, truth) if r.predicted_n > 0]
        e_ratio = [e / r.predicted_e for r, (e, _) in zip(result.records, truth) if r.predicted_e > 0]
        sections.append(f"### {strategy}, {iterations} iterations ({wall:.1f} s of wall time in all)\n\n{table}\n\n"
                        f"Measured over predicted contrast: median {statistics.median(ratios):.2f}, range "
                        f"{min(ratios):.2f} to {max(ratios):.2f}. True over predicted excitation: E "
                        f"{statistics.median(e_ratio):.2f}, N {statistics.median(n_ratio):.2f} (medians; the prediction "
                        f"runs on the loop's {result.grid.shape[0]}-plane reconstruction grid, the truth on the "
                        f"microscope's {world.grid.shape[0]} planes).\n")
    timing_rows = []
    for s, m in zip(stages, medians):
        kind = "computation" if s in COMPUTE_STAGES else "device" if s in DEVICE_STAGES else "after projection"
        cold = 1000 * result.records[0].timings_s[s]
        timing_rows.append([s, kind, f"{m:.1f}", f"{cold:.1f}"])
    compute = [1000 * r.compute_s for r in warm]
    met = "met" if statistics.median(compute) <= TARGET_COMPUTE_MS else "not met"
    usb_reports = runs["S2"][3]
    ndx = "\n".join(_ndx_evidence(pip_dry_run))
    text = f"""# The closed loop through Micro-Manager devices

Generated by `python -m benchmarks.closed_loop` on {machine()}. Devices: a real pymmcore-plus
`UniMMCore` holding the project's DLPC900 SLM device (on the virtual controller over pyusb) and the
simulated light-field camera, at the GUV recording's scale ({setup.imaging.name} side
{measured.calibration.imaging.n_t} x {measured.calibration.imaging.n_s} lenslets of
{measured.calibration.imaging.n_directions} x {measured.calibration.imaging.n_directions} pixels; the paper's 60x DMD path,
{measured.calibration.illumination.n_s} x {measured.calibration.illumination.n_t} lenslets of
{measured.calibration.illumination.n_directions} x {measured.calibration.illumination.n_directions} mirrors on a 1920 x 1080 DLP6500).
The sample: {len(world.radii_um)} vesicles (radius {world.radii_um.min():.1f} to {world.radii_um.max():.1f} um)
drifting ({', '.join(f'{v:g}' for v in world.drift_um_per_frame)}) um (z, y, x) per camera frame, under an
illumination path shifted ({world.misalignment.shift_um[0]:g}, {world.misalignment.shift_um[1]:g}) um and scaled
{world.misalignment.scale:g} against the imaging path, with diffraction and camera noise.

![predicted, measured and true contrast over the iterations; time per stage](closed_loop.png)

## Predicted against measured contrast

Per iteration: the loop records under wide-field light, reconstructs ({result.setup.n_iter} Richardson-Lucy
iterations), follows its targets by phase correlation, casts the mask on the imaging rays, maps it
through T onto the mirrors, projects it, re-records, and measures each class's excitation as
fluorescence under the mask over fluorescence under wide-field light ({result.setup.measure_n_iter} iterations for both).
The prediction simulates the mask the mirrors show through the calibration's fitted geometry; the
truth is the simulated microscope's own illumination of its own objects (finer grid, true
misalignment), which the loop never sees. Every other object from the brightest is E, the rest N.

{chr(10).join(sections)}
The stated tolerance of `tests/core/test_closed_loop.py` (S1, ten iterations): measured contrast within
30 % of the prediction and E's excitation within 0.06 of it, every iteration. With S2, N gets well under 1 %
of its wide-field light, and the measured contrast, a ratio over that faint N signal, reads higher than
predicted and true: the reconstruction does not resolve light that faint on N (it is near the camera
noise), so S2's measured contrast overstates how dark N is; at that level the prediction is the
closer estimate of N (the truth columns show by how much).

## Time per stage (S2; median of iterations 2 to {iterations}, and the first, cold)

{format_markdown_table(["stage", "kind", "median (ms)", "first iteration (ms)"], timing_rows)}

Computation before the projection (reconstruct, register, mask, frame): median {statistics.median(compute):.1f} ms,
at most {max(compute):.1f} ms against the target of {TARGET_COMPUTE_MS:g} ms: **{met}**. The first iteration also
computes the focal-stack PSF and loads the numba kernels. Beside one busy neighbour (a CPU-bound
process started before the loop, default threads): median {statistics.median(busy_compute):.1f} ms, at most
{max(busy_compute):.1f} ms, against the target of {BUSY_TARGET_MS:g} ms (median):
**{'met' if statistics.median(busy_compute) <= BUSY_TARGET_MS else 'not met'}**. The device stages are what the simulated pair
costs here: `project` is the virtual controller receiving and decoding the USB stream
({usb_reports:.0f} HID reports for the last pattern); a real DLPC900 takes at full-speed USB HID one 64-byte
report per millisecond, about {usb_reports * REPORT_PERIOD_S:.1f} s per uploaded pattern (an estimate from the
report count, not measured on hardware), so with real hardware the loop is upload-bound unless patterns
go over the video port. `record` and `rerecord` are the simulated camera rendering a frame.

## The calibration T through the devices

{measured.n_patterns} patterns (the all-on pattern, then each Gray-code bit of s, t, u, v and its inverse) put
into the SLM's pattern LUT as one triggered sequence, stepped by the camera's frames:

{format_markdown_table(["upload (s)", "capture (s)", "camera-bound (s)", "decode (s)", "wall (s)", "imaging rays mapped"],
                       [[f"{measured.upload_s:.2f}", f"{measured.capture_s:.2f}", f"{measured.camera_bound_s:.2f}",
                         f"{measured.decode_s:.2f}", f"{calibration_wall:.2f}",
                         f"{100 * measured.calibration.fraction_mapped:.1f} %"]])}

Camera-bound is {measured.n_patterns} patterns at the camera's {measured.camera_bound_s / measured.n_patterns * 1000:g} ms exposure;
capture is longer because the simulated camera renders each frame. Fitted misalignment: shift
({fit.shift_um[0]:.3f}, {fit.shift_um[1]:.3f}) um, rotation {fit.rotation_deg:.3f} deg, scale {fit.scale:.4f};
the truth: ({world.misalignment.shift_um[0]:g}, {world.misalignment.shift_um[1]:g}) um, {world.misalignment.rotation_deg:g} deg,
{world.misalignment.scale:g}. Only a quarter of the imaging rays see an illumination ray: the DMD's lenslets are
{setup.illumination.lateral_sample_spacing_um:.2f} um in the sample, the camera's {setup.imaging.lateral_sample_spacing_um:.2f} um,
and T maps each illumination ray to the imaging rays it lands on; every illumination ray inside the field
of view takes its mask value from them.

## NWB records: the decision

The loop's records are written with NWB's core types only: `OptogeneticStimulusSite` for the light-field
excitation path, an `OptogeneticSeries` of each pattern's power, the DMD patterns as an `Images`
set in `stimulus_template` (each distinct pattern once) with an `IndexSeries` of which was shown when, and a `photostimulation` `TimeIntervals` table with one row per pattern (start, stop,
pattern index, exposure, targeted and spared object ids, predicted and measured contrast). The
`ndx-patterned-ogen` extension was left out because it cannot join this environment as it is:

{ndx}

pymmcore-plus is what runs the devices, so numpy 2 stays; the extension's containers
(`PatternedOptogeneticStimulusSite`, `OptogeneticStimulusTarget`, `PatternedOptogeneticStimulusTable`) map onto
the core types above one for one (site, target ids in the table, one row per stimulus), so a
conversion is possible once the extension admits numpy 2. `make test` installs pymmcore-plus, pynwb,
pymmcore-widgets and napari-micromanager in one environment, and the tests read back every NWB file they write with pynwb.
"""
    write_text_atomic(docs / "closed_loop.md", text)
    return text


def main() -> None:
    print(bench_closed_loop())


if __name__ == "__main__":
    main()
