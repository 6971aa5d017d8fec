"""Dose-constrained masks: every E target its dose, every N voxel under its budget.

The ray-cast masks (S1-S3) say which rays are on; SART and FISTA fit v = 1 at E and 0 at N in least
squares. An optogenetics or bleaching experiment asks for bounds instead: each E voxel at least a
dose d_i (enough light to respond), each N voxel at most a budget b_i (below the level that
activates, bleaches or heats it), every mirror on for a fraction r_j in [0, 1] of the exposure.
That is a linear programme in the transport matrix B of Eq. 1 (v = B r), solved here two ways:
exactly with HiGHS (:func:`scipy.optimize.linprog`) as the reference, and by a restarted,
diagonally preconditioned primal-dual hybrid gradient (PDHG, the method of PDLP) whose products
with B are the parallel CSR kernels of :mod:`.solvers`, for the paper's Fig. 2 scale.

Units: doses and budgets are fractions of the **open-field dose** F (:func:`open_field_dose`), the
light a voxel of a transparent sample receives with every ray of the illumination light field on
for the whole exposure. ``dose=0.3, budget=0.05`` asks for 30 % of full light on every E voxel and
at most 5 % on any N voxel.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination._dose_lp import _build_lp, _solve_exact
from napari_vlfe.core.illumination._pdhg import _pdhg
from napari_vlfe.core.illumination.metrics import mask_rays
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import limits_threads

__all__ = ["DOSE_OBJECTIVES", "DOSE_METHODS", "DoseMetrics", "DoseResult", "open_field_dose", "dose_mask",
           "dose_metrics", "scale_to_budgets", "row_values", "showable_rays"]

#: "light": the least total light with every dose met; "weakest": the strongest weakest E voxel
DOSE_OBJECTIVES = ("light", "weakest")
#: "exact": HiGHS; "pdhg": restarted PDHG with a certified gap; "auto": HiGHS where it is expected
#: to finish (EXACT_NNZ_LIMIT, EXACT_WORK_LIMIT, EXACT_ATTEMPT_S), PDHG where not
DOSE_METHODS = ("auto", "pdhg", "exact")
# "auto" solves exactly up to this many non-zeros of the LP (HiGHS: 0.1 s at 18k, 15 s at 4.8M here)
EXACT_NNZ_LIMIT = 1_000_000
# above it, "auto" tries HiGHS first where rows x non-zeros (a dual simplex's iterations grow with the
# rows, each one's pricing with the non-zeros) is at most this, for at most EXACT_ATTEMPT_S seconds.
# Measured here: the microsphere sample's dose LP on B_beam (1,513 rows, 2.9 M non-zeros: 4.4e9)
# HiGHS 7-8 s exact, PDHG 39 s for 4,000 iterations with a certified gap of 62 % (21 of 145 doses
# short); the dense benchmark scene (18,514 rows, 6 M: 1.1e11) HiGHS > 120 s, PDHG 23 s
EXACT_WORK_LIMIT = 2e10
EXACT_ATTEMPT_S = 30.0
# a dose counts as met within this relative tolerance (float32 coefficients of B, solver tolerance)
DOSE_TOLERANCE = 1e-6


def open_field_dose(grid: VolumeGrid, rays: RayBundle) -> float:
    """F: the light one voxel of a transparent sample receives with every ray on, in B's units.

    Notes
    -----
    B weighs a ray's light in a voxel by its chord over dz (Eq. 1 with the exact traversal). The
    rays of one direction cross every plane z = const at a density of 1 / d^2 (one per lenslet,
    d the lenslet spacing in the sample); per unit area normal to the rays that is
    1 / (d^2 cos theta), so their chords in a voxel of volume dz dy dx sum to
    dz dy dx / (d^2 cos theta). Over the directions inside the NA, with
    1 / cos theta = sqrt(1 + (dy/dz)^2 + (dx/dz)^2) of each direction,

        F = (dy dx / d^2) * sum_k sqrt(1 + slope_y,k^2 + slope_x,k^2).

    A voxel away from the light field's lateral edges receives F on average (tested against the row
    sums of B).

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Eq. 1 (the light a voxel receives from the rays that cross it).

    Examples
    --------
    A voxel of a transparent sample, away from the edges, receives F with every mirror on (the row
    sums of B at alpha = 1):

    >>> import numpy as np
    >>> from napari_vlfe.core import RayBundle, VolumeGrid, paper_60x_setup, transport_matrix
    >>> rays = RayBundle.from_side(paper_60x_setup().illumination)
    >>> d = rays.lenslet_spacing_um
    >>> grid = VolumeGrid.centred([0.0], 5, 5, d, d)
    >>> labels = np.zeros(grid.shape, np.uint8)
    >>> labels[0, 2, 2] = 1
    >>> B = transport_matrix(labels, grid, rays, alpha=1.0)
    >>> bool(np.isclose(B.matrix.sum(), open_field_dose(grid, rays), rtol=1e-4))
    True
    """
    _, dy, dx = grid.spacing_um
    slope_y, slope_x = rays.slopes()
    pupil = rays.pupil()
    secant = np.sqrt(1.0 + slope_y[pupil] ** 2 + slope_x[pupil] ** 2)
    return float(dy * dx / rays.lenslet_spacing_um**2 * secant.sum())


def row_values(transport: TransportMatrix, e_value, n_value, objects=None) -> np.ndarray:
    """One value per row of B: ``e_value`` at E rows, ``n_value`` at N rows.

    Each value is a number, or a mapping ``{object id: number}`` looked up in ``objects`` (an
    integer volume on the labels' grid, e.g. instance labels from a segmentation) at each row's
    voxel; a row whose object is not in the mapping gets the mapping's ``"default"`` entry."""
    n_rows = transport.matrix.shape[0]
    out = np.empty(n_rows, dtype=np.float64)
    ids = None
    if objects is not None:
        objects = np.asarray(objects)
        if objects.shape != transport.grid.shape:
            raise ValueError(f"objects must be on the labels' grid {transport.grid.shape}, got shape {objects.shape}")
        ids = objects.ravel()[transport.voxel_index]
    for cls, value, name in ((LABEL_E, e_value, "dose"), (LABEL_N, n_value, "budget")):
        rows = transport.row_class == cls
        if isinstance(value, dict):
            if ids is None:
                raise ValueError(f"a per-object {name} needs the objects volume")
            default = value.get("default", math.nan)
            lookup = np.array([value.get(int(i), default) for i in ids[rows]], dtype=np.float64)
            out[rows] = lookup
        else:
            out[rows] = float(value)
    return out


def _per_row(name: str, value, transport: TransportMatrix, cls: int, allow_inf: bool) -> np.ndarray:
    """A number or one value per row of B (only the rows of class ``cls`` are used), checked."""
    n_rows = transport.matrix.shape[0]
    rows = transport.row_class == cls
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number or one number per row of B, got {value!r}")
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(n_rows, float(array))
    if array.shape != (n_rows,):
        raise ValueError(f"{name} must be a number or an array of one value per row of B ({n_rows}), "
                         f"got shape {array.shape}")
    picked = array[rows]
    if np.isnan(picked).any() or (picked < 0).any() or (not allow_inf and np.isinf(picked).any()):
        kind = "non-negative numbers or inf (no budget)" if allow_inf else "finite non-negative numbers"
        raise ValueError(f"{name} must be {kind} (fractions of the open-field dose), got "
                         f"{np.unique(picked[np.isnan(picked) | (picked < 0) | np.isinf(picked)])[:5].tolist()}")
    return picked


@dataclass
class DoseMetrics:
    """What a mask does against doses and budgets, all in fractions of the open-field dose F."""

    min_dose_e: float  # the weakest E voxel's dose
    mean_dose_e: float
    cv_dose_e: float  # coefficient of variation of the dose over E voxels
    weakest_fraction: float  # min over E of dose / required dose (>= 1: every dose met)
    doses_met: int  # E voxels at or above their dose
    n_e: int
    max_dose_n: float
    worst_budget_fraction: float  # max over N of dose / budget (<= 1: every budget kept)
    budgets_met: bool
    total_light: float  # sum of r: mirrors' on-time in full exposures
    fraction_lit: float  # total light over the rays inside the NA
    missing_dose: float  # sum over E of the missing share of each voxel's dose, max(0, 1 - dose / required)

    @property
    def feasible(self) -> bool:
        return self.budgets_met and self.doses_met == self.n_e

    def as_row(self) -> list[str]:
        return [f"{self.min_dose_e:.4f}", f"{self.mean_dose_e:.4f}", f"{self.cv_dose_e:.3f}",
                f"{self.doses_met}/{self.n_e}", f"{self.max_dose_n:.4f}", "yes" if self.budgets_met else "no",
                f"{self.total_light:.1f}"]


DOSE_METRIC_HEADER = ["min dose at E", "mean dose at E", "CV at E", "doses met", "max dose at N", "budgets kept",
                      "total light"]


def dose_metrics(transport: TransportMatrix, mask, dose, budget, light=None) -> DoseMetrics:
    """Doses v = B r at E and N in fractions of F, against the required doses and the budgets.

    ``v`` is computed with scipy's own sparse product in float64, not the solvers' kernels; or,
    with ``light`` (per row of B, B's units), taken from elsewhere: e.g. the simulator's light at
    B's voxels (:func:`~napari_vlfe.core.simulation.engine.simulated_dose`)."""
    r = mask_rays(transport, mask)
    B = transport.matrix
    d = _per_row("dose", dose, transport, LABEL_E, allow_inf=False)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    unit = open_field_dose(transport.grid, transport.rays)
    if light is None:
        v = (sparse.csr_matrix(B) @ r) / unit
    else:
        v = np.asarray(light, dtype=np.float64).ravel() / unit
        if v.shape != (B.shape[0],):
            raise ValueError(f"light must hold one value per row of B ({B.shape[0]}), got {np.shape(light)}")
    is_e, is_n = transport.row_class == LABEL_E, transport.row_class == LABEL_N
    v_e, v_n = v[is_e], v[is_n]
    wanted = d > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(wanted, v_e / np.where(wanted, d, 1.0), np.inf)
        over = np.where(np.isfinite(b) & (b > 0), v_n / np.where(b > 0, b, 1.0), np.where(v_n > 0, np.inf, 0.0))
        over = np.where(np.isinf(b), 0.0, over)
    mean_e = float(v_e.mean()) if v_e.size else 0.0
    cv = float(v_e.std() / mean_e) if mean_e > 0 else 0.0
    met = int(np.count_nonzero(v_e >= d * (1 - DOSE_TOLERANCE)))
    n_pupil = transport.rays.n_rays_in_pupil
    return DoseMetrics(
        min_dose_e=float(v_e.min()) if v_e.size else 0.0, mean_dose_e=mean_e, cv_dose_e=cv,
        weakest_fraction=float(ratio.min()) if wanted.any() else math.inf, doses_met=met, n_e=int(v_e.size),
        max_dose_n=float(v_n.max()) if v_n.size else 0.0, worst_budget_fraction=float(over.max()) if over.size else 0.0,
        budgets_met=bool(np.all(v_n <= b * (1 + DOSE_TOLERANCE))), total_light=float(r.sum()),
        fraction_lit=float(r.sum() / n_pupil) if n_pupil else 0.0,
        missing_dose=float(np.sum(np.maximum(0.0, 1.0 - np.where(wanted, v_e / np.where(wanted, d, 1.0), 1.0)))))


def scale_to_budgets(transport: TransportMatrix, mask, budget) -> np.ndarray:
    """A mask scaled by the largest factor that keeps every N budget and every ray in [0, 1].

    How a binary or least-squares mask (S1-S3, SART, FISTA) is compared with a dose mask: dimmed
    until its brightest N voxel sits at its budget, or brightened until a mirror is fully on."""
    r = np.clip(mask_rays(transport, mask), 0.0, None)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    v_n = (sparse.csr_matrix(transport.matrix)[transport.row_class == LABEL_N] @ r) / open_field_dose(
        transport.grid, transport.rays)
    factor = 1.0 / r.max() if r.max() > 0 else 0.0
    lit = v_n > 0
    if lit.any():
        factor = min(factor, float(np.min(b[lit] / v_n[lit])))
    return (r * factor).reshape(np.shape(mask))


# ----------------------------------------------------------------------------------------------
# the linear programme


@dataclass
class DoseResult:
    """A dose mask and how it was found.

    ``mask`` is (V, U, T, S) float in [0, 1]; ``metrics`` are computed from B r afresh."""

    mask: np.ndarray
    objective: str
    method: str
    metrics: DoseMetrics
    objective_value: float  # "light": total light + dose_priority * missing dose; "weakest": min dose / required
    time_s: float
    iterations: int
    converged: bool
    info: dict = field(default_factory=dict)


@limits_threads
def dose_mask(
    transport: TransportMatrix,
    dose=0.3,
    budget=0.05,
    *,
    objective: str = "light",
    method: str = "auto",
    tol: float = 1e-3,
    max_iter: int = 4000,
    time_limit_s: float | None = None,
    dose_priority: float | None = None,
    mirrors="nominal",
    margin: float = 0.0,
    threads: int | None = None,
    progress: ProgressCallback = None,
) -> DoseResult:
    """A continuous mask r in [0, 1] that gives every E voxel its dose and keeps every N voxel
    within its budget.

    Parameters
    ----------
    transport : TransportMatrix
        B of Eq. 1 with the sample's attenuation.
    dose : float or array
        Required dose at E, as a fraction of the open-field dose F: one number, or one per row of
        B (see :func:`row_values` for per-object doses). A row with dose 0 asks for nothing.
    budget : float or array
        Largest dose allowed at N, fraction of F; ``inf`` for no limit.
    objective : "light" or "weakest"
        ``"light"``: meet every dose with the least total light (sum of r). Where the budgets do
        not allow every dose, it minimises light plus ``dose_priority`` times the *total* missing
        share of the doses (an L1 trade-off, not max-min). With the default priority every E
        voxel's best ray is worth its light, so a dose is met as far as the budgets let its rays go
        (one ray that can give 83 % of a dose is lit), but the shortfall may fall on a few voxels
        (some met in full, some far short) where ``"weakest"`` shares it evenly. With a priority
        below the light a dose costs, a dose is left missing rather than paid for (that ray stays
        off at ``dose_priority=1``). The shortfall is reported in ``metrics``.
        ``"weakest"``: maximise the smallest ratio dose / required dose over E within the budgets
        (using all the light the budgets allow).
    method : "auto", "pdhg" or "exact"
        First-order primal-dual (large scenes) or HiGHS's LP solver (the reference). "auto": exact
        up to ``EXACT_NNZ_LIMIT`` non-zeros of the LP; above it, where rows x non-zeros is at most
        ``EXACT_WORK_LIMIT``, HiGHS for at most ``EXACT_ATTEMPT_S`` seconds (PDHG can take far
        longer on such an LP and still leave doses short), then PDHG for the rest of
        ``time_limit_s`` if HiGHS did not finish (``info["exact_attempt_s"]`` says how long it
        ran); PDHG alone on larger LPs. HiGHS reports no progress while it runs (scipy's interface
        takes no callback): with a time limit (``time_limit_s``, or "auto"'s attempt) and a
        ``progress`` callback it runs in a thread of its own and a cancel returns within 0.25 s
        (HiGHS itself runs on to its limit in the background); without a limit, a cancel lands
        when it returns.
    tol : float
        Relative KKT tolerance of PDHG (primal infeasibility, dual infeasibility, duality gap).
    max_iter, time_limit_s
        Limits of PDHG; ``time_limit_s`` also bounds HiGHS, which then raises RuntimeError.
    dose_priority : float, optional
        ``"light"`` only: the light one whole missing dose of one E voxel is worth; default the
        larger of the number of rays that reach E (all of them on) and twice the light any E
        voxel's best ray costs per share of its dose (``max_i 2 d_i / max_j B_ij``), so a dose is
        met wherever it can be, and pursued as far as it goes where it cannot.
    mirrors : "nominal", Mla2Geometry, bool array (V, U, T, S) or None
        Which rays the DMD can show: only those are variables, so a planned dose is one the device
        can deliver. ``"nominal"`` (default): MLA2's nominal geometry on the side's DMD
        (:meth:`~napari_vlfe.core.optics.mla2.Mla2Geometry.nominal`; at the paper's 60x set-up
        7,112 of 779,240 rays fall between pixels); a geometry (a measured one) or a mask of the
        showable rays; None: every ray (the paper's idealisation). ``info["rays_without_pixel"]``
        says how many rays were left out.
    margin : float
        Headroom on every dose, a fraction: the LP asks for ``(1 + margin) d``, the metrics judge
        against d. For what the plan's model leaves out (B_beam's quadrature against the converged
        beam, a calibration's error); its price in light is in ``docs/dose_masks.md``.
    threads : int, optional
        Threads for numba, BLAS, FFTs and dask's local scheduler (:func:`~napari_vlfe.core.threads.thread_limits`);
        default :func:`~napari_vlfe.core.threads.default_threads` (the free CPUs; 1 in a dask worker).

    Returns
    -------
    DoseResult
        Every budget holds in the returned mask (over-budget rays dimmed after the solve, then
        checked with scipy's float64 product in ``metrics``), whichever method and however early
        PDHG stopped; ``metrics`` say how far each dose is met.

    Notes
    -----
    With B_E and B_N the rows of B at E and N, d and b the doses and budgets times F:

    * ``"light"``: min sum_j r_j + w sum_i s_i  s.t.  B_E r + d s >= d,  B_N r <= b,
      0 <= r <= 1, 0 <= s <= 1 (s_i the missing share of voxel i's dose, w = ``dose_priority``);
    * ``"weakest"``: max t  s.t.  B_E r >= t d,  B_N r <= b,  0 <= r <= 1, 0 <= t <= t_max.

    Rays that reach no E voxel with a dose are off (they add only light, and light on N); N
    voxels with no budget or reached by no such ray impose nothing. PDHG: x <- proj(x - tau (c -
    K^T y)), y <- max(0, y + sigma (q - K (2 x_new - x))) on the LP scaled by Ruiz and
    Pock-Chambolle (so ||K|| <= 1 and tau = sigma = 0.99 / omega and 0.99 omega), restarted from
    the better of the last and the averaged iterate when its KKT error falls by 0.2 (or by 0.8 and
    stops falling), with the primal weight omega updated at each restart (Applegate et al. 2021).

    References
    ----------
    .. [1] D. Applegate et al., "Practical large-scale linear programming using primal-dual hybrid
       gradient", NeurIPS 2021 (PDLP).
    .. [2] Q. Huangfu and J. A. J. Hall, "Parallelizing the dual revised simplex method", Math. Prog.
       Comp. 10, 119-142 (2018) (HiGHS).

    Examples
    --------
    >>> from napari_vlfe.core import shadowed_target, transport_matrix
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> B = transport_matrix(labels, grid, rays, alpha=0.5)
    >>> result = dose_mask(B, dose=0.1, budget=0.02)
    >>> result.metrics.budgets_met, result.metrics.doses_met == result.metrics.n_e
    (True, True)
    """
    if not isinstance(transport, TransportMatrix):
        raise ValueError(f"transport must be a TransportMatrix (from transport_matrix), got {type(transport).__name__}")
    if objective not in DOSE_OBJECTIVES:
        raise ValueError(f"objective must be one of {DOSE_OBJECTIVES}, got {objective!r}")
    if method not in DOSE_METHODS:
        raise ValueError(f"method must be one of {DOSE_METHODS}, got {method!r}")
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if (isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer, float, np.floating))
            or not math.isfinite(max_iter) or int(max_iter) != max_iter or max_iter < 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    if time_limit_s is not None and (isinstance(time_limit_s, bool) or not isinstance(time_limit_s, (int, float, np.number))
                                     or not math.isfinite(time_limit_s) or time_limit_s <= 0):
        raise ValueError(f"time_limit_s must be a positive number of seconds (or None: no limit), got {time_limit_s!r}")
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < 1:
        raise ValueError(f"margin must be a fraction in [0, 1), got {margin!r}")
    if dose_priority is not None and not (dose_priority > 0 and math.isfinite(dose_priority)):
        raise ValueError(f"dose_priority must be a positive number, got {dose_priority!r}")
    d = _per_row("dose", dose, transport, LABEL_E, allow_inf=False)
    b = _per_row("budget", budget, transport, LABEL_N, allow_inf=True)
    showable = showable_rays(transport.rays, mirrors)
    unit = open_field_dose(transport.grid, transport.rays)
    start = time.perf_counter()
    lp = _build_lp(transport, d * (1.0 + margin) * unit, b * unit, objective, dose_priority, showable)
    attempt = None  # "auto" above EXACT_NNZ_LIMIT: HiGHS's time limit for a first try
    if method == "auto":
        method = "exact" if lp.nnz <= EXACT_NNZ_LIMIT else "pdhg"
        if method == "pdhg" and float(lp.shape[0]) * lp.nnz <= EXACT_WORK_LIMIT:
            attempt = EXACT_ATTEMPT_S if time_limit_s is None else min(EXACT_ATTEMPT_S, time_limit_s)
    r = np.zeros(transport.matrix.shape[1])
    info: dict = {"iterations": 0, "converged": True}
    if lp.n_rays and lp.shape[0]:
        x = None
        if attempt is not None:
            report(progress, 0, 1, "dose mask (exact, HiGHS)")
            tried = time.perf_counter()
            try:
                x, info = _solve_watched(lp, attempt, progress)
                method = "exact"
            except RuntimeError:  # not within its time (or HiGHS failed): PDHG for the rest
                used = time.perf_counter() - tried
                if time_limit_s is not None:
                    time_limit_s = max(time_limit_s - used, 1e-3)
                info = {"exact_attempt_s": used}
        report(progress, 0, 1, f"dose mask ({method})")
        if x is None:
            x, solved = (_solve_watched(lp, time_limit_s, progress) if method == "exact"
                         else _pdhg(lp, tol, max_iter, time_limit_s, progress))
            info = {**info, **solved}
        # HiGHS meets the budgets to its tolerance, PDHG's point is repaired already: one pass for both
        r[lp.active], _ = lp.feasible_objective(x[:lp.n_rays])
    elapsed = time.perf_counter() - start
    report(progress, 1, 1, f"dose mask ({method})")
    metrics = dose_metrics(transport, r, _d_full(transport, d), _b_full(transport, b))
    value = (metrics.total_light + lp.priority * metrics.missing_dose if objective == "light"
             else metrics.weakest_fraction)
    info = dict(info, n_active_rays=int(lp.n_rays), lp_shape=lp.shape, lp_nonzeros=lp.nnz, dose_priority=lp.priority,
                rays_without_pixel=0 if showable is None else int(showable.size - np.count_nonzero(showable)))
    return DoseResult(r.reshape(transport.rays.shape), objective, method, metrics, float(value), elapsed,
                      int(info.get("iterations", 0)), bool(info.get("converged", False)), info)


