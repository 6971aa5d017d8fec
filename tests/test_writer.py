"""The npe2 DMD-frame writer: a dose mask's layer keeps its budgets on the mirrors, and a TIFF stack
carries the bit planes' exposures (read back with tifffile and json, not the project's readers)."""

import json

import numpy as np
import tifffile

from napari_vlfe._layers import mask_layer
from napari_vlfe._writer import write_dmd_frames
from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.dose import dose_mask, open_field_dose
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.labels import LABEL_N
from napari_vlfe.core.optics.mla2 import Mla2Geometry, frame_to_mask
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.samples import random_sphere_labels


def _time_average(frames, exposures, rays):
    geometry = Mla2Geometry.nominal(rays)
    index = geometry.pixel_rays()
    on = sum(e * frame_to_mask(f > 0, geometry, index)[0].astype(np.float64) for f, e in zip(frames, exposures))
    return on / (np.sum(exposures) if len(exposures) > 1 else exposures[0])


def test_a_dose_layer_written_as_tiff_keeps_its_budgets(tmp_path):
    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 300, 250, "dmd"), 470)
    rays = RayBundle.from_side(side)
    d = side.lateral_sample_spacing_um
    grid = VolumeGrid.centred(np.linspace(-10, 10, 15), 24, 26, d * 0.8, d * 0.8)
    labels = random_sphere_labels(grid, 0.04, seed=2)
    B = transport_matrix(labels, grid, rays, alpha=0.8)
    # "weakest" spends all the light the budgets allow: N voxels sit at their budgets
    plan = dose_mask(B, 0.1, 0.02, method="exact", objective="weakest")
    budget = 0.02 * open_field_dose(grid, rays)
    n_rows = B.row_class == LABEL_N
    over = {}
    for rounding in ("nearest", "down"):
        data, meta, _ = mask_layer(plan.mask, rays, "dose", rounding=rounding)
        paths = write_dmd_frames(str(tmp_path / f"dose_{rounding}.tif"), data, meta)
        assert len(paths) == 2 and paths[1].endswith("_sequence.json")
        frames = tifffile.imread(paths[0])
        index = json.loads(open(paths[1]).read())
        assert index["n_frames"] == frames.shape[0] == len(index["exposures_us"]) > 1  # bit planes
        shown = _time_average(frames, np.asarray(index["exposures_us"], float), rays)
        over[rounding] = float(((B.matrix @ shown.ravel())[n_rows] / budget).max())
    assert over["down"] <= 1 + 1e-6
    assert over["nearest"] > 1 + 1e-6  # what the writer did before: rounding to nearest broke a budget
