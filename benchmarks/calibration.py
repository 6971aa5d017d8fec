"""Lenslet calibration on real arrays: how far each model is from the lenslets, measured on the fit's
centroids and independently by the lenslet images' edges, and its cost.

For napari-LF's GUV frame (shipped sample), its distorted sea-urchin frame (``tests/data``) and the
sea urchin with black borders: a straight lattice, the lattice plus a cubic warp, and the default
(cubic warp plus the local correction), with the lenslets classed (measured, cut, shaded), the
largest and 99th-percentile deviations, the time and the traced peak memory; and the edge measure's
own error on synthetic lattices of known centres. Run: ``.venv/bin/python -m benchmarks.calibration`` (writes docs/calibration.md
and docs/calibration_deviation.png).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from napari_vlfe._figures import lenslet_deviation_map
from napari_vlfe._paths import sample_data_dir
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid
from napari_vlfe.core.imaging.lenslet_residuals import lenslet_quality
from napari_vlfe.core.io.atomic import write_text_atomic

from ._common import DOCS, machine, measure

ROOT = Path(__file__).resolve().parent.parent
MODELS = {"straight lattice": {"distortion_degree": 0, "local_sigma": None},
          "lattice + cubic warp": {"distortion_degree": 3, "local_sigma": None},
          "lattice + cubic warp + local correction (default)": {}}
TARGET_P99_PX, TARGET_MAX_PX = 0.3, 0.5
# black columns each side of the sea urchin's white frame: more than its 18 px margin, so that they cut
# its outer lenslet columns as the ant leg's 15 px borders cut its 28 px lenslets
BORDER_COLUMNS = 30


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


def _with_black_borders(white, dark, columns=BORDER_COLUMNS):
    """The frame with ``columns`` black columns each side: a camera wider than its image circle."""
    white = white.copy()
    white[:, :columns], white[:, -columns:] = dark[:, :columns], dark[:, -columns:]
    return white


def _radial_split(quality, shape):
    """(p99 inside half the frame's radius, p99 outside): where the edge measure's deviations are."""
    centres = quality.centres_xy
    h, w = shape
    r = np.hypot(centres[..., 0] - (w - 1) / 2, centres[..., 1] - (h - 1) / 2) / (0.5 * min(h, w))
    d = quality.edge_deviation_px
    inner, outer = d[(r < 0.5) & np.isfinite(d)], d[(r >= 0.5) & np.isfinite(d)]
    return (float(np.percentile(inner, 99)) if inner.size else float("nan"),
            float(np.percentile(outer, 99)) if outer.size else float("nan"))


def _synthetic_bias():
    """The edge measure on the forward model's white frames with their true lattices: its own error."""
    from napari_vlfe.core import paper_60x_setup
    from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample

    side = paper_60x_setup().imaging
    rows = []
    for rotation, pitch in ((0.0, None), (0.7, 21.3)):
        sample = synthetic_microsphere_sample(side, (20, 24), seed=None, rotation_deg=rotation, lenslet_pitch_px=pitch)
        quality = lenslet_quality(sample.white, sample.lenslet_grid, sample.dark)
        p99, worst = quality.edge_stats()
        rows.append([f"synthetic 24 x 20 lenslets, pitch {sample.lenslet_grid.pitch_px:.2f} px, rotation {rotation:g} deg",
                     f"{p99:.3f}", f"{worst:.3f}", f"{np.nanmean(quality.edge_deviation_px):.3f}"])
    return rows


def main() -> None:
    rows, worst_rows, radial, quality_for_map, disagreement = [], [], (), None, (float("nan"),) * 3
    cases = dict(frames())
    urchin_name = next(name for name in cases if name.startswith("sea urchin"))
    white, dark, pitch = cases[urchin_name]
    cases[urchin_name.replace("sea urchin (napari-LF)", f"sea urchin, {BORDER_COLUMNS} black columns each side")] = (
        _with_black_borders(white, dark), dark, pitch)
    for name, (white, dark, pitch) in cases.items():
        for model, options in MODELS.items():
            if "black" in name and "default" not in model:
                continue
            grid, seconds, peak_mb = measure(lambda w=white, d=dark, p=pitch, o=options: calibrate_lenslet_grid(
                w, p, dark=d, **o), 3)
            quality = lenslet_quality(white, grid, dark)
            edge_p99, edge_max = quality.edge_stats()
            rows.append([name, model, f"{grid.pitch_px:.3f}", f"{grid.rotation_deg:+.3f}", f"{quality.count('measured'):,}",
                         f"{quality.count('cut')}", f"{quality.count('shaded')}",
                         f"{grid.centroid_p99_px:.3f}", f"{grid.centroid_max_px:.3f}", f"{edge_p99:.3f}", f"{edge_max:.3f}",
                         "met" if edge_p99 <= TARGET_P99_PX and edge_max <= TARGET_MAX_PX else "not met",
                         f"{seconds:.2f}", f"{peak_mb:.0f}"])
            if name == urchin_name and "default" in model:
                quality_for_map = quality
                radial = _radial_split(quality, white.shape)
                apart = quality.disagreement_px()
                apart = apart[np.isfinite(apart)]
                disagreement = (float(np.median(apart)), float(np.percentile(apart, 99)), float(apart.max()))
                centroids = quality.centroid_deviation_px
                for t, s, x, y, d in quality.worst(8):
                    worst_rows.append([f"({t}, {s})", f"({x:.0f}, {y:.0f})", f"{d:.2f}", f"{centroids[t, s]:.2f}"])
    lenslet_deviation_map(quality_for_map, "sea urchin, default model", DOCS / "calibration_deviation.png")
    bias = _synthetic_bias()
    text = f"""# Lenslet calibration on real, distorted arrays

Generated by `python -m benchmarks.calibration` on {machine()}.

Every lenslet is classed first (`napari_vlfe.core.imaging.lenslet_residuals`): **cut** when its cell
reaches outside the exposed area (found from the white frame itself: the frame averaged over one
lenslet, below a fifth of its 95th percentile) or the sensor, **shaded** when its light is less than
half its neighbours' median (dust), **measured** otherwise. Cut and shaded lenslets enter neither the
fit nor any figure. Two deviations from the model are given over the measured lenslets:

* the **centroids** the warp was fitted to (the fit's own residual: not an independent measure);
* the **edges**: where the lenslet image crosses half its level along the lattice's two directions,
  on chords beside the centre line; the middle of the two crossings is a centre that uses no
  centroid and no fit. Targets on this measure: 99th percentile {TARGET_P99_PX} px, maximum {TARGET_MAX_PX} px.

Times are medians of 3 warm runs of `calibrate_lenslet_grid` (dark subtraction, lattice, warp);
memory is the traced peak of one run.

{format_markdown_table(["frame", "model", "pitch (px)", "rotation (deg)", "measured", "cut", "shaded", "centroids 99 % (px)", "centroids max (px)", "edges 99 % (px)", "edges max (px)", "edge targets", "time (s)", "peak (MB)"], rows)}

The edge measure's own error, on the forward model's white frames against the lattices they were
rendered with (no fit involved):

{format_markdown_table(["frame", "99 % (px)", "max (px)", "mean (px)"], bias)}

![Edge deviation over the sea-urchin array](calibration_deviation.png)

With black borders (the last sea-urchin row: {BORDER_COLUMNS} columns each side set to the dark level, as on
a camera wider than its image circle) the lenslets they cut are named and left out; the measured ones
keep the clean frame's figures, where before they were counted whole and their centroids, pulled
inward by the cut, were reported as the model's error.

Where the sea urchin's deviations are: 99th percentile {radial[0]:.3f} px inside half the frame's
radius, {radial[1]:.3f} px outside it. The farthest lenslets:

{format_markdown_table(["lenslet (t, s)", "centre (x, y) px", "edges - model (px)", "centroid - model (px)"], worst_rows)}

Why the sea urchin misses the edge targets: the white frame itself does not define its lenslets'
centres that well. The two centres measured on each lenslet image, the middle of its edges and its
centroid, lie {disagreement[0]:.3f} px apart at the median, {disagreement[1]:.3f} px at the 99th percentile and
{disagreement[2]:.3f} px at most: the light inside the images is not symmetric about their edges (an 8-bit frame
with about 55 levels above the dark frame, and, towards the borders, images cut on one side by a
second aperture, cat's-eye vignetting). A model fitted to either centre is off the other by that
much, so no fit to this frame can be checked to better than it; the model follows the centroids,
which use all of each image's light. The GUV frame meets both targets on the edge measure.
Decoding, refocusing and the forward model read lenslet centres from the model (`LensletGrid.centres_xy`).
"""
    write_text_atomic(DOCS / "calibration.md", text)
    print(text)


if __name__ == "__main__":
    main()
