"""How well a lenslet grid fits its white frame, measured where it can be and named where it cannot.

The calibration's own figure (the centroids' distance from the model) is measured on the very
centroids the warp was fitted to, and it counts every lenslet whose model cell lies on the sensor:
also those an unexposed border cuts (their centroids move inward, away from a model that is right)
and those dust shades. Here each lenslet is classed first, then measured independently of the fit:

* **cut**: its cell reaches outside the *exposed area*, found from the white frame itself (the frame
  smoothed over one lenslet, below a fifth of its 95th percentile: black borders, a field stop);
* **shaded**: its light is less than half the median of its 3 x 3 neighbours' (dust, a scratch);
* **dark**: no light at all;
* **measured**: the rest. Their centres are found by their **edges**: along the lattice's two
  directions, through the model centre, where the lenslet image crosses half its level (the
  middle of the two crossings), averaged over chords beside the centre line each way. That uses no
  centroid and no fit, so its distance from the model is an independent measure of the model.

Notes
-----
The edge midpoint of a lenslet image is the centre of the pupil image the lenslet forms, which is
the lenslet's centre only where the pupil image is whole. In a vignetted corner the image is
cat's-eye shaped (cut by a second aperture on one side): centroid and edge midpoint both move
towards the uncut side, by different amounts, and the white frame holds no feature that marks the
lenslet's own centre there (docs/calibration.md states the effect measured on the sea urchin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from napari_vlfe.core.imaging.calibration import (
    LensletGrid,
    _neighbour_median,
    cells_in_exposed,
    exposed_area,
    lenslet_centroids,
)

__all__ = ["LENSLET_CLASSES", "LensletQuality", "lenslet_quality"]

#: per-lenslet classes of :class:`LensletQuality`
LENSLET_CLASSES = {0: "measured", 1: "cut", 2: "shaded", 3: "dark", 4: "off the sensor"}
#: a lenslet is shaded below this share of its neighbours' median light
SHADED_SHARE = 0.5


@dataclass
class LensletQuality:
    """Per-lenslet classes and deviations from the model (pixels), and their summary.

    Attributes
    ----------
    classes : int8 (T, S)
        :data:`LENSLET_CLASSES`.
    edge_deviation_px, centroid_deviation_px : float (T, S)
        Distance of the edge-midpoint centre and of the intensity centroid from the model's centre
        (NaN where not measured).
    centres_xy : float (T, S, 2)
        The model's centres.
    exposed : bool (H, W)
        The exposed area.
    edge_centres_xy, centroids_xy : float (T, S, 2)
        The two measured centres (NaN where not measured).
    """

    classes: np.ndarray
    edge_deviation_px: np.ndarray
    centroid_deviation_px: np.ndarray
    centres_xy: np.ndarray
    exposed: np.ndarray
    edge_centres_xy: np.ndarray
    centroids_xy: np.ndarray

    def disagreement_px(self) -> np.ndarray:
        """Per measured lenslet, the distance between its edge-midpoint centre and its centroid: how
        well the white frame itself defines the lenslet's centre (NaN where not measured)."""
        return np.hypot(*(self.edge_centres_xy - self.centroids_xy).transpose(2, 0, 1))

    def count(self, name: str) -> int:
        code = {v: k for k, v in LENSLET_CLASSES.items()}[name]
        return int((self.classes == code).sum())

    def edge_stats(self) -> tuple[float, float]:
        """(99th percentile, maximum) of the edge measure over the measured lenslets (NaN: none)."""
        values = self.edge_deviation_px[np.isfinite(self.edge_deviation_px)]
        if not values.size:
            return float("nan"), float("nan")
        return float(np.percentile(values, 99)), float(values.max())

    def worst(self, n: int = 5) -> list[tuple[int, int, float, float, float]]:
        """The ``n`` measured lenslets farthest from the model by their edges: (t, s, x px, y px, deviation px)."""
        deviation = np.where(np.isfinite(self.edge_deviation_px), self.edge_deviation_px, -1.0)
        order = np.argsort(deviation, axis=None)[::-1][:n]
        out = []
        for flat in order:
            t, s = np.unravel_index(flat, deviation.shape)
            if deviation[t, s] < 0:
                break
            x, y = self.centres_xy[t, s]
            out.append((int(t), int(s), float(x), float(y), float(deviation[t, s])))
        return out

    def summary(self) -> str:
        """One paragraph for a report: what was measured, the independent figure, where the worst are."""
        p99, worst = self.edge_stats()
        parts = [f"{self.count('measured'):,} lenslets measured"]
        for name, why in (("cut", "cut by the exposed area or the sensor's edge"), ("shaded", "shaded (dust)"),
                          ("dark", "dark")):
            if self.count(name):
                parts.append(f"{self.count(name):,} {why}, left out")
        text = "; ".join(parts) + "."
        if math.isfinite(p99):
            places = ", ".join(f"({x:.0f}, {y:.0f}) px {d:.2f}" for _, _, x, y, d in self.worst(3))
            text += (f" Lenslet centres by their edges (half-level crossings, independent of the fit): within "
                     f"{worst:.3f} px of the model (99 %: {p99:.3f} px); the farthest at {places}.")
        return text


#: the lines (offsets across, in pitches) whose half-level crossings locate a lenslet along one axis:
#: chords beside the centre line, where the gap to the next lenslet image is deep (through the centre
#: neighbouring images can touch, or be bridged by a rounded square's sides)
EDGE_LINES = (-0.3, -0.2, 0.2, 0.3)
#: a line counts when its gap falls below this share of the image's level on both sides
GAP_SHARE = 0.35


