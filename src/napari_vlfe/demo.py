"""The headless demo: every stage built so far, run on the shipped sample, written to ``out/``.

``make demo`` and ``napari-vlfe demo`` run :func:`run_demo`. Each stage writes its files and adds
a section to ``out/report.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_vlfe._paths import sample_data_dir
from napari_vlfe._tables import format_markdown_table, sampling_rows, sampling_table_text
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.io.volume_io import write_tiff
from napari_vlfe.core.metrics import format_contrast
from napari_vlfe.core.progress import ProgressCallback, report


@dataclass
class DemoContext:
    out: Path
    progress: ProgressCallback = None
    sections: list[str] = field(default_factory=list)
    timings: list[tuple[str, float]] = field(default_factory=list)
    state: dict = field(default_factory=dict)

    def section(self, title: str, body: str) -> None:
        self.sections.append(f"## {title}\n\n{body.strip()}\n")


def _stage_setup(ctx: DemoContext) -> None:
    from napari_vlfe.core.optics.setup_io import load_setup

    guv = sample_data_dir() / "guv"
    setup = load_setup(guv / "setup.json")
    ctx.state["setup"] = setup
    print(setup.description)
    print(sampling_table_text(setup))
    header, rows = sampling_rows(setup)
    ctx.section("Optical set-up and sampling (GUV sample)", setup.description + "\n\n" + format_markdown_table(header, rows))


def _stage_raw_nominal_grid(ctx: DemoContext) -> None:
    from napari_vlfe._figures import raw_with_grid
    from napari_vlfe.core.imaging.raw_io import read_raw_image
    from napari_vlfe.core.optics.rays import lenslet_offsets

    guv = sample_data_dir() / "guv"
    raw = read_raw_image(guv / "Lightfield_GUVExperim1.tif").astype(np.float32)
    side = ctx.state["setup"].imaging
    pitch = side.lenslet_pitch_px
    # The nominal grid: pitch m/p from the optics, no rotation, centred on the sensor.
    n_y, n_x = int(raw.shape[0] // pitch), int(raw.shape[1] // pitch)
    cy, cx = (raw.shape[0] - 1) / 2, (raw.shape[1] - 1) / 2
    xs = cx + lenslet_offsets(n_x, pitch)
    ys = cy + lenslet_offsets(n_y, pitch)
    centres = np.stack(np.meshgrid(xs, ys), axis=-1)
    path = raw_with_grid(raw, centres, pitch, f"GUV raw light field with the nominal lenslet grid (m/p = {pitch:.3f} px)",
                         ctx.out / "raw_nominal_grid.png")
    ctx.section("Raw image", f"Raw GUV frame {raw.shape[1]} x {raw.shape[0]} px with the nominal {n_x} x {n_y} lenslet "
                f"grid (pitch m/p = {pitch:.3f} px): `{path.name}`.")


def _stage_guv_imaging(ctx: DemoContext) -> None:
    from napari_vlfe._figures import perspective_montage, raw_with_grid, volume_montage
    from napari_vlfe.core.imaging.calibration import save_lenslet_grid
    from napari_vlfe.core.imaging.lightfield import perspective_views
    from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
    from napari_vlfe.core.io.volume_io import write_ome_tiff

    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, progress=ctx.progress)
    grid = result.lenslet_grid
    save_lenslet_grid(grid, ctx.out / "guv_lenslet_grid.json")
    raw_with_grid(sample.white.astype(np.float32), grid.centres_xy(), grid.pitch_px,
                  f"GUV white image with the fitted grid: pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, "
                  f"rotation {grid.rotation_deg:+.3f} deg, centroids within {grid.centroid_max_px:.2f} px",
                  ctx.out / "guv_calibration.png", rotation_deg=grid.rotation_deg)
    raw_with_grid(sample.raw.astype(np.float32), grid.centres_xy(), grid.pitch_px,
                  "GUV raw light field with the fitted lenslet grid", ctx.out / "guv_raw_grid.png",
                  rotation_deg=grid.rotation_deg)
    perspective_montage(perspective_views(result.lightfield), ctx.out / "guv_perspective_views.png",
                        title="GUV perspective views L[v, u], every 2nd direction (blank: outside the NA)")
    write_ome_tiff(result.focal_stack, ctx.out / "guv_focal_stack.ome.tif", "GUV focal stack")
    write_ome_tiff(result.zstack, ctx.out / "guv_zstack.ome.tif", "GUV z-stack")
    # a finer display stack: 1 um planes, 2 pixels per lenslet (as napari-LF's 10-slice example)
    fine = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, lenslet_grid=grid,
                       depths_um=np.arange(-7.0, 7.5, 1.0), supersample=2, mode="fast")
    write_ome_tiff(fine.zstack, ctx.out / "guv_zstack_fine.ome.tif", "GUV z-stack, 1 um planes")
    volume_montage({"focal stack": fine.focal_stack, "z-stack": fine.zstack}, ctx.out / "guv_zstack_montage.png",
                   title="GUV: focal stack and its 3D Richardson-Lucy z-stack (fast mode, 1 um planes, 2 px per lenslet)")
    ctx.state["guv"] = result
    t = result.timings_s
    ctx.section("GUV imaging pipeline (real data)", f"""
