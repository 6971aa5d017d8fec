"""Command line: ``napari-vlfe`` (or ``python -m napari_vlfe``)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from pathlib import Path

from napari_vlfe import __version__


def _tqdm_progress():
    """A progress callback with one tqdm bar per step ("step: detail" messages), nested steps below."""
    from tqdm import tqdm

    bars: dict = {}

    def progress(done: int, total: int, message: str) -> None:
        step, _, detail = message.partition(": ")
        bar = bars.get(step)
        if bar is None:
            bar = bars[step] = tqdm(total=total, desc=step, file=sys.stderr, leave=False, position=len(bars))
        bar.total = total
        bar.n = done
        bar.set_postfix_str(detail, refresh=False)
        bar.refresh()
        if done >= total:
            bars.pop(step).close()

    return progress


_POOL_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _limit_pools_loaded_later(threads: int, given: bool) -> None:
    """BLAS and OpenMP libraries a command loads after its thread limit began (scipy's OpenBLAS on
    its first import) read their pool size from the environment when they load: set it for this
    process, the user's ``--threads`` over their environment, the default only where it is unset."""
    for name in _POOL_VARIABLES:
        if given:
            os.environ[name] = str(threads)
        else:
            os.environ.setdefault(name, str(threads))


def _cmd_warm_up(args) -> int:
    from napari_vlfe.warmup import warm_up

    start = time.perf_counter()
    seconds = warm_up(processes=args.processes)
    for name, value in seconds.items():
        print(f"{name}: {value:.1f} s")
    print(f"numba's kernels compiled or loaded in {time.perf_counter() - start:.1f} s; a first mask now loads them")
    return 0


def _cmd_info(args) -> int:
    from napari_vlfe._tables import sampling_table_text
    from napari_vlfe.core.imaging.raw_io import RAW_SUFFIXES
    from napari_vlfe.core.optics.setup_io import load_setup

    if Path(args.setup).is_dir():
        return _info_on_folder(Path(args.setup))
    source = _input_file(args.setup, "set-up or raw frame")
    if source.suffix.lower() in RAW_SUFFIXES:
        # a raw frame: its metadata beside it, with the sensor's real size
        from napari_vlfe.core.imaging.pipeline import open_raw_lightfield

        setup = open_raw_lightfield(source).setup
        print(f"raw frame {source.name}: {setup.imaging.device.width_px} x {setup.imaging.device.height_px} px")
    else:
        from napari_vlfe.core.imaging.raw_io import find_raw_beside, read_raw_image

        raw_path = find_raw_beside(source) if source.name != "setup.json" else None
        shape = read_raw_image(raw_path).shape if raw_path is not None else None
        setup = load_setup(source, device_shape_px=shape)
        if raw_path is not None:
            print(f"raw frame beside it: {raw_path.name} ({shape[1]} x {shape[0]} px)")
        elif source.name != "setup.json":
            print("no raw frame found beside it: the field of view below is one lenslet's (pass the raw frame)")
    if setup.description:
        print(setup.description)
        print()
    print(sampling_table_text(setup))
    return 0


