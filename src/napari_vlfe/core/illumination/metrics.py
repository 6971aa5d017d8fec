"""How good a mask is: the light v = B r it puts on E and N voxels, contrast, coverage and residual."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from napari_vlfe.core.illumination.solvers import _norm
from napari_vlfe.core.illumination.transport import TransportMatrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.metrics import contrast_ratio, format_contrast

__all__ = ["MaskMetrics", "METRIC_HEADER", "mask_metrics"]


@dataclass
class MaskMetrics:
    """What a mask r does (:func:`mask_metrics`): mean v = B r at E and N, their contrast (infinite
    when N receives exactly no light), whether N is dark, the mean at E relative to S1's, the residual
    ``||B r - v||`` against v = 1 at E and 0 at N, and the share of rays lit."""

    mean_e: float
    mean_n: float
    contrast: float
    n_leakage_zero: bool
    coverage_vs_s1: float
    residual: float
    fraction_lit: float

    def as_row(self) -> list[str]:
        return [f"{self.mean_e:.4f}", f"{self.mean_n:.4f}", format_contrast(self.contrast), f"{self.coverage_vs_s1:.3f}",
                f"{self.residual:.3f}", f"{self.fraction_lit:.4f}"]


#: the column names of :meth:`MaskMetrics.as_row`
METRIC_HEADER = ["mean v at E", "mean v at N", "contrast E/N", "E coverage vs S1", "residual ||Br - v||",
                 "rays lit"]


def mask_rays(transport: TransportMatrix, mask, name: str = "mask") -> np.ndarray:
    """A mask as float64 rays, one per column of B, checked (count and finite values); ``name``
    is the parameter the messages name."""
    r = np.asarray(mask, dtype=np.float64).ravel()
    if r.shape != (transport.matrix.shape[1],):
        raise ValueError(f"{name} has {r.size} rays; B has {transport.matrix.shape[1]} columns "
                         f"(a (V, U, T, S) = {transport.rays.shape} mask)")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{name} must be finite: {int(np.count_nonzero(~np.isfinite(r)))} rays are NaN or inf")
    return r


def mask_metrics(transport: TransportMatrix, mask, s1_mask=None) -> MaskMetrics:
    """Illumination v = B r at E and N, contrast (paper Fig. 6), leakage, coverage and residual.

    Contrast is mean(v at E) / mean(v at N) by :func:`~napari_vlfe.core.metrics.contrast_ratio` (infinite
    when E is lit and N dark, 0 when E is dark); ``n_leakage_zero`` says that no N voxel receives light.
    """
    r = mask_rays(transport, mask)
    B = transport.matrix
    v = B @ r
    is_e = transport.row_class == LABEL_E
    is_n = transport.row_class == LABEL_N
    mean_e = float(v[is_e].mean()) if is_e.any() else 0.0
    mean_n = float(v[is_n].mean()) if is_n.any() else 0.0
    leakage_zero = not is_n.any() or bool(np.all(v[is_n] == 0))
    contrast = contrast_ratio(mean_e, max(mean_n, 0.0))
    if s1_mask is not None:
        s1_e = float((B @ np.asarray(s1_mask, dtype=np.float64).ravel())[is_e].mean()) if is_e.any() else 0.0
        coverage = mean_e / s1_e if s1_e > 0 else 0.0
    else:
        coverage = math.nan
    residual = _norm(v - transport.target)
    return MaskMetrics(mean_e, mean_n, contrast, leakage_zero, coverage, residual, float(np.mean(r > 0)))