Lenslet grid from the white image: pitch {grid.pitch_x_px:.3f} px (x) and {grid.pitch_y_px:.3f} px (y),
rotation {grid.rotation_deg:+.3f} deg, {grid.n_s} x {grid.n_t} lenslets (napari-LF 0.1.7 on the same image:
15.40 px, -0.116 deg), with a cubic warp and a local correction fitted to the lenslet centroids: over
{grid.n_lenslets_fitted} whole, lit lenslets the centroids lie within {grid.centroid_max_px:.3f} px of the model
(99th percentile {grid.centroid_p99_px:.3f} px).
Light field {result.lightfield.shape} (V, U, T, S); focal stack {result.focal_stack.data.shape} at
{result.focal_stack.grid.spacing_um[0]:.2f} um spacing (S) over the focusable range; z-stack by
{result.n_iter} Richardson-Lucy iterations on the light field with the ray model ({result.mode} mode, the default;
the montage shows the fast mode's focal-stack deconvolution on finer planes).

Times (s): calibrate {t["calibrate"]:.3f}, decode {t["decode"]:.3f}, refocus {t["refocus"]:.3f}, deconvolve {t["deconvolve"]:.3f}.

Files: `guv_lenslet_grid.json`, `guv_calibration.png`, `guv_raw_grid.png`, `guv_perspective_views.png`,
`guv_focal_stack.ome.tif`, `guv_zstack.ome.tif`, `guv_zstack_fine.ome.tif`, `guv_zstack_montage.png`.
""")


def _stage_guv_wave(ctx: DemoContext) -> None:
    from napari_vlfe._figures import volume_montage
    from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
    from napari_vlfe.core.imaging.series import reconstruct_series
    from napari_vlfe.core.io.volume_io import write_ome_tiff
    from napari_vlfe.core.metrics import axial_spot_length, thinnest_membrane_fwhm

    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    grid = ctx.state["guv"].lenslet_grid
    # napari-LF's planes for its reference reconstruction of this frame: 10 slices 1 um apart
    depths = np.arange(-4.5, 5.0, 1.0)
    results = {mode: reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, lenslet_grid=grid,
                                 depths_um=depths, supersample=1 if mode == "rays" else 3, mode=mode)
               for mode in ("rays", "fast", "wave")}
    write_ome_tiff(results["wave"].zstack, ctx.out / "guv_zstack_wave.ome.tif", "GUV z-stack, wave mode")
    volume_montage({f"{mode} mode": r.zstack for mode, r in results.items()}, ctx.out / "guv_modes_montage.png",
                   title="GUV: rays mode (light-field RL, ray model), fast mode (focal stack + 3D RL) and wave mode "
                         "(light-field PSF), 1 um planes")
    rows = []
    for mode, r in results.items():
        volume, spacing = np.asarray(r.zstack.data), r.zstack.grid.spacing_um
        thinnest = thinnest_membrane_fwhm(volume, spacing)
        seconds = sum(v for k, v in r.timings_s.items() if k != "calibrate")
        rows.append(f"| {mode} | {thinnest:.2f} | {axial_spot_length(volume, spacing):.2f} | {seconds:.2f} |")
    # a short series: the frame moved by a lenslet per frame, one calibration, one OME-Zarr store
    frames = np.stack([np.roll(sample.raw, 15 * k, axis=1) for k in range(3)])
    store, _ = reconstruct_series(frames, side, grid, ctx.out / "guv_series.ome.zarr", white=sample.white,
                                  dark=sample.dark, depths_um=depths, mode="fast", time_interval_s=0.1,
                                  overwrite=True)
    ctx.section("GUV in the three imaging modes, and a time series", """
The same frame on napari-LF's planes (10 x 1 um) in the rays mode (the default: Richardson-Lucy on the
light field with the ray model, one voxel per lenslet), the fast mode (the paper's focal stack and 3D
Richardson-Lucy, 3 voxels per lenslet) and the wave mode (Broxton et al. 2013: the light-field PSF by
scalar diffraction, Richardson-Lucy on the light field, 3 voxels per lenslet; `docs/imaging_modes.md`
has the full table):

