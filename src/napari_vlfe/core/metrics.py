"""Accuracy measures shared by tests, benchmarks and the demo."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["scaled_relative_error", "fwhm", "contrast_ratio", "format_contrast", "ring_centre_radius", "membrane_fwhm",
           "thinnest_membrane_fwhm", "axial_spot_length", "lattice_artefact", "projection_correlation"]


def contrast_ratio(mean_e: float, mean_n: float) -> float:
    """The paper's contrast (Fig. 6): mean light on E over mean light on N, with one rule for the
    unlit cases, used by mask metrics, the simulator, the CLI and the widgets.

    * E receives no light: 0, whatever N receives (nothing to excite is the worst outcome);
    * E lit, N receives none (or there is no N): ``inf`` ("N dark"), never a division by zero;
    * otherwise ``mean_e / mean_n``.

    Negative or non-finite means are refused: they are not amounts of light.
    """
    mean_e, mean_n = float(mean_e), float(mean_n)
    if not (math.isfinite(mean_e) and math.isfinite(mean_n)) or mean_e < 0 or mean_n < 0:
        raise ValueError(f"mean light on E and N must be finite and >= 0, got {mean_e!r} and {mean_n!r}")
    if mean_e == 0.0:
        return 0.0
    if mean_n == 0.0:
        return math.inf
    return mean_e / mean_n


def format_contrast(contrast: float) -> str:
    """``contrast_ratio`` for people: "inf (N dark)", "0 (E dark)" or three decimals."""
    if math.isinf(contrast):
        return "inf (N dark)"
    if contrast == 0.0:
        return "0 (E dark)"
    return f"{contrast:.3f}"


def scaled_relative_error(estimate, truth) -> float:
    """``min_a ||a x - t|| / ||t||``: relative L2 error after the best intensity scale a >= 0.

    Reconstructions are in detector units, truths in emission units; the scale removes that
    difference and nothing else.
    """
    x = np.asarray(estimate, dtype=np.float64).ravel()
    t = np.asarray(truth, dtype=np.float64).ravel()
    if x.shape != t.shape:
        raise ValueError(f"estimate and truth differ in size: {x.size} vs {t.size}")
    norm_t = np.linalg.norm(t)
    if norm_t == 0:
        raise ValueError("truth is all zero; the relative error is undefined")
    xx = float(x @ x)
    a = max(float(x @ t) / xx, 0.0) if xx > 0 else 0.0
    return float(np.linalg.norm(a * x - t) / norm_t)


def fwhm(profile, spacing: float = 1.0) -> float:
    """Full width at half maximum of a 1D profile, linearly interpolated between samples."""
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 1 or p.size < 2:
        raise ValueError("profile must be 1D with at least two samples")
    peak = int(np.argmax(p))
    half = p[peak] / 2.0
    if p[peak] <= 0:
        return 0.0
    left = peak
    while left > 0 and p[left - 1] >= half:
        left -= 1
    right = peak
    while right < p.size - 1 and p[right + 1] >= half:
        right += 1
    x_left = float(left)
    if left > 0:
        x_left = left - (p[left] - half) / (p[left] - p[left - 1])
    else:
        x_left = left - 0.5
    x_right = float(right)
    if right < p.size - 1:
        x_right = right + (p[right] - half) / (p[right] - p[right + 1])
    else:
        x_right = right + 0.5
    return float((x_right - x_left) * spacing)


def ring_centre_radius(projection, spacing_um: float) -> tuple[tuple[float, float], float]:
    """Centre (y, x in pixels) and radius (um) of the brightest ring in a 2D image: the intensity-
    weighted centre of the light above the median, and the peak of the angular mean around it."""
    projection = np.asarray(projection, dtype=np.float64)
    if projection.ndim != 2:
        raise ValueError(f"projection must be 2D, got shape {projection.shape}")
    weights = np.clip(projection - np.median(projection), 0, None)
    if weights.sum() == 0:
        raise ValueError("projection is flat: no ring to measure")
    yy, xx = np.indices(projection.shape)
    centre = (float((weights * yy).sum() / weights.sum()), float((weights * xx).sum() / weights.sum()))
    r = np.hypot(yy - centre[0], xx - centre[1]) * spacing_um
    bins = np.arange(0, r.max(), spacing_um)
    index = np.digitize(r.ravel(), bins)
    counts = np.maximum(np.bincount(index, None, len(bins) + 1), 1)
    profile = np.bincount(index, projection.ravel(), len(bins) + 1) / counts
    k = int(np.argmax(profile[1:len(bins)])) + 1
    return centre, float(bins[k - 1] + spacing_um / 2)


def membrane_fwhm(plane, spacing_um: float, centre, radius_um: float, *, n_angles: int = 72,
                  half_window_um: float | None = None) -> float:
    """Median FWHM (um) of a ring-shaped membrane across its radius, over ``n_angles`` radial lines.

    Each line is sampled (cubic interpolation, a quarter voxel apart) from ``radius - w`` to
    ``radius + w`` (w = ``half_window_um``, default a third of the radius); its FWHM is taken above
    the line's own minimum (the local background), around its peak. Lines whose peak sits on the
    window's edge or rises less than 5 % of the plane's range (no membrane there) are left out;
    NaN when none is left.
    """
    from scipy import ndimage

    plane = np.asarray(plane, dtype=np.float64)
    if plane.ndim != 2:
        raise ValueError(f"plane must be 2D, got shape {plane.shape}")
    w = radius_um / 3.0 if half_window_um is None else float(half_window_um)
    step = spacing_um / 4.0
    r = np.arange(radius_um - w, radius_um + w + step / 2, step)
    widths = []
    # a line whose peak rises less than 5 % of the plane's range above its minimum crosses no membrane
    least = 0.05 * float(plane.max() - plane.min())
    if least <= 1e-12 * max(float(np.abs(plane).max()), 1e-300):
        return float("nan")
    for angle in np.linspace(0, 2 * np.pi, int(n_angles), endpoint=False):
        y = centre[0] + r / spacing_um * np.sin(angle)
        x = centre[1] + r / spacing_um * np.cos(angle)
        line = ndimage.map_coordinates(plane, [y, x], order=3, mode="nearest")
        line = line - line.min()
        peak = int(np.argmax(line))
        if peak in (0, line.size - 1) or line[peak] <= least:
            continue
        widths.append(fwhm(line, step))
    return float(np.median(widths)) if widths else float("nan")


def thinnest_membrane_fwhm(volume, spacing_um) -> float:
    """The membrane FWHM (um) of a ring-shaped object in its thinnest plane of a volume (Z, Y, X):
    the ring found on the xy maximum projection (:func:`ring_centre_radius`), then
    :func:`membrane_fwhm` in every plane, the smallest (NaN where no plane shows the membrane)."""
    volume = np.asarray(volume, dtype=np.float64)
    if volume.ndim != 3:
        raise ValueError(f"volume must be (Z, Y, X), got shape {volume.shape}")
    dx = float(spacing_um[1])
    centre, radius = ring_centre_radius(volume.max(axis=0), dx)
    widths = [membrane_fwhm(plane, dx, centre, radius) for plane in volume]
    return float(np.nanmin(widths)) if np.any(np.isfinite(widths)) else float("nan")


def axial_spot_length(volume, spacing_um, *, n_spots: int = 5, separation_um: float = 2.0,
                      smooth_voxels: float = 1.0) -> float:
    """Median FWHM along z (um) through the ``n_spots`` brightest spots of a volume (Z, Y, X).

    Spots are the local maxima of the xy maximum projection at least ``separation_um`` apart, after
    a lateral Gaussian of ``smooth_voxels`` (so one noisy voxel is not a spot); each one's axial
    profile, above its minimum, is interpolated linearly. The median over several spots keeps one
    odd spot from deciding the figure.
    """
    from scipy import ndimage

    volume = np.asarray(volume, dtype=np.float64)
    if volume.ndim != 3 or volume.shape[0] < 3:
        raise ValueError(f"volume must be (Z, Y, X) with Z >= 3, got shape {volume.shape}")
    if int(n_spots) < 1:
        raise ValueError(f"n_spots must be >= 1, got {n_spots!r}")
    smoothed = ndimage.gaussian_filter(volume, (0, smooth_voxels, smooth_voxels))
    projection = smoothed.max(axis=0)
    size = max(3, int(round(2 * separation_um / float(spacing_um[1]))) | 1)
    peaks = (projection == ndimage.maximum_filter(projection, size=size)) & (projection > 0)
    ys, xs = np.nonzero(peaks)
    if ys.size == 0:
        return float("nan")
    order = np.argsort(projection[ys, xs])[::-1][:int(n_spots)]
    lengths = []
    for y, x in zip(ys[order], xs[order]):
        profile = smoothed[:, y, x]
        lengths.append(fwhm(profile - profile.min(), float(spacing_um[0])))
    return float(np.median(lengths))


def lattice_artefact(plane, voxels_per_lenslet: int) -> float:
    """Share of a plane's varying power at the lenslet lattice's frequencies: the grid artefact.

    Light-field reconstructions near the native plane show the lenslet lattice as a periodic
    pattern (Broxton et al. 2013, Sec. 5); its strength is the power at the lattice frequency
    ``1 / (s voxels)`` and its harmonics, in x, in y and in both (each within one frequency bin),
    over the power of the plane minus its mean. 0: no lattice pattern; 1: nothing but.
    The plane's sides should be whole numbers of lenslets.
    """
    plane = np.asarray(plane, dtype=np.float64)
    if plane.ndim != 2:
        raise ValueError(f"plane must be 2D, got shape {plane.shape}")
    s = int(voxels_per_lenslet)
    if s < 2:
        raise ValueError(f"voxels_per_lenslet must be >= 2 (a lattice finer than the voxels), got {voxels_per_lenslet!r}")
    power = np.abs(np.fft.fft2(plane - plane.mean())) ** 2
    total = power.sum()
    if total == 0:
        return 0.0
    n_y, n_x = plane.shape
    harmonics_y = [round(a * n_y / s) for a in range(s)]
    harmonics_x = [round(b * n_x / s) for b in range(s)]
    hit = np.zeros_like(power, dtype=bool)
    for fy in harmonics_y:
        for fx in harmonics_x:
            if fy == 0 and fx == 0:
                continue
            rows = [(fy + d) % n_y for d in (-1, 0, 1)] if fy else [0]
            cols = [(fx + d) % n_x for d in (-1, 0, 1)] if fx else [0]
            hit[np.ix_(rows, cols)] = True
    return float(power[hit].sum() / total)


def projection_correlation(volume, spacing_um: float, reference, reference_spacing_um: float) -> float:
    """Pearson r of two volumes' xy maximum projections, after resampling the first to the
    reference's lateral voxels and registering it by phase correlation (whole voxels), over the overlap."""
    from scipy import ndimage

    ours = ndimage.zoom(np.asarray(volume, dtype=np.float64).max(axis=0), spacing_um / reference_spacing_um, order=1)
    ref = np.asarray(reference, dtype=np.float64).max(axis=0)
    h, w = max(ours.shape[0], ref.shape[0]), max(ours.shape[1], ref.shape[1])
    a, b = np.zeros((h, w)), np.zeros((h, w))
    a[:ours.shape[0], :ours.shape[1]] = ours - ours.mean()
    b[:ref.shape[0], :ref.shape[1]] = ref - ref.mean()
    cross = np.fft.ifft2(np.fft.fft2(b) * np.conj(np.fft.fft2(a))).real
    dy, dx = np.unravel_index(int(np.argmax(cross)), cross.shape)
    dy, dx = (dy + h // 2) % h - h // 2, (dx + w // 2) % w - w // 2
    shifted = ndimage.shift(ours, (dy, dx), order=0, cval=np.nan)
    y1, x1 = min(shifted.shape[0], ref.shape[0]), min(shifted.shape[1], ref.shape[1])
    sa, sb = shifted[:y1, :x1], ref[:y1, :x1]
    ok = np.isfinite(sa)
    if ok.sum() < 2:
        raise ValueError("the registered projections do not overlap")
    return float(np.corrcoef(sa[ok], sb[ok])[0, 1])
