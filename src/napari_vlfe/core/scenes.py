"""Labelled test scenes for masks: random spheres of class E or N on a volume grid."""

from __future__ import annotations

import numpy as np

from .grid import VolumeGrid
from .optics import OpticalSide
from .raycast import LABEL_E, LABEL_N

__all__ = ["paper_fig2_grid", "random_sphere_labels", "sphere_labels"]


def paper_fig2_grid(imaging: OpticalSide, illumination: OpticalSide, shape=(61, 45, 55)) -> VolumeGrid:
    """The paper's Fig. 2 z-stack: 55 x 45 lenslets of the imaging side, 61 planes over the
    illumination side's focusable range (the depth a mask can address)."""
    n_z, n_y, n_x = shape
    d = imaging.lateral_sample_spacing_um
    half = illumination.focusable_range_um() / 2
    return VolumeGrid.centred(np.linspace(-half, half, n_z), n_y, n_x, d, d)


def sphere_labels(grid: VolumeGrid, centres_um, radii_um, classes) -> np.ndarray:
    """uint8 labels of spheres (voxel centres inside); a later sphere overwrites an earlier one."""
    labels = np.zeros(grid.shape, dtype=np.uint8)
    z, y, x = (grid.axis_um(a) for a in range(3))
    for c, r, cls in zip(np.atleast_2d(centres_um), np.broadcast_to(radii_um, (len(classes),)), classes):
        inside = ((z[:, None, None] - c[0]) ** 2 + (y[None, :, None] - c[1]) ** 2 + (x[None, None, :] - c[2]) ** 2) <= r * r
        labels[inside] = cls
    return labels


def random_sphere_labels(grid: VolumeGrid, fraction: float, radius_range_um=(5.0, 10.0), e_share: float = 0.5,
                         seed: int = 0) -> np.ndarray:
    """Random spheres (radii in ``radius_range_um``) until ``fraction`` of the voxels are E or N.

    Spheres alternate so that the share of E spheres stays at ``e_share`` (the first is E), so a
    scene always has both classes once it has two spheres.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    labels = np.zeros(grid.shape, dtype=np.uint8)
    z, y, x = (grid.axis_um(a) for a in range(3))
    target = fraction * labels.size
    filled = 0
    n_spheres = n_e = 0
    while filled < target:
        r = rng.uniform(*radius_range_um)
        c = [rng.uniform(a[0], a[-1]) for a in (z, y, x)]
        inside = ((z[:, None, None] - c[0]) ** 2 + (y[None, :, None] - c[1]) ** 2 + (x[None, None, :] - c[2]) ** 2) <= r * r
        is_e = n_e <= e_share * n_spheres
        labels[inside & (labels == 0)] = LABEL_E if is_e else LABEL_N
        n_spheres += 1
        n_e += int(is_e)
        filled = int(np.count_nonzero(labels))
    return labels
