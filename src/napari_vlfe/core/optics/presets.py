"""Optical set-ups of the paper, shared by the demo, samples, tests and benchmarks."""

from __future__ import annotations

from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice

__all__ = ["paper_60x_setup"]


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
