"""The rays of a light field (imaging or illumination side): the one place their geometry is computed.

Ray (v, u, t, s) crosses z = 0 at ``x = (s - (S-1)/2) d``, ``y = (t - (T-1)/2) d`` with
d = m / M, and has ``sin(theta_x) = ((u + 0.5)/U * 2 - 1) NA / n`` (DESIGN.md). The geometry is
separable: x depends on (u, s) only and y on (v, t) only, so the voxel a ray visits in plane k is
given by two small index tables, ``ix[k, u*S + s]`` and ``iy[k, v*T + t]``, instead of one entry
per ray and plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.optics.sampling import OpticalSide

__all__ = ["RayBundle", "pupil_coordinates", "pupil_mask", "ray_direction_sines", "direction_index", "lenslet_offsets",
           "lenslet_index", "ray_positions"]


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


def ray_positions(n_lenslets: int, lenslet_spacing_um: float, tangents: np.ndarray, z_um) -> np.ndarray:
    """Lateral position (um) of every (direction, lenslet) ray at depth z, shape ``z.shape + (n_dirs, n_lenslets)``:
    the lenslet's centre plus ``z tan(theta)``."""
    z = np.asarray(z_um, dtype=np.float64)
    return lenslet_offsets(n_lenslets, lenslet_spacing_um) + z[..., None, None] * np.asarray(tangents)[:, None]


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

    def tangents(self) -> np.ndarray:
        return self.side.ray_direction_tangents(self.n_directions)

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

    def index_tables(self, grid: VolumeGrid) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-voxel tables ``iy`` (Z, V*T) and ``ix`` (Z, U*S), int32, -1 where outside the grid.

        One sample per grid plane, at the plane's depth: the step along a ray is dz / cos(theta).
        """
        n_z, n_y, n_x = grid.shape
        _, dy, dx = grid.spacing_um
        _, y0, x0 = grid.origin_um
        z = grid.z_um  # every plane at once: positions (Z, U, S) and (Z, V, T)
        tan, d = self.tangents(), self.lenslet_spacing_um
        jx = np.rint((ray_positions(self.n_s, d, tan, z) - x0) / dx).reshape(n_z, -1)
        jy = np.rint((ray_positions(self.n_t, d, tan, z) - y0) / dy).reshape(n_z, -1)
        ix = np.where((jx >= 0) & (jx < n_x), jx, -1).astype(np.int32)
        iy = np.where((jy >= 0) & (jy < n_y), jy, -1).astype(np.int32)
        return iy, ix

    def to_lightfield_layout(self, per_ray_2d: np.ndarray) -> np.ndarray:
        """(V*T, U*S) -> (V, U, T, S)."""
        n, t, s = self.n_directions, self.n_t, self.n_s
        return per_ray_2d.reshape(n, t, n, s).transpose(0, 2, 1, 3)

    def from_lightfield_layout(self, lf: np.ndarray) -> np.ndarray:
        """(V, U, T, S) -> (V*T, U*S)."""
        n, t, s = self.n_directions, self.n_t, self.n_s
        return np.ascontiguousarray(np.asarray(lf).transpose(0, 2, 1, 3).reshape(n * t, n * s))
