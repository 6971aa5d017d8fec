"""The one Richardson-Lucy loop behind every deconvolution of the project.

The fast mode (a focal stack and its 3D PSF: :func:`~.deconvolution.richardson_lucy`, its lateral
tiles in dask and its blocks of planes) and the wave mode (the light field and its wave-optics
PSF: :func:`~.wave_deconvolution.wave_richardson_lucy` and its dask tiles) differ only in their
operators H and H^T and in how the arrays are held (numpy, dask tiles, dask blocks of planes).
The iteration, the guarded ratio, the multiplicative update and the rule for voxels no measurement
sees are written once, here, and work on numpy and dask arrays alike (NumPy's array protocols
dispatch ``np.where``, ``np.maximum`` and ``np.clip`` to dask).

Notes
-----
``x_{k+1} = x_k H^T(y / H x_k) / H^T M`` (Richardson 1972; Lucy 1974; with the measured region M of
Bertero & Boccacci 2005), with y the measurements, H the forward operator and H^T its adjoint.

Two guards keep every iterate finite and non-negative:

* the ratio ``y / max(H x, floor)`` with ``floor = RATIO_FLOOR[dtype] * max(y)``: never a division
  by zero, never inf, whatever the blur does where the estimate has gone dark;
* **the sensitivity guard**: a voxel whose sensitivity ``H^T M`` (how much of its light reaches a
  measured sample) is below ``SENSITIVITY_FLOOR`` (1e-3) of a fully seen voxel's is *unseen*: its
  estimate is set to 0 and stays there, instead of a division by (almost) zero that would amplify
  noise into it. A fully seen voxel's sensitivity is 1 in the fast mode (its PSF sums to 1) and the
  largest sensitivity in the wave mode (its operator carries the white image's units).

References
----------
.. [1] W. H. Richardson, "Bayesian-based iterative method of image restoration", J. Opt. Soc. Am. 62,
   55-59 (1972).
.. [2] L. B. Lucy, "An iterative technique for the rectification of observed distributions",
   Astron. J. 79, 745-754 (1974).
.. [3] M. Bertero and P. Boccacci, "A simple method for the reduction of boundary effects in the
   Richardson-Lucy approach to image deconvolution", Astron. Astrophys. 437, 369-374 (2005).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["SENSITIVITY_FLOOR", "RATIO_FLOOR", "ratio_floor", "inverse_sensitivity", "rl_ratio", "rl_update",
           "richardson_lucy_loop"]

#: below this share of a fully seen voxel's sensitivity H^T M a voxel is unseen (kept at 0)
SENSITIVITY_FLOOR = 1e-3
#: the ratio's floor relative to the largest measurement, per arithmetic
RATIO_FLOOR = {np.dtype(np.float32): 1e-7, np.dtype(np.float64): 1e-12}


def ratio_floor(max_observed: float, dtype=np.float32) -> float:
    """The floor of ``H x`` in the ratio: ``RATIO_FLOOR[dtype]`` of the largest measurement (never 0)."""
    return max(float(max_observed), 1e-30) * RATIO_FLOOR[np.dtype(dtype)]


def inverse_sensitivity(sensitivity, full: float = 1.0):
    """``1 / H^T M`` where a voxel is seen (sensitivity >= SENSITIVITY_FLOOR * ``full``), 0 where it is
    not; float32 for float32 input. ``full`` is a fully seen voxel's sensitivity."""
    seen = sensitivity >= SENSITIVITY_FLOOR * full
    one = sensitivity.dtype.type(1)
    return np.where(seen, one / np.where(seen, sensitivity, one), sensitivity.dtype.type(0))


def rl_ratio(observed, blurred, floor: float):
    """``y / max(H x, floor)``: finite and non-negative for finite non-negative input."""
    return observed / np.maximum(blurred, blurred.dtype.type(floor))


def rl_update(estimate, back_projected, inverse_sens):
    """``x H^T(ratio) / H^T M``, clipped at 0 (the products of non-negative terms; the clip removes
    the rounding noise of the FFT convolutions, which can dip below 0)."""
    return np.clip(estimate * back_projected * inverse_sens, 0, None)


def richardson_lucy_loop(estimate, observed, n_iter: int, *, blur: Callable, update: Callable, floor: float,
                         after_update: Callable | None = None, persist: Callable | None = None,
                         progress: ProgressCallback = None, message: str = "Richardson-Lucy"):
    """Run ``n_iter`` Richardson-Lucy iterations from ``estimate``; returns the last estimate.

    Parameters
    ----------
    estimate : array (numpy or dask)
        The start, on the estimate's grid (which may extend beyond the measured samples).
    observed : array
        The measurements y, on the measured samples, non-negative.
    n_iter : int
    blur : callable
        ``blur(x) -> H x`` on the measured samples.
    update : callable
        ``update(x, ratio) -> x H^T(ratio) / H^T M`` (clipped at 0), usually
        ``rl_update(x, back_project(ratio), inverse_sensitivity(H^T M))``; a variant that holds its
        arrays in blocks fuses the three in one task per block.
    floor : float
        The ratio's floor (:func:`ratio_floor`).
    after_update : callable, optional
        ``after_update(x) -> x``, e.g. the wave mode's per-plane anti-aliasing.
    persist : callable, optional
        ``persist(x) -> x`` after each iteration, e.g. dask's persist, so the graph does not grow.
    progress : callable, optional
        ``progress(done, total, message)`` before each iteration; raise
        :class:`~napari_vlfe.core.progress.Cancelled` there to stop.

    Notes
    -----
    ``x_{k+1} = x_k H^T(y / max(H x_k, floor)) / H^T M`` (module docstring).

    References
    ----------
    .. [1] W. H. Richardson, J. Opt. Soc. Am. 62, 55-59 (1972); L. B. Lucy, Astron. J. 79, 745 (1974).
    .. [2] M. Bertero and P. Boccacci, Astron. Astrophys. 437, 369-374 (2005) (the measured region M).

    Examples
    --------
    One iteration on a 1D blur by [1/4, 1/2, 1/4] keeps the flux of a flat start and moves light
    towards the measured peak:

    >>> import numpy as np
    >>> from scipy.ndimage import convolve1d
    >>> kernel = np.array([0.25, 0.5, 0.25])
    >>> y = np.array([0.0, 1.0, 4.0, 1.0, 0.0])
    >>> def blur(x): return convolve1d(x, kernel, mode="constant")
    >>> sens = inverse_sensitivity(blur(np.ones(5)))
    >>> def update(x, ratio): return rl_update(x, blur(ratio), sens)
    >>> x = richardson_lucy_loop(np.full(5, y.mean()), y, 1, blur=blur, update=update, floor=ratio_floor(y.max(), np.float64))
    >>> bool(x[2] > x[1] > x[0])
    True
    """
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    n_iter = int(n_iter)
    for k in range(n_iter):
        report(progress, k, n_iter, f"{message}: iteration {k + 1}/{n_iter}")
        updated = update(estimate, rl_ratio(observed, blur(estimate), floor))
        if after_update is not None:
            updated = after_update(updated)
        if persist is not None:
            # the previous estimate is held until the new one is computed: a graph may name its
            # persisted blocks by key only, and a block no one holds is released (lost dependencies)
            updated = persist(updated)
        estimate = updated
    report(progress, n_iter, n_iter, f"{message}: done")
    return estimate
