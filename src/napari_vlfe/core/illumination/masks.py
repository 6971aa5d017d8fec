"""One call from E/N/O labels to an illumination mask, whatever the strategy, and what it puts where.

:func:`compute_mask` is the illumination half's counterpart of the imaging half's
:func:`~napari_vlfe.core.imaging.pipeline.reconstruct`: the napari step, the ``napari-vlfe mask``
command, the demo and the benchmarks all call it, so a strategy is dispatched, timed and judged
(v = B r on the E and N voxels, contrast, coverage against S1) in one place.
:func:`compare_strategies` times each strategy alone for the accuracy-against-time plot.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.labels import LABEL_E, check_labels
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.progress import ProgressCallback
from napari_vlfe.core.threads import limits_threads

if TYPE_CHECKING:  # the kernels' modules load when a mask is computed, not when the names are read
    from napari_vlfe.core.illumination.dose import DoseResult
    from napari_vlfe.core.illumination.feasibility import TargetFeasibility
    from napari_vlfe.core.illumination.metrics import MaskMetrics
    from napari_vlfe.core.illumination.solvers import SolverResult
    from napari_vlfe.core.illumination.transport import TransportMatrix

__all__ = ["MASK_STRATEGIES", "MaskTimings", "MaskResult", "StrategyPoint", "compute_mask", "compare_strategies",
           "predicted_light"]

#: every strategy :func:`compute_mask` knows: the ray casts (``raycast.STRATEGIES``, a test holds the two
#: equal), the two least-squares solvers and the dose LP; read by the CLI's parser without loading a kernel
MASK_STRATEGIES = ("S1", "S2", "S3", "SART", "FISTA", "dose")
_CAST = MASK_STRATEGIES[:3]
_SOLVED = ("SART", "FISTA", "dose")


class MaskTimings(NamedTuple):
    """Where a mask's time went, in seconds: building B (0 when it was given) and the mask itself
    (the ray cast or the solve)."""

    transport_s: float
    mask_s: float

    @property
    def total_s(self) -> float:
        return self.transport_s + self.mask_s


@dataclass(frozen=True)
class MaskResult:
    """An illumination mask and what it does (:func:`compute_mask`).

    Attributes
    ----------
    strategy : str
        One of :data:`MASK_STRATEGIES`.
    mask : ndarray float32 (V, U, T, S)
        In [0, 1]: binary for S1-S3, continuous for SART, FISTA and dose.
    rays : RayBundle
        The rays the mask switches (the illumination side, or the imaging side for v = B T r').
    grid : VolumeGrid
        The labels' grid.
    rounding : {"nearest", "down"}
        How the mirrors should quantise its grey levels: "down" for a dose mask (no ray gets more
        light than planned, so every N budget holds on the DMD too), "nearest" otherwise.
    transport : TransportMatrix or None
        B over the E and N voxels (None when nothing was predicted and no solver needed it).
    metrics : MaskMetrics or None
        v = B r at E and N, contrast, coverage against S1, residual, rays lit (None without
        ``predict``).
    illumination : ndarray float32 (Z, Y, X) or None
        The predicted light v = B r on the grid (0 on O voxels, which are not rows of B).
    solver : SolverResult or DoseResult or None
        How SART, FISTA or the dose LP got there (residuals, iterations, dose metrics).
    targets : list of TargetFeasibility or None
        Per E object, for ``strategy="dose"`` with ``feasibility=True``.
    timings : MaskTimings
    """

    strategy: str
    mask: np.ndarray
    rays: RayBundle
    grid: VolumeGrid
    rounding: str
    transport: TransportMatrix | None
    metrics: MaskMetrics | None
    illumination: np.ndarray | None
    solver: SolverResult | DoseResult | None
    targets: list[TargetFeasibility] | None
    timings: MaskTimings


class StrategyPoint(NamedTuple):
    """One point of the accuracy-against-time comparison: a strategy, its time alone and its metrics."""

    name: str
    time_s: float
    metrics: MaskMetrics


def _check_transport(transport, grid: VolumeGrid, rays: RayBundle, labels: np.ndarray) -> TransportMatrix:
    from napari_vlfe.core.illumination.transport import TransportMatrix

    if not isinstance(transport, TransportMatrix):
        raise ValueError(f"transport must be a TransportMatrix (from transport_matrix), got {type(transport).__name__}")
    if transport.matrix.shape[1] != rays.n_rays or transport.grid.shape != grid.shape:
        raise ValueError(f"transport was built for {transport.matrix.shape[1]} rays on a {transport.grid.shape} grid; "
                         f"the mask is for {rays.n_rays} rays on {grid.shape}")
    if transport.voxel_index.size != np.count_nonzero(labels):
        raise ValueError(f"transport has {transport.voxel_index.size} rows; the labels have "
                         f"{np.count_nonzero(labels)} E and N voxels (build B from these labels)")
    return transport


@limits_threads
def compute_mask(
    labels,
    grid: VolumeGrid,
    rays: RayBundle,
    strategy: str = "S2",
    *,
    alpha: float = 0.9,
    n_iter: int = 50,
    x0=None,
    target=None,
    dose=0.1,
    budget=0.02,
    objective: str = "light",
    feasibility: bool = False,
    transport: TransportMatrix | None = None,
    model: str | None = None,
    levels: int | None = 63,
    predict: bool = True,
    solver_options: dict | None = None,
    threads: int | None = None,
    progress: ProgressCallback = None,
) -> MaskResult:
    """The illumination mask of E/N/O labels by one strategy, and the light it puts on E and N.

    Parameters
    ----------
    labels : ndarray (Z, Y, X) of {0, 1, 2}
        O, E, N (:mod:`napari_vlfe.core.labels`); at least one E voxel.
    grid : VolumeGrid
        The labels' grid (um).
    rays : RayBundle
        The rays the mask switches, e.g. ``RayBundle.from_side(setup.illumination)``.
    strategy : str
        "S1" (every ray through E), "S2" (and through no N), "S3" (no N before the first E): the
        paper's ray casts; "SART" or "FISTA": least squares on v = B r with r in [0, 1]; "dose":
        the least light (``objective="light"``) or the strongest weakest E voxel
        (``objective="weakest"``) with every E voxel at ``dose`` and every N voxel within ``budget``.
    alpha : float
        Transmission of a labelled voxel in [0, 1] (Eq. 3): B's attenuation, and so every metric.
    n_iter : int
        SART or FISTA iterations.
    x0 : array, optional
        SART or FISTA warm start (flattened or (V, U, T, S)), e.g. the S2 mask.
    target : array, optional
        SART or FISTA: v per row of B; default 1 at E and 0 at N.
    dose, budget : float or array
        "dose" only: fractions of the open-field dose F (:func:`~.dose.open_field_dose`).
    objective : {"light", "weakest"}
        "dose" only: as in :func:`~.dose.dose_mask`.
    feasibility : bool
        "dose" only: also each E object's reachable share and needed budget
        (:func:`~.dose.target_feasibility`, against S2).
    transport : TransportMatrix, optional
        B of these labels, rays and ``alpha`` built before (a benchmark, a comparison): not rebuilt.
    model : "line", "beam" or None
        The transport B is built with (:func:`~.transport.transport_matrix`): thin lines, or the
        pixels' beams (the simulator's ``diffraction`` model). Default: "beam" for "dose", whose
        promise is the dose that arrives, "line" for the paper's strategies. Ignored with ``transport``.
    levels : int or None
        "dose" only: the mask comes out on the mirrors' grey levels, multiples of 1 / ``levels``
        (63: the 6 bit planes the DMD path shows by default), rounded down and repaired so that every
        budget holds and the doses are met (:func:`~.quantised.quantise_dose_mask`); the continuous
        plan stays in ``solver``. None: the continuous plan.
    predict : bool
        Compute B (if needed), v = B r, the metrics and the coverage reference S1. ``False`` with a
        ray cast gives the mask alone, at the cost of the cast.
    solver_options : dict, optional
        Further keywords of the strategy's solver: :func:`~.solvers.sart` (``relaxation``, ``tol``,
        ``monotone``), :func:`~.solvers.projected_fista` (``tol``, ``target_residual``) or
        :func:`~.dose.dose_mask` (``method``, ``tol``, ``max_iter``, ``time_limit_s``, ``dose_priority``).
    progress : callable, optional
        ``progress(done, total, message)``; raise :class:`~napari_vlfe.core.progress.Cancelled` to stop.
    threads : int, optional
        Threads for numba, BLAS, FFTs and dask's local scheduler (:func:`~napari_vlfe.core.threads.thread_limits`);
        default :func:`~napari_vlfe.core.threads.default_threads` (the free CPUs; 1 in a dask worker).

    Returns
    -------
    MaskResult

    Notes
    -----
    The light a mask r puts on voxel i is ``v_i = sum_j beta_ij r_j`` (paper Eq. 1, v = B r), with
    ``beta_ij`` the transmission of ray j up to voxel i times its sampling weight there
    (:func:`~.transport.transport_matrix`). S1-S3 need only the traversal (paper: Masked
    Light-Field Illumination); SART and FISTA minimise ``||B r - v||`` with v = 1 at E and 0 at N;
    the dose LP is :func:`~.dose.dose_mask`. Contrast is mean v at E over mean v at N (paper Fig. 6).

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016).

    Examples
    --------
    >>> from napari_vlfe.core import compute_mask, shadowed_target
    >>> labels, grid, rays = shadowed_target()  # E deep in the sample, N in front of it
    >>> s2 = compute_mask(labels, grid, rays, "S2")
    >>> s2.metrics.n_leakage_zero, bool(s2.metrics.mean_e > 0)
    (True, True)
    >>> s1 = compute_mask(labels, grid, rays, "S1", transport=s2.transport)
    >>> bool(s1.metrics.mean_n > 0)   # S1 lights every ray through E, also through N
    True
    """
    from napari_vlfe.core.illumination.metrics import mask_metrics
    from napari_vlfe.core.illumination.raycast import raycast_mask
    from napari_vlfe.core.illumination.transport import transport_matrix

    if strategy not in MASK_STRATEGIES:
        raise ValueError(f"strategy must be one of {MASK_STRATEGIES}, got {strategy!r}")
    if not isinstance(rays, RayBundle):
        raise ValueError(f"rays must be a RayBundle, got {type(rays).__name__}")
    labels = check_labels(labels, grid)
    if not np.any(labels == LABEL_E):
        # every mask would be dark and its contrast meaningless: say so before computing
        raise ValueError("labels hold no E (excite) voxel: label the targets 1 (E) first")
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    options = dict(solver_options or {})
    if options and strategy not in _SOLVED:
        raise ValueError(f"solver_options are for the solved strategies {_SOLVED}; {strategy} is a ray cast")
    if transport is not None:
        transport = _check_transport(transport, grid, rays, labels)
    transport_s = 0.0
    if transport is None and (predict or strategy in _SOLVED):
        start = time.perf_counter()
        if model is None:
            model = "beam" if strategy == "dose" else "line"
        transport = transport_matrix(labels, grid, rays, alpha, model=model, progress=progress)
        transport_s = time.perf_counter() - start
    solver: SolverResult | DoseResult | None = None
    targets = None
    start = time.perf_counter()
    if strategy in _CAST:
        mask = raycast_mask(labels, grid, rays, strategy, progress=progress)
    else:
        assert transport is not None  # built above: every solver needs B
        if strategy == "SART":
            from napari_vlfe.core.illumination.solvers import sart

            solver = sart(transport, target, n_iter=int(n_iter), x0=x0, progress=progress, **options)
            mask = solver.r.reshape(rays.shape)
        elif strategy == "FISTA":
            from napari_vlfe.core.illumination.solvers import projected_fista

            solver = projected_fista(transport, target, n_iter=int(n_iter), x0=x0, progress=progress, **options)
            mask = solver.r.reshape(rays.shape)
        else:
            from napari_vlfe.core.illumination.dose import dose_mask

            dose_result = dose_mask(transport, dose, budget, objective=objective, progress=progress, **options)
            solver, mask = dose_result, dose_result.mask
            if levels is not None:
                from napari_vlfe.core.illumination.quantised import quantise_dose_mask

                mask = quantise_dose_mask(transport, mask, levels, dose, budget, margin=options.get("margin", 0.0),
                                          mirrors=options.get("mirrors", "nominal")).mask
    mask_s = time.perf_counter() - start
    mask = np.asarray(mask, dtype=np.float32)
    if strategy == "dose" and feasibility:
        from napari_vlfe.core.illumination.feasibility import target_feasibility

        assert transport is not None
        s2 = raycast_mask(labels, grid, rays, "S2")
        targets = target_feasibility(transport, dose, budget, s2_mask=s2, progress=progress)
    metrics = illumination = None
    if predict:
        assert transport is not None  # built above when predicting
        s1 = mask if strategy == "S1" else raycast_mask(labels, grid, rays, "S1")
        metrics = mask_metrics(transport, mask, s1)
        illumination = predicted_light(transport, mask)
    return MaskResult(strategy, mask, rays, grid, "down" if strategy == "dose" else "nearest", transport, metrics,
                      illumination, solver, targets, MaskTimings(transport_s, mask_s))


def predicted_light(transport: TransportMatrix, mask) -> np.ndarray:
    """v = B r on the grid, float32 (Z, Y, X): the light a mask puts on each E and N voxel, 0 elsewhere."""
    light = np.zeros(transport.grid.shape, np.float32)
    light.ravel()[transport.voxel_index] = transport.matrix @ np.asarray(mask, dtype=np.float64).ravel()
    return light


def compare_strategies(labels, grid: VolumeGrid, rays: RayBundle, *, alpha: float = 0.9,
                       sart_iterations=(1, 10, 50), transport: TransportMatrix | None = None,
                       transport_s: float = 0.0, progress: ProgressCallback = None) -> list[StrategyPoint]:
    """S1, S2, S3 and SART at ``sart_iterations``, each computed and timed alone, with its metrics.

    A ray cast's time is its cast; SART's includes building B (what a user waits for when asking
    for that mask): measured once here, or, when ``transport`` is given (B built before, e.g. by
    :func:`compute_mask`), the ``transport_s`` it took.

    Returns
    -------
    list of StrategyPoint
        In the order S1, S2, S3, SART k...; each with v = B r metrics against the same B and S1.
    """
    from napari_vlfe.core.illumination.metrics import mask_metrics
    from napari_vlfe.core.illumination.transport import transport_matrix

    labels = check_labels(labels, grid)
    if transport is None:
        start = time.perf_counter()
        transport = transport_matrix(labels, grid, rays, alpha, progress=progress)
        transport_s = time.perf_counter() - start
    runs: list[tuple[str, dict]] = [(name, {}) for name in _CAST] + [("SART", {"n_iter": int(k)}) for k in sart_iterations]
    masks = {}
    points = []
    for name, options in runs:
        result = compute_mask(labels, grid, rays, name, alpha=alpha, transport=transport, predict=False,
                              progress=progress, **options)
        masks[name] = result.mask
        seconds = result.timings.mask_s + (transport_s if name == "SART" else 0.0)
        points.append((f"SART {options['n_iter']}" if name == "SART" else name, seconds, result.mask))
    return [StrategyPoint(name, seconds, mask_metrics(transport, mask, masks["S1"])) for name, seconds, mask in points]
