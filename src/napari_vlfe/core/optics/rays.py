"""The rays of a light field (imaging or illumination side): the one place their geometry is computed.

Ray (v, u, t, s) crosses z = 0 at ``x = (s - (S-1)/2) d``, ``y = (t - (T-1)/2) d`` with
d = m / M. Its direction cosines are ``kx = ((u + 0.5)/U * 2 - 1) NA / n`` and ``ky`` likewise
with v (the sine condition: the pupil position is linear in the direction cosine), and it moves
``dx/dz = kx / sqrt(1 - kx^2 - ky^2)``, ``dy/dz = ky / sqrt(1 - kx^2 - ky^2)`` (DESIGN.md). The
lateral shift per um of depth therefore depends on both angular indices: x on (v, u, s) and y on
(v, u, t). Rays with ``kx^2 + ky^2 > (NA/n)^2`` lie outside the pupil and carry no light.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["RayBundle", "pupil_coordinates", "pupil_mask", "ray_direction_sines", "direction_index", "lenslet_offsets",
           "lenslet_index", "ray_slopes", "slopes_of_cosines", "cell_slopes", "cell_directions"]


def pupil_coordinates(n_directions: int) -> np.ndarray:
    """Normalised pupil position of each of ``n`` angular samples across a lenslet, in (-1, 1):
    ``(u + 0.5) / U * 2 - 1`` (sample centres; the lenslet's edge is the pupil's edge, the NA)."""
    if isinstance(n_directions, bool) or int(n_directions) != n_directions or n_directions < 1:
        raise ValueError(f"n_directions must be a positive integer, got {n_directions!r}")
    return (np.arange(int(n_directions), dtype=np.float64) + 0.5) / n_directions * 2.0 - 1.0


def pupil_mask(n_v: int, n_u: int) -> np.ndarray:
    """True where a direction's sample centre lies inside the circular pupil, ``kx^2 + ky^2 <= (NA/n)^2``
    (DESIGN.md), shape (n_v, n_u). Rays outside carry no light on either side: never lit in a mask,
    never a column of B, never deposited."""
    su, sv = pupil_coordinates(n_u), pupil_coordinates(n_v)
    return (sv[:, None] ** 2 + su[None, :] ** 2) <= 1.0 + 1e-12


def ray_direction_sines(n_directions: int, numerical_aperture: float, immersion_index: float) -> np.ndarray:
    """Direction sines of the angular samples of a lenslet.

    Parameters
    ----------
    n_directions : int
        Number of angular samples U (or V) across a lenslet.
    numerical_aperture, immersion_index : float
        NA and n of the objective.

    Returns
    -------
    numpy.ndarray of float64, shape (n_directions,)
        ``sin(theta_u) = ((u + 0.5) / U * 2 - 1) * NA / n`` (DESIGN.md, ray geometry): the sine
        condition makes the pupil position linear in the direction sine.
    """
    if not 0 < numerical_aperture < immersion_index:
        raise ValueError(
            f"numerical_aperture must be in (0, immersion_index={immersion_index}), got {numerical_aperture}"
        )
    return pupil_coordinates(n_directions) * (numerical_aperture / immersion_index)


def direction_index(sines, n_directions: int, numerical_aperture: float, immersion_index: float) -> np.ndarray:
    """The (continuous) angular index of direction sines: the inverse of :func:`ray_direction_sines`."""
    return (np.asarray(sines, dtype=np.float64) / (numerical_aperture / immersion_index) + 1.0) / 2.0 * n_directions - 0.5


def lenslet_offsets(n_lenslets: int, spacing: float) -> np.ndarray:
    """Centres of ``n`` lenslets on a lattice centred on the axis: ``(s - (S - 1) / 2) * spacing``
    (um in the sample with spacing d = m / M, or pixels on a device)."""
    return (np.arange(int(n_lenslets), dtype=np.float64) - (n_lenslets - 1) / 2.0) * spacing


def lenslet_index(positions, n_lenslets: int, spacing: float) -> np.ndarray:
    """The (continuous) lenslet index of lateral positions: the inverse of :func:`lenslet_offsets`."""
    return np.asarray(positions, dtype=np.float64) / spacing + (n_lenslets - 1) / 2.0


def slopes_of_cosines(kx, ky) -> tuple[np.ndarray, np.ndarray]:
    """Lateral shift per um of depth, ``(dx/dz, dy/dz) = (kx, ky) / sqrt(1 - kx^2 - ky^2)``.

    Raises where ``kx^2 + ky^2 >= 1`` (no such propagating ray)."""
    kx, ky = np.broadcast_arrays(np.asarray(kx, dtype=np.float64), np.asarray(ky, dtype=np.float64))
    cos_z2 = 1.0 - kx * kx - ky * ky
    if np.any(cos_z2 <= 0):
        raise ValueError("direction cosines must satisfy kx^2 + ky^2 < 1 (a ray travelling into the sample)")
    cos_z = np.sqrt(cos_z2)
    return kx / cos_z, ky / cos_z


def ray_slopes(n_v: int, n_u: int, numerical_aperture: float, immersion_index: float) -> tuple[np.ndarray, np.ndarray]:
    """Lateral shift per um of depth of every direction (v, u): ``(slope_y, slope_x)``, each (V, U) float64.

    Notes
    -----
    ``kx = ((u + 0.5)/U * 2 - 1) NA/n``, ``ky`` likewise with v, and
    ``dx/dz = kx / sqrt(1 - kx^2 - ky^2)``, ``dy/dz = ky / sqrt(1 - kx^2 - ky^2)`` (the 2D sine
    condition of DESIGN.md). Directions outside the pupil get slope 0: they carry no light and
    every user of these slopes skips them (:func:`pupil_mask`).
    """
    ky = ray_direction_sines(n_v, numerical_aperture, immersion_index)[:, None]
    kx = ray_direction_sines(n_u, numerical_aperture, immersion_index)[None, :]
    inside = pupil_mask(n_v, n_u)
    kx, ky = np.where(inside, kx, 0.0), np.where(inside, ky, 0.0)
    slope_x, slope_y = slopes_of_cosines(kx, ky)
    return slope_y, slope_x


def _cell_offsets(width: float, sigma: float, q: int) -> np.ndarray:
    """``q`` offsets that split a box of ``width`` convolved with a Gaussian of ``sigma`` into
    ``q`` parts of equal probability, each at its part's median (midpoint quadrature of the
    distribution): evenly spaced over the box when sigma = 0."""
    if sigma <= 0:
        return ((np.arange(q) + 0.5) / q - 0.5) * width
    from scipy.special import ndtr

    half = width / 2 + 8 * sigma
    x = np.linspace(-half, half, 4001)
    # CDF of box * Gaussian: the box-averaged Gaussian CDF, by differences of its integral
    def ramp(y):
        r = y / sigma
        return y * ndtr(r) + sigma * np.exp(-0.5 * r * r) / np.sqrt(2 * np.pi)

    cdf = (ramp(x + width / 2) - ramp(x - width / 2)) / width if width > 0 else ndtr(x / sigma)
    return np.interp((np.arange(q) + 0.5) / q, cdf, x)


def cell_directions(n_directions: int, numerical_aperture: float, immersion_index: float, samples_per_axis: int,
                    diffraction_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direction cosines of ``q x q`` sub-directions covering each pixel's cell (width
    ``2 NA / (n U)`` per axis), and their weights: ``(ky, kx, weight)``, each (V, U, q*q), the
    sub-directions in row order (ky outer, kx inner).

    These are the directions a pixel's beam covers; under the sine condition the cell is square in
    (kx, ky). With ``diffraction_sigma`` (in direction cosine) the cell is convolved with a Gaussian
    of that width, the far-field spread of the lenslet aperture, and the sub-directions sit at the
    medians of ``q`` equal-probability parts of the result per axis. The pupil clips the cells on
    its rim: a sub-direction outside the NA has weight 0 (and cosines 0), the others ``1 / q^2``, so
    a clipped pixel sends less light. Cells of directions outside the pupil are all 0.
    """
    q = int(samples_per_axis)
    if q < 1 or q != samples_per_axis:
        raise ValueError(f"samples_per_axis must be a positive integer, got {samples_per_axis!r}")
    if not (diffraction_sigma >= 0 and np.isfinite(diffraction_sigma)):
        raise ValueError(f"diffraction_sigma must be finite and >= 0, got {diffraction_sigma!r}")
    n = int(n_directions)
    k_max = numerical_aperture / immersion_index
    centre = ray_direction_sines(n, numerical_aperture, immersion_index)
    offsets = _cell_offsets(2.0 * k_max / n, float(diffraction_sigma), q)
    k = centre[:, None] + offsets[None, :]  # (U, q)
    kx, ky = np.broadcast_arrays(k[None, :, None, :], k[:, None, :, None])  # (V, U, q, q)
    inside = pupil_mask(n, n)[:, :, None, None] & (kx * kx + ky * ky <= k_max * k_max)
    kx, ky = np.where(inside, kx, 0.0), np.where(inside, ky, 0.0)
    weight = inside / float(q * q)
    return ky.reshape(n, n, q * q), kx.reshape(n, n, q * q), weight.reshape(n, n, q * q)