def _solve_watched(lp, time_limit_s: float | None, progress: ProgressCallback) -> tuple[np.ndarray, dict]:
    """HiGHS on the LP; with a time limit and a progress callback, in a thread of its own, watched:
    a report every quarter second (seconds run against the limit), so that a cancel (the callback
    raising) returns within one. HiGHS cannot be interrupted through scipy: a cancelled solve runs
    on in the background until it ends or meets its time limit, and its result is dropped."""
    if progress is None or time_limit_s is None:
        return _solve_exact(lp, time_limit_s)
    outcome: dict = {}

    def solve():
        try:
            outcome["result"] = _solve_exact(lp, time_limit_s)
        except Exception as error:  # handed to the caller below
            outcome["error"] = error

    start = time.perf_counter()
    worker = threading.Thread(target=solve, name="napari-vlfe HiGHS", daemon=True)
    worker.start()
    total = max(1, int(math.ceil(time_limit_s)))
    while True:
        worker.join(0.25)
        if not worker.is_alive():
            break
        elapsed = time.perf_counter() - start
        report(progress, min(int(elapsed), total), total, f"dose mask (exact, HiGHS): {elapsed:.0f} s")
    if "error" in outcome:
        raise outcome["error"]
    return outcome["result"]


def showable_rays(rays: RayBundle, mirrors="nominal") -> np.ndarray | None:
    """The rays a DMD shows, flat bool (V*U*T*S,), for :func:`dose_mask`'s ``mirrors``: a ray shows
    when at least one mirror lies behind it (:meth:`Mla2Geometry.pixel_rays`); None for every ray."""
    from napari_vlfe.core.optics.mla2 import Mla2Geometry

    if mirrors is None:
        return None
    if isinstance(mirrors, str):
        if mirrors != "nominal":
            raise ValueError(f"mirrors must be 'nominal', an Mla2Geometry, a bool mask of the rays or None, got {mirrors!r}")
        mirrors = Mla2Geometry.nominal(rays)
    if isinstance(mirrors, Mla2Geometry):
        if mirrors.rays.shape != rays.shape:
            raise ValueError(f"mirrors' geometry has rays {mirrors.rays.shape}; B's rays are {rays.shape}")
        index = mirrors.pixel_rays()
        return np.bincount(index[index >= 0], minlength=rays.n_rays) > 0
    shown = np.asarray(mirrors)
    if shown.shape != rays.shape or shown.dtype != bool:
        raise ValueError(f"mirrors as an array must be bool of the rays' shape {rays.shape}, got {shown.dtype} {shown.shape}")
    return shown.ravel()


def _d_full(transport: TransportMatrix, d_e: np.ndarray) -> np.ndarray:
    out = np.zeros(transport.matrix.shape[0])
    out[transport.row_class == LABEL_E] = d_e
    return out


def _b_full(transport: TransportMatrix, b_n: np.ndarray) -> np.ndarray:
    out = np.zeros(transport.matrix.shape[0])
    out[transport.row_class == LABEL_N] = b_n
    return out


# ----------------------------------------------------------------------------------------------
# which targets can be reached