def _info_on_folder(folder: Path) -> int:
    """``info FOLDER``: what ``reconstruct FOLDER`` would use, before it runs."""
    from napari_vlfe._tables import sampling_table_text
    from napari_vlfe.core.imaging.pipeline import (
        DEFAULT_MODE,
        DEFAULT_SUPERSAMPLE,
        MODES,
        default_iterations,
        open_raw_lightfield,
    )
    from napari_vlfe.core.imaging.raw_io import frames_in_folder

    frames = frames_in_folder(folder)
    if not frames:
        raise FileNotFoundError(f"no frames in {folder}: expected images other than the white and dark frames")
    sample = open_raw_lightfield(frames[0])
    side = sample.setup.imaging
    count = sample.n_frames if len(frames) == 1 else len(frames)
    print(f"{folder}: {count} light-field frame{'s' if count != 1 else ''} "
          f"({frames[0].name}{' ...' if len(frames) > 1 else ''}, {side.device.width_px} x {side.device.height_px} px)")
    for key in ("white", "dark"):
        path = getattr(sample, f"{key}_path")
        print(f"{key} frame: {path.name}" if path is not None else f"{key} frame: none ({sample.looked_for[key]})")
    depths = sample.depths_um if sample.depths_um is not None else side.default_depths_um()
    where = "metadata.txt" if sample.depths_um is not None else "the focusable range at spacing S"
    print(f"planes: {depths.size} from {depths[0]:g} to {depths[-1]:g} um ({where})")
    for mode in MODES:
        # as reconstruct decides: the rays mode on the lenslet grid, napari-LF's max_iter for its own (wave) solver
        from_metadata = {"supersample": bool(sample.supersample) and mode != "rays",
                         "iterations": bool(sample.iterations) and mode == "wave"}
        supersample = sample.supersample if from_metadata["supersample"] else DEFAULT_SUPERSAMPLE[mode]
        iterations = sample.iterations if from_metadata["iterations"] else default_iterations(mode)
        print(f"{mode} mode{' (the default)' if mode == DEFAULT_MODE else ''}: supersampling {supersample} "
              f"({'metadata.txt' if from_metadata['supersample'] else 'default'}), {iterations} Richardson-Lucy "
              f"iterations ({'metadata.txt max_iter' if from_metadata['iterations'] else 'default'})")
    mla = side.microlens_array
    if mla.sensor_distance_um is not None:
        print(f"array-to-sensor distance: {mla.sensor_distance_um:g} um (lenslet focal length {mla.focal_length_um:g} um; "
              "the wave PSF propagates over it)")
    print()
    print(sampling_table_text(sample.setup))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with a usage error in one line (the project's rule for every user error)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _count(minimum: int):
    """An ``--option`` type: a whole number >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {value}")
        return value

    return parse


def _number(low: float | None = None, high: float | None = None, *, above: bool = False, unit: str = ""):
    """An ``--option`` type: a finite number in [low, high] (or above ``low`` with ``above``)."""
    import math

    span = (f"> {low:g}" if above else f">= {low:g}") if high is None else f"in [{low:g}, {high:g}]"
    expected = f"a finite number {span}{unit}" if low is not None else f"a finite number{unit}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not math.isfinite(value) or (low is not None and (value <= low if above else value < low)) or (
                high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return value

    return parse


def _memory_size(text: str) -> int:
    """``--memory-limit``: a size such as 2GiB or 500MB (dask's notation), in bytes."""
    from dask.utils import parse_bytes

    try:
        value = int(parse_bytes(text))
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(f"expected a memory size such as 2GiB or 500MB, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive memory size such as 2GiB, got {text!r}")
    return value


#: more planes than any reconstruction here needs: a typo (a step of 1e-9) is refused, not allocated
MAX_DEPTHS = 10_000


def _threads_option(p) -> None:
    p.add_argument("--threads", type=_count(1), help="threads for numba, BLAS and FFTs (default: the CPUs not busy "
                   "with other work, or NAPARI_VLFE_THREADS)")


def _parse_depths(text: str):
    """``--depths``: ``start:stop:step`` (um, stop included when on the grid) or a comma list."""
    import numpy as np

    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not (np.isfinite([start, stop, step]).all() and step > 0 and stop >= start):
                raise ValueError
            count = int((stop - start) // step) + 1
            if count > MAX_DEPTHS:
                raise OverflowError(f"--depths {text!r} makes {count:,} planes; at most {MAX_DEPTHS:,} (is the step right?)")
            return np.arange(start, stop + step / 2, step)
        depths = np.array([float(v) for v in text.split(",")])
        if not np.isfinite(depths).all() or depths.size > MAX_DEPTHS:
            raise ValueError
        return depths
    except ValueError:
        raise ValueError(f"--depths {text!r}: expected start:stop:step in um (e.g. -10:10:2, stop >= start, "
                         f"step > 0) or a comma list of at most {MAX_DEPTHS:,} finite depths") from None


def _cmd_reconstruct(args) -> int:
    import numpy as np

    from napari_vlfe._figures import raw_with_grid, volume_montage
    from napari_vlfe.core.imaging.calibration import save_lenslet_grid
    from napari_vlfe.core.imaging.pipeline import open_raw_lightfield, reconstruct
    from napari_vlfe.core.io.volume_io import write_ome_tiff

    if args.memory_limit is not None and not args.workers:
        raise ValueError("--memory-limit is the limit of each local worker process: give it with --workers N")
    given_depths = _parse_depths(args.depths) if args.depths else None  # checked before any work
    source = Path(args.raw)
    folder_frames = None
    if source.is_dir():
        # a folder of frames (a time series): the first image that is not a white or dark frame
        # stands for the set; the white and dark frames beside it are found as for one frame
        from napari_vlfe.core.imaging.raw_io import frames_in_folder

        folder_frames = frames_in_folder(source)
        if not folder_frames:
            raise FileNotFoundError(f"no frames in {source}: expected images other than the white and dark frames")
        raw_path = folder_frames[0]
    else:
        raw_path = _input_file(args.raw, "raw frame")
    out = _output_folder(args.out)
    sample = open_raw_lightfield(raw_path, white=args.white, dark=args.dark, setup=args.setup)
    side = sample.setup.imaging
    out_of_core = bool(args.tiles or args.workers or args.scheduler) and not (folder_frames is not None
                                                                              or sample.n_frames > 1)
    if args.mode is None:
        args.mode = "fast" if out_of_core else "rays"
    elif args.mode == "rays" and out_of_core:
        raise ValueError("--mode rays runs in memory (one frame, or a series frame by frame): out of core "
                         "(--tiles, --workers, --scheduler) give --mode fast or wave")
    given_grid = _given_grid(args, sample.raw.shape, side)
    if sample.white is None and given_grid is None:
        raise FileNotFoundError(f"{sample.looked_for['white']}; pass --white (or a saved grid: --calibration)")
    psf_path = _psf_option(args)
    notes = []
    if sample.white is None:
        notes.append(f"No white frame ({sample.looked_for['white']}): the saved lenslet grid decodes the frame, "
                     "without flat-field correction.")
    if sample.dark is None:
        notes.append(f"No dark frame: {sample.looked_for['dark']}; reconstructed without dark subtraction.")
    mla = side.microlens_array
    if mla.sensor_distance_um is not None and mla.sensor_distance_um != mla.focal_length_um:
        notes.append(f"Array-to-sensor distance {mla.sensor_distance_um:g} um (lenslet focal length "
                     f"{mla.focal_length_um:g} um): " + ("the wave PSF propagates over it." if args.mode == "wave" else
                     f"the {args.mode} mode's ray model takes its directions from the NA, so the distance does not enter it."))
    if args.iterations is None and sample.iterations is not None:
        if args.mode == "wave":  # napari-LF's own solver: Richardson-Lucy with the wave-optics PSF
            notes.append(f"{sample.iterations} Richardson-Lucy iterations: metadata.txt's max_iter (--iterations to "
                         "change).")
            args.iterations = sample.iterations
        else:
            from napari_vlfe.core.imaging.pipeline import default_iterations

            notes.append(f"metadata.txt's max_iter ({sample.iterations}) counts napari-LF's wave-optics iterations; the "
                         f"{args.mode} mode converges differently and runs its own {default_iterations(args.mode)} "
                         "(docs/imaging_modes.md; --iterations to change).")
    depths = given_depths if given_depths is not None else sample.depths_um
    supersample = args.supersample or sample.supersample  # None: the mode's default
    if args.mode == "rays" and args.supersample is None and supersample not in (None, 1):
        # a hint of napari-LF's metadata, not the user's choice: the rays mode works on the lenslet grid
        notes.append(f"The metadata's supersampling {supersample} is not used: the rays mode deconvolves on the "
                     "lenslet grid (--mode wave for finer voxels).")
        supersample = 1
    half = side.focusable_range_um() / 2
    if depths is not None and np.any(np.abs(depths) > half * (1 + 1e-9)):
        notes.append(f"Depths reach {np.abs(depths).max():.1f} um, beyond the focusable range +/-{half:.1f} um: "
                     "planes there are refocused from few rays.")
    many = folder_frames is not None or sample.n_frames > 1
    if (many or args.tiles or args.workers or args.scheduler) and (psf_path is not None or sample.white is None):
        raise ValueError("the series and out-of-core reconstructions need " +
                         ("no --psf (they build the PSF once per run)" if psf_path is not None
                          else "a white frame (pass --white)"))
    with _cluster(args) as client:
        if many:
            frames = folder_frames if folder_frames is not None else raw_path
            return _reconstruct_series(args, sample, frames, depths, supersample, out, notes, client, given_grid)
        if client is not None or args.tiles:
            return _reconstruct_out_of_core(args, sample, raw_path, depths, supersample, out, notes, client, given_grid)
    psf = None
    if psf_path is not None and psf_path.is_file():
        from napari_vlfe.core.imaging.wave_psf import load_lightfield_psf

        psf = load_lightfield_psf(psf_path, side=side)
        notes.append(f"Wave PSF read from {psf_path} (computed before, in {psf.seconds:.1f} s).")
    result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, depths_um=depths,
                         supersample=supersample, n_iter=args.iterations, mode=args.mode, allow_outside_range=True,
                         antialias=args.antialias, lenslet_grid=given_grid, psf=psf,
                         progress=None if args.quiet else _tqdm_progress())
    if psf_path is not None and psf is None:
        from napari_vlfe.core.imaging.wave_psf import LightFieldPSF, save_lightfield_psf

        if not isinstance(result.psf, LightFieldPSF):  # the wave mode always makes one
            raise TypeError("the wave reconstruction returned no light-field PSF to save")
        save_lightfield_psf(result.psf, psf_path)
        notes.append(f"Wave PSF saved to {psf_path}: a later reconstruction with the same optics, depths and "
                     "supersampling reads it (--psf) instead of computing it.")
    supersample, iterations = result.supersample, result.n_iter
    grid = result.lenslet_grid
    save_lenslet_grid(grid, out / "lenslet_grid.json")
    files = ["`zstack.ome.tif`"]
    if result.focal_stack is not None:
        write_ome_tiff(result.focal_stack, out / "focal_stack.ome.tif", f"{raw_path.name}: focal stack")
        files.insert(0, "`focal_stack.ome.tif`")
    write_ome_tiff(result.zstack, out / "zstack.ome.tif", f"{raw_path.name}: z-stack ({result.mode} mode)")
    quality = _lenslet_quality(sample.white, sample.dark, grid, out, sample.white_path)
    backdrop, backdrop_name = ((sample.white, sample.white_path.name) if sample.white is not None
                               and sample.white_path is not None else (sample.raw, raw_path.name))
    raw_with_grid(backdrop.astype(np.float32), grid.centres_xy(), grid.pitch_px,
                  f"{backdrop_name} with the {'saved' if given_grid is not None else 'fitted'} lenslet grid",
                  out / "calibration.png", rotation_deg=grid.rotation_deg)
    shown = {"z-stack": result.zstack} if result.focal_stack is None else {"focal stack": result.focal_stack,
                                                                          "z-stack": result.zstack}
    volume_montage(shown, out / "zstack_montage.png",
                   title=f"{raw_path.name}: Richardson-Lucy z-stack ({result.mode} mode)")
    z = result.zstack.grid
    t = result.timings_s
    lines = [
        f"# Reconstruction of {raw_path.name}", "",
        (f"White frame {sample.white_path.name}" if sample.white_path is not None else "No white frame")
        + (f", dark frame {sample.dark_path.name}" if sample.dark_path is not None else ", no dark frame")
        + f"; optics from {side.name} side of "
        f"{'the given set-up' if args.setup else 'the metadata beside the frame'}.", "",
        ("Lenslet grid from " + Path(args.calibration).name + " (calibrated before):" if given_grid is not None
         else "Lenslet grid:") + f" pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, rotation {grid.rotation_deg:+.3f} deg, "
        f"{grid.n_s} x {grid.n_t} lenslets; centroids of {grid.n_lenslets_fitted:,} lenslets within "
        f"{grid.centroid_max_px:.3f} px of the model they were fitted to (99 %: {grid.centroid_p99_px:.3f} px). "
        + (quality.summary() + " Map: `calibration_deviation.png`." if quality is not None else ""),
        f"Light field {result.lightfield.shape} (V, U, T, S).",
        f"z-stack {z.shape} (Z, Y, X), spacing {z.spacing_um[0]:.3f} x {z.spacing_um[1]:.3f} x {z.spacing_um[2]:.3f} um, "
        f"z from {z.z_um[0]:.2f} to {z.z_um[-1]:.2f} um, supersampling {supersample}, {iterations} Richardson-Lucy "
        f"iterations, {result.mode} mode ("
        + ({"fast": "focal stack deconvolved with the ray model's PSF, a quick preview",
            "rays": "light field deconvolved with the ray model"}.get(result.mode)
           or "light field deconvolved with the wave-optics PSF, Broxton et al. 2013"
           + (", depth-dependent anti-aliasing every iteration" if args.antialias else ", no anti-aliasing")) + ").",
        "Time: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()) + ".", "",
        "Files: " + ", ".join(files) + " (OME-TIFF, physical sizes in um), `lenslet_grid.json`, "
        "`calibration.png`" + (", `calibration_deviation.png`" if quality is not None else "") + ", `zstack_montage.png`.",
    ]
    report = _write_report(out, lines, notes)
    for note in notes:
        print(note, file=sys.stderr)
    print(f"reconstruction written to {out.resolve()} (report: {report})")
    return 0


def _cmd_calibrate(args) -> int:
    """Fit the lenslet grid once per optical set-up: from a white frame, or from a napari-LF ``.lfc``
    (its optics, its stored dark frame, and the radiometry frame it names, beside it)."""
    import time

    import numpy as np

    from napari_vlfe._figures import raw_with_grid
    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid, save_lenslet_grid
    from napari_vlfe.core.imaging.pipeline import setup_beside
    from napari_vlfe.core.imaging.raw_io import read_lfc, read_raw_image

    source = _input_file(args.white, "white frame or napari-LF .lfc")
    out = Path(args.out)
    if out.suffix.lower() != ".json" or out.is_dir():
        raise ValueError(f"--out must be a .json file for the lenslet grid, got {args.out!r}")
    _output_folder(str(out.parent) if str(out.parent) else ".")
    lfc = None
    if source.suffix.lower() == ".lfc":
        lfc = read_lfc(source)
        if not lfc.white_frame_name:
            raise ValueError(f"{source.name} names no radiometry frame (/geometry calibration_image_filename)")
        white_path = _input_file(str(source.parent / lfc.white_frame_name), f"radiometry frame {source.name} names")
        white = read_raw_image(white_path)
        side = read_lfc(source, device_shape_px=white.shape).setup.imaging
        dark = lfc.dark_frame if args.dark is None else read_raw_image(_input_file(args.dark, "dark frame"))
        if dark is not None and dark.shape != white.shape:
            raise ValueError(f"the dark frame is {dark.shape}; the radiometry frame {white_path.name} is {white.shape}")
        optics_from = f"the optics of {source.name}"
    else:
        white_path = source
        white = read_raw_image(white_path)
        setup, metadata = setup_beside(white_path, white.shape, args.setup)
        side = setup.imaging
        dark = None
        if args.dark is not None:
            dark = read_raw_image(_input_file(args.dark, "dark frame"))
            if dark.shape != white.shape:
                raise ValueError(f"the dark frame is {dark.shape}; the white frame is {white.shape}")
        optics_from = f"the optics of {metadata.name}" if metadata is not None else "the .lfc beside it"
    start = time.perf_counter()
    grid = calibrate_lenslet_grid(white, side.lenslet_pitch_px, dark=dark)
    seconds = time.perf_counter() - start
    save_lenslet_grid(grid, out)
    figure = out.with_suffix(".png")
    raw_with_grid(white.astype(np.float32), grid.centres_xy(), grid.pitch_px, f"{white_path.name} with the fitted "
                  "lenslet grid", figure, rotation_deg=grid.rotation_deg)
    print(f"lenslet grid of {white_path.name} ({optics_from}{', dark frame subtracted' if dark is not None else ''}): "
          f"pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, rotation {grid.rotation_deg:+.3f} deg, "
          f"{grid.n_s} x {grid.n_t} lenslets, centroids within {grid.centroid_max_px:.3f} px of the model "
          f"(99 %: {grid.centroid_p99_px:.3f} px); {seconds:.2f} s")
    quality = _lenslet_quality(white, dark, grid, out.parent, white_path, out.stem + "_deviation.png")
    print(quality.summary())
    if lfc is not None:
        print(f"napari-LF's calibration in {source.name}: pitch {lfc.pitch_x_px:.3f} x {lfc.pitch_y_px:.3f} px, "
              f"rotation {lfc.rotation_deg:+.3f} deg, {lfc.n_s} x {lfc.n_t} lenslets")
    print(f"written to {out.resolve()} (figures: {figure.name}, {out.stem}_deviation.png); use it with "
          f"napari-vlfe reconstruct RAW --calibration {out}")
    return 0


def _psf_option(args) -> Path | None:
    """``--psf``: the wave PSF file to read (if it exists) or to write (if not)."""
    if not args.psf:
        return None
    if args.mode != "wave":
        raise ValueError("--psf is the wave mode's light-field PSF: give it with --mode wave")
    path = Path(args.psf)
    if path.suffix.lower() != ".npz" or path.is_dir():
        raise ValueError(f"--psf must be a .npz file (read if it exists, written if not), got {args.psf!r}")
    return path


def _given_grid(args, shape, side):
    """``--calibration``: the saved lenslet grid, checked against the frame and the optics (None without it)."""
    if not args.calibration:
        return None
    from napari_vlfe.core.imaging.calibration import check_saved_grid, load_lenslet_grid

    path = _input_file(args.calibration, "lenslet grid (--calibration)")
    if path.suffix.lower() == ".lfc":
        raise ValueError(f"--calibration takes a lenslet grid JSON; make one from {path.name} first: "
                         f"napari-vlfe calibrate {path} --out lenslet_grid.json")
    return check_saved_grid(load_lenslet_grid(path), shape, side.lenslet_pitch_px, path.name)


def _lenslet_quality(white, dark, grid, out: Path, white_path: Path | None, figure: str = "calibration_deviation.png"):
    """The grid's lenslets classed and measured by their edges on the white frame, with the map
    written to ``out / figure`` (None without a white frame)."""
    if white is None:
        return None
    from napari_vlfe._figures import lenslet_deviation_map
    from napari_vlfe.core.imaging.lenslet_residuals import lenslet_quality

    quality = lenslet_quality(white, grid, dark)
    lenslet_deviation_map(quality, f"{white_path.name if white_path is not None else 'white frame'}: lenslet "
                          "centres against the model", out / figure)
    return quality


def _calibrated(sample, out, grid=None) -> tuple:
    """The lenslet grid fitted on the white frame and saved beside the outputs, and the seconds it took."""
    import time

    from napari_vlfe.core.imaging.calibration import calibrate_lenslet_grid, save_lenslet_grid

    start = time.perf_counter()
    if grid is None:
        grid = calibrate_lenslet_grid(sample.white, sample.setup.imaging.lenslet_pitch_px, dark=sample.dark)
    seconds = time.perf_counter() - start
    save_lenslet_grid(grid, out / "lenslet_grid.json")
    return grid, seconds


def _write_report(out, lines, notes) -> Path:
    """``report.md``: the lines, then the notes as a list."""
    from napari_vlfe.core.io.atomic import write_text_atomic

    if notes:
        lines = lines + [""] + [f"- {n}" for n in notes]
    return write_text_atomic(out / "report.md", "\n".join(lines) + "\n")


class _cluster:
    """The dask.distributed client ``--scheduler`` or ``--workers`` asks for (None without either)."""

    def __init__(self, args):
        self.args, self.cluster, self.client = args, None, None

    def __enter__(self):
        args = self.args
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be a positive number of worker processes, got {args.workers}")
        if not (args.scheduler or args.workers):
            return None
        try:
            import distributed
        except ImportError:
            raise ValueError("--scheduler and --workers need dask.distributed: pip install 'napari-vlfe[all]'") from None
        if args.scheduler and args.workers:
            raise ValueError("give --scheduler (an existing cluster) or --workers (a local one), not both")
        if args.scheduler:
            self.client = distributed.Client(args.scheduler)
        else:
            from napari_vlfe.core.cluster import local_cluster

            # no spilling or pausing (the graphs' blocks are bounded); a limit below a worker at rest is refused
            self.cluster = local_cluster(args.workers, args.memory_limit)
            self.client = distributed.Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


@contextlib.contextmanager
def _workers_killed_by_their_limit(args):
    """A run whose workers the nanny killed for passing their ``--memory-limit`` (dask gives up on a
    task after its workers died, or cancels what they held) ends in one line that says so."""
    try:
        yield
    except Exception as exc:
        names = {type(exc).__name__} | {type(e).__name__ for e in (exc.__cause__, exc.__context__) if e is not None}
        if getattr(args, "memory_limit", None) and names & {"KilledWorker", "FuturesCancelledError", "CancelledError"}:
            from dask.utils import format_bytes

            raise MemoryError(f"the workers were killed for passing their memory limit of "
                              f"{format_bytes(args.memory_limit)} ({type(exc).__name__}): give a larger "
                              "--memory-limit or more, smaller tiles (--tiles)") from exc
        raise


def _reconstruct_out_of_core(args, sample, raw_path, depths, supersample, out, notes, client, grid=None) -> int:
    """One frame in bands and tiles (``reconstruct_chunked``), the z-stack written to OME-Zarr."""
    import time

    from napari_vlfe.core.imaging.chunked import WAVE_TILE_LENSLETS, reconstruct_chunked
    from napari_vlfe.core.imaging.raw_io import lazy_raw_image, white_statistics

    side = sample.setup.imaging
    if args.mode == "fast" and args.supersample is None and supersample not in (None, 1):
        # a hint of the metadata (napari-LF's), not the user's choice: the chunked fast mode refocuses
        # one voxel per lenslet, so it is not used rather than refused
        notes.append(f"The metadata's supersampling {supersample} is not used: the chunked fast mode refocuses one "
                     "voxel per lenslet (supersampling 1).")
        supersample = 1
    grid, calibrate_s = _calibrated(sample, out, grid)
    tile = (args.tiles, args.tiles) if args.tiles else None

    def frame(path, array):
        # a TIFF is read by each band from the file (the workers never hold a whole frame); other
        # images are sent to the workers in blocks of rows
        return lazy_raw_image(path) if path is not None and path.suffix.lower() in (".tif", ".tiff") else array

    start = time.perf_counter()
    with _workers_killed_by_their_limit(args):
        _, zstack = reconstruct_chunked(frame(raw_path, sample.raw), side, grid,
                                        white=frame(sample.white_path, sample.white),
                                        dark=None if sample.dark is None else frame(sample.dark_path, sample.dark),
                                        white_stats=white_statistics(sample.white, sample.dark), depths_um=depths,
                                        mode=args.mode, n_iter=args.iterations, supersample=supersample, tile=tile,
                                        antialias=args.antialias, out=out / "zstack.ome.zarr", client=client,
                                        progress=None if args.quiet else _tqdm_progress())
    seconds = time.perf_counter() - start
    z = zstack.grid
    where = (f"the cluster at {args.scheduler}" if args.scheduler else
             f"a local cluster of {args.workers} worker processes" if args.workers else "local threads")
    lines = [
        f"# Reconstruction of {raw_path.name} out of core", "",
        f"White frame {sample.white_path.name}" + (f", dark frame {sample.dark_path.name}" if sample.dark is not None
                                                   else ", no dark frame") + ".", "",
        f"Lenslet grid: pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, {grid.n_s} x {grid.n_t} lenslets "
        f"(calibration {calibrate_s:.2f} s).",
        f"z-stack {z.shape} (Z, Y, X), spacing {z.spacing_um[0]:.3f} x {z.spacing_um[1]:.3f} x {z.spacing_um[2]:.3f} um, "
        f"{args.mode} mode, decoded in bands of lenslet rows and deconvolved "
        + (f"in lateral tiles of {args.tiles} x {args.tiles} {'lenslets' if args.mode == 'wave' else 'voxels'}"
           if args.tiles else "in lateral tiles of {} x {} lenslets".format(*WAVE_TILE_LENSLETS) if args.mode == "wave" else
           "in blocks of planes") + f" on {where}.",
        f"Time: {seconds:.2f} s from the calibrated frame to the stored z-stack.", "",
        "Files: `zstack.ome.zarr` (OME-Zarr written block by block, physical sizes in um; napari opens it "
        "lazily), `lenslet_grid.json`.",
    ]
    report = _write_report(out, lines, notes)
    for note in notes:
        print(note, file=sys.stderr)
    print(f"reconstruction written to {out.resolve()} (report: {report})")
    return 0


def _reconstruct_series(args, sample, frames, depths, supersample, out, notes, client=None, grid=None) -> int:
    """``reconstruct`` on a time series: one calibration, every frame into ``zstack.ome.zarr``."""
    import time

    from napari_vlfe.core.imaging.series import reconstruct_series

    side = sample.setup.imaging
    grid, calibrate_s = _calibrated(sample, out, grid)
    start = time.perf_counter()
    store, volume_grid = reconstruct_series(frames, side, grid, out / "zstack.ome.zarr", white=sample.white,
                                            dark=sample.dark, depths_um=depths, supersample=supersample,
                                            n_iter=args.iterations, mode=args.mode, time_interval_s=args.interval,
                                            overwrite=True, client=client,
                                            progress=None if args.quiet else _tqdm_progress())
    seconds = time.perf_counter() - start
    from napari_vlfe.core.io.ome_zarr import read_ome_zarr

    written = read_ome_zarr(store)
    n_frames = written.data.shape[0]
    z = volume_grid
    lines = [
        f"# Reconstruction of a series of {n_frames} frames ({Path(args.raw).name})", "",
        f"White frame {sample.white_path.name}" + (f", dark frame {sample.dark_path.name}" if sample.dark is not None
                                                   else ", no dark frame") + "; one calibration for every frame.", "",
        f"Lenslet grid: pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, {grid.n_s} x {grid.n_t} lenslets "
        f"(calibration {calibrate_s:.2f} s).",
        f"Series {tuple(written.data.shape)} (T, Z, Y, X), spacing {z.spacing_um[0]:.3f} x {z.spacing_um[1]:.3f} x "
        f"{z.spacing_um[2]:.3f} um, {written.scale[0]:g} s between frames, {args.mode} mode, "
        f"{written.attributes.get('iterations')} Richardson-Lucy iterations, supersampling "
        f"{written.attributes.get('supersample')}.",
        f"Time: {seconds:.2f} s for {n_frames} frames ({n_frames / max(seconds, 1e-9):.2f} frames per second).", "",
        "Files: `zstack.ome.zarr` (OME-Zarr, axes t z y x with units; napari opens it lazily), `lenslet_grid.json`.",
    ]
    report = _write_report(out, lines, notes)
    print(f"series of {n_frames} frames written to {store.resolve()} (report: {report})")
    return 0


def _cmd_demo(args) -> int:
    from napari_vlfe.demo import run_demo

    report = run_demo(_output_folder(args.out), progress=None if args.quiet else _tqdm_progress())
    print(f"demo written to {Path(args.out).resolve()} (report: {report})")
    return 0


def _output_folder(path: str) -> Path:
    """``--out``: a folder that exists or can be made, and is writable; never a file."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise PermissionError(f"--out {out} is not writable")
    return out


def _input_file(path: str, what: str) -> Path:
    source = Path(path)
    if source.is_dir():
        raise IsADirectoryError(f"{what} {source} is a folder, expected a file")
    if not source.is_file():
        raise FileNotFoundError(f"{what} not found: {source}")
    return source


def _cmd_simulate(args) -> int:
    import json

    from napari_vlfe._figures import volume_montage
    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.io.atomic import write_text_atomic
    from napari_vlfe.core.io.volume_io import write_ome_tiff, write_tiff
    from napari_vlfe.core.metrics import format_contrast
    from napari_vlfe.core.simulation.engine import simulate
    from napari_vlfe.core.simulation.scene import load_scene, safe_stem

    scene = load_scene(_input_file(args.scene, "scene"))
    out = _output_folder(args.out)
    stem = safe_stem(scene.name)  # a scene named "../x" or "/etc/x" still writes under --out
    result = simulate(scene, rerecord=args.rerecord, progress=None if args.quiet else _tqdm_progress())
    illumination = Volume(result.illumination, scene.grid, "illumination")
    write_ome_tiff(illumination, out / f"{stem}_illumination.ome.tif", f"{scene.name}: illumination")
    labels = Volume(result.labels.astype("float32"), scene.grid, "labels")
    volume_montage({"E (1) / N (2)": labels, "illumination": illumination}, out / f"{stem}_illumination.png",
                   title=f"{scene.name}: mask {scene.mask if isinstance(scene.mask, str) else 'array'}, effects "
                         f"{[e.name for e in scene.effects] or ['geometric']}")
    contrast = result.metrics.contrast
    metrics = {**result.metrics._asdict(), "contrast": None if contrast == float("inf") else contrast,
               "timings_s": result.timings_s, "effects": [e.name for e in scene.effects]}
    # allow_nan=False: a NaN anywhere is a bug to report, not a file that is not JSON
    write_text_atomic(out / f"{stem}_metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    if result.raw is not None:
        write_tiff(out / f"{stem}_rerecorded_raw.tif", result.raw, "YX")
    print(f"{scene.name}: mean illumination E {result.metrics.mean_e:.4g}, N {result.metrics.mean_n:.4g}, "
          f"contrast {format_contrast(contrast)}; wrote {out}")
    return 0


def _labels_and_side(args):
    """(labels, grid, illumination side, where the side came from) of ``napari-vlfe mask``: labels from
    a session folder or an OME-TIFF volume; the side from --setup, else the session's, else the paper's."""
    from napari_vlfe.core.io.session import is_session, load_session
    from napari_vlfe.core.io.volume_io import read_ome_tiff
    from napari_vlfe.core.optics.presets import paper_60x_setup
    from napari_vlfe.core.optics.setup_io import load_setup

    source = Path(args.labels)
    session_setup = None
    if is_session(source):
        session = load_session(source)
        if session.labels is None:
            raise ValueError(f"the session in {source} holds no E/N/O labels")
        labels, grid, session_setup = session.labels, session.grid, session.setup
    else:
        volume = read_ome_tiff(_input_file(args.labels, "labels"))
        labels, grid = volume.data, volume.grid
    if args.setup:
        setup, where = load_setup(_input_file(args.setup, "--setup")), args.setup
    elif session_setup is not None and session_setup.illumination is not None:
        setup, where = session_setup, "the session's set-up"
    else:
        setup, where = paper_60x_setup(), "the paper's 60x DMD path (no --setup given)"
    if setup.illumination is None:
        raise ValueError(f"{where} has no illumination side (DMD, MLA2, objective)")
    return labels, grid, setup.illumination, where


def _cmd_mask(args) -> int:
    import json

    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.illumination.dose import DoseResult
    from napari_vlfe.core.illumination.masks import compare_strategies, compute_mask
    from napari_vlfe.core.illumination.solvers import SolverResult
    from napari_vlfe.core.io.atomic import write_text_atomic
    from napari_vlfe.core.io.volume_io import write_ome_tiff, write_tiff
    from napari_vlfe.core.metrics import format_contrast
    from napari_vlfe.core.optics.rays import RayBundle
    from napari_vlfe.device.frames import mask_to_dmd_frames, save_frames

    labels, grid, side, where = _labels_and_side(args)
    out = _output_folder(args.out)
    rays = RayBundle.from_side(side)
    progress = None if args.quiet else _tqdm_progress()
    result = compute_mask(labels, grid, rays, args.strategy, alpha=args.alpha, n_iter=args.iterations, dose=args.dose,
                          budget=args.budget, objective=args.objective, feasibility=args.strategy == "dose",
                          progress=progress)
    name = args.strategy
    write_tiff(out / f"mask_{name}.tif", result.mask, "QQYX")  # (V, U, T, S)
    write_ome_tiff(Volume(result.illumination, grid, "illumination"), out / f"illumination_{name}.ome.tif",
                   f"predicted illumination v = B r, {name}")
    frames, exposures = mask_to_dmd_frames(result.mask, rays, exposure_us=args.exposure, rounding=result.rounding)
    save_frames(frames, out / f"dmd_{name}", exposures_us=exposures.tolist())
    m = result.metrics
    assert m is not None  # compute_mask predicts unless told not to

    def finite(value: float):
        return None if value == float("inf") else value

    record = {"strategy": name, "alpha": args.alpha, "illumination_side": where, "rays": list(rays.shape),
              "mean_e": m.mean_e, "mean_n": m.mean_n, "contrast": finite(m.contrast), "n_leakage_zero": m.n_leakage_zero,
              "coverage_vs_s1": m.coverage_vs_s1, "residual": m.residual, "fraction_lit": m.fraction_lit,
              "timings_s": {"transport": result.timings.transport_s, "mask": result.timings.mask_s},
              "dmd_frames": len(frames), "dmd_exposures_us": exposures.tolist(), "dmd_rounding": result.rounding}
    solver = result.solver
    if isinstance(solver, SolverResult):
        record["iterations"] = solver.iterations
    if isinstance(solver, DoseResult):
        d = solver.metrics
        record["dose"] = {"dose_F": args.dose, "budget_F": args.budget, "objective": args.objective,
                          "method": solver.method, "doses_met": d.doses_met, "n_e": d.n_e,
                          "min_dose_e_F": d.min_dose_e, "max_dose_n_F": d.max_dose_n, "budgets_met": d.budgets_met,
                          "targets": [row.as_row() for row in result.targets or []]}
    if args.compare:
        points = compare_strategies(labels, grid, rays, alpha=args.alpha, transport=result.transport,
                                    transport_s=result.timings.transport_s, progress=progress)
        record["compare"] = [{"strategy": p.name, "time_s": p.time_s, "contrast": finite(p.metrics.contrast),
                              "coverage_vs_s1": p.metrics.coverage_vs_s1, "residual": p.metrics.residual}
                             for p in points]
    # allow_nan=False: a NaN anywhere is a bug to report, not a file that is not JSON
    write_text_atomic(out / f"mask_{name}.json", json.dumps(record, indent=2, allow_nan=False) + "\n")
    print(f"{name} mask: contrast E/N {format_contrast(m.contrast)}, mean v at E {m.mean_e:.4g}, at N {m.mean_n:.4g}, "
          f"{100 * m.fraction_lit:.2f} % of {rays.n_rays:,} rays lit, {len(frames)} DMD frame(s); wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="napari-vlfe", description="Volumetric light-field excitation tools.")
    parser.add_argument("--version", action="version", version=f"napari-vlfe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print the sampling of both sides of an optical set-up")
    info.add_argument("setup", help="set-up JSON (napari-vlfe), napari-LF metadata.txt, a folder of frames (what "
                      "reconstruct would use), or a raw frame with its "
                                    "metadata beside it")

    rec = sub.add_parser("reconstruct", help="your own light field: calibrate, decode, refocus, deconvolve")
    rec.add_argument("raw", help="raw light-field frame (TIFF or PNG) with setup.json, metadata.txt or .lfc beside it; "
                                 "a multi-page TIFF or a folder of frames is a time series (written to OME-Zarr)")
    rec.add_argument("--white", help="white (radiometry) frame; default: found beside the raw frame")
    rec.add_argument("--dark", help="dark frame; default: found beside the raw frame")
    rec.add_argument("--setup", help="set-up JSON or napari-LF metadata.txt; default: the one beside the raw frame")
    rec.add_argument("--calibration", help="a lenslet grid saved before (napari-vlfe calibrate, or a reconstruction's "
                     "lenslet_grid.json): no calibration, and the white frame becomes optional")
    rec.add_argument("--psf", help="wave mode: the PSF file (.npz); read when it exists (it must be for the same "
                     "optics, depths and supersampling), else computed and written there")
    rec.add_argument("--depths", help="planes in um, start:stop:step or a comma list; default: metadata.txt's "
                                      "slices, else spacing S over the focusable range")
    rec.add_argument("--mode", choices=("rays", "fast", "wave"),
                     help="rays (default): the light field deconvolved with the ray model, which separates depths; "
                          "fast: focal stack + 3D Richardson-Lucy (the paper's Fig. 2), a quick preview that "
                          "separates depths poorly on thick samples; wave: the light field deconvolved with the "
                          "wave-optics PSF (Broxton et al. 2013), sharpest and slowest (docs/imaging_modes.md). "
                          "Out of core (--tiles, --workers, --scheduler) the default is fast")
    rec.add_argument("--supersample", type=_count(1), help="voxels per lenslet; default: metadata.txt's, else 1 (fast) "
                                                     "or 3 (wave)")
    rec.add_argument("--iterations", type=_count(0), help="Richardson-Lucy iterations (default: metadata.txt's "
                     "max_iter, else 30 (fast) or 20 (wave))")
    rec.add_argument("--interval", type=_number(0, above=True, unit=" s"),
                     help="seconds between frames of a series (default 1)")
    aliasing = rec.add_mutually_exclusive_group()
    aliasing.add_argument("--antialias", action="store_true",
                          help="wave mode: smooth each plane every iteration down to the detail the light field holds "
                               "at its depth (dims the planes next to the native plane; docs/imaging_modes.md)")
    aliasing.add_argument("--no-antialias", action="store_true", help="wave mode: no anti-aliasing (the default)")
    rec.add_argument("--tiles", type=_count(1), help="reconstruct one frame out of core: decode in bands, deconvolve in "
                                               "lateral tiles of this many lenslets (wave) or voxels (fast), write "
                                               "zstack.ome.zarr (docs/scaling.md)")
    rec.add_argument("--workers", type=_count(1), help="run on a local dask.distributed cluster of this many worker "
                                                 "processes (out of core, to OME-Zarr)")
    rec.add_argument("--memory-limit", type=_memory_size,
                     help="memory limit per local worker (its whole resident set), e.g. 2GiB (default: dask's share "
                          "of RAM); the workers neither spill nor pause, and a limit below a worker at rest is refused")
    rec.add_argument("--scheduler", help="run on an existing dask.distributed cluster, e.g. tcp://host:8786 (frames "
                                         "and output folder on a file system its workers share)")
    rec.add_argument("--out", default="out/reconstruction", help="output folder (default: out/reconstruction)")
    rec.add_argument("--quiet", action="store_true", help="no progress bars")
    _threads_option(rec)
    info.set_defaults(func=_cmd_info)
    rec.set_defaults(func=_cmd_reconstruct)
    cal = sub.add_parser("calibrate", help="fit the lenslet grid once per set-up: a white frame (or napari-LF .lfc) "
                         "-> lenslet_grid.json for reconstruct --calibration")
    cal.add_argument("white", help="the white (radiometry) frame with setup.json, metadata.txt or .lfc beside it, or a "
                     "napari-LF .lfc (its optics, dark frame and the radiometry frame it names)")
    cal.add_argument("--dark", help="dark frame (default: none; a .lfc's own)")
    cal.add_argument("--setup", help="set-up JSON or napari-LF metadata.txt; default: the one beside the frame")
    cal.add_argument("--out", default="lenslet_grid.json", help="the grid's JSON file (default: lenslet_grid.json); "
                     "a figure of the fit is written beside it (.png)")
    _threads_option(cal)
    cal.set_defaults(func=_cmd_calibrate)

    demo = sub.add_parser("demo", help="run the headless pipeline on the shipped sample")
    demo.add_argument("--out", default="out", help="output folder (default: out)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    _threads_option(demo)
    demo.set_defaults(func=_cmd_demo)
    simulate = sub.add_parser("simulate", help="simulate a scene: illumination volume, metrics, figures")
    simulate.add_argument("scene", help="scene JSON (format napari-vlfe/scene)")
    simulate.add_argument("--out", default="out/simulation", help="output folder (default: out/simulation)")
    simulate.add_argument("--rerecord", action="store_true", help="also render the re-recorded raw light field")
    simulate.add_argument("--quiet", action="store_true", help="no progress bars")
    _threads_option(simulate)
    simulate.set_defaults(func=_cmd_simulate)
    from napari_vlfe.core.illumination.masks import MASK_STRATEGIES  # the list only: no kernels load

    mask = sub.add_parser("mask", help="the illumination mask of E/N/O labels: 4D mask, predicted light, DMD frames")
    mask.add_argument("labels", help="a session folder (session.json: labels, grid, set-up) or an OME-TIFF label "
                                     "volume (0 = O, 1 = E, 2 = N; its grid from the physical sizes)")
    mask.add_argument("--setup", help="set-up JSON with the illumination side (DMD, MLA2, objective); default: the "
                                      "session's, else the paper's 60x DMD path")
    mask.add_argument("--strategy", choices=MASK_STRATEGIES, default="S2",
                      help="S1/S2/S3 ray cast, SART/FISTA least squares on v = B r, dose LP (default S2)")
    mask.add_argument("--alpha", type=_number(0, 1), default=0.9, help="transmission of a labelled voxel, 0-1 (default 0.9)")
    mask.add_argument("--iterations", type=_count(1), default=50, help="SART or FISTA iterations (default 50)")
    mask.add_argument("--dose", type=_number(0), default=0.1, help="dose: light every E voxel needs, fraction of the "
                                                              "open-field dose F (default 0.1)")
    mask.add_argument("--budget", type=_number(0), default=0.02, help="dose: most light any N voxel may get, fraction "
                                                                 "of F (default 0.02)")
    mask.add_argument("--objective", choices=("light", "weakest"), default="light",
                      help="dose: least total light, or the strongest weakest E voxel (default light)")
    mask.add_argument("--exposure", type=_count(1), default=10_000, help="DMD exposure of a fully-on mirror, us "
                                                                   "(default 10000)")
    mask.add_argument("--compare", action="store_true", help="also time S1-S3 and SART 1/10/50 alone, with metrics")
    mask.add_argument("--out", default="out/mask", help="output folder (default: out/mask)")
    mask.add_argument("--quiet", action="store_true", help="no progress bars")
    _threads_option(mask)
    mask.set_defaults(func=_cmd_mask)
    for name, helptext in (("calibrate-devices", "measure the calibration T through Micro-Manager devices (structured "
                                                 "light on a mirror)"),
                           ("closed-loop", "record, reconstruct, select, project, re-record, through Micro-Manager "
                                           "devices; writes a session and its NWB file")):
        p = sub.add_parser(name, help=helptext + " (default: the simulated camera and a virtual DLPC900)")
        p.add_argument("--config", help="Micro-Manager configuration with the real camera (the DLPC900 is added "
                                        "on USB); default: the simulated pair")
        p.add_argument("--setup", help="set-up JSON with both sides (with --config)")
        p.add_argument("--white", help="the camera's white frame (with --config)")
        p.add_argument("--dark", help="the camera's dark frame (with --config, optional)")
        p.add_argument("--exposure", type=_number(0, above=True, unit=" ms"), default=10.0,
                       help="camera and DMD exposure, ms (default 10)")
        p.add_argument("--seed", type=_count(0), default=0, help="the simulated sample's seed (default 0)")
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        _threads_option(p)
        if name == "closed-loop":
            p.add_argument("--calibration", help="a folder from calibrate-devices (default with the simulated pair: "
                                                 "calibrate first)")
            p.add_argument("--iterations", type=_count(1), default=10, help="time points (default 10)")
            p.add_argument("--interval", type=_number(0, unit=" s"), default=0.0,
                           help="seconds between time points (default 0)")
            p.add_argument("--strategy", choices=("S1", "S2", "S3"), default="S2", help="mask strategy (default S2)")
            p.add_argument("--out", default="out/closed_loop", help="output folder (default out/closed_loop)")
            _nwb_options(p)
            p.set_defaults(func=_cmd_closed_loop)
        else:
            p.add_argument("--out", default="out/calibration_T", help="output folder (default out/calibration_T)")
            p.set_defaults(func=_cmd_calibrate_devices)
    warm = sub.add_parser("warm-up", help="compile numba's kernels into its cache once (after installing): a first "
                          "mask then loads them instead of compiling for seconds")
    warm.add_argument("--processes", type=_count(1), default=None,
                      help="compile in this many processes (default: the free CPUs)")
    warm.set_defaults(func=_cmd_warm_up)
    export = sub.add_parser("export-nwb", help="write a saved closed-loop session as an NWB file")
    export.add_argument("session", help="a session folder written by closed-loop (loop.json inside)")
    export.add_argument("-o", "--output", help="NWB file (default: SESSION.nwb)")
    _nwb_options(export)
    export.add_argument("--laser-power-mw", type=_number(0, unit=" mW"), default=1.0,
                        help="laser power at the sample with every mirror on, mW (default 1, nominal)")
    export.set_defaults(func=_cmd_export_nwb)
    return parser


def _loop_devices(args):
    """(core, setup, white, dark, simulated microscope or None): a Micro-Manager configuration with
    a real camera and the DLPC900 on USB, or the simulated pair at the GUV recording's scale."""
    import logging

    import numpy as np

    from napari_vlfe.device import mm

    if args.config is None:  # the options were checked by the command (_check_device_options)
        logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)  # no Micro-Manager installation is needed
        setup, world = mm.guv_scale_microscope(seed=args.seed)
        core, _, _ = mm.simulated_core(world)
        return core, setup, world.white(), None, world
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_vlfe.core.imaging.raw_io import read_raw_image
    from napari_vlfe.core.optics.setup_io import load_setup

    config = _input_file(args.config, "--config")
    setup = load_setup(_input_file(args.setup, "--setup"))
    white = read_raw_image(_input_file(args.white, "--white")).astype(np.float32)
    dark = read_raw_image(_input_file(args.dark, "--dark")).astype(np.float32) if args.dark else None
    core = UniMMCore()
    try:
        core.loadSystemConfiguration(str(config))
    except Exception as exc:  # pymmcore raises RuntimeError (and others) for a config it cannot load
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--config {config}: Micro-Manager could not load it: {first}") from None
    if not core.getCameraDevice():
        raise ValueError(f"{args.config} sets no camera device (Core-Camera)")
    mm.load_dlpc900(core)  # the DLPC900 on USB through libusb
    return core, setup, white, dark, None


def _check_device_options(args) -> None:
    """The device options, before any work: a real set-up needs its optics and white frame, and
    options only a real set-up uses are an error with the simulated pair, never ignored."""
    if args.config is not None:
        if not args.setup or not args.white:
            raise ValueError("with --config, give --setup (both optical sides) and --white (the camera's white frame)")
        return
    given = [f"--{name}" for name in ("setup", "white", "dark") if getattr(args, name, None)]
    if given:
        raise ValueError(f"{', '.join(given)} {'apply' if len(given) > 1 else 'applies'} only with --config (a real "
                         "camera); the simulated pair has its own")


def _cmd_calibrate_devices(args) -> int:
    from napari_vlfe.core.io.loop_records import save_device_calibration
    from napari_vlfe.device import mm

    _check_device_options(args)
    _output_folder(args.out)  # before any device work
    core, setup, white, dark, world = _loop_devices(args)
    if world is not None:
        core.setProperty(mm.CAMERA_LABEL, "sample", "mirror")
    else:
        input("Put the front-surface mirror in the focal plane, then press Enter ")
    grid, measured = mm.calibrate_core(core, setup, white, dark=dark, exposure_ms=args.exposure,
                                       progress=None if args.quiet else _tqdm_progress())
    folder = save_device_calibration(measured, grid, setup, args.out)
    print(_calibration_summary(measured, world))
    print(f"wrote {folder}")
    return 0


def _calibration_summary(measured, world) -> str:
    from napari_vlfe.core.illumination.structured_light import fit_misalignment

    fit = fit_misalignment(measured.calibration)
    lines = [f"{measured.n_patterns} patterns: upload {measured.upload_s:.2f} s, capture {measured.capture_s:.2f} s "
             f"(camera-bound {measured.camera_bound_s:.2f} s), decode {measured.decode_s:.2f} s; "
             f"{100 * measured.calibration.fraction_mapped:.1f} % of imaging rays mapped",
             f"fitted: shift ({fit.shift_um[0]:.3f}, {fit.shift_um[1]:.3f}) um, rotation {fit.rotation_deg:.3f} deg, "
             f"scale {fit.scale:.4f}"]
    if world is not None:
        m = world.misalignment
        lines.append(f"truth:  shift ({m.shift_um[0]:.3f}, {m.shift_um[1]:.3f}) um, rotation {m.rotation_deg:.3f} deg, "
                     f"scale {m.scale:.4f} (the simulated microscope's)")
    return "\n".join(lines)


def _cmd_closed_loop(args) -> int:
    import useq

    from napari_vlfe._tables import format_text_table
    from napari_vlfe.core.closed_loop import LoopSetup, run_closed_loop
    from napari_vlfe.core.io.loop_records import export_nwb, load_device_calibration, save_loop_session
    from napari_vlfe.device import mm

    _check_device_options(args)
    calibration_folder = Path(args.calibration) if args.calibration else None
    if calibration_folder is not None and not calibration_folder.is_dir():
        raise FileNotFoundError(f"--calibration {calibration_folder}: no such folder (write one with calibrate-devices)")
    out = _output_folder(args.out)  # before any device work
    core, setup, white, dark, world = _loop_devices(args)
    if args.calibration:
        grid, calibration = load_device_calibration(args.calibration)
    elif world is not None:
        core.setProperty(mm.CAMERA_LABEL, "sample", "mirror")
        grid, measured = mm.calibrate_core(core, setup, white, exposure_ms=args.exposure,
                                           progress=None if args.quiet else _tqdm_progress())
        print(_calibration_summary(measured, world))
        calibration = measured.calibration
        core.setProperty(mm.CAMERA_LABEL, "sample", "sample")
    else:
        raise ValueError("with --config, give --calibration (a folder written by napari-vlfe calibrate-devices)")
    loop_setup = LoopSetup(setup.imaging, setup.illumination, grid, calibration, white=white, dark=dark,
                           strategy=args.strategy, exposure_ms=args.exposure)
    sequence = useq.MDASequence(time_plan={"interval": args.interval, "loops": args.iterations})
    result = run_closed_loop(core, loop_setup, sequence, progress=None if args.quiet else _tqdm_progress())
    header, rows = result.table()
    print(format_text_table(header[:6], [r[:6] for r in rows]))
    folder = save_loop_session(result, out / "session", description=f"napari-vlfe closed-loop, {args.iterations} "
                               f"iterations, {'simulated pair' if world is not None else args.config}")
    nwb = export_nwb(folder, out / "session.nwb", **_nwb_metadata(args))
    print(f"wrote {folder} and {nwb}")
    return 0


def _nwb_options(p) -> None:
    """The NWB file's Subject and general metadata (DANDI requires subject id, species, sex and age)."""
    group = p.add_argument_group("NWB metadata (DANDI requires --subject-id, --species, --sex and --age)")
    group.add_argument("--subject-id", help="the subject's identifier (no '/')")
    group.add_argument("--species", help="Latin binomial (e.g. 'Mus musculus') or an NCBI taxonomy URL")
    group.add_argument("--sex", choices=("M", "F", "U", "O"), help="M, F, U (unknown) or O (other)")
    group.add_argument("--age", help="ISO 8601 duration, e.g. P90D")
    group.add_argument("--experimenter", action="append", help="'Last, First'; repeat for several")
    group.add_argument("--institution")
    group.add_argument("--lab")
    group.add_argument("--keyword", action="append", default=[], help="added to the file's keywords; repeat")


def _nwb_metadata(args) -> dict:
    import warnings

    fields = {"subject_id": args.subject_id, "species": args.species, "sex": args.sex, "age": args.age}
    given = {k: v for k, v in fields.items() if v is not None}
    if given and "subject_id" not in given:
        raise ValueError("--species, --sex and --age describe a subject: give --subject-id too")
    missing = [f"--{k.replace('_', '-')}" for k in fields if k not in given]
    if missing:
        warnings.warn(f"the NWB file lacks {', '.join(missing)}: DANDI requires a Subject with id, species, sex and "
                      "age", UserWarning, stacklevel=2)
    return {"subject": given or None, "experimenter": args.experimenter, "institution": args.institution,
            "lab": args.lab, "keywords": args.keyword}


def _cmd_export_nwb(args) -> int:
    from napari_vlfe.core.io.loop_records import export_nwb

    session = Path(args.session)
    output = Path(args.output) if args.output else session.with_suffix(".nwb")
    if output.is_dir():
        raise IsADirectoryError(f"-o {output} is a folder; expected the NWB file to write")
    if not output.parent.is_dir():
        raise FileNotFoundError(f"-o {output}: its folder {output.parent} does not exist")
    path = export_nwb(session, output, laser_power_mw=args.laser_power_mw, **_nwb_metadata(args))
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run a command; bad input and OS errors are one line on stderr and exit status 2, no traceback."""
    import warnings

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # a usage error (already one line on stderr) or --help/--version
        return exit_.code if isinstance(exit_.code, int) else 2
    # pymmcore-plus logs an ERROR when it finds no Micro-Manager installation (none is needed for
    # a Python device or a config with Python devices); a real failure reaches us as an exception
    logging.getLogger("pymmcore-plus").setLevel(logging.CRITICAL)
    # libraries' log warnings (tifffile logs through logging, not warnings) are held like warnings
    logged = _LogRecorder(logging.WARNING)
    root = logging.getLogger()
    root.addHandler(logged)
    with warnings.catch_warnings(record=True) as caught, _removed_handler(root, logged):
        warnings.simplefilter("default")
        # libraries' deprecations are for their callers' developers, not for a user of the command
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        try:
            if hasattr(args, "threads"):
                from napari_vlfe.core.threads import thread_limits

                # numba, BLAS, FFTs and dask's local scheduler: the user's number, else the free CPUs
                with thread_limits(args.threads) as threads:
                    _limit_pools_loaded_later(threads, given=args.threads is not None)
                    status = int(args.func(args) or 0)
            else:
                status = int(args.func(args) or 0)
        except (ValueError, TypeError, OSError, OverflowError, KeyError, MemoryError) as exc:
            message = str(exc).replace("\n", "; ") or type(exc).__name__
            if isinstance(exc, KeyError):
                message = f"missing field {exc}"
            # the error alone: the warnings that came before it are its symptoms
            print(f"napari-vlfe {args.command}: error: {message}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"napari-vlfe {args.command}: interrupted", file=sys.stderr)
            return 130
    # warnings of a run that worked: one line each, once, after the run's own output
    texts = [str(w.message) for w in caught] + [record.getMessage() for record in logged.records]
    for text in dict.fromkeys(t.replace("\n", "; ") for t in texts):
        print(f"napari-vlfe {args.command}: warning: {text}", file=sys.stderr)
    return status


class _LogRecorder(logging.Handler):
    """Keeps log records (warnings and errors of libraries) instead of printing them."""

    def __init__(self, level):
        super().__init__(level)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


@contextlib.contextmanager
def _removed_handler(logger, handler):
    try:
        yield
    finally:
        logger.removeHandler(handler)
