"""Lenslet calibration on real arrays: how far the lenslet centroids lie from each model, and its cost.

For napari-LF's GUV frame (shipped sample) and its distorted sea-urchin frame (``tests/data``):
a straight lattice, the lattice plus a cubic warp, and the default (cubic warp plus the local
correction), each with the largest and the 99th-percentile centroid deviation, the time and the
traced peak memory. Run: ``.venv/bin/python -m benchmarks.calibration`` (writes docs/calibration.md
and docs/calibration_deviation.png).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from napari_vlfe._figures import _pyplot, save_figure
from napari_vlfe._paths import sample_data_dir
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid, lenslet_centroids
from napari_vlfe.core.io.atomic import write_text_atomic

from ._common import DOCS, machine, measure

ROOT = Path(__file__).resolve().parent.parent
MODELS = {"straight lattice": {"distortion_degree": 0, "local_sigma": None},
          "lattice + cubic warp": {"distortion_degree": 3, "local_sigma": None},
          "lattice + cubic warp + local correction (default)": {}}
TARGET_P99_PX, TARGET_MAX_PX = 0.3, 0.5


def frames():
    guv = sample_data_dir() / "guv"
    urchin = ROOT / "tests" / "data" / "napari-lf-seaurchin"
    sets = {"GUV (napari-LF sample)": (guv / "Radiometry_GUVExperim1.tif", guv / "DarkFrame_GUVExperim1.tif", 15.38),
            "sea urchin (napari-LF)": (urchin / "radiometry_frame.tif", urchin / "dark_frame.tif", 17.2)}
    out = {}
    for name, (white_path, dark_path, pitch) in sets.items():
        white = tifffile.imread(white_path)
        out[f"{name}, {white.shape[1]} x {white.shape[0]}, nominal {pitch} px"] = (white, tifffile.imread(dark_path), pitch)
    return out


def deviation_map(white, dark, grid):
    image = np.clip(white.astype(np.float64) - dark, 0, None)
    centroids, mass, whole = lenslet_centroids(image, grid)
    good = whole & (mass > 0)
    lit = good & (mass > 0.5 * np.median(mass[good]))
    distance = np.hypot(*(centroids - grid.centres_xy()).transpose(2, 0, 1))
    return np.where(lit, distance, np.nan)


def _edge_centre_x(image, x, y, pitch):
    """x of a lenslet image's centre from its two half-maximum edges (median over 5 rows): an
    estimate independent of the centroid, blind to light inside the disk."""
    from scipy import ndimage

    xs = np.arange(x - 0.7 * pitch, x + 0.7 * pitch + 1e-9, 0.05)
    centres = []
    for dy in (-2, -1, 0, 1, 2):
        profile = ndimage.map_coordinates(image, [np.full_like(xs, y + dy), xs], order=1)
        half = 0.5 * (profile.max() + profile.min())
        lo = hi = xs.size // 2
        while lo > 0 and profile[lo - 1] >= half:
            lo -= 1
        while hi < xs.size - 1 and profile[hi + 1] >= half:
            hi += 1
        centres.append(0.5 * (xs[lo] + xs[hi]))
    return float(np.median(centres))


def worst_lenslets(white, dark, grid, pitch, count=8):
    """The lenslets farthest from the model: their centroid's and their edges' x offset, and the
    median offset of their neighbours (a deviation the neighbours share is the model's; one they do
    not share is the lenslet's own)."""
    image = np.clip(white.astype(np.float64) - dark, 0, None)
    centroids, mass, whole = lenslet_centroids(image, grid)
    good = whole & (mass > 0)
    lit = good & (mass > 0.5 * np.median(mass[good]))
    model = grid.centres_xy()
    offset = centroids - model
    distance = np.where(lit, np.hypot(*offset.transpose(2, 0, 1)), -1.0)
    rows = []
    for k in np.argsort(distance.ravel())[::-1][:count]:
        t, s = divmod(int(k), grid.n_s)
        x, y = model[t, s]
        around = offset[max(t - 1, 0):t + 2, max(s - 1, 0):s + 2, 0].ravel()
        around = np.delete(around, np.flatnonzero((np.arange(around.size) == around.size // 2)
                                                 & (around.size == 9)))
        rows.append([f"({t}, {s})", f"{distance[t, s]:.2f}", f"{offset[t, s, 0]:+.2f}",
                     f"{_edge_centre_x(image, x, y, pitch) - x:+.2f}", f"{np.nanmedian(around):+.2f}"])
    return rows


def main() -> None:
    rows, maps, worst = [], {}, []
    for name, (white, dark, pitch) in frames().items():
        for model, options in MODELS.items():
            grid, seconds, peak_mb = measure(lambda w=white, d=dark, p=pitch, o=options: calibrate_lenslet_grid(
                w, p, dark=d, **o), 3)
            rows.append([name, model, f"{grid.pitch_px:.3f}", f"{grid.rotation_deg:+.3f}", f"{grid.n_lenslets_fitted:,}",
                         f"{grid.centroid_p99_px:.3f}", f"{grid.centroid_max_px:.3f}", f"{grid.residual_px:.3f}",
                         "met" if grid.centroid_p99_px <= TARGET_P99_PX else "not met",
                         "met" if grid.centroid_max_px <= TARGET_MAX_PX else "not met",
                         f"{seconds:.2f}", f"{peak_mb:.0f}"])
            if name.startswith("sea urchin") and model != "lattice + cubic warp":
                maps[model] = deviation_map(white, dark, grid)
                if "default" in model:
                    worst = worst_lenslets(white, dark, grid, pitch)
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4))
    for ax, (model, values) in zip(axes, maps.items()):
        im = ax.imshow(values, cmap="magma", vmin=0, vmax=max(1.0, float(np.nanmax(values))), origin="upper")
        ax.set_title(f"sea urchin: {model}\nmax {np.nanmax(values):.2f} px, 99 % {np.nanpercentile(values, 99):.2f} px",
                     fontsize=8)
        ax.set_xlabel("lenslet column s")
        ax.set_ylabel("lenslet row t")
        fig.colorbar(im, ax=ax, label="centroid deviation (px)")
    fig.tight_layout()
    save_figure(fig, DOCS / "calibration_deviation.png")
    text = f"""# Lenslet calibration on real, distorted arrays

Generated by `python -m benchmarks.calibration` on {machine()}.

Each lenslet's centroid (its light above the gap level, in the cell the model gives it) against the
model's centre, over every whole lenslet with at least half the median light: the largest and the
99th-percentile distance (targets {TARGET_P99_PX} and {TARGET_MAX_PX} px), and the RMS. Times are medians of 3
warm runs of `calibrate_lenslet_grid` (dark subtraction, lattice, warp); memory is the traced peak of
one run.

{format_markdown_table(["frame", "model", "pitch (px)", "rotation (deg)", "lenslets", "99 % (px)", "max (px)", "RMS (px)", "99 % target", "max target", "time (s)", "peak (MB)"], rows)}

![Centroid deviation over the sea-urchin array](calibration_deviation.png)

A straight lattice through the sea-urchin array misses its corner lenslets by pixels; the cubic warp
(napari-LF's model) follows the bowl of the rows but leaves a smooth residual near the corners; the
local correction (the residual smoothed over about one lenslet, lenslets off their own neighbours
left out) follows it, to the array's edges. What remains are single lenslets off their neighbourhood:
the sea urchin's farthest, with the x offset of their centroid, of their half-maximum edges (a
second estimate, blind to light inside the disk) and the median of their neighbours' centroid offsets:

{format_markdown_table(["lenslet (t, s)", "deviation (px)", "centroid x - model", "edges x - model", "neighbours x - model"], worst)}

Where the two estimates agree in sign and size and the neighbours sit on the model, the lenslet's image
itself is displaced against the array: a smooth model cannot follow it, and fitting each lenslet on
its own centroid would make the deviation measured here an echo of the fit. The max target stays
unmet for these few lenslets; the 99th percentile holds.
Decoding, refocusing and the forward model read lenslet centres from the model (`LensletGrid.centres_xy`),
so they use the warped centres. A synthetic frame bent by a known cubic warp of up to 3.5 px is
recovered within 0.05 px at every lenslet (`tests/core/imaging/test_calibration.py`).
"""
    write_text_atomic(DOCS / "calibration.md", text)
    print(text)


if __name__ == "__main__":
    main()
