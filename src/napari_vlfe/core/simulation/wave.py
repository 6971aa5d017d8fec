"""Scalar wave optics of light-field illumination: the ``wave_optics`` effect.

One lit DMD pixel behind its lenslet sends, in the sample, a tilted plane wave through the image
of the lenslet's aperture: at the native plane z = 0 the field is a square of side d = m / M
carrying ``exp(i 2 pi n (kx x + ky y) / lambda)`` with the pixel's direction cosines (kx, ky). The
objective passes the spatial frequencies inside its pupil, ``|f| <= NA / lambda``. The field at
depth z follows by the angular spectrum method,

``E_z = F^-1[ F[E_0](f) P(f) exp(i 2 pi z sqrt((n / lambda)^2 - |f|^2)) ]``,

with the aperture's spectrum written analytically (a product of two sincs), so no sampling of the
square's edges enters. Pixels (and points across one pixel, ``directions_per_pixel`` per axis over
its cell of directions) are mutually incoherent: their intensities add. Rays of one direction
from different lenslets are the same pattern shifted by the lenslet pitch, so each direction's
pattern is computed once per plane on a window around its beam and added at each lit lenslet.

Sampling: the field, of bandwidth ``NA / lambda``, is computed on a grid ``f`` times finer than the
volume's with ``h <= lambda / (2 NA)`` (Nyquist: the power of each plane is exact by Parseval) and
its intensity summed over each voxel: the light a voxel receives is the intensity integrated over
it. The window around a beam covers the aperture and the lateral spread of the slopes its
diffracted plane waves can take inside the pupil at that depth. Each
pattern is placed at the nearest fine sample (an error of at most h / 2). Normalisation: a pixel
of intensity 1 puts ``1 / cos(theta)`` through every plane before the pupil clips it, as a ray of
the geometric model does (its chord per dz).

The cost is one 2D FFT per direction, point of a pixel and plane: what this accuracy costs in
time is measured beside the ray model in ``docs/fig4_fig5.md``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import fft

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.optics.rays import RayBundle, cell_directions, slopes_of_cosines
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import current_threads

__all__ = ["wave_illumination", "WINDOW_ZEROS"]

#: how many zeros of the aperture's far field each window spans on either side of a beam, and the
# most samples a window may have per axis (a 2048 x 2048 complex field is 64 MiB)
WINDOW_ZEROS = 8
MAX_WINDOW = 2048


def _window_size(extent_um: float, step_um: float) -> int:
    return fft.next_fast_len(min(MAX_WINDOW, max(16, int(math.ceil(extent_um / step_um)))))


def _slope_range(k_along: float, k_across: float, half_width: float, k_max: float) -> float:
    """Width of the slopes ``k / sqrt(1 - k^2 - k_across^2)`` for k within ``half_width`` of
    ``k_along`` and inside the pupil."""
    edge = math.sqrt(max(k_max * k_max - k_across * k_across, 0.0))
    lo, hi = max(k_along - half_width, -edge), min(k_along + half_width, edge)
    c = 1.0 - k_across * k_across
    return (hi / math.sqrt(max(c - hi * hi, 1e-12))) - (lo / math.sqrt(max(c - lo * lo, 1e-12)))


def wave_illumination(grid: VolumeGrid, rays: RayBundle, mask, *, directions_per_pixel: int = 2,
                      progress: ProgressCallback = None) -> np.ndarray:
    """Light per voxel (Z, Y, X) float64 of an illumination mask by scalar wave optics.

    Parameters
    ----------
    grid : VolumeGrid
    rays : RayBundle
        The illumination side's rays; the mask has their shape (V, U, T, S).
    mask : array (V, U, T, S)
        Intensity of each pixel in [0, 1].
    directions_per_pixel : int
        Mutually incoherent points per axis across each pixel's cell of directions (1: its centre).

    Notes
    -----
    See the module docstring: angular-spectrum propagation of each pixel's tilted, aperture-limited
    plane wave through the objective's pupil, incoherent over pixels, integrated over voxels.
    """
    mask = np.asarray(mask, dtype=np.float64)
    if mask.shape != rays.shape:
        raise ValueError(f"mask has shape {mask.shape}; the illumination rays are {rays.shape}")
    q = int(directions_per_pixel)
    if q != directions_per_pixel or not 1 <= q <= 8:
        raise ValueError(f"directions_per_pixel must be an integer in [1, 8], got {directions_per_pixel!r}")
    side = rays.side
    na, n_medium = side.objective.numerical_aperture, side.objective.immersion_index
    wavelength = side.wavelength_um
    d = rays.lenslet_spacing_um
    n_z, n_y, n_x = grid.shape
    _, dy, dx = grid.spacing_um
    _, y0, x0 = grid.origin_um
    # fine sampling: an integer number of samples per voxel, each at most lambda / (2 NA)
    fy, fx = (max(1, int(math.ceil(step / (wavelength / (2 * na))))) for step in (dy, dx))
    hy, hx = dy / fy, dx / fx
    k_max = na / n_medium
    # each pixel's cell of directions, q x q sub-directions (the pupil clips them: weight 0 outside)
    cell_ky, cell_kx, cell_weight = cell_directions(rays.n_directions, na, n_medium, q)
    pupil = rays.pupil()
    lit_directions = [(v, u) for v, u in zip(*np.nonzero(pupil & mask.any(axis=(2, 3))))]
    out = np.zeros((n_z, n_y * fy, n_x * fx))  # the fine grid, summed into voxels at the end
    # fine-grid coordinates of the volume's first sample: the voxel's lower edge plus half a sample
    fine_y0, fine_x0 = y0 - dy / 2 + hy / 2, x0 - dx / 2 + hx / 2
    lens_y, lens_x = rays.lenslet_y_um(), rays.lenslet_x_um()
    spread_k = wavelength / (n_medium * d)  # first zero of the aperture's sinc, in direction cosine
    margin = 2.0 * wavelength / na  # for the fringes at the window's edges
    total = max(1, len(lit_directions) * q * q)
    done = 0
    for v, u in lit_directions:
        t_lit, s_lit = np.nonzero(mask[v, u])
        weights = mask[v, u, t_lit, s_lit]
        for ky, kx, share in zip(cell_ky[v, u], cell_kx[v, u], cell_weight[v, u]):
            report(progress, done, total, "wave optics")
            done += 1
            if share == 0:
                continue  # this part of the pixel lies outside the pupil
            slope_x, slope_y = (float(a) for a in slopes_of_cosines(kx, ky))
            cos_theta = math.sqrt(1.0 - kx * kx - ky * ky)
            # the slopes the aperture's diffraction can reach inside the pupil, out to its
            # WINDOW_ZEROS-th zero: the window is a period of the sampled spectrum, so the field's
            # tails beyond it fold back; at the n-th zero the sinc's amplitude is 1 / (pi n)
            reach_x = _slope_range(kx, ky, WINDOW_ZEROS * spread_k, k_max)
            reach_y = _slope_range(ky, kx, WINDOW_ZEROS * spread_k, k_max)
            for k, z in enumerate(grid.z_um):
                ny_w = _window_size(d + abs(z) * reach_y + 2 * margin, hy)
                nx_w = _window_size(d + abs(z) * reach_x + 2 * margin, hx)
                f_y = fft.fftfreq(ny_w, hy)[:, None]
                f_x = fft.fftfreq(nx_w, hx)[None, :]
                # the aperture's field at z = 0, centred on the window, carrying the tilt
                carrier_x, carrier_y = n_medium * kx / wavelength, n_medium * ky / wavelength
                spectrum = (d * np.sinc(d * (f_x - carrier_x))) * (d * np.sinc(d * (f_y - carrier_y)))
                f2 = f_x**2 + f_y**2
                passed = f2 <= (na / wavelength) ** 2
                kz = np.sqrt(np.maximum((n_medium / wavelength) ** 2 - f2, 0.0))
                # propagate by z and move the beam's centre (z * slope) to the window's centre
                centre_y, centre_x = z * slope_y, z * slope_x
                phase = 2 * np.pi * (z * kz + f_x * centre_x + f_y * centre_y)
                # the window's sample i sits at (i - n/2) h from its centre: shift by n/2 samples
                phase -= 2 * np.pi * (f_x * (nx_w // 2) * hx + f_y * (ny_w // 2) * hy)
                field = fft.ifft2(np.where(passed, spectrum * np.exp(1j * phase), 0.0), workers=current_threads())
                # samples are 1/(h_y h_x) times the field's spectrum density: intensity per area
                intensity = np.abs(field) ** 2 / (hx * hy) ** 2
                # a pixel of intensity 1 puts 1/cos(theta) through the plane (before the pupil)
                intensity *= (hx * hy) / (d * d * cos_theta) * share  # share: 1 / q^2 of the pixel
                # place the window at each lit lenslet, at the nearest fine sample
                j0 = np.rint((lens_y[t_lit] + centre_y - (ny_w // 2) * hy - fine_y0) / hy).astype(int)
                i0 = np.rint((lens_x[s_lit] + centre_x - (nx_w // 2) * hx - fine_x0) / hx).astype(int)
                plane = out[k]
                for jj, ii, w in zip(j0, i0, weights):
                    ya, yb = max(jj, 0), min(jj + ny_w, plane.shape[0])
                    xa, xb = max(ii, 0), min(ii + nx_w, plane.shape[1])
                    if ya < yb and xa < xb:
                        plane[ya:yb, xa:xb] += w * intensity[ya - jj:yb - jj, xa - ii:xb - ii]
    report(progress, total, total, "wave optics")
    # the light a voxel receives: the intensity integrated over it (fine samples summed)
    return out.reshape(n_z, n_y, fy, n_x, fx).sum(axis=(2, 4))
