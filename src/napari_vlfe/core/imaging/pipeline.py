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
from napari_vlfe.core.imaging.raw_io import (  # the frame finders live with the readers: info needs no pipeline
    _DARK_HINTS,
    _WHITE_HINTS,
    _find_frame,
    correct_raw,
    read_lfc,
    read_raw_image,
)
from napari_vlfe.core.imaging.refocus import focal_stack
from napari_vlfe.core.optics.sampling import OpticalSetup, OpticalSide
from napari_vlfe.core.optics.setup_io import load_setup
from napari_vlfe.core.progress import ProgressCallback, report
from napari_vlfe.core.threads import limits_threads

__all__ = ["DEFAULT_MODE", "DEFAULT_RAY_ITERATIONS", "DEFAULT_RL_ITERATIONS", "DEFAULT_WAVE_ITERATIONS", "MODES",
           "default_iterations", "ImagingResult", "RawLightField", "reconstruct", "open_raw_lightfield", "setup_beside"]

#: Chosen from docs/deconvolution_accuracy.md: on the synthetic microsphere sample the error against
# the truth stops falling between 30 and 100 iterations, while the time grows linearly.
DEFAULT_RL_ITERATIONS = 30
#: Chosen from docs/imaging_modes.md (no anti-aliasing, the default): on GUV, 20 iterations keep the
# planes beside the native plane within 15 % of napari-LF's peak profile (its own 15 iterations)
# with the membrane at 1.2 um; 30 sharpen the membrane past napari-LF's but dim those planes by a
# quarter, and the correlation with its volume falls (noise grows into specks).
DEFAULT_WAVE_ITERATIONS = 20
#: Chosen from docs/imaging_modes.md: on the sea urchin the depth separation (planes two or more
# apart, their mean correlation) falls from 0.90 at 10 iterations to 0.83 at 30, past the wave mode's.
DEFAULT_RAY_ITERATIONS = 30
# voxels per lenslet and axis of each mode by default (wave: Broxton et al. use 3 to 5; rays: the
# lenslet grid, on which its projectors are exact transposes)
DEFAULT_SUPERSAMPLE = {"rays": 1, "fast": 1, "wave": 3}
#: "rays" (the default): the light field deconvolved with the ray model; "fast": focal stack and 3D
#: Richardson-Lucy (the paper's Fig. 2; a quick preview, it separates depths poorly on thick
#: samples); "wave": the light field deconvolved with the wave-optics PSF (sharpest, slowest)
MODES = ("rays", "fast", "wave")
#: the mode a reconstruction runs in when not told: the one that separates depths on a thick sample
DEFAULT_MODE = "rays"


def default_iterations(mode: str) -> int:
    """Each mode's Richardson-Lucy iterations by default (docs/imaging_modes.md)."""
    return {"rays": DEFAULT_RAY_ITERATIONS, "fast": DEFAULT_RL_ITERATIONS, "wave": DEFAULT_WAVE_ITERATIONS}[mode]


@dataclass
class RawLightField:
    """A raw frame with its optics and, where found, its white and dark frames.

    ``depths_um``, ``supersample`` and ``iterations`` are the reconstruction napari-LF's metadata
    asks for (None without it); ``looked_for`` says, for a white or dark frame not found, what was searched."""

    raw: np.ndarray
    setup: OpticalSetup
    white: np.ndarray | None = None
    dark: np.ndarray | None = None
    source: Path | None = None
    white_path: Path | None = None
    dark_path: Path | None = None
    depths_um: np.ndarray | None = None
    supersample: int | None = None
    iterations: int | None = None  # napari-LF's deconvolve.max_iter
    looked_for: dict = field(default_factory=dict)
    n_frames: int = 1  # a multi-page TIFF of a time series: ``raw`` is its first frame


def _stack_length(path: Path) -> int:
    """Frames in a TIFF holding a (T, H, W) stack (1 for a single frame or another image type)."""
    if path.suffix.lower() not in (".tif", ".tiff") or not path.is_file():
        return 1
    from napari_vlfe.core.imaging.raw_io import tiff_frames

    try:
        # every layout: one series of N pages, N series of one page (written frame by frame), ImageJ
        return tiff_frames(path).count
    except ValueError:  # unreadable or inconsistent: read_raw_image names the problem
        return 1


