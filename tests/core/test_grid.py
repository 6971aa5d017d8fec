import math

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid, sphere_coverage


def test_covered_volume_approaches_the_sphere_volume():
    grid = VolumeGrid((30, 30, 30), (0.5, 0.5, 0.5), (-7.25, -7.25, -7.25))
    region, fraction = sphere_coverage(grid, (0.1, -0.3, 0.2), 4.0, supersample=5)
    covered = fraction.sum() * 0.5**3
    assert covered == pytest.approx(4 / 3 * math.pi * 4.0**3, rel=0.01)
    assert fraction.min() >= 0 and fraction.max() == 1.0


def test_voxel_centre_rule_and_clipping_at_the_border():
    grid = VolumeGrid((5, 5, 5), (1.0, 1.0, 1.0))
    region, fraction = sphere_coverage(grid, (0, 0, 0), 1.0)  # centred on the corner voxel
    labels = np.zeros(grid.shape)
    labels[region] = fraction
    # voxel centres within one unit of the corner: itself and its three face neighbours
    assert labels.sum() == 4 and labels[0, 0, 0] == labels[1, 0, 0] == labels[0, 1, 0] == labels[0, 0, 1] == 1


def test_a_sphere_smaller_than_a_voxel_marks_its_nearest_voxel_only_when_asked():
    grid = VolumeGrid((4, 4, 4), (2.0, 2.0, 2.0))
    _, plain = sphere_coverage(grid, (3.1, 2.9, 3.2), 1.0)
    region, marked = sphere_coverage(grid, (3.1, 2.9, 3.2), 1.0, mark_nearest=True)
    assert plain.sum() == 0 and marked.sum() == 1
    index = tuple(s.start + int(i) for s, i in zip(region, np.argwhere(marked)[0]))
    # the voxel centre nearest (3.1, 2.9, 3.2) um at 2 um spacing is (4, 2, 4) um: 1.5 um away, outside the
    # sphere, but within one radius along every axis
    assert index == (2, 1, 2)


def test_a_sphere_outside_the_grid_covers_nothing():
    grid = VolumeGrid((4, 4, 4), (1.0, 1.0, 1.0))
    _, fraction = sphere_coverage(grid, (100, 0, 0), 2.0, mark_nearest=True)
    assert fraction.sum() == 0


@pytest.mark.parametrize("kwargs, match", [({"centre_um": (0, 0)}, "centre_um"), ({"radius_um": 0}, "radius_um"),
                                           ({"radius_um": float("nan")}, "radius_um"), ({"supersample": 0}, "supersample")])
def test_bad_input(kwargs, match):
    grid = VolumeGrid((4, 4, 4), (1.0, 1.0, 1.0))
    args = {"centre_um": (1, 1, 1), "radius_um": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        sphere_coverage(grid, **args)
