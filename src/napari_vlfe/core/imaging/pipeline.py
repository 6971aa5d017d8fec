"""Steps 1-4 of the paper's Fig. 2 in one call: raw frame -> lenslet grid -> light field -> focal stack -> z-stack.

This is the function the demo, the CLI, the benchmarks and the napari widgets call; each step is
also public on its own (``calibration``, ``lightfield``, ``refocus``, ``deconvolution``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import Volume
from napari_vlfe.core.imaging.calibration import LensletGrid, calibrate_lenslet_grid
from napari_vlfe.core.imaging.deconvolution import focal_stack_psf, richardson_lucy
from napari_vlfe.core.imaging.lightfield import LightField, decode_lightfield
from napari_vlfe.core.imaging.raw_io import correct_raw, read_lfc, read_raw_image
from napari_vlfe.core.imaging.refocus import focal_stack
from napari_vlfe.core.optics.sampling import OpticalSetup, OpticalSide
from napari_vlfe.core.optics.setup_io import load_setup
from napari_vlfe.core.progress import ProgressCallback, report

__all__ = ["DEFAULT_RL_ITERATIONS", "ImagingResult", "RawLightField", "reconstruct", "open_raw_lightfield"]

# Chosen from docs/deconvolution_accuracy.md: on the synthetic microsphere sample the error against
# the truth stops falling between 30 and 100 iterations, while the time grows linearly.
DEFAULT_RL_ITERATIONS = 30


@dataclass
class RawLightField:
    """A raw frame with its optics and, where found, its white and dark frames."""

    raw: np.ndarray
    setup: OpticalSetup
    white: np.ndarray | None = None
    dark: np.ndarray | None = None
    source: Path | None = None


_WHITE_HINTS = ("radiometry", "white", "flat")
_DARK_HINTS = ("dark",)


def open_raw_lightfield(path: str | os.PathLike) -> RawLightField:
    """Open a raw light-field frame with the metadata beside it.

    Looks in the frame's folder for ``setup.json`` (napari-vlfe), then ``metadata.txt``
    (napari-LF), then a ``.lfc`` file (napari-LF, HDF5), and for white (``*Radiometry*``,
    ``*white*``, ``*flat*``) and dark (``*Dark*``) frames of the same type.

    Raises
    ------
    ValueError
        When no metadata is found, or the frames disagree in shape.
    """
    path = Path(path)
    raw = read_raw_image(path)
    folder = path.parent
    setup = None
    for candidate in ("setup.json", "metadata.txt"):
        if (folder / candidate).is_file():
            setup = load_setup(folder / candidate, device_shape_px=raw.shape)
            break
    if setup is None:
        lfcs = sorted(folder.glob("*.lfc"))
        if lfcs:
            setup = read_lfc(lfcs[0], device_shape_px=raw.shape).setup
    if setup is None:
        raise ValueError(
            f"no optics metadata beside {path.name}: expected setup.json, metadata.txt or a .lfc file in {folder}"
        )
    if (setup.imaging.device.height_px, setup.imaging.device.width_px) != raw.shape:
        raise ValueError(
            f"{path.name} is {raw.shape[1]} x {raw.shape[0]} px but the set-up's camera is "
            f"{setup.imaging.device.width_px} x {setup.imaging.device.height_px} px: contradictory metadata"
        )

    def find(hints):
        for other in sorted(folder.iterdir()):
            if other == path or other.suffix.lower() != path.suffix.lower():
                continue
            if any(h in other.name.lower() for h in hints):
                frame = read_raw_image(other)
                if frame.shape != raw.shape:
                    raise ValueError(f"{other.name} has shape {frame.shape}; expected the raw frame's {raw.shape}")
                return frame
        return None

    return RawLightField(raw=raw, setup=setup, white=find(_WHITE_HINTS), dark=find(_DARK_HINTS), source=path)


@dataclass
class ImagingResult:
    lenslet_grid: LensletGrid
    lightfield: LightField
    focal_stack: Volume
    psf: np.ndarray
    zstack: Volume
    timings_s: dict = field(default_factory=dict)


def reconstruct(
    raw: np.ndarray,
    side: OpticalSide,
    *,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    lenslet_grid: LensletGrid | None = None,
    depths_um=None,
    supersample: int = 1,
    n_iter: int = DEFAULT_RL_ITERATIONS,
    n_directions: int | None = None,
    progress: ProgressCallback = None,
) -> ImagingResult:
    """Calibrate (unless a grid is given), decode, refocus and deconvolve one raw frame.

    Parameters
    ----------
    raw : ndarray (H, W)
    side : OpticalSide
        The imaging side.
    white, dark : ndarray (H, W), optional
        White frame (needed unless ``lenslet_grid`` is given) and dark frame.
    lenslet_grid : LensletGrid, optional
        A saved calibration; skips the calibration step.
    depths_um, supersample
        As in :func:`~.refocus.focal_stack` (default spacing S over the focusable range F).
    n_iter : int
        Richardson-Lucy iterations (``DEFAULT_RL_ITERATIONS``).
    """
    timings = {}
    steps = 4
    start = time.perf_counter()
    report(progress, 0, steps, "imaging: calibrating the lenslet grid")
    if lenslet_grid is None:
        if white is None:
            raise ValueError("a white (radiometry) frame or a saved lenslet_grid is needed to decode the light field")
        lenslet_grid = calibrate_lenslet_grid(white, side.lenslet_pitch_px, dark=dark)
    timings["calibrate"] = time.perf_counter() - start
    start = time.perf_counter()
    report(progress, 1, steps, "imaging: decoding the 4D light field")
    corrected = correct_raw(raw, dark, white)
    lightfield = decode_lightfield(corrected, lenslet_grid, side, n_directions)
    timings["decode"] = time.perf_counter() - start
    start = time.perf_counter()
    report(progress, 2, steps, "imaging: refocusing the focal stack")
    stack = focal_stack(lightfield, depths_um, supersample=supersample)
    timings["refocus"] = time.perf_counter() - start
    start = time.perf_counter()
    report(progress, 3, steps, "imaging: deconvolving (Richardson-Lucy)")
    psf = focal_stack_psf(lightfield, stack.grid, supersample=supersample)
    zstack = richardson_lucy(stack, psf, n_iter)
    timings["deconvolve"] = time.perf_counter() - start
    report(progress, steps, steps, "imaging: done")
    return ImagingResult(lenslet_grid, lightfield, stack, psf, zstack, timings)
