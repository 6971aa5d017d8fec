"""Light-field deconvolution with the ray model: the default ("rays") mode of the imaging pipeline.

The paper's fast route (Fig. 2: refocus a focal stack, deconvolve it in 3D) throws away the parallax
between the perspective views before it deconvolves: on a thick sample every refocused plane holds
the whole sample, blurred, and a 3D deconvolution of that stack with one shift-invariant PSF cannot
take the depths apart again (the sea urchin's planes two or more apart correlated 0.96). Here
Richardson-Lucy runs on the light field itself, with the ray model's projector as H: each view
is the sum of the planes shifted by their depth times the view's slope, so a structure's depth is
the one whose shifts line its views up. It costs one forward and one back-projection per
iteration (numba kernels of :mod:`._projector`), seconds on a 2048 x 2048 frame.

Notes
-----
``L[v,u,t,s] = sum_z X_z(y_t + z slope_y[v,u], x_s + z slope_x[v,u])`` with bilinear interpolation
on the lenslet grid (:func:`~.forward.project_volume`), whose adjoint is the un-normalised
refocusing sum (:func:`~._projector.back_project_planes`): on the lenslet grid the two are exact
transposes. ``x_{k+1} = x_k H^T(y / H x_k) / H^T M`` over the rays inside the NA (M), with the
guards of :mod:`.rl`; ``H^T M`` is the ray count refocusing divides by, ``Q`` (the views inside the
NA) for a voxel every view sees.

References
----------
.. [1] M. Levoy et al., "Light field microscopy", ACM Trans. Graph. 25, 924-934 (2006).
.. [2] M. Broxton et al., "Wave optics theory and 3-D deconvolution for the light field microscope",
   Opt. Express 21, 25418 (2013) (light-field-domain deconvolution; here with rays instead of waves).
"""

from __future__ import annotations

import time

import numpy as np

from napari_vlfe.core.grid import Volume
from napari_vlfe.core.imaging._projector import back_project_planes, forward_project_plane, ray_counts
from napari_vlfe.core.imaging.lightfield import LightField
from napari_vlfe.core.imaging.refocus import check_depths
from napari_vlfe.core.imaging.rl import inverse_sensitivity, ratio_floor, richardson_lucy_loop, rl_update
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["RayLightFieldModel", "ray_richardson_lucy"]


class RayLightFieldModel:
    """The ray model's H (planes on the lenslet grid -> the rays inside the NA) and its transpose.

    Parameters
    ----------
    lightfield : LightField
        Gives the geometry (lenslets, directions, slopes, aperture); its samples are not read.
    depths_um : array_like (Z,)
        The planes.
    """

    def __init__(self, lightfield: LightField, depths_um):
        n_v, n_u, n_t, n_s = lightfield.data.shape
        self.depths_um = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
        self.grid = lightfield.lateral_grid(self.depths_um, 1)
        self.aperture = np.asarray(lightfield.aperture, dtype=bool)
        self.slope_y, self.slope_x = lightfield.slopes()
        self.d_um = lightfield.lenslet_spacing_um
        self.shape_4d = (n_v, n_u, n_t, n_s)
        self.volume_shape = self.grid.shape
        self.n_views = int(self.aperture.sum())

    def forward(self, volume: np.ndarray) -> np.ndarray:
        """``H x``: the rays inside the NA, (Q, T, S) float64, of planes (Z, T, S)."""
        volume = np.asarray(volume, dtype=np.float64)
        if volume.shape != self.volume_shape:
            raise ValueError(f"volume must have shape {self.volume_shape}, got {volume.shape}")
        out = np.zeros(self.shape_4d)
        for k, z in enumerate(self.depths_um):
            forward_project_plane(volume[k], self.aperture, self.slope_y, self.slope_x, self.d_um, z, self.grid.y_um,
                                  self.grid.x_um, out)
        return out[self.aperture]

    def adjoint(self, rays: np.ndarray) -> np.ndarray:
        """``H^T r``: planes (Z, T, S) float64 from values on the rays inside the NA (Q, T, S)."""
        rays = np.asarray(rays, dtype=np.float64)
        if rays.shape != (self.n_views, *self.shape_4d[2:]):
            raise ValueError(f"rays must have shape {(self.n_views, *self.shape_4d[2:])}, got {rays.shape}")
        full = np.zeros(self.shape_4d, dtype=np.float32)
        full[self.aperture] = rays
        planes, _ = back_project_planes(full, self.aperture, self.slope_y, self.slope_x, self.d_um, self.depths_um,
                                        self.grid.y_um, self.grid.x_um, want_count=False)
        return planes

    def sensitivity(self) -> np.ndarray:
        """``H^T M``: the rays' summed weight at every voxel (the ray count), (Z, T, S) float64."""
        n_t, n_s = self.shape_4d[2:]
        return ray_counts(self.aperture, self.slope_y, self.slope_x, self.d_um, self.depths_um, self.grid.y_um,
                          self.grid.x_um, n_t, n_s)


def ray_richardson_lucy(lightfield: LightField, depths_um=None, n_iter: int = 30, *,
                        allow_outside_range: bool = False, progress: ProgressCallback = None) -> Volume:
    """Deconvolve a light field into planes with the ray model (Richardson-Lucy on the light field).

    Parameters
    ----------
    lightfield : LightField
        Decoded (white-normalised) light field.
    depths_um : array_like, optional
        Planes (um), evenly spaced; default spacing S over the focusable range F.
    n_iter : int
        Richardson-Lucy iterations.
    allow_outside_range : bool
        Planes beyond the focusable range F/2 without raising.
    progress : callable, optional
        ``progress(done, total, message)`` before each iteration; raise ``Cancelled`` to stop.

    Returns
    -------
    Volume
        (Z, T, S) float32 on the lenslet grid (one voxel per lenslet), in the light field's units
        per voxel and ray.

    Notes
    -----
    See the module docstring: ``x_{k+1} = x_k H^T(y / H x_k) / H^T M``, H the ray model's forward
    projection. Voxels fewer than ``SENSITIVITY_FLOOR`` of the views see stay 0.
    """
    if isinstance(n_iter, bool) or int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter must be a non-negative integer, got {n_iter!r}")
    depths = check_depths(lightfield, depths_um, allow_outside_range)
    data = np.asarray(lightfield.data, dtype=np.float32)
    if not np.all(np.isfinite(data)):
        raise ValueError("the light field holds NaN or inf samples; expected finite values")
    model = RayLightFieldModel(lightfield, depths)
    y = np.clip(data[model.aperture].astype(np.float64), 0.0, None)
    if model.n_views == 0:
        raise ValueError("the light field's aperture holds no view: nothing to deconvolve")
    inv_sensitivity = inverse_sensitivity(model.sensitivity(), full=float(model.n_views))
    # a uniform start of the data's level over the seen voxels: H x0 carries y's total
    x = (inv_sensitivity > 0).astype(np.float64)
    total = float(model.forward(x).sum())
    x *= float(y.sum()) / total if total > 0 else 0.0
    start = time.perf_counter()
    x = richardson_lucy_loop(x, y, int(n_iter), blur=model.forward,
                             update=lambda x, ratio: rl_update(x, model.adjoint(ratio), inv_sensitivity),
                             floor=ratio_floor(y.max() if y.size else 0.0, np.float64), progress=progress,
                             message="ray deconvolution")
    report(progress, int(n_iter), int(n_iter), f"ray deconvolution: done in {time.perf_counter() - start:.2f} s")
    return Volume(x.astype(np.float32), model.grid, kind="z-stack")
