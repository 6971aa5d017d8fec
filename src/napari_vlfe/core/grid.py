"""The volume grid shared by focal stacks, z-stacks, labels and simulated illumination."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VolumeGrid", "Volume", "sphere_coverage"]


def check_allocation(n_bytes: float, what: str) -> None:
    """Refuse, before allocating, an array larger than this machine's memory (a clear error instead
    of a MemoryError or swapping half-way through a step)."""
    import os

    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 16 * 2**30
    if n_bytes > total:
        raise ValueError(f"{what} would need {n_bytes / 2**30:,.1f} GiB, more than this machine's "
                         f"{total / 2**30:,.1f} GiB of memory; use a smaller device, grid or field of view")


@dataclass(frozen=True)
class VolumeGrid:
    """A regular (Z, Y, X) grid in sample space, lengths in um.

    Voxel (k, j, i) has its centre at ``origin_um + (k, j, i) * spacing_um``; index z = 0 is
    nearest the objective and z grows into the sample (light travels towards +z).
    """

    shape: tuple[int, int, int]
    spacing_um: tuple[float, float, float]
    origin_um: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        shape = tuple(int(v) for v in self.shape)
        if len(shape) != 3 or any(v < 0 for v in shape):
            raise ValueError(f"grid.shape must be three non-negative sizes (Z, Y, X), got {self.shape!r}")
        spacing = tuple(float(v) for v in self.spacing_um)
        if len(spacing) != 3 or not all(np.isfinite(spacing)) or any(v <= 0 for v in spacing):
            raise ValueError(f"grid.spacing_um must be three positive lengths (dz, dy, dx), got {self.spacing_um!r}")
        origin = tuple(float(v) for v in self.origin_um)
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise ValueError(f"grid.origin_um must be three finite lengths (z0, y0, x0), got {self.origin_um!r}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing_um", spacing)
        object.__setattr__(self, "origin_um", origin)

    def axis_um(self, axis: int) -> np.ndarray:
        """Voxel-centre coordinates along axis 0 (z), 1 (y) or 2 (x)."""
        return self.origin_um[axis] + np.arange(self.shape[axis]) * self.spacing_um[axis]

    @property
    def z_um(self) -> np.ndarray:
        return self.axis_um(0)

    @property
    def y_um(self) -> np.ndarray:
        return self.axis_um(1)

    @property
    def x_um(self) -> np.ndarray:
        return self.axis_um(2)

    @classmethod
    def centred(cls, depths_um, n_y: int, n_x: int, dy_um: float, dx_um: float) -> VolumeGrid:
        """Grid with the given (evenly spaced) depths and a lateral grid centred on the optical axis."""
        depths = np.asarray(depths_um, dtype=np.float64)
        if depths.ndim != 1 or depths.size == 0:
            raise ValueError("depths_um must be a non-empty 1D sequence of depths in um")
        dz = float(depths[1] - depths[0]) if depths.size > 1 else 1.0
        if depths.size > 2 and not np.allclose(np.diff(depths), dz, rtol=1e-6, atol=1e-9):
            raise ValueError("depths_um must be evenly spaced to form a volume grid")
        if dz <= 0:
            raise ValueError("depths_um must increase (z grows into the sample)")
        return cls(
            shape=(depths.size, int(n_y), int(n_x)),
            spacing_um=(dz, float(dy_um), float(dx_um)),
            origin_um=(float(depths[0]), -(n_y - 1) / 2 * dy_um, -(n_x - 1) / 2 * dx_um),
        )

    def napari_kwargs(self) -> dict:
        """``scale``, ``translate``, ``units`` and ``axis_labels`` for a napari layer on this grid."""
        return {"scale": self.spacing_um, "translate": self.origin_um, "units": ("um", "um", "um"),
                "axis_labels": ("z", "y", "x")}


@dataclass
class Volume:
    """A 3D array (numpy or dask) on a :class:`VolumeGrid`; ``kind`` says what it holds."""

    data: object
    grid: VolumeGrid
    kind: str = "volume"

    def __post_init__(self):
        if tuple(self.data.shape) != self.grid.shape:
            raise ValueError(f"volume data shape {tuple(self.data.shape)} does not match grid shape {self.grid.shape}")


def sphere_coverage(grid: VolumeGrid, centre_um, radius_um: float, supersample: int = 1,
                    mark_nearest: bool = False) -> tuple[tuple[slice, slice, slice], np.ndarray]:
    """The voxels a sphere covers: the grid region around it and the covered fraction of each voxel.

    The one sphere rasteriser of the project (labels of scenes and benchmarks, emission of the
    synthetic microspheres).

    Parameters
    ----------
    grid : VolumeGrid
    centre_um : (z, y, x) in um
    radius_um : float
        > 0.
    supersample : int
        Sub-samples per voxel and axis: the fraction is the share of the ``supersample**3`` points
        of each voxel inside the sphere; 1 is the voxel-centre rule (1 inside, 0 outside).
    mark_nearest : bool
        A sphere that covers no sub-sample at all still marks the voxel nearest its centre, as long
        as that voxel lies within one radius of the centre along every axis (a sphere smaller than a
        voxel is not lost).

    Returns
    -------
    region : tuple of three slices
        The part of the grid the fraction covers (empty slices when the sphere misses the grid).
    fraction : ndarray of float64, the region's shape
    """
    centre = np.asarray(centre_um, dtype=np.float64)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"centre_um must be three finite numbers (z, y, x), got {centre_um!r}")
    radius = float(radius_um)
    if not (radius > 0 and np.isfinite(radius)):
        raise ValueError(f"radius_um must be a positive finite length, got {radius_um!r}")
    if isinstance(supersample, bool) or int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample!r}")
    spacing, origin = np.asarray(grid.spacing_um), np.asarray(grid.origin_um)
    lo = np.maximum(0, np.floor((centre - radius - origin) / spacing).astype(int) - 1)
    hi = np.minimum(grid.shape, np.ceil((centre + radius - origin) / spacing).astype(int) + 2)
    region = tuple(slice(int(a), int(max(a, b))) for a, b in zip(lo, hi))
    if np.any(hi <= lo):
        return region, np.zeros([max(0, int(b - a)) for a, b in zip(lo, hi)])
    offsets = (np.arange(int(supersample)) + 0.5) / supersample - 0.5
    # sub-sample offsets from the centre per axis: (voxels, sub-samples)
    d = [grid.axis_um(a)[lo[a]:hi[a], None] + offsets[None, :] * spacing[a] - centre[a] for a in range(3)]
    inside = (d[0][:, None, None, :, None, None] ** 2 + d[1][None, :, None, None, :, None] ** 2
              + d[2][None, None, :, None, None, :] ** 2) <= radius * radius
    fraction = inside.mean(axis=(3, 4, 5))
    if mark_nearest and not fraction.any():
        nearest = np.clip(np.rint((centre - origin) / spacing).astype(int), lo, hi - 1)
        if np.all(np.abs(origin + nearest * spacing - centre) <= radius + 1e-9):
            fraction[tuple(nearest - lo)] = 1.0
    return region, fraction