def cell_slopes(n_directions: int, numerical_aperture: float, immersion_index: float, samples_per_axis: int,
                diffraction_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slopes of the sub-directions of :func:`cell_directions`, and their weights:
    ``(slope_y, slope_x, weight)``, each (V, U, q*q). Under the sine condition the cell's width in
    slope grows towards the edge of the pupil (about 1 / cos^3(theta)); a sub-direction outside the
    NA has slope 0 and weight 0."""
    ky, kx, weight = cell_directions(n_directions, numerical_aperture, immersion_index, samples_per_axis,
                                     diffraction_sigma)
    slope_x, slope_y = slopes_of_cosines(kx, ky)
    return slope_y, slope_x, weight


@dataclass(frozen=True)
class RayBundle:
    """The rays of one side: ``n_directions`` x ``n_directions`` per lenslet, ``n_t`` x ``n_s`` lenslets."""

    side: OpticalSide
    n_directions: int
    n_t: int
    n_s: int

    def __post_init__(self):
        for name in ("n_directions", "n_t", "n_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    @classmethod
    def from_side(cls, side: OpticalSide) -> RayBundle:
        """Every whole lenslet on the device, ``round(m / p)`` directions per lenslet and axis.

        For the paper's 1024 x 768 DMD behind 300 um lenslets: 46 x 35 lenslets of 22 x 22 rays.
        """
        n_s, n_t = side.sampling().lenslets
        return cls(side, max(1, int(round(side.lenslet_pitch_px))), n_t, n_s)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(V, U, T, S) of a light field of these rays."""
        return (self.n_directions, self.n_directions, self.n_t, self.n_s)

    @property
    def n_rays(self) -> int:
        return self.n_directions**2 * self.n_t * self.n_s

    @property
    def lenslet_spacing_um(self) -> float:
        return self.side.lateral_sample_spacing_um

    def sines(self) -> np.ndarray:
        """Direction sines of the U (= V) directions."""
        return self.side.ray_direction_sines(self.n_directions)

    def slopes(self) -> tuple[np.ndarray, np.ndarray]:
        """(slope_y, slope_x), each (V, U): lateral shift per um of depth (see :func:`ray_slopes`)."""
        return self.side.ray_slopes(self.n_directions, self.n_directions)

    def pupil(self) -> np.ndarray:
        """(V, U) bool: the directions inside the NA (see :func:`pupil_mask`)."""
        return pupil_mask(self.n_directions, self.n_directions)

    @property
    def n_rays_in_pupil(self) -> int:
        return int(self.pupil().sum()) * self.n_t * self.n_s

    def lenslet_x_um(self) -> np.ndarray:
        """x of lenslet column s at z = 0 (um)."""
        return lenslet_offsets(self.n_s, self.lenslet_spacing_um)

    def lenslet_y_um(self) -> np.ndarray:
        """y of lenslet row t at z = 0 (um)."""
        return lenslet_offsets(self.n_t, self.lenslet_spacing_um)
