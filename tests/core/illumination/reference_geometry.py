"""Ray geometry written out from DESIGN.md for the tests, independent of the code under test."""

import numpy as np


def sample_voxel(rays, grid, v, u, t, s, k):
    """The voxel ray (v, u, t, s) samples in plane k, from DESIGN.md's ray geometry written out here
    (not the code's index tables): x = (s - (S-1)/2) m/M + z tan(theta_u), sin(theta_u) =
    ((u + 0.5)/U * 2 - 1) NA/n, nearest voxel centre."""
    o = rays.side.objective
    n = rays.n_directions
    d = rays.side.microlens_array.pitch_um / o.magnification
    z = grid.origin_um[0] + k * grid.spacing_um[0]
    sin_u = ((u + 0.5) / n * 2 - 1) * o.numerical_aperture / o.immersion_index
    sin_v = ((v + 0.5) / n * 2 - 1) * o.numerical_aperture / o.immersion_index
    x = (s - (rays.n_s - 1) / 2) * d + z * sin_u / np.sqrt(1 - sin_u**2)
    y = (t - (rays.n_t - 1) / 2) * d + z * sin_v / np.sqrt(1 - sin_v**2)
    i = int(np.rint((x - grid.origin_um[2]) / grid.spacing_um[2]))
    j = int(np.rint((y - grid.origin_um[1]) / grid.spacing_um[1]))
    return (j, i) if 0 <= i < grid.shape[2] and 0 <= j < grid.shape[1] else None


def in_pupil(rays, v, u) -> bool:
    """DESIGN.md: a direction carries light when its sample centre is inside the NA,
    ((u + 0.5)/U * 2 - 1)^2 + ((v + 0.5)/V * 2 - 1)^2 <= 1."""
    n = rays.n_directions
    return ((u + 0.5) / n * 2 - 1) ** 2 + ((v + 0.5) / n * 2 - 1) ** 2 <= 1 + 1e-12
