"""Synthetic samples with a known answer: the paper's microspheres as a raw frame, labelled sphere scenes
for masks (Fig. 2 scale, random E/N spheres), and Poisson-disk points (Fig. 6)."""

from __future__ import annotations

import numpy as np

from napari_vlfe.core.grid import VolumeGrid, sphere_coverage
from napari_vlfe.core.imaging.forward import SyntheticSample, synthetic_microsphere_sample
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.sampling import OpticalSetup, OpticalSide

__all__ = ["microsphere_sample", "paper_fig2_grid", "poisson_disk_points", "random_sphere_labels", "sphere_labels",
           "shadowed_target"]


def microsphere_sample(
    n_lenslets: tuple[int, int] = (24, 24),
    n_spheres: int = 6,
    radius_range_um: tuple[float, float] = (5.0, 10.0),
    depths_um=None,
    seed: int = 0,
    setup: OpticalSetup | None = None,
) -> SyntheticSample:
    """10-20 um fluorescent microspheres (the paper's Fig. 2 sample) rendered through the 60x camera.

    Sphere centres are drawn uniformly inside the field of view and the central 70 % of the
    focusable range, non-overlapping; the volume grid is the lenslet grid at spacing S (or
    ``depths_um``).
    """
    setup = setup or paper_60x_setup()
    side = setup.imaging
    rng = np.random.default_rng(seed)
    d = side.lateral_sample_spacing_um
    half_fov = np.array(n_lenslets[::-1]) * d / 2  # (x, y)
    half_depth = 0.35 * side.focusable_range_um()
    centres, radii = [], []
    tries = 0
    while len(centres) < n_spheres and tries < 10_000:
        tries += 1
        r = rng.uniform(*radius_range_um)
        c = np.array([rng.uniform(-half_depth, half_depth),
                      rng.uniform(-half_fov[1] + r, half_fov[1] - r),
                      rng.uniform(-half_fov[0] + r, half_fov[0] - r)])
        if all(np.linalg.norm(c - o) > r + ro for o, ro in zip(centres, radii)):
            centres.append(c)
            radii.append(r)
    return synthetic_microsphere_sample(side, n_lenslets, centres_um=np.array(centres), radii_um=np.array(radii),
                                        depths_um=depths_um, seed=seed)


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
    for c, r, cls in zip(np.atleast_2d(centres_um), np.broadcast_to(radii_um, (len(classes),)), classes):
        region, fraction = sphere_coverage(grid, c, r)
        labels[region][fraction > 0] = cls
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
        region, covered = sphere_coverage(grid, c, r)
        is_e = n_e <= e_share * n_spheres
        part = labels[region]
        part[(covered > 0) & (part == 0)] = LABEL_E if is_e else LABEL_N
        n_spheres += 1
        n_e += int(is_e)
        filled = int(np.count_nonzero(labels))
    return labels


def poisson_disk_points(extent_um, min_distance_um: float, n_points: int | None = None, seed: int = 0) -> np.ndarray:
    """Points in a box (z, y, x extents in um) no closer than ``min_distance_um``: Bridson's
    algorithm as scipy.stats.qmc.PoissonDisk implements it (in the box's own bounds, so thin boxes
    cost no more than cubes). ``n_points``: at most this many (fewer when the box is full);
    None fills the box."""
    from scipy.stats import qmc

    extent = np.asarray(extent_um, dtype=np.float64)
    if extent.shape != (3,) or np.any(extent <= 0):
        raise ValueError(f"extent_um must be three positive lengths, got {extent_um!r}")
    if not min_distance_um > 0:
        raise ValueError(f"min_distance_um must be positive, got {min_distance_um!r}")
    engine = qmc.PoissonDisk(d=3, radius=float(min_distance_um), l_bounds=[0.0, 0.0, 0.0], u_bounds=extent, rng=seed)
    points = engine.fill_space() if n_points is None else engine.random(int(n_points))
    return np.asarray(points, dtype=np.float64)


def shadowed_target(side: OpticalSide | None = None):
    """A small scene with a known answer, for examples and quick checks: ``(labels, grid, rays)``.

    E voxels (a 2 x 2 block, 12 um deep) with N voxels in front of them (the same block, nearer the
    objective) on a 5 x 12 x 12 grid of 6 um voxels centred on the axis, and the illumination rays of
    ``side`` (default the paper's 60x DMD path). N shadows part of E's rays: the case S2 exists for
    (S1 lights N as well, S2 does not)."""
    from napari_vlfe.core.optics.rays import RayBundle

    if side is None:
        side = paper_60x_setup().illumination
        assert side is not None  # the paper's preset has both sides
    grid = VolumeGrid.centred(np.linspace(-10, 10, 5), 12, 12, 6.0, 6.0)
    labels = np.zeros(grid.shape, np.uint8)
    labels[3, 5:7, 5:7] = LABEL_E
    labels[1, 5:7, 5:7] = LABEL_N
    return labels, grid, RayBundle.from_side(side)
