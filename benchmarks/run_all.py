"""Run every benchmark and reproduction; each writes its tables and plots to docs/."""

from . import (
    beam_transport,
    calibration,
    closed_loop,
    deconvolution_accuracy,
    dmd_encoding,
    dmd_upload,
    dose_masks,
    fig3_fig7,
    fig4_fig5,
    imaging,
    imaging_modes,
    masks,
    refocus_speed,
    reliability,
    scaling,
    simulation,
    startup,
    table1_sampling,
    threads,
    ui_responsiveness,
)
from ._common import DOCS


def main() -> None:
    table1_sampling.main()
    startup.main()
    reliability.main()
    calibration.main()
    imaging.main()
    deconvolution_accuracy.main()
    imaging_modes.main()
    threads.main()
    refocus_speed.main()
    scaling.main()
    dmd_encoding.main()
    dmd_upload.main()
    simulation.main()
    fig4_fig5.main()
    fig3_fig7.main()
    print(masks.bench_masks(DOCS))
    print(dose_masks.bench_dose_masks(DOCS))
    print(beam_transport.bench_beam_transport(DOCS))  # after masks and dose_masks: it adds to their docs
    ui_responsiveness.main()
    closed_loop.main()


if __name__ == "__main__":
    main()
