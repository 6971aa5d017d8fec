"""Linear-interpolation projectors between light-field rays and a volume grid.

Rays are separable (DESIGN.md): x depends only on (s, u) and y only on (t, v). At depth z, ray
(u, s) crosses ``x = x0(s) + z tan(theta_u)``; its weight on grid column i is the linear hat
``max(0, 1 - |x - x_i| / dx)``. Forward projection (volume -> light field) gathers with these
weights, back-projection (light field -> plane) is its exact transpose, so refocusing and the
forward model use one operator.
"""

from __future__ import annotations

import numpy as np

from napari_vlfe.core.optics.rays import ray_positions


def hat_weights(positions: np.ndarray, grid_axis: np.ndarray, width: float | None = None) -> np.ndarray:
    """Dense linear interpolation weights, shape ``positions.shape + (len(grid_axis),)``.

    ``grid_axis`` must be evenly spaced. The hat's half width is ``width`` (default the grid
    spacing: linear interpolation); positions farther than that from every node get no weight.
    """
    if width is None:
        width = 1.0 if grid_axis.size == 1 else float(grid_axis[1] - grid_axis[0])
    distance = np.abs(positions[..., None] - grid_axis) / width
    return np.clip(1.0 - distance, 0.0, None)


def axis_weights(n_lenslets, lenslet_spacing_um, tangents, z_um, grid_axis, width=None) -> np.ndarray:
    """Weights W[dir, lenslet, grid index] of each ray on a lateral grid axis at depth z.

    ``width``: the hat's half width (default the grid spacing). Refocusing passes the lenslet
    spacing: a ray carries the light of a whole lenslet, so on a grid finer than the lenslets
    (supersampling) it still covers one lenslet's width and the native plane has no holes.
    """
    return hat_weights(ray_positions(n_lenslets, lenslet_spacing_um, tangents, z_um), grid_axis, width)