| mode | membrane FWHM, thinnest plane (um) | axial spot length (um) | seconds (PSF included) |
|---|---|---|---|
""" + "\n".join(rows) + f"""

A 3-frame series (the frame moved by one lenslet per frame) reconstructed with one calibration into
one (T, Z, Y, X) OME-Zarr store, `{store.name}` (napari opens it lazily through the plugin).

Files: `guv_zstack_wave.ome.tif`, `guv_modes_montage.png`, `guv_series.ome.zarr`.
""")


def _stage_synthetic_imaging(ctx: DemoContext) -> None:
    from napari_vlfe._figures import volume_montage
    from napari_vlfe.core.imaging.pipeline import reconstruct
    from napari_vlfe.core.io.volume_io import write_ome_tiff
    from napari_vlfe.core.simulation.samples import microsphere_sample

    sample = microsphere_sample()
    for name, frame in (("raw", sample.raw), ("white", sample.white), ("dark", sample.dark)):
        write_tiff(ctx.out / f"microspheres_{name}.tif", frame, "YX")
    result = reconstruct(sample.raw, sample.side, white=sample.white, dark=sample.dark, progress=ctx.progress)
    truth = sample.truth
    write_ome_tiff(truth, ctx.out / "microspheres_truth.ome.tif", "microspheres: ground truth")
    write_ome_tiff(result.zstack, ctx.out / "microspheres_zstack.ome.tif", "microspheres: z-stack")
    volume_montage({"truth": truth, "focal stack": result.focal_stack, "z-stack": result.zstack},
                   ctx.out / "microspheres_montage.png",
                   title="Synthetic 10-20 um microspheres, 60x/1.2 NA water, 250 um lenslets: truth, focal stack, z-stack")
    from napari_vlfe.core.metrics import scaled_relative_error

    err_fs = scaled_relative_error(result.focal_stack.data, truth.data)
    err_zs = scaled_relative_error(result.zstack.data, truth.data)
    ctx.state["microspheres"] = (sample, result)
    ctx.section("Synthetic microspheres (known volume)", f"""
Raw frame {sample.raw.shape[1]} x {sample.raw.shape[0]} px rendered by the forward model (Poisson and read noise);
the pipeline recovers the lenslet grid (pitch {result.lenslet_grid.pitch_px:.3f} px, true {sample.lenslet_grid.pitch_px:.3f} px).
Relative error against the truth (after the best intensity scale): focal stack {err_fs:.3f}, z-stack {err_zs:.3f}.
Files: `microspheres_raw.tif` (with `_white`, `_dark`), `microspheres_truth.ome.tif`, `microspheres_zstack.ome.tif`,
`microspheres_montage.png`.
""")


def _stage_simulation(ctx: DemoContext) -> None:
    from napari_vlfe._figures import volume_montage
    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.io.volume_io import write_ome_tiff
    from napari_vlfe.core.simulation.engine import simulate
    from napari_vlfe.core.simulation.scene import Effect, Scene

    labels, grid, illumination, masks, B = ctx.state["masks"]
    sample, result = ctx.state["microspheres"]
    rows = []
    volumes = {"E (1) / N (2)": Volume(labels.astype(np.float32), grid)}
    for name in ("S1", "S2", "SART50"):
        scene = Scene(grid, [], sample.side, illumination.side, masks[name],
                      [Effect("attenuation"), Effect("diffraction"), Effect("camera_noise", {"photons_per_unit": 20.0})],
                      name=f"demo_{name}", labels=labels, label_transmission=0.9)
        simulated = simulate(scene, rerecord=name == "S2")
        m = simulated.metrics
        contrast = format_contrast(m.contrast)
        rows.append([name, f"{m.mean_e:.4g}", f"{m.mean_n:.4g}", contrast,
                     f"{sum(simulated.timings_s.values()):.2f}"])
        volume = Volume(simulated.illumination, grid, "illumination")
        write_ome_tiff(volume, ctx.out / f"simulated_illumination_{name}.ome.tif", f"simulated illumination {name}")
        volumes[f"illumination {name}"] = volume
        if simulated.raw is not None:
            write_tiff(ctx.out / "simulated_rerecording_S2.tif", simulated.raw, "YX")
            rerecorded = simulated
    volume_montage(volumes, ctx.out / "simulated_illumination.png",
                   title="Predicted illumination of the demo masks (attenuation alpha 0.9, diffraction)")
    from napari_vlfe._tables import format_markdown_table

    ctx.section("Simulated excitation of the demo masks", f"""
