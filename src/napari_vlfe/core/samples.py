"""Optical set-ups and synthetic samples of the paper, shared by the demo, tests and benchmarks."""

from __future__ import annotations

import numpy as np

from .forward import SyntheticSample, synthetic_microsphere_sample
from .optics import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice

__all__ = ["paper_60x_setup", "microsphere_sample"]


def paper_60x_setup(camera_px: tuple[int, int] = (2048, 2048)) -> OpticalSetup:
    """The paper's Fig. 2 prototype (Table 1, Method): 60x/1.2 NA water objective (n = 1.33).

    Imaging: 250 um lenslets, Retiga 4000R camera of 7.4 um pixels, 505 nm emission.
    Illumination: 300 um lenslets, 1024 x 768 DMD of 13.7 um pixels, 470 nm excitation.
    Lenslet focal lengths match the objective's image-side f-number M / (2 NA) = 25.
    """
    objective = Objective(60, 1.2, 1.33)
    imaging = OpticalSide(objective, MicrolensArray(250, 6250), PixelDevice(7.4, camera_px[1], camera_px[0], "camera"),
                          505, name="imaging")
    illumination = OpticalSide(objective, MicrolensArray(300, 7500), PixelDevice(13.7, 1024, 768, "dmd"), 470,
                               name="illumination")
    return OpticalSetup(imaging, illumination, description="Schedl & Bimber (2016) 60x/1.2 NA water prototype")


def microsphere_sample(
    n_lenslets: tuple[int, int] = (24, 24),
    n_spheres: int = 6,
    radius_range_um: tuple[float, float] = (5.0, 10.0),
    depths_um=None,
    seed: int = 0,
    setup: OpticalSetup | None = None,
) -> SyntheticSample:
    """10-20 um fluorescent microspheres (the paper's Fig. 2 sample) rendered through the 60x camera.

    Sphere centres are drawn uniformly inside the field of view and the central 70 % of the
    focusable range, non-overlapping; the volume grid is the lenslet grid at spacing S (or
    ``depths_um``).
    """
    setup = setup or paper_60x_setup()
    side = setup.imaging
    rng = np.random.default_rng(seed)
    d = side.lateral_sample_spacing_um
    half_fov = np.array(n_lenslets[::-1]) * d / 2  # (x, y)
    half_depth = 0.35 * side.focusable_range_um()
    centres, radii = [], []
    tries = 0
    while len(centres) < n_spheres and tries < 10_000:
        tries += 1
        r = rng.uniform(*radius_range_um)
        c = np.array([rng.uniform(-half_depth, half_depth),
                      rng.uniform(-half_fov[1] + r, half_fov[1] - r),
                      rng.uniform(-half_fov[0] + r, half_fov[0] - r)])
        if all(np.linalg.norm(c - o) > r + ro for o, ro in zip(centres, radii)):
            centres.append(c)
            radii.append(r)
    return synthetic_microsphere_sample(side, n_lenslets, centres_um=np.array(centres), radii_um=np.array(radii),
                                        depths_um=depths_um, seed=seed)