def setup_beside(path: str | os.PathLike, shape: tuple[int, int], setup=None) -> tuple[OpticalSetup, Path | None]:
    """The optics of the frame at ``path`` (of ``shape`` pixels): from ``setup`` (``setup.json`` or
    napari-LF ``metadata.txt``), else the one beside the frame, else a ``.lfc`` file there. Returns
    (set-up, the metadata file or None for a ``.lfc``); raises ValueError naming what is missing or
    contradicts the frame."""
    path = Path(path)
    folder = path.parent
    loaded = None
    metadata = Path(setup) if setup is not None else None
    if metadata is None:
        for candidate in ("setup.json", "metadata.txt"):
            if (folder / candidate).is_file():
                metadata = folder / candidate
                break
    if metadata is not None:
        loaded = load_setup(metadata, device_shape_px=shape)
    else:
        lfcs = sorted(folder.glob("*.lfc"))
        if lfcs:
            loaded = read_lfc(lfcs[0], device_shape_px=shape).setup
    if loaded is None:
        raise ValueError(
            f"no optics metadata beside {path.name}: expected setup.json, metadata.txt or a .lfc file in {folder} "
            "(or pass one)"
        )
    if (loaded.imaging.device.height_px, loaded.imaging.device.width_px) != tuple(shape):
        raise ValueError(
            f"{path.name} is {shape[1]} x {shape[0]} px but the set-up's camera is "
            f"{loaded.imaging.device.width_px} x {loaded.imaging.device.height_px} px: contradictory metadata"
        )
    return loaded, metadata


def open_raw_lightfield(path: str | os.PathLike, *, white=None, dark=None, setup=None) -> RawLightField:
    """Open a raw light-field frame with the metadata and calibration frames beside it.

    Parameters
    ----------
    path : path-like
        The raw frame (TIFF or PNG).
    white, dark : path-like, optional
        The white (radiometry) and dark frames; by default found beside the raw frame: the names
        napari-LF's ``metadata.txt`` gives (whatever their extension), else an image whose name
        contains ``radiometry``, ``white`` or ``flat`` (white) or ``dark``.
    setup : path-like, optional
        ``setup.json`` or napari-LF ``metadata.txt``; by default the one beside the frame, then a
        ``.lfc`` file there.

    Raises
    ------
    ValueError
        When no metadata is found, or the frames disagree in shape.
    """
    from napari_vlfe.core.optics.setup_io import napari_lf_hints

    path = Path(path)
    n_frames = _stack_length(path)
    if n_frames > 1:
        # a time series in one file: its first frame stands for the set (optics, white, dark)
        from napari_vlfe.core.imaging.series import open_frames

        raw = np.asarray(open_frames(path)[0][0].compute())
    else:
        raw = read_raw_image(path)
    folder = path.parent
    loaded, metadata = setup_beside(path, raw.shape, setup)
    # napari-LF's metadata.txt also names the frames and the reconstruction, whichever file gave the optics
    napari_lf = metadata if metadata is not None and metadata.name != "setup.json" else folder / "metadata.txt"
    hints = napari_lf_hints(napari_lf) if napari_lf.is_file() else {}
    result = RawLightField(raw=raw, setup=loaded, source=path, depths_um=hints.get("depths_um"),
                           supersample=hints.get("supersample"), iterations=hints.get("iterations"),
                           n_frames=n_frames)
    for key, given, hint_names in (("white", white, _WHITE_HINTS), ("dark", dark, _DARK_HINTS)):
        if given is not None:
            frame_path, missing = Path(given), ""
            if not frame_path.is_file():
                raise FileNotFoundError(f"{key} frame not found: {frame_path}")
        else:
            frame_path, missing = _find_frame(folder, path, hints.get(key), hint_names, key)
        if frame_path is None:
            result.looked_for[key] = missing
            continue
        frame = read_raw_image(frame_path)
        if frame.shape != raw.shape:
            raise ValueError(f"{frame_path.name} has shape {frame.shape}; expected the raw frame's {raw.shape}")
        setattr(result, key, frame)
        setattr(result, f"{key}_path", frame_path)
    return result