The demo's masks applied to its labelled microspheres, effects: attenuation (transmission 0.9), diffraction
(pixel beams: each pixel's cell of directions and the lenslet aperture), and, for the re-recording, camera noise. Predicted illumination (mean per voxel):

{format_markdown_table(["mask", "mean at E", "mean at N", "predicted contrast E/N", "time (s)"], rows)}

Files: `simulated_illumination_*.ome.tif`, `simulated_illumination.png`, and the predicted re-recording of the
raw light field under S2 excitation, `simulated_rerecording_S2.tif` ({rerecorded.raw.shape[1]} x
{rerecorded.raw.shape[0]} px): the paper's Fig. 2 "orange" row, predicted.
""")


def _stage_masks(ctx: DemoContext) -> None:
    from napari_vlfe._tables import format_markdown_table
    from napari_vlfe.core.illumination.masks import compute_mask
    from napari_vlfe.core.illumination.metrics import METRIC_HEADER, mask_metrics
    from napari_vlfe.core.illumination.raycast import STRATEGIES, raycast_masks
    from napari_vlfe.core.illumination.segmentation import classify_objects, segment_objects
    from napari_vlfe.core.illumination.structured_light import (
        Misalignment,
        capture_patterns,
        decode_calibration,
        fit_misalignment,
        gray_code_patterns,
        imaging_to_illumination,
        simulate_mirror_transport,
    )
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.rays import RayBundle

    sample, result = ctx.state["microspheres"]
    zstack = result.zstack
    objects = segment_objects(zstack.data)
    n_objects = int(objects.max())
    excite = list(range(1, n_objects + 1, 2))  # every other sphere, brightest first
    spare = list(range(2, n_objects + 1, 2))
    labels = classify_objects(objects, excite, spare)
    write_tiff(ctx.out / "microspheres_labels.tif", labels, "ZYX")
    setup = paper_60x_setup()
    illumination = RayBundle.from_side(setup.illumination)
    alpha = 0.9
    rows, masks, timings = [], {}, {}
    # the first call in this process loads (or compiles) the numba kernels: reported apart, cold
    start = time.perf_counter()
    raycast_masks(labels, zstack.grid, illumination)
    t_first_cast = time.perf_counter() - start
    # then each strategy alone, warm, as a user asks for one mask; B is built once, with S1
    results = {"S1": compute_mask(labels, zstack.grid, illumination, "S1", alpha=alpha)}
    B = results["S1"].transport
    t_b = results["S1"].timings.transport_s
    for strategy in STRATEGIES[1:]:
        results[strategy] = compute_mask(labels, zstack.grid, illumination, strategy, alpha=alpha, transport=B)
    s2 = results["S2"].mask
    scale = results["S2"].metrics.mean_e or 1.0
    results["SART50"] = compute_mask(labels, zstack.grid, illumination, "SART", alpha=alpha, n_iter=50, x0=s2 / scale,
                                     transport=B)
    results["FISTA"] = compute_mask(labels, zstack.grid, illumination, "FISTA", alpha=alpha, n_iter=500, transport=B,
                                    solver_options={"target_residual": results["SART50"].solver.residuals[-1]})
    for name, computed in results.items():
        masks[name] = computed.mask
        # SART and FISTA include building B: what a user waits for when asking for them
        timings[name] = computed.timings.mask_s + (t_b if name in ("SART50", "FISTA") else 0.0)
        write_tiff(ctx.out / f"mask_{name}.tif", computed.mask, "QQYX")  # (V, U, T, S)
        rows.append([name, f"{timings[name]:.4f}"] + computed.metrics.as_row())
    table = format_markdown_table(["mask", "time (s)"] + METRIC_HEADER, rows)
    from napari_vlfe.core.io.atomic import write_text_atomic

    write_text_atomic(ctx.out / "mask_accuracy_time.md", "# Masks of the demo scene: accuracy and time\n\n" + table + "\n")
    ctx.state["masks"] = (labels, zstack.grid, illumination, masks, B)

    # imaging-to-illumination calibration T, simulated with a known misalignment
    imaging = RayBundle(sample.side, result.lightfield.shape[0], *result.lightfield.shape[2:])
    known = Misalignment(shift_um=(2.0, -1.5), rotation_deg=0.5, scale=1.01, blur_lenslets=0.3, noise=0.01)
    start = time.perf_counter()
    true_transport = simulate_mirror_transport(illumination, imaging, known)
    patterns, order = gray_code_patterns(illumination)
    captured = capture_patterns(true_transport, patterns, noise=known.noise)
    calibration = decode_calibration(captured, order, illumination, imaging)
    found = fit_misalignment(calibration)
    t_cal = time.perf_counter() - start
    imaging_s2 = compute_mask(labels, zstack.grid, imaging, "S2", alpha=alpha)
    B_imaging = imaging_s2.transport
    mapped = imaging_to_illumination(imaging_s2.mask, calibration)
    write_tiff(ctx.out / "mask_S2_through_T.tif", mapped, "QQYX")
    # the imaging-space light field the mapped mask produces, T r', relative to a fully lit ray
    light = calibration.matrix @ mapped.ravel().astype(np.float64)
    light /= max(float(calibration.matrix.max()), 1e-300)
    through_t = mask_metrics(B_imaging, light)
    ctx.section("Illumination masks (demo microspheres)", f"""
Segmented {n_objects} microspheres in the z-stack (Otsu threshold, connected components); objects
{excite} are E and {spare} are N (`microspheres_labels.tif`). Illumination light field: the paper's
1024 x 768 DMD behind 300 um lenslets, {illumination.n_s} x {illumination.n_t} lenslets of
{illumination.n_directions} x {illumination.n_directions} rays ({illumination.n_rays:,} rays), alpha = {alpha}.

{table}

Times: S1, S2 and S3 each alone, warm; SART and FISTA include building B. The first ray cast in this
process (all three strategies in one pass, with numba loading its compiled kernels) took {t_first_cast:.2f} s.

Masks: `mask_S1.tif`, `mask_S2.tif`, `mask_S3.tif`, `mask_SART50.tif` (50 SART iterations warm-started
from S2), `mask_FISTA.tif` (projected FISTA to the same residual), each (V, U, T, S); the table is also in
`mask_accuracy_time.md`.

Calibration T by {len(patterns)} Gray-code patterns on a simulated mirror with a known misalignment
(shift {known.shift_um} um, rotation {known.rotation_deg} deg, scale {known.scale}, blur, 1 % noise):
recovered shift ({found.shift_um[0]:.2f}, {found.shift_um[1]:.2f}) um, rotation {found.rotation_deg:.2f} deg,
scale {found.scale:.4f}; {100 * calibration.fraction_mapped:.1f} % of the imaging rays decoded, in {t_cal:.2f} s.
S2 computed in imaging ray space and mapped through T (`mask_S2_through_T.tif`) puts
mean v = {through_t.mean_e:.2f} on E and {through_t.mean_n:.3f} on N (v = B T r', B on imaging rays; the N light
comes from the misalignment's blur and the multi-mappings of two lenslet pitches). The same mask cast directly in
imaging space, S2 there, puts {imaging_s2.metrics.mean_e:.2f} on E and exactly 0 on N.
""")


def _stage_dose_masks(ctx: DemoContext) -> None:
    from napari_vlfe._tables import format_markdown_table
    from napari_vlfe.core.illumination.dose import (
        DOSE_METRIC_HEADER,
        dose_mask,
        dose_metrics,
        open_field_dose,
        scale_to_budgets,
    )
    from napari_vlfe.core.illumination.feasibility import TARGET_HEADER
    from napari_vlfe.core.illumination.masks import compute_mask
    from napari_vlfe.core.illumination.quantised import quantise_dose_mask
    from napari_vlfe.core.illumination.transport import transport_matrix
    from napari_vlfe.core.io.atomic import write_text_atomic
    from napari_vlfe.core.optics.mla2 import Mla2Geometry, shown_mask
    from napari_vlfe.core.simulation.engine import simulated_dose
    from napari_vlfe.device.frames import mask_to_bitplanes

    labels, grid, illumination, masks, B = ctx.state["masks"]
    dose, budget = 0.1, 0.02  # fractions of the open-field dose F
    rows = []
    for name in ("S1", "S2", "SART50"):
        rows.append([f"{name}, dimmed to the budgets", "-"]
                    + dose_metrics(B, scale_to_budgets(B, masks[name], budget), dose, budget).as_row())
    results = {}
    for objective in ("light", "weakest"):
        results[objective] = compute_mask(labels, grid, illumination, "dose", dose=dose, budget=budget,
                                          objective=objective, feasibility=objective == "light", transport=B)
        solved = results[objective].solver
        rows.append([f"dose, {objective} ({solved.method})", f"{solved.time_s:.3f}"] + solved.metrics.as_row())
    line_plan = results["light"].mask
    # the plan the user gets: on the pixels' beams (B_beam, the simulator's diffraction model), with
    # 3 % headroom for its quadrature (q = 8 against the converged q = 16: docs/dose_masks.md), on
    # the rays the mirrors show, then as 6 bit planes rounded down and repaired
    start = time.perf_counter()
    B_beam = transport_matrix(labels, grid, illumination, 0.9, model="beam")
    t_beam = time.perf_counter() - start
    margin = 0.03
    beam_result = dose_mask(B_beam, dose, budget, margin=margin)
    geometry = Mla2Geometry.nominal(illumination)
    down = quantise_dose_mask(B_beam, beam_result.mask, 63, dose, budget, repair=False)
    repaired = quantise_dose_mask(B_beam, beam_result.mask, 63, dose, budget, margin=margin)
    planes, weights = mask_to_bitplanes(repaired.mask, geometry, 6, "down")
    shown = shown_mask(planes, weights, geometry)
    mask = shown.astype(np.float32)
    write_tiff(ctx.out / "mask_dose.tif", mask, "QQYX")
    write_tiff(ctx.out / "mask_dose_line_model.tif", line_plan, "QQYX")
    check = {"labels": labels, "alpha": 0.9, "directions_per_pixel": 16}
    rows.append(["dose, light (line B), in the simulator", "-"]
                + simulated_dose(B_beam, line_plan, dose, budget, **check).as_row())
    rows.append([f"dose, light (beam B, q = {B_beam.directions_per_pixel}, margin {margin:.0%}, {beam_result.method})",
                 f"{t_beam + beam_result.time_s:.3f}"] + beam_result.metrics.as_row())
    rows.append(["  as 6 bit planes, rounded down", "-"] + down.metrics.as_row())
    rows.append([f"  as 6 bit planes, rounded down and repaired ({repaired.raised} levels raised)",
                 f"{repaired.time_s:.3f}"] + dose_metrics(B_beam, shown, dose, budget).as_row())
    in_simulator = simulated_dose(B_beam, shown, dose, budget, **check)
    rows.append(["  those frames in the simulator", "-"] + in_simulator.as_row())
    table = format_markdown_table(["mask", "time (s)"] + DOSE_METRIC_HEADER, rows)
    target_table = format_markdown_table(TARGET_HEADER, [row.as_row() for row in results["light"].targets])
    write_text_atomic(ctx.out / "dose_targets.md", "# Dose masks of the demo scene\n\n" + table + "\n\n## Per target\n\n"
                      + target_table + "\n")
    unit = open_field_dose(grid, illumination)
    ctx.section("Dose-constrained masks (demo microspheres)", f"""
Every E voxel asks for {dose} F and every N voxel allows at most {budget} F, F = {unit:.1f} being the open-field dose (what
a voxel of a transparent sample receives with every mirror on). "light" meets every dose with the least total light,
"weakest" gives the weakest E voxel as much as the budgets allow; S1, S2 and SART are dimmed by the one factor that puts
their brightest N voxel at the budget. The first rows are planned on thin lines (B, the paper's model); "in the
simulator" is what a mask delivers with attenuation + diffraction (the pixels' beams, 16 x 16 sub-rays per pixel).
The user's mask is planned on the beams (B_beam: {B_beam.matrix.nnz:,} non-zeros against B's {B.matrix.nnz:,}, built in
{t_beam:.2f} s), on the {illumination.n_rays - beam_result.info["rays_without_pixel"]:,} rays the mirrors show, and shown
as 6 bit planes: rounded down (every budget kept, doses lost), then repaired level by level where a dose is short and
every budget has room. On the mirrors, in the simulator: doses met {in_simulator.doses_met}/{in_simulator.n_e},
budgets {"kept" if in_simulator.budgets_met else "NOT kept"} (weakest E voxel at {in_simulator.weakest_fraction:.3f} of
its dose).

{table}

Per E object alone (`dose_targets.md`): the share of its dose reachable within the budgets, the N budget its whole dose
needs, and what S2 gives it.

{target_table}

The mask on the mirrors is `mask_dose.tif` (V, U, T, S), the thin-line plan `mask_dose_line_model.tif`.
""")


def _stage_dmd(ctx: DemoContext) -> None:
    from napari_vlfe.core.io.atomic import atomic_path
    from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask
    from napari_vlfe.device import DLPC900Driver, VirtualBackend, VirtualDLPC900
    from napari_vlfe.device import protocol as p
    from napari_vlfe.device.frames import mask_to_dmd_frames, save_frames

    labels, grid, illumination, masks, B = ctx.state["masks"]
    dmd = ctx.out / "dmd"
    device = VirtualDLPC900()  # a DLP LightCrafter 6500, as TI's guide describes its controller
    with DLPC900Driver(backend=VirtualBackend(device)) as driver:
        shape, minimum = driver.dmd_shape, driver.dmd.min_exposure_us
        binary = [mask_to_dmd_frames(masks[name], illumination, shape, exposure_us=10_000, min_exposure_us=minimum)
                  for name in ("S1", "S2", "S3")]
        # the SART mask is continuous: 6 binary-weighted bit planes within one 12.6 ms exposure
        grey, grey_exposures = mask_to_dmd_frames(masks["SART50"], illumination, shape, exposure_us=63 * 200,
                                                  bit_depth=6, min_exposure_us=minimum)
        frames = np.concatenate([f for f, _ in binary] + [grey])
        exposures = [int(e) for _, ex in binary for e in ex] + [int(e) for e in grey_exposures]
        save_frames(np.concatenate([f for f, _ in binary]), dmd, prefix="binary", exposures_us=exposures[:3])
        save_frames(grey, dmd, prefix="sart_bitplane", exposures_us=grey_exposures.tolist())
        report = driver.upload_sequence(frames, exposure_us=exposures)
        driver.start()
        running = driver.main_status()["running"]
        lut = device.lut_entries()
        shown = device.displayed_sequence()
    blob = p.splash_image(p.pack_patterns(frames))
    with atomic_path(dmd / "sequence_image0.splash") as tmp:
        tmp.write_bytes(blob)
    same = len(shown) == frames.shape[0] and all(np.array_equal(a, b) for a, b in zip(shown, frames))
    lut_exposures = [e.exposure_us for e in lut]
    # what each mirror integrates over the six grey planes, read back from the controller's LUT,
    # against the SART mask's grey levels
    geometry = Mla2Geometry.nominal(illumination, shape)
    on_dmd = frame_to_mask(shown[0], geometry)[1] > 0  # rays with mirrors behind them
    dose = sum(frame_to_mask(frame, geometry)[0].astype(np.float64) * e for frame, e in zip(shown[3:], lut_exposures[3:]))
    lsb = sum(lut_exposures[3:]) / 63  # one grey level of the exposure the planes add up to
    error_lsb = float(np.max(np.abs(dose / lsb - masks["SART50"].astype(np.float64) * 63)[on_dmd]))
    ctx.section("DMD frames (DLP LightCrafter 6500, 1920 x 1080)", f"""
S1, S2 and S3 rendered through MLA2 ({illumination.side.lenslet_pitch_px:.2f} DMD pixels per lenslet, lenslets invert
directions) as binary frames `dmd/binary_000.png`..`002.png` of {exposures[0]:,} us each; the continuous SART-50 mask
as 6 bit planes (`dmd/sart_bitplane_*.png`); each folder has a `*_sequence.json` with the exposures.
All {frames.shape[0]} patterns uploaded in one sequence to the virtual DLPC900 over pyusb in the documented order
(LUT definitions, LUT configuration, images last-first): {report.reports_sent:,} HID reports in {report.seconds:.2f} s;
the sequencer {"runs" if running else "does not run"}, and the mirror sequence it holds
{"equals" if same else "DIFFERS FROM"} the frames sent. LUT exposures read back from the controller:
{lut_exposures[:3]} us for S1-S3 and {lut_exposures[3:]} us for the bit planes (binary-weighted, adding up to
{sum(lut_exposures[3:]):,} us, the exposure asked); each mirror's light over the bit planes matches the SART grey level within {error_lsb:.2f} LSB.
The same {frames.shape[0]} patterns packed in one 24-bit image and ERLE-compressed: `dmd/sequence_image0.splash`,
{len(blob):,} bytes ({100 * len(blob) / (shape[0] * shape[1] * 3):.2f} % of raw).
""")


def _stage_closed_loop(ctx: DemoContext) -> None:
    import importlib.util
    import logging

    missing = [name for name in ("pymmcore_plus", "useq", "pynwb") if importlib.util.find_spec(name) is None]
    if missing:  # the micromanager extra is optional; make demo installs it
        ctx.section("Closed loop through Micro-Manager devices", f"Not run: it needs the micromanager extra "
                    f"(`pip install 'napari-vlfe[micromanager]'`; missing: {', '.join(missing)}).")
        return

    from napari_vlfe._tables import format_markdown_table
    from napari_vlfe.core.closed_loop import LoopSetup, run_closed_loop
    from napari_vlfe.core.illumination.structured_light import fit_misalignment
    from napari_vlfe.core.io.loop_records import export_nwb, save_device_calibration, save_loop_session
    from napari_vlfe.device import mm

    logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)  # no Micro-Manager installation is needed
    out = ctx.out / "closed_loop"
    setup, world = mm.guv_scale_microscope()
    core, slm, camera = mm.simulated_core(world)
    white = world.white()
    core.setProperty(mm.CAMERA_LABEL, "sample", "mirror")
    grid, measured = mm.calibrate_core(core, setup, white, progress=ctx.progress)
    save_device_calibration(measured, grid, setup, out / "calibration_T")
    core.setProperty(mm.CAMERA_LABEL, "sample", "sample")
    loop_setup = LoopSetup(setup.imaging, setup.illumination, grid, measured.calibration, white=white, strategy="S2")
    result = run_closed_loop(core, loop_setup, 6, progress=ctx.progress)
    core.unloadAllDevices()
    folder = save_loop_session(result, out / "session", description="napari-vlfe demo: the closed loop on the "
                               "simulated pair (virtual DLPC900, simulated light-field camera)")
    nwb = export_nwb(folder, out / "session.nwb")
    header, rows = result.table()
    fit = fit_misalignment(measured.calibration)
    truth = world.misalignment
    compute = [1000 * r.compute_s for r in result.records[1:]]
    ctx.section("Closed loop through Micro-Manager devices (simulated pair)", f"""
A pymmcore-plus UniMMCore holds the DLPC900 SLM device (the virtual controller over pyusb) and the simulated
light-field camera (six vesicles drifting {np.linalg.norm(world.drift_um_per_frame):.2f} um per frame at the GUV
recording's scale). The calibration T: {measured.n_patterns} Gray-code patterns through the SLM's pattern LUT in
{measured.total_s:.1f} s; fitted shift ({fit.shift_um[0]:.2f}, {fit.shift_um[1]:.2f}) um and scale {fit.scale:.4f}
against the microscope's true ({truth.shift_um[0]:g}, {truth.shift_um[1]:g}) um and {truth.scale:g}
(`closed_loop/calibration_T/`). Then {len(result.records)} iterations of record, reconstruct, follow, mask (S2)
through T, project, re-record; computation before each projection {np.median(compute):.1f} ms (median of iterations
2 on):

{format_markdown_table(header[:6], [r[:6] for r in rows])}

Files: `closed_loop/session/` (patterns, camera frames, z-stacks and labels as OME-Zarr; `loop.json`) and
`closed_loop/{nwb.name}` (NWB: one photostimulation row and one pattern frame per projection). docs/closed_loop.md
compares measured with predicted and true contrast over ten iterations.
""")


STAGES = [
    ("optical set-up", _stage_setup),
    ("raw image and nominal grid", _stage_raw_nominal_grid),
    ("GUV imaging", _stage_guv_imaging),
    ("GUV wave mode and series", _stage_guv_wave),
    ("synthetic microspheres", _stage_synthetic_imaging),
    ("illumination masks", _stage_masks),
    ("dose-constrained masks", _stage_dose_masks),
    ("simulated excitation", _stage_simulation),
    ("DMD frames", _stage_dmd),
    ("closed loop", _stage_closed_loop),
]


def run_demo(out: Path, progress: ProgressCallback = None) -> Path:
    """Run every demo stage; returns the path of the Markdown report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out=out, progress=progress)
    for i, (name, stage) in enumerate(STAGES):
        report(progress, i, len(STAGES), f"demo: {name}")
        start = time.perf_counter()
        stage(ctx)
        ctx.timings.append((name, time.perf_counter() - start))
    report(progress, len(STAGES), len(STAGES), "demo: done")
    timing_rows = [[name, f"{seconds:.3f}"] for name, seconds in ctx.timings]
    ctx.section("Run time", format_markdown_table(["stage", "seconds"], timing_rows))
    text = "# napari-vlfe demo report\n\nSample: GUV light field (credit MBL / napari-LF, BSD-3).\n\n" + "\n".join(ctx.sections)
    return write_text_atomic(out / "report.md", text)
