import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.segmentation import classify_objects, segment_objects
from napari_vlfe.core.simulation.samples import sphere_labels


def test_segments_spheres_brightest_first():
    grid = VolumeGrid((20, 30, 30), (1, 1, 1), (0, 0, 0))
    volume = (sphere_labels(grid, [(5, 8, 8)], 3.0, [1]) * 1.0 + sphere_labels(grid, [(14, 20, 20)], 4.0, [1]) * 2.0)
    objects = segment_objects(volume.astype(np.float32))
    assert objects.max() == 2
    assert objects[14, 20, 20] == 1 and objects[5, 8, 8] == 2  # the brighter, larger sphere first


def test_classify_and_bad_ids():
    objects = np.array([[[0, 1, 2, 3]]])
    labels = classify_objects(objects, excite=[1, 3], spare=[2])
    assert labels.tolist() == [[[0, 1, 2, 1]]]
    with pytest.raises(ValueError, match="both"):
        classify_objects(objects, excite=[1], spare=[1])
    with pytest.raises(ValueError, match="not in the segmentation"):
        classify_objects(objects, excite=[7])


def test_flat_and_bad_volumes():
    assert segment_objects(np.ones((3, 4, 4))).max() == 0
    with pytest.raises(ValueError, match="3D"):
        segment_objects(np.ones((4, 4)))
    with pytest.raises(ValueError, match="NaN"):
        segment_objects(np.full((2, 2, 2), np.nan))
