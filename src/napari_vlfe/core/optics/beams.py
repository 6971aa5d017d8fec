"""The beam of one illumination ray: the tube of light a DMD pixel sends through its lenslet.

The geometric model draws a ray as a line through its lenslet's centre. The beam model (the
simulator's ``diffraction`` effect and the beam-accurate transport B_beam share it) gives it the
pixel's **cell of directions** (a square of side ``2 NA / (n U)`` in direction cosines), widened by
the **far-field spread of the lenslet's aperture** (a square of side d = m / M diffracts into
``sinc^2``, taken as the Gaussian of the same FWHM), and the **aperture itself** (a box of width d
around the line in every plane). The directions are covered by ``q x q`` sub-rays at the medians of
equal-probability parts (:func:`~napari_vlfe.core.optics.rays.cell_directions`, weight 1 / q^2
each, nothing outside the NA); each sub-ray's light in a plane is spread over the aperture's box,
integrated exactly over the voxels (:func:`beam_kernel`).
"""

from __future__ import annotations

import math

import numpy as np

from napari_vlfe.core.optics.rays import RayBundle, cell_slopes
from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["aperture_diffraction_sigma", "beam_kernel", "beam_sub_rays", "SINC2_SIGMA"]

#: sigma of the Gaussian with the FWHM of sinc^2(pi x) (0.8859, over 2 sqrt(2 ln 2))
SINC2_SIGMA = 0.8859 / 2.3548


def aperture_diffraction_sigma(side: OpticalSide) -> float:
    """Far-field spread of one lenslet's aperture in the sample, as a sigma in direction cosine.

    A uniformly lit square aperture of side d = m / M in a medium of index n diffracts into
    ``sinc^2(pi n d k / lambda)``, first zero at ``k = lambda / (n d)``; the Gaussian of the same
    FWHM has ``sigma = 0.376 lambda / (n d)``."""
    return SINC2_SIGMA * side.wavelength_um / (side.objective.immersion_index * side.lateral_sample_spacing_um)


def _box_gauss_cdf(x, box_um, sigma_um):
    """CDF of a box of width ``box_um`` convolved with a Gaussian of ``sigma_um`` (unit area)."""
    from scipy.special import ndtr

    def ramp(y):  # integral of the Gaussian's CDF: y Phi(y / sigma) + sigma phi(y / sigma)
        if sigma_um <= 0:
            return np.maximum(y, 0.0)
        r = y / sigma_um
        return y * ndtr(r) + sigma_um * np.exp(-0.5 * r * r) / math.sqrt(2 * math.pi)

    if box_um <= 0:
        return ndtr(x / sigma_um) if sigma_um > 0 else (x >= 0).astype(np.float64)
    return (ramp(x + box_um / 2) - ramp(x - box_um / 2)) / box_um


def beam_kernel(cell_um: float, box_um: float, sigma_um: float) -> np.ndarray:
    """1D kernel of a box (width ``box_um``) convolved with a Gaussian (``sigma_um``), integrated
    exactly over cells of width ``cell_um`` centred on offsets 0, +-1, ...: sums to 1."""
    half = int(math.ceil((box_um / 2 + 5 * sigma_um) / cell_um)) + 1
    offsets = np.arange(-half, half + 1) * cell_um
    weights = _box_gauss_cdf(offsets + cell_um / 2, box_um, sigma_um) - _box_gauss_cdf(offsets - cell_um / 2, box_um,
                                                                                      sigma_um)
    return weights / weights.sum()


def beam_sub_rays(rays: RayBundle, directions_per_pixel: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sub-rays of every pixel's beam: ``(slope_y, slope_x, weight)``, each (V, U, q*q), for
    ``q = directions_per_pixel`` per axis over the pixel's cell of directions widened by the
    aperture's diffraction (:func:`aperture_diffraction_sigma`); weights sum to the share of the
    cell inside the NA."""
    q = int(directions_per_pixel)
    if q != directions_per_pixel or not 1 <= q <= 16:
        raise ValueError(f"directions_per_pixel must be an integer in [1, 16], got {directions_per_pixel!r}")
    side = rays.side
    return cell_slopes(rays.n_directions, side.objective.numerical_aperture, side.objective.immersion_index, q,
                       aperture_diffraction_sigma(side))
