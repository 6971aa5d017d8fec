"""``python -m benchmarks.dose_masks``: dose-constrained masks against S1-S3, SART and FISTA.

On the paper's Fig. 2 scale (the scenes of ``benchmarks.masks`` plus a transparent one): the exact
LP (HiGHS) and PDHG for both objectives, beside the ray-cast and least-squares masks dimmed to the
same N budgets; what PDHG needs to come within 2 % of the optimum; the dose error that putting a
dose mask on the mirrors leaves, against the number of frames; the per-target feasibility table.
Writes ``docs/dose_masks.md``, ``docs/dose_pareto.png`` and ``docs/dose_quantisation.png``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks._common import bench_main, timed
from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.illumination.dose import DOSE_METRIC_HEADER, dose_metrics, open_field_dose, scale_to_budgets
from napari_vlfe.core.illumination.feasibility import TARGET_HEADER, target_feasibility
from napari_vlfe.core.illumination.masks import compute_mask
from napari_vlfe.core.illumination.raycast import STRATEGIES, raycast_masks
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.simulation.samples import paper_fig2_grid, random_sphere_labels
from napari_vlfe.device.frames import mask_to_bitplanes, mask_to_equal_frames

from .masks import scenes as mask_scenes

DOSE, BUDGET = 0.1, 0.02  # fractions of the open-field dose F
TARGET_GAP, TARGET_S = 0.02, 2.0  # the issue: within 2 % of the exact optimum in <= 2 s
EXACT_LIMIT_S, PDHG_LIMIT_S = 120.0, 60.0  # so that the benchmark ends: HiGHS took minutes on dense "light"
FRAME_COUNTS = (1, 2, 4, 8, 16, 32, 64)
BIT_DEPTHS = (1, 2, 3, 4, 5, 6, 7, 8)


def scenes(grid) -> dict:
    out = {"transparent (alpha = 1), 0.16 %": (random_sphere_labels(grid, 0.0016, seed=0), 1.0)}
    out.update(mask_scenes(grid))
    return out


def _dose(B, labels, grid, rays, **options):
    """compute_mask's dose strategy on B, predicting nothing beyond its own dose metrics."""
    return compute_mask(labels, grid, rays, "dose", dose=DOSE, budget=BUDGET, transport=B, predict=False,
                        **options).solver


def _rows(B, labels, grid, rays, quick: bool):
    """(method, time s, DoseMetrics, note) for every method on one scene."""
    rows = []
    masks, t_cast = timed(lambda: raycast_masks(labels, grid, rays), 3)
    for name in STRATEGIES:
        rows.append((name, t_cast, dose_metrics(B, scale_to_budgets(B, masks[name], BUDGET), DOSE, BUDGET),
                     "binary ray cast (one shared pass), dimmed to the budgets"))
    # the least-squares solvers aimed at the dose itself: v = d F at E and 0 at N
    target = np.where(B.row_class == LABEL_E, DOSE * open_field_dose(grid, rays), 0.0)
    for label, strategy, n_iter in (("SART 50", "SART", 50), ("FISTA 100", "FISTA", 100)):
        solved = compute_mask(labels, grid, rays, strategy, n_iter=n_iter, target=target, transport=B, predict=False)
        rows.append((label, solved.timings.mask_s,
                     dose_metrics(B, scale_to_budgets(B, solved.mask, BUDGET), DOSE, BUDGET),
                     "least squares v = dose at E, 0 at N, dimmed to the budgets"))
    exact, first_order = {}, {}
    for objective in ("light", "weakest"):
        start = time.perf_counter()
        try:
            result = _dose(B, labels, grid, rays, objective=objective,
                           solver_options={"method": "exact", "time_limit_s": EXACT_LIMIT_S})
        except RuntimeError as exc:
            result, failure = None, str(exc)  # PDHG's certified gap is the only bound then
        t = time.perf_counter() - start
        exact[objective] = (result, t)
        if result is None:
            rows.append((f"dose, {objective}, exact", t, None, f"no solution: {failure.split(': ', 1)[-1]}"))
        else:
            rows.append((f"dose, {objective}, exact", t, result.metrics,
                         f"HiGHS; objective {result.objective_value:.6g}"))
        for tol in ((TARGET_GAP,) if quick else (TARGET_GAP, 0.001)):
            pdhg, t = timed(lambda objective=objective, tol=tol: _dose(
                B, labels, grid, rays, objective=objective, solver_options={
                    "method": "pdhg", "tol": tol, "max_iter": 3000, "time_limit_s": PDHG_LIMIT_S}), 1)
            if tol == TARGET_GAP:
                first_order[objective] = (pdhg, t)
            off = "" if result is None else f"; off the exact optimum by {_off(pdhg, result):.2%}"
            stopped = "" if pdhg.converged else f" (stopped at {pdhg.iterations} iterations / {PDHG_LIMIT_S:.0f} s)"
            rows.append((f"dose, {objective}, PDHG tol {tol:g}", t, pdhg.metrics,
                         f"{pdhg.iterations} iterations, certified gap {pdhg.info['certified_gap']:.2%}{stopped}{off}"))
    return rows, exact, first_order, masks


