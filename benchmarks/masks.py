"""``python -m benchmarks.masks``: what accuracy costs in time for illumination masks.

S1, S2, S3 (ray cast) against SART at 1, 10, 50 and 500 iterations (cold and warm-started from
S2) and projected FISTA run to the residual of SART-500, on the paper-scale scene (Fig. 2: a
55 x 45 x 61 z-stack, a 1024 x 768 DMD behind 300 um lenslets of 22 x 22 pixels, 60x/1.2 NA
water, 470 nm) and on hard scenes. Also the speed of the ray cast and of B, and how both scale
with 4x the rays and 4x the voxels. Writes a Markdown table and Pareto plots.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from benchmarks._common import bench_main
from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.masks import compute_mask
from napari_vlfe.core.illumination.metrics import METRIC_HEADER, mask_metrics
from napari_vlfe.core.illumination.raycast import STRATEGIES, raycast_masks
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import OpticalSide, PixelDevice
from napari_vlfe.core.simulation.samples import paper_fig2_grid, random_sphere_labels

SART_ITERATIONS = (1, 10, 50, 500)
# the speed targets for the exact traversal at the paper's Fig. 2 scale
CAST_TARGET_SPARSE_S, CAST_TARGET_DENSE_S, B_TARGET_S, SOLVE_TARGET_S = 0.010, 0.020, 0.100, 1.0


def _median_time(function, repeats=5):
    times = []
    result = None
    for _ in range(repeats):
        result = None  # the last result freed first: each run allocates as a user's next call would
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, statistics.median(times)


def _alternating_medians(first, second, repeats=7):
    """Both results and the medians of their times, the two timed alone, in turn: on a shared
    machine whose speed moves within minutes, each sees the same moments (one after the other
    moved a fast job's ratio from 0.7x to 1.2x between two runs)."""
    times: tuple[list, list] = ([], [])
    results = [None, None]
    for _ in range(repeats):
        for n, function in enumerate((first, second)):
            results[n] = None  # the last result freed first: each run allocates as a user's next call would
            start = time.perf_counter()
            results[n] = function()
            times[n].append(time.perf_counter() - start)
    return results[0], statistics.median(times[0]), results[1], statistics.median(times[1])


def _e_behind_n(grid: VolumeGrid, seed=0) -> np.ndarray:
    """E spheres in the deeper half, a layer of N spheres in front of them."""
    labels = random_sphere_labels(grid, 0.03, radius_range_um=(6, 10), e_share=1.0, seed=seed)
    deep = grid.z_um > 0
    labels[~deep] = 0
    front = random_sphere_labels(grid, 0.06, radius_range_um=(6, 10), e_share=0.0, seed=seed + 1)
    front[deep] = 0
    labels[front == LABEL_N] = LABEL_N
    return labels


def scenes(grid: VolumeGrid) -> dict:
    return {
        "paper scale, 0.16 % E/N": (random_sphere_labels(grid, 0.0016, seed=0), 0.9),
        "dense, 12.25 % E/N": (random_sphere_labels(grid, 0.1225, seed=1), 0.9),
        "E behind N": (_e_behind_n(grid), 0.9),
        "opaque (alpha = 0), 12.25 %": (random_sphere_labels(grid, 0.1225, seed=1), 0.0),
    }


def _median_mask(labels, grid, rays, strategy, repeats=5, **options):
    """compute_mask's result and the median of its own time for the mask (the cast or the solve, not
    the validation around it), over ``repeats`` calls."""
    results = [compute_mask(labels, grid, rays, strategy, predict=False, **options) for _ in range(repeats)]
    return results[-1], statistics.median(r.timings.mask_s for r in results)


def _evaluate(labels, grid, rays, alpha, sart_iterations):
    rows = []
    # the fast jobs against the targets: medians of 7 and 9 runs (of 3 and 5, a moment of the shared
    # machine's slowness moved one strategy of the dense scene from 16.5 to 26 ms between runs)
    B, t_b = _median_time(lambda: transport_matrix(labels, grid, rays, alpha), 7)
    # each strategy alone (its own call, as a user asks for one mask), and the shared pass that
    # computes all three states at once
    masks, alone = {}, {}
    for name in STRATEGIES:
        result, alone[name] = _median_mask(labels, grid, rays, name, 9)
        masks[name] = result.mask
    _, t_cast = _median_time(lambda: raycast_masks(labels, grid, rays), 9)
    for name in STRATEGIES:
        rows.append((name, alone[name], mask_metrics(B, masks[name], masks["S1"]), "ray cast of this strategy alone"))
    rows.append(("S1+S2+S3 shared pass", t_cast, mask_metrics(B, masks["S2"], masks["S1"]),
                 "one ray-cast pass for all three masks (metrics of S2)"))
    s2 = masks["S2"]
    scale = mask_metrics(B, s2).mean_e
    warm = s2 / scale if scale > 0 else None
    sart500 = None
    for k in sart_iterations:
        repeats = 1 if k >= 50 else 3
        result, t = _median_mask(labels, grid, rays, "SART", repeats, n_iter=k, transport=B)
        rows.append((f"SART {k}", t, mask_metrics(B, result.mask, masks["S1"]), "cold start"))
        if k == max(sart_iterations):
            sart500 = result.solver
        if warm is not None:
            result, t = _median_mask(labels, grid, rays, "SART", repeats, n_iter=k, x0=warm, transport=B)
            rows.append((f"SART {k} warm", t, mask_metrics(B, result.mask, masks["S1"]), "warm start from S2"))
    # "the residual of 500 SART iterations", to 0.1 %: where SART has reached the optimum exactly
    # (opaque scenes), FISTA only approaches it asymptotically
    target = sart500.residuals[-1] * 1.001
    fista_result, t_fista = _median_mask(labels, grid, rays, "FISTA", 1, n_iter=2000, transport=B,
                                         solver_options={"target_residual": target})
    fista = fista_result.solver
    rows.append((f"FISTA to SART-{max(sart_iterations)} residual", t_fista,
                 mask_metrics(B, fista_result.mask, masks["S1"]),
                 f"{fista.iterations} iterations, {'reached' if fista.converged else 'did not reach'} the target"))
    return rows, alone, t_cast, t_b, B, fista, t_fista


def _pareto(all_rows: dict, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for scene, rows in all_rows.items():
        times = [max(r[1], 1e-5) for r in rows]
        contrast = [min(r[2].contrast, 1e4) for r in rows]
        coverage = [r[2].coverage_vs_s1 for r in rows]
        residual = [r[2].residual for r in rows]
        for ax, values in zip(axes, (contrast, coverage, residual)):
            ax.plot(times, values, "o", label=scene, alpha=0.8)
            for name, t, v in zip((r[0] for r in rows), times, values):
                if name in STRATEGIES or name.startswith("FISTA") or name == f"SART {max(SART_ITERATIONS)}":
                    ax.annotate(name.split(" to ")[0], (t, v), fontsize=6, xytext=(3, 3), textcoords="offset points")
    for ax, label in zip(axes, ("contrast E/N (N dark shown as 1e4)", "E coverage vs S1", "residual ||Br - v||")):
        ax.set_xscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
    axes[0].set_yscale("log")
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle("Illumination masks: accuracy against time (ray-cast S1-S3, SART at 1-500 iterations, FISTA)",
                 fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _scaling(setup, grid, labels, alpha):
    """Ray cast and B at 1x and 4x rays, 1x and 4x voxels."""
    ill = setup.illumination
    # 4x the rays over the same field: a DMD of half the pixel pitch and twice the pixels per axis
    # (44 x 44 directions per lenslet instead of 22 x 22)
    big_dmd = OpticalSide(ill.objective, ill.microlens_array,
                          PixelDevice(ill.device.pixel_pitch_um / 2, 2048, 1536, "dmd"), ill.wavelength_nm,
                          name="illumination")
    rays_1, rays_4 = RayBundle.from_side(ill), RayBundle.from_side(big_dmd)
    fine = VolumeGrid(
        (grid.shape[0], 2 * grid.shape[1], 2 * grid.shape[2]),
        (grid.spacing_um[0], grid.spacing_um[1] / 2, grid.spacing_um[2] / 2),
        (grid.origin_um[0], grid.origin_um[1] - grid.spacing_um[1] / 4, grid.origin_um[2] - grid.spacing_um[2] / 4),
    )
    labels_fine = np.repeat(np.repeat(labels, 2, axis=1), 2, axis=2)
    rows = []
    for name, rays, g, lab in (("1x rays, 1x voxels", rays_1, grid, labels), ("4x rays, 1x voxels", rays_4, grid, labels),
                               ("1x rays, 4x voxels", rays_1, fine, labels_fine)):
        raycast_masks(lab, g, rays)
        _, t_s2 = _median_mask(lab, g, rays, "S2")
        _, t_cast = _median_time(lambda lab=lab, g=g, rays=rays: raycast_masks(lab, g, rays))
        B, t_b = _median_time(lambda lab=lab, g=g, rays=rays: transport_matrix(lab, g, rays, alpha), 3)
        rows.append([name, f"{rays.n_rays:,}", f"{int(np.count_nonzero(lab)):,}", f"{1e3 * t_s2:.2f}",
                     f"{1e3 * t_cast:.2f}", f"{1e3 * t_b:.1f}", f"{B.matrix.nnz:,}"])
    return rows


# the ratios against the plain references (benchmarks/_references.py), same B, one run
WALK_RATIO_TARGET, SART_RATIO_TARGET, FISTA_RATIO_TARGET = 1.2, 1.2, 1.1


def _against_references(grid, rays, labels, alpha, sart_iterations: int, fista_iterations: int = 100):
    """Rows of (job, package, reference, ratio, target, check): each pair timed alone, warm,
    medians of 3 (1 for the long SART runs; B and its reference 7 times, in turn), the reference's
    result checked against the package's."""
    import numba

    from benchmarks import _references as ref
    from napari_vlfe.core.illumination.solvers import projected_fista, sart
    from napari_vlfe.core.illumination.traversal import DEPOSIT, walk_rays

    rows = []
    B, t_b, sampled, t_sampled = _alternating_medians(lambda: transport_matrix(labels, grid, rays, alpha),
                                                      lambda: ref.sampled_transport(labels, grid, rays, alpha))
    per_entry = (t_b / B.matrix.nnz) / (t_sampled / sampled.nnz)
    rows.append(["B, thin lines (s)", f"{t_b:.3f}", f"{t_sampled:.3f} (one sample per plane)", f"{t_b / t_sampled:.2f}x",
                 f"B <= {B_TARGET_S * 1e3:.0f} ms: {'met' if t_b <= B_TARGET_S else 'not met'}",
                 f"{B.matrix.nnz:,} vs {sampled.nnz:,} entries ({per_entry:.2f}x per entry): the sampling misses "
                 f"{1 - sampled.nnz / B.matrix.nnz:.0%} of the (ray, voxel) pairs"])
    # the simulator's walk: every voxel attenuates (alpha), every ray lit, one thread
    n_voxels = int(np.prod(grid.shape))
    log_alpha = np.full(n_voxels, np.log(alpha))
    intensity = np.ones(rays.n_rays)
    slope_y, slope_x = rays.slopes()
    previous = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        ours, t_walk = _median_time(lambda: walk_rays(DEPOSIT, grid, rays.lenslet_y_um(), rays.lenslet_x_um(), slope_y,
                                                      slope_x, None, log_alpha, intensity=intensity,
                                                      n_rows_out=n_voxels, pupil=rays.pupil()), 3)
        (plain, steps), t_plain = _median_time(lambda: ref.plain_deposit(grid, rays, intensity, log_alpha), 3)
    finally:
        numba.set_num_threads(previous)
    deviation = float(np.max(np.abs(ours - plain)) / plain.max())
    ratio = t_walk / t_plain
    rows.append(["simulator's walk, one thread (ns per voxel step)", f"{1e9 * t_walk / steps:.2f}",
                 f"{1e9 * t_plain / steps:.2f} (incremental DDA)", f"{ratio:.2f}x",
                 f"<= {WALK_RATIO_TARGET}x: {'met' if ratio <= WALK_RATIO_TARGET else 'not met'}",
                 f"{steps:,} steps; light equal to {deviation:.1e} of the maximum"])
    for name, run_package, run_reference, target in (
            (f"SART-{sart_iterations}", lambda: sart(B, n_iter=sart_iterations).residuals[-1],
             lambda: ref.float32_sart(B.matrix, B.target, sart_iterations), SART_RATIO_TARGET),
            (f"FISTA, {fista_iterations} iterations", lambda: projected_fista(B, n_iter=fista_iterations).residuals[-1],
             lambda: ref.float32_fista(B.matrix, B.target, fista_iterations), FISTA_RATIO_TARGET)):
        repeats = 1 if sart_iterations >= 100 and name.startswith("SART") else 3
        run_package(), run_reference()  # warm: compiled kernels, cached operators
        residual, t_package = _median_time(run_package, repeats)
        residual_ref, t_reference = _median_time(run_reference, repeats)
        ratio = t_package / t_reference
        rows.append([f"{name} (s)", f"{t_package:.2f}", f"{t_reference:.2f} (float32, fused)", f"{ratio:.2f}x",
                     f"<= {target}x: {'met' if ratio <= target else 'not met'}",
                     f"residual {residual:.5f} vs {residual_ref:.5f}"])
    return rows


def bench_masks(docs: Path = Path("docs"), quick: bool = False) -> Path:
    """Run the mask benchmark and write ``docs/mask_benchmark.md`` and ``docs/mask_pareto.png``."""
    import numba

    docs = Path(docs)
    setup = paper_60x_setup()
    grid = paper_fig2_grid(setup.imaging, setup.illumination)
    rays = RayBundle.from_side(setup.illumination)
    probe = random_sphere_labels(grid, 0.01, seed=5)
    # the first calls in this process: numba compiles the kernels, or loads them from its cache
    start = time.perf_counter()
    raycast_masks(probe, grid, rays)
    first_cast = time.perf_counter() - start
    start = time.perf_counter()
    probe_b = transport_matrix(probe, grid, rays, 0.9)
    first_b = time.perf_counter() - start
    first_solve = compute_mask(probe, grid, rays, "SART", n_iter=1, transport=probe_b, predict=False).timings.mask_s
    sart_iterations = (1, 10) if quick else SART_ITERATIONS
    all_rows, tables, perf, notes = {}, [], [], []
    chosen = dict(list(scenes(grid).items())[:2]) if quick else scenes(grid)
    for scene, (labels, alpha) in chosen.items():
        rows, alone, t_cast, t_b, B, fista, t_fista = _evaluate(labels, grid, rays, alpha, sart_iterations)
        all_rows[scene] = rows
        n_e = int(np.count_nonzero(labels == LABEL_E))
        n_n = int(np.count_nonzero(labels == LABEL_N))
        tables.append(f"### {scene} (alpha = {alpha}, {n_e:,} E and {n_n:,} N voxels, B: {B.matrix.nnz:,} non-zeros)\n\n"
                      + format_markdown_table(["method", "time (s)"] + METRIC_HEADER + ["note"],
                                              [[r[0], f"{r[1]:.4f}"] + r[2].as_row() + [r[3]] for r in rows]))
        sart_time = next(r[1] for r in rows if r[0] == f"SART {max(sart_iterations)}")
        slowest = max(alone.values())
        perf.append([scene] + [f"{1e3 * alone[s]:.2f}" for s in STRATEGIES] + [
            f"{1e3 * t_cast:.2f}", f"{1e3 * t_b:.1f}", f"{sart_time:.2f}", f"{t_b + t_fista:.2f}",
            " / ".join("met" if ok else "not met" for ok in (
                slowest <= (CAST_TARGET_SPARSE_S if scene.startswith("paper scale") else CAST_TARGET_DENSE_S),
                t_b <= B_TARGET_S, t_b + t_fista <= SOLVE_TARGET_S))])
        notes.append(f"{scene}: B has {B.matrix.nnz:,} non-zeros; projected FISTA took {fista.iterations} iterations "
                     f"({t_fista:.2f} s) to reach SART-{max(sart_iterations)}'s residual, "
                     f"{'reaching' if fista.converged else 'not reaching'} it.")
    _pareto(all_rows, docs / "mask_pareto.png")
    scaling = _scaling(setup, grid, *chosen["dense, 12.25 % E/N"])
    references = _against_references(grid, rays, *chosen["dense, 12.25 % E/N"], max(sart_iterations))
    n = max(sart_iterations)
    text = f"""# Illumination masks: what accuracy costs in time

Generated by `python -m benchmarks.masks{' --quick' if quick else ''}` (numba threads: {numba.get_num_threads()}).
Scene geometry: the paper's Fig. 2 scale, a {grid.shape[2]} x {grid.shape[1]} x {grid.shape[0]} z-stack
({grid.spacing_um[2]:.2f} um lateral, {grid.spacing_um[0]:.2f} um axial) and the illumination light field of a
1024 x 768 DMD behind 300 um lenslets: {rays.n_s} x {rays.n_t} lenslets of {rays.n_directions} x {rays.n_directions}
rays = {rays.n_rays:,} rays (60x/1.2 NA water, 470 nm). Spheres of 10-20 um diameter, E and N alternating.

The ray cast and B use the exact traversal (`core/illumination/traversal.py`): a ray counts every voxel
it enters, with its chord, under the 2D sine condition; rays outside the NA carry no light. The (ray,
voxel) pairs are found from the labelled voxels' side (runs of one class along x tested against the
few rays per direction that can reach them) or by walking every ray, whichever an estimate says is
cheaper; both give the same masks and the same B (tested). B holds float32 values, int32 indices.

Times are warm medians (9 runs for ray casts, 7 for B, 3 for short solves, 1 for 50 and more iterations).
Each strategy is timed alone (`compute_mask(..., strategy)`, one call per mask, its own time for the
mask), and the shared pass
that computes all three (`raycast_masks`) is timed apart: it is not divided among them. Cold start, in
this process, before the warm runs (numba compiles the kernels or loads them from its cache): ray cast
{first_cast:.2f} s, B {first_b:.2f} s, first solver call {first_solve:.2f} s.

Metrics: v = B r with the scene's alpha; contrast = mean(v at E) / mean(v at N) (paper Fig. 6; "inf"
when N receives exactly no light, 0 when E receives none); E coverage = mean(v at E) relative to S1;
residual = ||B r - v|| with v = 1 at E and 0 at N (Eq. 1). The ray-cast masks are binary: every selected
ray carries the full DMD intensity, so their residual against v = 1 is large and only their contrast and
coverage compare with the solvers'. SART and FISTA solve for v = 1, so their coverage relative to S1 is
small by design.

![Pareto plots](mask_pareto.png)

## Speed against the paper and the targets

| scene | S1 alone (ms) | S2 alone (ms) | S3 alone (ms) | S1+S2+S3 pass (ms) | B (ms) | SART {n} (s) | B + FISTA to SART-{n} residual (s) | targets: each strategy <= {1e3 * CAST_TARGET_SPARSE_S:.0f} ms sparse, <= {1e3 * CAST_TARGET_DENSE_S:.0f} ms otherwise / B <= {1e3 * B_TARGET_S:.0f} ms / B + solve <= {SOLVE_TARGET_S:.0f} s |
|---|---|---|---|---|---|---|---|---|
""" + "\n".join("| " + " | ".join(r) + " |" for r in perf) + "\n\n" + "\n".join(f"- {note}" for note in notes) + f"""

Paper: 7-10 s for the ray-cast masks (Matlab, i7 2.7 GHz); up to 8 hours for B plus SART at 12.25 %
non-zero voxels.

## Against references written here (dense scene)

Each job of the package against the plain way to do it, written apart in `benchmarks/_references.py`
and checked against the package's result: B from one sample per plane (the prototype the exact
traversal replaced), a textbook incremental DDA for the simulator's attenuated light (one thread
each), and SART / projected FISTA in float32 with two fused passes over B per iteration. Ratios are
package / reference, measured here in one run (B and its reference: medians of 7, timed in turn);
the package keeps float64 sums and chords, and SART's monotone step.

{format_markdown_table(["job", "package", "reference", "ratio", "target", "check"], references)}

## Scaling (dense scene)

{format_markdown_table(["case", "rays", "E/N voxels", "S2 alone (ms)", "S1+S2+S3 pass (ms)", "B (ms)", "B non-zeros"], scaling)}

## Accuracy and time per scene

""" + "\n\n".join(tables) + "\n"
    from .beam_transport import with_section_kept

    return write_text_atomic(docs / "mask_benchmark.md", with_section_kept(docs / "mask_benchmark.md", text))


def main(argv=None) -> None:
    bench_main(bench_masks, __doc__.splitlines()[0], "two scenes and short solves (a smoke run)", argv)


if __name__ == "__main__":
    main()