@dataclass
class ImagingResult:
    """What :func:`reconstruct` made. ``focal_stack`` is None in wave mode (it deconvolves the light
    field itself), and ``psf`` is the focal-stack PSF (fast) or the :class:`~.wave_psf.LightFieldPSF` (wave)."""

    lenslet_grid: LensletGrid
    lightfield: LightField
    focal_stack: Volume | None
    psf: object
    zstack: Volume
    timings_s: dict = field(default_factory=dict)
    mode: str = "fast"
    n_iter: int = DEFAULT_RL_ITERATIONS
    supersample: int = 1
    observed: np.ndarray | None = None  # wave mode: the pixel positions under a lenslet that carry data


@limits_threads
def reconstruct(
    raw: np.ndarray,
    side: OpticalSide,
    *,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    lenslet_grid: LensletGrid | None = None,
    depths_um=None,
    supersample: int | None = None,
    n_iter: int | None = None,
    mode: str = DEFAULT_MODE,
    n_directions: int | None = None,
    allow_outside_range: bool = False,
    antialias: bool = False,
    psf=None,
    threads: int | None = None,
    progress: ProgressCallback = None,
) -> ImagingResult:
    """Calibrate (unless a grid is given), decode, and reconstruct one raw frame, in one of three modes.

    * ``"rays"`` (default): refocus a focal stack (kept, to look at), and deconvolve the light field
      itself with the ray model's projector (:mod:`.ray_deconvolution`): the views' parallax places
      each structure in its plane (sea urchin: planes two or more apart correlate 0.83, against 0.96
      for the fast mode; docs/imaging_modes.md);
    * ``"fast"`` (the paper's Fig. 2): refocus a focal stack, deconvolve it in 3D with the ray
      model's shift-invariant focal-stack PSF; a quick preview, which on a thick sample shows
      nearly the same picture on every plane;
    * ``"wave"`` (Broxton et al. 2013): compute the light-field PSF by scalar diffraction and
      deconvolve the light field itself (:mod:`.wave_deconvolution`); sharper, about as fast on
      small frames, and its memory grows with depths x supersample^2 x pixels.

    Parameters
    ----------
    raw : ndarray (H, W)
    side : OpticalSide
        The imaging side.
    white, dark : ndarray (H, W), optional
        White frame (needed unless ``lenslet_grid`` is given) and dark frame.
    lenslet_grid : LensletGrid, optional
        A saved calibration; skips the calibration step.
    depths_um : array_like, optional
        Planes (um); default spacing S over the focusable range F.
    supersample : int, optional
        Voxels per lenslet and axis; default 1 (rays, fast; rays takes no other) or 3 (wave).
    n_iter : int, optional
        Richardson-Lucy iterations; default :func:`default_iterations` of the mode.
    mode : {"rays", "fast", "wave"}
    allow_outside_range : bool
        Refocus beyond the focusable range F/2 without raising (fast mode).
    antialias : bool
        Wave mode: the depth-dependent anti-aliasing of
        :func:`~.wave_deconvolution.wave_richardson_lucy`, applied every iteration (off by default:
        it dims the planes next to the native plane far below napari-LF's; docs/imaging_modes.md).
    psf : LightFieldPSF, optional
        Wave mode: the PSF computed or loaded before (:func:`~.wave_psf.load_lightfield_psf`), for
        these optics, depths and supersampling; by default computed (or taken from this process's
        cache, :func:`~.wave_psf.wave_lightfield_psf`).
    threads : int, optional
        Threads for numba, BLAS, FFTs and dask's local scheduler (:func:`~napari_vlfe.core.threads.thread_limits`);
        default :func:`~napari_vlfe.core.threads.default_threads` (the free CPUs; 1 in a dask worker).

    References
    ----------
    .. [1] D. C. Schedl and O. Bimber, "Volumetric Light-Field Excitation", Sci. Rep. 6, 29193 (2016), Fig. 2.

    Examples
    --------
    The z-stack of a synthetic frame holds its sphere where it was put, on the axis at z = 0:

    >>> import numpy as np
    >>> from napari_vlfe.core import paper_60x_setup, synthetic_microsphere_sample
    >>> side = paper_60x_setup().imaging
    >>> sample = synthetic_microsphere_sample(side, (16, 16), seed=None)  # a sphere on the axis, z = 0
    >>> result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=np.linspace(-10, 10, 5),
    ...                      n_iter=10)
    >>> z = result.zstack.data
    >>> int(np.unravel_index(z.argmax(), z.shape)[0])  # the middle of the 5 planes: z = 0
    2
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if supersample is None:
        supersample = DEFAULT_SUPERSAMPLE[mode]
    if mode == "rays" and supersample != 1:
        raise ValueError(f"the rays mode deconvolves on the lenslet grid: supersample must be 1, got {supersample!r} "
                         "(finer voxels: mode='wave')")
    if n_iter is None:
        n_iter = default_iterations(mode)
    if psf is not None and mode != "wave":
        raise ValueError(f"psf is the wave mode's light-field PSF: the {mode} mode needs none (mode='wave' to use it)")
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
    if mode == "wave":
        return _reconstruct_wave(lightfield, lenslet_grid, side, white, dark, depths_um, supersample, n_iter,
                                 timings, progress, antialias, psf)
    start = time.perf_counter()
    report(progress, 2, steps, "imaging: refocusing the focal stack")
    stack = focal_stack(lightfield, depths_um, supersample=supersample, allow_outside_range=allow_outside_range)
    timings["refocus"] = time.perf_counter() - start
    if mode == "rays":
        from napari_vlfe.core.imaging.ray_deconvolution import ray_richardson_lucy

        start = time.perf_counter()
        report(progress, 3, steps, "imaging: deconvolving the light field (Richardson-Lucy, ray model)")
        zstack = ray_richardson_lucy(lightfield, stack.grid.z_um, n_iter, allow_outside_range=True)
        timings["deconvolve"] = time.perf_counter() - start
        report(progress, steps, steps, "imaging: done")
        return ImagingResult(lenslet_grid, lightfield, stack, None, zstack, timings, "rays", int(n_iter), 1)
    start = time.perf_counter()
    report(progress, 3, steps, "imaging: deconvolving (Richardson-Lucy)")
    psf = focal_stack_psf(lightfield, stack.grid, supersample=supersample)
    zstack = richardson_lucy(stack, psf, n_iter)
    timings["deconvolve"] = time.perf_counter() - start
    report(progress, steps, steps, "imaging: done")
    return ImagingResult(lenslet_grid, lightfield, stack, psf, zstack, timings, "fast", int(n_iter), int(supersample))


def _reconstruct_wave(lightfield, lenslet_grid, side, white, dark, depths_um, supersample, n_iter, timings, progress,
                      antialias=False, psf=None):
    from napari_vlfe.core.imaging.wave_deconvolution import (
        WaveLightFieldModel,
        wave_deconvolve,
        wave_model,
        wave_tile_lenslets,
    )

    steps = 4
    depths = side.default_depths_um() if depths_um is None else np.asarray(depths_um, dtype=np.float64)
    start = time.perf_counter()
    report(progress, 2, steps, "imaging: wave-optics light-field PSF")
    psf, _, observed = wave_model(side, lenslet_grid, depths, supersample, lightfield.data.shape[0], white=white,
                                  dark=dark, psf=psf, build=False)
    tile = wave_tile_lenslets(psf, lightfield.data.shape[2:], int(np.count_nonzero(observed)))
    model = WaveLightFieldModel(psf, lightfield.data.shape[2:], observed) if tile is None else None
    timings["psf"] = time.perf_counter() - start
    start = time.perf_counter()
    report(progress, 3, steps, "imaging: deconvolving the light field (Richardson-Lucy, wave PSF)"
           + ("" if tile is None else f", in tiles of {tile} x {tile} lenslets"))
    zstack = wave_deconvolve(lightfield, psf, n_iter, observed=observed, antialias=antialias, model=model, tile=tile)
    timings["deconvolve"] = time.perf_counter() - start
    report(progress, steps, steps, "imaging: done")
    return ImagingResult(lenslet_grid, lightfield, None, psf, zstack, timings, "wave", int(n_iter), int(supersample),
                         observed)