def _off(result, reference) -> float:
    return abs(result.objective_value - reference.objective_value) / max(abs(reference.objective_value), 1e-300)


def _speed(B, labels, grid, rays, exact: dict, first_order: dict, repeats: int):
    """PDHG stopped at a certified gap of 2 %: its time (median of ``repeats``; the run of the table
    when 1), and how far it is from the exact optimum."""
    out = []
    for objective, (reference, t_exact) in exact.items():
        result, t = first_order[objective]
        if repeats > 1:
            result, t = timed(lambda objective=objective: _dose(
                B, labels, grid, rays, objective=objective, solver_options={
                    "method": "pdhg", "tol": TARGET_GAP, "max_iter": 3000, "time_limit_s": PDHG_LIMIT_S}), repeats)
        out.append((objective, t, None if reference is None else _off(result, reference), result, t_exact,
                    reference is not None))
    return out


def _quantisation(B, rays, mask):
    """Dose error of a dose mask shown as K equal frames or K bit planes, read back from the frames."""
    geometry = Mla2Geometry.nominal(rays)
    index = geometry.pixel_rays()
    unit = open_field_dose(B.grid, B.rays)
    is_e, is_n = B.row_class == LABEL_E, B.row_class == LABEL_N
    # rays behind no DMD pixel (22 directions per lenslet on 21.9 pixels: some lenslets have one column
    # fewer) cannot be shown at any K: that floor is measured apart, and the quantisation error against
    # what the mirrors can show
    _, pixels = frame_to_mask(np.zeros(geometry.dmd_shape, bool), geometry, index)
    showable = mask.ravel() * (pixels.ravel() > 0)
    v_full = B.matrix @ mask.ravel()
    v = B.matrix @ showable
    floor = {"light share": float(1 - showable.sum() / max(mask.sum(), 1e-300)),
             "max E error": float(np.abs(v - v_full)[is_e].max() / unit / DOSE) if is_e.any() else 0.0,
             "rays": int(np.count_nonzero(pixels == 0)), "of": int(pixels.size)}
    rows = []
    for scheme, counts in (("equal frames", FRAME_COUNTS), ("bit planes", BIT_DEPTHS)):
        for k in counts:
            for rounding in ("nearest", "down"):
                if scheme == "equal frames":
                    frames = mask_to_equal_frames(mask, geometry, k, rounding)
                    shown = np.mean([frame_to_mask(f, geometry, index)[0] for f in frames], axis=0)
                else:
                    planes, weights = mask_to_bitplanes(mask, geometry, k, rounding)
                    shown = sum(w * frame_to_mask(p, geometry, index)[0] for p, w in zip(planes, weights))
                v_q = B.matrix @ shown.ravel().astype(np.float64)
                error_e = np.abs(v_q[is_e] - v[is_e]).max() / unit / DOSE
                worst_n = v_q[is_n].max() / unit / BUDGET if is_n.any() else 0.0
                m = dose_metrics(B, shown, DOSE, BUDGET)
                rows.append((scheme, k, rounding, error_e, m.weakest_fraction, worst_n, m.budgets_met))
    return rows, floor


