import numpy as np
import pytest


@pytest.fixture(scope="module")
def small_illumination():
    """A small illumination side (40x/0.95, 125 um lenslets, 300 x 250 DMD) and a volume grid of
    voxels a little finer than its lenslets: (side, rays, grid)."""
    from napari_vlfe.core.grid import VolumeGrid
    from napari_vlfe.core.optics.rays import RayBundle
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 300, 250, "dmd"), 470,
                       name="illumination")
    d = side.lateral_sample_spacing_um
    return side, RayBundle.from_side(side), VolumeGrid.centred(np.linspace(-10, 10, 15), 24, 26, d * 0.8, d * 0.8)