def _edge_midpoints(image, centres, along, across, pitch_px, step=0.25, lines=EDGE_LINES):
    """Per lenslet, the offset (px, along ``along``) of the middle of the two half-level crossings of
    the lenslet image's profile, on lines ``lines`` pitches across from its model centre: the mean
    over the lines where both crossings lie within the lenslet's cell and the gap beyond them is
    deep; NaN where fewer than two lines do (a cut or flat image)."""
    half_width = 0.75 * pitch_px
    u = np.arange(-half_width, half_width + 1e-9, step)
    n = len(centres)
    centre = u.size // 2
    rows = np.arange(n)
    offsets = np.zeros((n, len(lines)))
    valid = np.ones((n, len(lines)), bool)
    for k, line in enumerate(lines):
        points = (centres[:, None, :] + u[None, :, None] * along[None, None, :]
                  + line * pitch_px * across[None, None, :])
        profile = ndimage.map_coordinates(image, [points[..., 1].ravel(), points[..., 0].ravel()], order=1,
                                          mode="nearest").reshape(n, u.size)
        top = profile[:, np.abs(u) <= 0.25 * pitch_px].max(axis=1)
        half = 0.5 * top  # the frame is dark-subtracted: the gaps' level is 0
        ok = top > 0
        crossings = []
        for side in (-1, 1):
            index = np.arange(centre, -1, -1) if side < 0 else np.arange(centre, u.size)
            values = profile[:, index]
            below = values < half[:, None]
            found = below.any(axis=1)
            first = np.maximum(np.argmax(below, axis=1), 1)  # the first sample below half, going outwards
            p_out, p_in = values[rows, first], values[rows, first - 1]
            frac = np.clip((p_in - half) / np.maximum(p_in - p_out, 1e-12), 0.0, 1.0)
            position = u[index[first - 1]] + frac * (u[index[first]] - u[index[first - 1]])
            # the gap beyond the crossing: deep, before the next lenslet's image begins
            beyond = np.abs(u[index]) >= np.abs(position)[:, None]
            gap = np.where(beyond & (np.abs(u[index]) <= 0.6 * pitch_px), values, np.inf).min(axis=1)
            ok &= found & (np.abs(position) <= 0.6 * pitch_px) & (gap <= GAP_SHARE * top)
            crossings.append(position)
        offsets[:, k] = 0.5 * (crossings[0] + crossings[1])
        valid[:, k] = ok
    counted = valid.sum(axis=1)
    mean = np.where(valid, offsets, 0.0).sum(axis=1) / np.maximum(counted, 1)
    return np.where(counted >= 2, mean, np.nan)


def lenslet_quality(white: np.ndarray, grid: LensletGrid, dark: np.ndarray | None = None) -> LensletQuality:
    """Class every lenslet of ``grid`` on its white frame and measure its centre by its edges.

    Parameters
    ----------
    white : ndarray (H, W)
        The white frame the grid was fitted to (or another of the same set-up).
    grid : LensletGrid
    dark : ndarray (H, W), optional

    Returns
    -------
    LensletQuality

    Notes
    -----
    See the module docstring. On a synthetic lattice with known centres (the forward model's white
    frame) the edge measure's own error is below 0.05 px (tested), so deviations above that are the
    model's, or the white frame's (vignetting, dust).
    """
    image = np.asarray(white, dtype=np.float64)
    if dark is not None:
        image = image - np.asarray(dark, dtype=np.float64)
    if image.ndim != 2 or tuple(grid.image_shape) not in ((0, 0), image.shape):
        raise ValueError(f"white must be the 2D frame the grid was fitted on ({grid.image_shape}), got {image.shape}")
    exposed = exposed_area(image, grid.pitch_px)
    centroids, mass, whole = lenslet_centroids(image, grid)
    in_exposed = cells_in_exposed(exposed, grid)
    centres = grid.centres_xy()
    n_t, n_s = grid.n_t, grid.n_s
    classes = np.full((n_t, n_s), 4, np.int8)
    classes[whole] = 0
    classes[whole & ~in_exposed] = 1
    # the median light of the 3 x 3 neighbours in the exposed area (calibration's own neighbour
    # median; a lenslet without such neighbours keeps its own light, so it is not shaded)
    local = _neighbour_median(mass[..., None], whole & in_exposed)[..., 0]
    shaded = (classes == 0) & (mass < SHADED_SHARE * local)
    classes[shaded] = 2
    classes[(classes == 0) & ~(mass > 0)] = 3
    measured = classes == 0
    step_s, step_t = np.asarray(grid.step_s_xy, float), np.asarray(grid.step_t_xy, float)
    e_s, e_t = step_s / np.hypot(*step_s), step_t / np.hypot(*step_t)
    flat_centres = centres[measured]
    edge = np.full((n_t, n_s), np.nan)
    centroid = np.full((n_t, n_s), np.nan)
    edge_centres = np.full((n_t, n_s, 2), np.nan)
    measured_centroids = np.where(measured[..., None], centroids, np.nan)
    if flat_centres.size:
        along_s = _edge_midpoints(image, flat_centres, e_s, e_t, grid.pitch_px)
        along_t = _edge_midpoints(image, flat_centres, e_t, e_s, grid.pitch_px)
        estimate = flat_centres + along_s[:, None] * e_s + along_t[:, None] * e_t
        edge_centres[measured] = estimate
        edge[measured] = np.hypot(*(estimate - flat_centres).T)
        centroid[measured] = np.hypot(*(centroids[measured] - flat_centres).T)
    return LensletQuality(classes, edge, centroid, centres, exposed, edge_centres, measured_centroids)
