"""The volume grid shared by focal stacks, z-stacks, labels and simulated illumination."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VolumeGrid", "Volume"]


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
    def centred(cls, depths_um, n_y: int, n_x: int, dy_um: float, dx_um: float) -> "VolumeGrid":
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
        """``scale``, ``translate`` and ``units`` for a napari layer on this grid."""
        return {"scale": self.spacing_um, "translate": self.origin_um, "units": ("um", "um", "um")}


@dataclass
class Volume:
    """A 3D array (numpy or dask) on a :class:`VolumeGrid`; ``kind`` says what it holds."""

    data: object
    grid: VolumeGrid
    kind: str = "volume"

    def __post_init__(self):
        if tuple(self.data.shape) != self.grid.shape:
            raise ValueError(f"volume data shape {tuple(self.data.shape)} does not match grid shape {self.grid.shape}")