def _pareto(all_rows: dict, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    markers = {"S1": "v", "S2": "^", "S3": "<", "SART 50": "s", "FISTA 100": "D"}
    for index, (scene, rows) in enumerate(all_rows.items()):
        colour = f"C{index}"
        for name, t, m, _ in rows:
            if m is None:
                continue
            marker = markers.get(name, "o" if "exact" in name else "*")
            kwargs = {"color": colour, "marker": marker, "linestyle": "none", "alpha": 0.85}
            axes[0].plot(max(t, 1e-4), max(m.weakest_fraction, 1e-4), **kwargs)
            axes[1].plot(max(t, 1e-4), max(m.total_light, 1e-2), **kwargs)
        axes[0].plot([], [], color=colour, marker="o", linestyle="none", label=scene)
    for name, marker in list(markers.items()) + [("dose LP, exact", "o"), ("dose LP, PDHG", "*")]:
        axes[1].plot([], [], color="grey", marker=marker, linestyle="none", label=name)
    axes[0].axhline(1.0, color="k", lw=0.8, ls="--")
    axes[0].set_ylabel("weakest E voxel: dose / required (N budgets kept)")
    axes[1].set_ylabel("total light (mirror-exposures)")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[1].legend(fontsize=7, loc="lower right", ncol=2)
    fig.suptitle(f"Dose masks against S1-S3, SART and FISTA (dose {DOSE} F at E, budget {BUDGET} F at N)",
                 fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _quantisation_plot(rows, path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for scheme, style in (("equal frames", "-"), ("bit planes", "--")):
        for rounding, colour in (("nearest", "C0"), ("down", "C1")):
            sub = [r for r in rows if r[0] == scheme and r[2] == rounding]
            ax.plot([r[1] for r in sub], [max(r[3], 1e-6) for r in sub], style, color=colour, marker="o",
                    label=f"{scheme}, {rounding}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("frames per exposure (K)")
    ax.set_ylabel("max |dose error| at E / required dose")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def bench_dose_masks(docs: Path = Path("docs"), quick: bool = False) -> Path:
    import numba

    docs = Path(docs)
    setup = paper_60x_setup()
    grid = paper_fig2_grid(setup.imaging, setup.illumination)
    rays = RayBundle.from_side(setup.illumination)
    unit = open_field_dose(grid, rays)
    # the first calls: numba compiles the PDHG kernels or loads them from its cache
    probe_labels = random_sphere_labels(grid, 0.01, seed=5)
    probe = transport_matrix(probe_labels, grid, rays, 0.9)
    start = time.perf_counter()
    _dose(probe, probe_labels, grid, rays, solver_options={"max_iter": 16})
    first = time.perf_counter() - start
    chosen = scenes(grid)
    if quick:
        chosen = dict(list(chosen.items())[:2])
    all_rows, sections, speed_rows, quantisation, feasibility = {}, [], [], None, None
    for scene, (labels, alpha) in chosen.items():
        B = transport_matrix(labels, grid, rays, alpha)
        rows, exact, first_order, masks = _rows(B, labels, grid, rays, quick)
        all_rows[scene] = rows
        n_e, n_n = int(np.count_nonzero(labels == LABEL_E)), int(np.count_nonzero(labels == LABEL_N))
        sections.append(
            f"### {scene} (alpha = {alpha}, {n_e:,} E and {n_n:,} N voxels, B: {B.matrix.nnz:,} non-zeros)\n\n"
            + format_markdown_table(["method", "time (s)"] + DOSE_METRIC_HEADER + ["note"],
                                    [[name, f"{t:.3f}"] + (m.as_row() if m is not None else ["-"] * len(
                                        DOSE_METRIC_HEADER)) + [note] for name, t, m, note in rows]))
        if scene.startswith(("paper scale", "dense")):
            repeats = 1 if quick or scene.startswith("dense") else 3
            for objective, t, off, result, t_exact, solved in _speed(B, labels, grid, rays, exact, first_order, repeats):
                # within 2 % of the optimum: measured against HiGHS's optimum, or, where HiGHS did not
                # finish, certified by PDHG's own dual bound
                gap = result.info["certified_gap"]
                close = off <= TARGET_GAP if solved else (result.converged and gap <= TARGET_GAP)
                speed_rows.append([scene, objective, f"{t:.2f}", f"{result.iterations}", f"{gap:.2%}",
                                   f"{off:.2%}" if solved else "HiGHS unsolved",
                                   f"{t_exact:.2f}" if solved else f"> {EXACT_LIMIT_S:.0f}",
                                   "met" if t <= TARGET_S and close else "not met"])
        if scene == "E behind N" or (quick and scene.startswith("paper scale")):
            quantisation = (scene, *_quantisation(B, rays, (exact["light"][0] or first_order["light"][0]).mask))
        if scene == "E behind N" or (quick and feasibility is None):
            # each E object's own LPs (no joint mask needed): target_feasibility alone
            feasibility = (scene, target_feasibility(B, DOSE, BUDGET, s2_mask=masks["S2"]))
    _pareto(all_rows, docs / "dose_pareto.png")
    quantisation_text = ""
    if quantisation is not None:
        quantisation_scene, quantisation, floor = quantisation
        _quantisation_plot(quantisation, docs / "dose_quantisation.png")
        quantisation_text = format_markdown_table(
            ["scheme", "K", "rounding", "max dose error at E / dose (against the showable mask)",
             "weakest E: dose / required",
             "brightest N / budget", "budgets kept"],
            [[s, str(k), rnd, f"{e:.4f}", f"{w:.4f}", f"{n:.4f}", "yes" if ok else "no"]
             for s, k, rnd, e, w, n, ok in quantisation])
    floor_text = ""
    if quantisation is not None:
        pitch = Mla2Geometry.nominal(rays).pitch_px
        floor_text = (
            f"Apart from quantisation, the nominal MLA2 geometry cannot show every ray: {floor['rays']:,} of the "
            f"{floor['of']:,} rays have no DMD pixel (a lenslet spans {pitch:.3f} pixels for {rays.n_directions} "
            f"directions), carrying {100 * floor['light share']:.2f} % of this mask's light; that alone changes an E "
            f"voxel's dose by up to {floor['max E error']:.4f} of its dose at any K. The error column is measured "
            "against the mask the mirrors can show (those rays off), so it is the quantisation error alone.")
    scene_name, table = feasibility
    ordered = sorted(table, key=lambda row: row.reachable_fraction)
    dropped = sum(1 for row in table if row.s2_fraction == 0)
    reachable = sum(1 for row in table if row.reachable)
    dropped_reachable = sum(1 for row in table if row.s2_fraction == 0 and row.reachable)
    feasibility_text = (
        f"{scene_name}: {len(table)} E objects (face-connected components), {reachable} reachable alone within "
        f"the budgets; S2 leaves {dropped} of them with a dark voxel, {dropped_reachable} of which a dose mask can "
        f"give their whole dose. The 12 hardest:\n\n"
        + format_markdown_table(TARGET_HEADER, [row.as_row() for row in ordered[:12]]))
    text = f"""# Dose-constrained masks: what accuracy costs in time

Generated by `python -m benchmarks.dose_masks{' --quick' if quick else ''}` (numba threads: {numba.get_num_threads()}).
The paper's Fig. 2 scale: a {grid.shape[2]} x {grid.shape[1]} x {grid.shape[0]} z-stack and {rays.n_rays:,} illumination
rays (the geometry of `docs/mask_benchmark.md`). Every E voxel asks for a dose of {DOSE} F and every N voxel
allows at most {BUDGET} F, with F = {unit:.1f} (B's units) the open-field dose: what a voxel of a transparent
sample receives with every ray on (`open_field_dose`, tested against the analytic law
F = (dy dx / d^2) sum_k sec theta_k).

Methods (`core/illumination/dose.py`):
- **dose, light**: min total light + w * missing dose s.t. B_E r + d s >= d, B_N r <= b, r, s in [0, 1]
  (w = the number of rays that reach E: a dose that can be met is met first);
- **dose, weakest**: max t s.t. B_E r >= t d, B_N r <= b, r in [0, 1];
- **exact**: HiGHS through `scipy.optimize.linprog`; **PDHG**: restarted, Ruiz + Pock-Chambolle
  preconditioned primal-dual hybrid gradient (as PDLP) on the numba CSR kernels, stopped when the best
  budget-repaired primal point is within `tol` of the best dual bound (a certified gap: never more than
  `tol` from the optimum);
- S1-S3, SART and FISTA masks are not made for doses (SART and FISTA here fit v = d F at E and 0 at N in
  least squares, 50 and 100 iterations): each is dimmed (or brightened) by the one factor that
  puts its brightest N voxel at the budget (`scale_to_budgets`), so all rows keep every budget and compare
  on what they give E.

Every mask's figures come from B r computed afresh with scipy in float64; "budgets kept" is checked, never
assumed. Times are single runs (medians of 3 for the target at paper scale); the first PDHG call in this
process took {first:.2f} s (numba compiling or loading its kernels), not counted below.

![Pareto plots](dose_pareto.png)

## Speed target: within {TARGET_GAP:.0%} of the exact optimum in <= {TARGET_S:.0f} s

PDHG with `tol={TARGET_GAP}` (a certified gap of {TARGET_GAP:.0%}), against HiGHS's exact optimum. HiGHS runs
with a {EXACT_LIMIT_S:.0f} s limit and PDHG with {PDHG_LIMIT_S:.0f} s; where HiGHS did not finish, the gap between
PDHG's best budget-repaired point and its best dual bound (weak duality: every variable is boxed) is the proof of
distance to the optimum.

{format_markdown_table(["scene", "objective", "PDHG (s)", "iterations", "certified gap", "off the exact optimum",
                         "exact LP (s)", "target"], speed_rows)}

## Per-target feasibility

For each E object alone: the largest share of its dose reachable within the N budgets, the smallest
uniform N budget (fraction of F) that gives it its whole dose, and what the S2 mask gives its weakest voxel.
{feasibility_text}

## On the mirrors: dose error against the number of frames

The "light" dose mask of the {quantisation_scene if quantisation is not None else "-"} scene shown as K binary frames of equal exposure (K + 1 grey levels) or as K
binary-weighted bit planes (2^K levels; the least significant plane lasts exposure / (2^K - 1), at least
105 us on the DLPC900, so K <= 6 at a 10 ms exposure). Each ray's time average is read back from the
frames through the MLA2 geometry (`frame_to_mask`), then B r again. Rounding down never adds light to
a ray, so every budget holds; rounding to nearest can exceed a budget (the column "brightest N / budget").

{floor_text}

![dose error against K](dose_quantisation.png)

{quantisation_text}

## Accuracy and time per scene

""" + "\n\n".join(sections) + "\n"
    from .beam_transport import with_section_kept

    return write_text_atomic(docs / "dose_masks.md", with_section_kept(docs / "dose_masks.md", text))


def main(argv=None) -> None:
    bench_main(bench_dose_masks, __doc__.splitlines()[0], "two scenes and one tolerance (a smoke run)", argv)


if __name__ == "__main__":
    main()
