"""Accuracy measures shared by tests, benchmarks and the demo."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["scaled_relative_error", "fwhm", "contrast_ratio", "format_contrast"]


def contrast_ratio(mean_e: float, mean_n: float) -> float:
    """The paper's contrast (Fig. 6): mean light on E over mean light on N, with one rule for the
    unlit cases, used by mask metrics, the simulator, the CLI and the widgets.

    * E receives no light: 0, whatever N receives (nothing to excite is the worst outcome);
    * E lit, N receives none (or there is no N): ``inf`` ("N dark"), never a division by zero;
    * otherwise ``mean_e / mean_n``.

    Negative or non-finite means are refused: they are not amounts of light.
    """
    mean_e, mean_n = float(mean_e), float(mean_n)
    if not (math.isfinite(mean_e) and math.isfinite(mean_n)) or mean_e < 0 or mean_n < 0:
        raise ValueError(f"mean light on E and N must be finite and >= 0, got {mean_e!r} and {mean_n!r}")
    if mean_e == 0.0:
        return 0.0
    if mean_n == 0.0:
        return math.inf
    return mean_e / mean_n


def format_contrast(contrast: float) -> str:
    """``contrast_ratio`` for people: "inf (N dark)", "0 (E dark)" or three decimals."""
    if math.isinf(contrast):
        return "inf (N dark)"
    if contrast == 0.0:
        return "0 (E dark)"
    return f"{contrast:.3f}"


def scaled_relative_error(estimate, truth) -> float:
    """``min_a ||a x - t|| / ||t||``: relative L2 error after the best intensity scale a >= 0.

    Reconstructions are in detector units, truths in emission units; the scale removes that
    difference and nothing else.
    """
    x = np.asarray(estimate, dtype=np.float64).ravel()
    t = np.asarray(truth, dtype=np.float64).ravel()
    if x.shape != t.shape:
        raise ValueError(f"estimate and truth differ in size: {x.size} vs {t.size}")
    norm_t = np.linalg.norm(t)
    if norm_t == 0:
        raise ValueError("truth is all zero; the relative error is undefined")
    xx = float(x @ x)
    a = max(float(x @ t) / xx, 0.0) if xx > 0 else 0.0
    return float(np.linalg.norm(a * x - t) / norm_t)


def fwhm(profile, spacing: float = 1.0) -> float:
    """Full width at half maximum of a 1D profile, linearly interpolated between samples."""
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 1 or p.size < 2:
        raise ValueError("profile must be 1D with at least two samples")
    peak = int(np.argmax(p))
    half = p[peak] / 2.0
    if p[peak] <= 0:
        return 0.0
    left = peak
    while left > 0 and p[left - 1] >= half:
        left -= 1
    right = peak
    while right < p.size - 1 and p[right + 1] >= half:
        right += 1
    x_left = float(left)
    if left > 0:
        x_left = left - (p[left] - half) / (p[left] - p[left - 1])
    else:
        x_left = left - 0.5
    x_right = float(right)
    if right < p.size - 1:
        x_right = right + (p[right] - half) / (p[right] - p[right + 1])
    else:
        x_right = right + 0.5
    return float((x_right - x_left) * spacing)
