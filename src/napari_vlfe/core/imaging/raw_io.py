"""Reading raw light-field frames and napari-LF calibration files.

Readers never modify their inputs: files are opened read-only and arrays are copied before any
correction.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSetup, OpticalSide, PixelDevice

__all__ = ["read_raw_image", "lazy_raw_image", "correct_raw", "white_statistics", "read_lfc", "LfcCalibration", "RAW_SUFFIXES",
           "TiffFrames", "tiff_frames", "find_raw_beside", "frames_in_folder"]

#: the file types a raw light-field frame is read from
RAW_SUFFIXES = (".tif", ".tiff", ".png")


@dataclass(frozen=True)
class TiffFrames:
    """The sensor frames a TIFF holds, however it was written (:func:`tiff_frames`).

    ``where`` gives each frame's (series, page within the series) in file order; ``None`` where the
    frames are not one page each (e.g. a (T, H, W) array stored in one page's samples), which is
    then read whole."""

    count: int
    shape: tuple[int, int]
    dtype: np.dtype
    where: tuple[tuple[int, int], ...] | None
    pages: int = 1  # pages in the file, all series together


def tiff_frames(path: str | os.PathLike) -> TiffFrames:
    """The 2D sensor frames of a TIFF, in every layout tifffile writes.

    One series of N pages (``imwrite`` of a (T, H, W) stack), N series of one page each (a
    ``TiffWriter`` writing frame by frame, plain or OME), an ImageJ hyperstack (T, Z or C axes, all
    flattened in page order), or one frame. An RGB(A) frame of one page is one frame (its channels
    are checked by :func:`read_raw_image`).

    Raises
    ------
    ValueError
        A truncated or corrupt file, or series that disagree in frame shape or type.
    """
    import tifffile

    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tif:
            layout = [(tuple(series.shape), series.dtype, len(series.pages), series.axes) for series in tif.series]
            pages = len(tif.pages)
    except MemoryError:
        raise  # too large for this machine, not corrupt
    except Exception as exc:  # tifffile raises many types for truncated or corrupt files
        raise ValueError(f"{path.name}: cannot read the image (truncated or corrupt file?): {exc}") from exc
    if not layout:
        raise ValueError(f"{path.name}: cannot read the image (truncated or corrupt file?): no image in it")
    if len(layout) == 1 and len(layout[0][0]) == 3 and layout[0][3].endswith("S") and layout[0][0][-1] in (3, 4):
        shape, dtype, _, _ = layout[0]
        return TiffFrames(1, (int(shape[0]), int(shape[1])), np.dtype(dtype), ((0, 0),), pages)  # one colour frame
    frame_shape, frame_dtype = None, None
    where: list[tuple[int, int]] = []
    contiguous = True
    for index, (shape, dtype, n_pages, axes) in enumerate(layout):
        if axes.endswith("S") or len(shape) < 2:
            raise ValueError(f"{path.name}: series {index} has axes {axes!r} (shape {shape}); expected monochrome "
                             "sensor frames (..., Y, X)")
        if frame_shape is None:
            frame_shape, frame_dtype = shape[-2:], dtype
        elif shape[-2:] != frame_shape or dtype != frame_dtype:
            raise ValueError(f"{path.name}: series {index} holds {shape[-2:]} {dtype} frames, series 0 "
                             f"{frame_shape} {frame_dtype}; expected frames of one shape and type")
        count = int(np.prod(shape[:-2], dtype=np.int64))
        contiguous = contiguous and n_pages == count
        where += [(index, k) for k in range(count)]
    assert frame_shape is not None and frame_dtype is not None
    return TiffFrames(len(where), (int(frame_shape[0]), int(frame_shape[1])), np.dtype(frame_dtype),
                      tuple(where) if contiguous or len(layout) == 1 and len(where) == 1 else None, pages)


def read_raw_image(path: str | os.PathLike) -> np.ndarray:
    """Read a raw sensor frame (TIFF or PNG; uint8, uint16 or float) as a 2D array, dtype kept.

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    ValueError
        For an unknown suffix, a truncated or corrupt file, or an image that is not 2D
        (an RGB PNG is accepted only when its channels are equal).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"raw light-field file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in RAW_SUFFIXES:
        raise ValueError(f"{path.name}: unknown raw image type {suffix!r}; expected one of {RAW_SUFFIXES}")
    if suffix in (".tif", ".tiff"):
        held = tiff_frames(path)
        if held.count != 1:
            # tifffile.imread would return the first series alone (frames written one by one): never
            # read a time series as its first frame without a word
            raise ValueError(f"{path.name}: holds {held.count} frames of {held.shape[1]} x {held.shape[0]} px, a time "
                             "series; expected one 2D sensor frame (read a series with open_frames, or `reconstruct`)")
    try:
        if suffix in (".tif", ".tiff"):
            import tifffile

            image = tifffile.imread(path)
        else:
            import imageio.v3 as iio

            image = iio.imread(path, plugin="pillow")
    except MemoryError:
        raise  # too large for this machine, not corrupt
    except Exception as exc:  # tifffile/imageio raise many types for truncated or corrupt files
        raise ValueError(f"{path.name}: cannot read the image (truncated or corrupt file?): {exc}") from exc
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        rgb = image[..., :3]
        if not (np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2])):
            raise ValueError(f"{path.name}: a colour image; expected a monochrome sensor frame")
        image = rgb[..., 0]
    if image.ndim != 2:
        raise ValueError(f"{path.name}: expected a 2D sensor frame, got an array of shape {image.shape}")
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise ValueError(f"{path.name}: unsupported pixel type {image.dtype}")
    return image


def _read_rows(path: str, first: int, stop: int) -> np.ndarray:
    """Sensor rows ``first:stop`` of a one-frame TIFF, reading (near) only those rows: through a
    memory map when the pixels are stored uncompressed and contiguous, else through tifffile's
    zarr view of the file's strips or tiles."""
    import tifffile

    try:
        mapped = tifffile.memmap(path, mode="r")
    except ValueError:  # compressed or not contiguous
        import zarr

        with tifffile.imread(path, aszarr=True) as store:
            return np.asarray(zarr.open(store, mode="r")[first:stop])
    rows = np.array(mapped[first:stop])
    del mapped
    return rows


def lazy_raw_image(path: str | os.PathLike, rows_per_chunk: int = 64):
    """A raw sensor frame as a lazy dask array (H, W) whose chunks are blocks of rows: a task that
    needs a band of the frame reads that band from the file, not the frame.

    TIFF frames are read by rows (:func:`read_raw_image`'s checks are made on the file's header);
    a PNG, which cannot be read in parts, is read whole by the first task that needs it.

    Parameters
    ----------
    path : path-like
        A one-frame TIFF or PNG.
    rows_per_chunk : int
        Sensor rows per chunk.
    """
    import dask
    import dask.array as da

    path = Path(path)
    if isinstance(rows_per_chunk, bool) or int(rows_per_chunk) != rows_per_chunk or rows_per_chunk < 1:
        raise ValueError(f"rows_per_chunk must be a positive integer, got {rows_per_chunk!r}")
    if not path.is_file():
        raise FileNotFoundError(f"raw light-field file not found: {path}")
    if path.suffix.lower() not in (".tif", ".tiff"):
        image = read_raw_image(path)  # validates; read once here
        return da.from_array(image, chunks=(int(rows_per_chunk), -1))
    held = tiff_frames(path)
    shape, dtype = held.shape, held.dtype
    if held.count != 1 or held.pages != 1:
        raise ValueError(f"{path.name}: expected one 2D sensor frame in one page, got {held.count} frame(s) of "
                         f"{shape[1]} x {shape[0]} px in {held.pages} pages")
    if not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
        raise ValueError(f"{path.name}: unsupported pixel type {dtype}")
    read = dask.delayed(_read_rows, pure=True)
    bounds = list(range(0, shape[0], int(rows_per_chunk))) + [shape[0]]
    return da.concatenate([da.from_delayed(read(str(path), a, b), shape=(b - a, shape[1]), dtype=dtype)
                           for a, b in zip(bounds[:-1], bounds[1:])])


def _calibration_frame(name: str, frame, shape) -> np.ndarray:
    """A dark or white frame as float32, checked against the raw frame's shape and for NaN/inf."""
    frame = np.asarray(frame).astype(np.float32)
    if frame.shape != tuple(shape):
        raise ValueError(f"{name} frame has shape {frame.shape}; expected the raw frame's shape {tuple(shape)}")
    if not np.all(np.isfinite(frame)):
        raise ValueError(f"{name} frame contains NaN or inf pixels; expected finite values")
    return frame


def white_statistics(white: np.ndarray, dark: np.ndarray | None = None, white_floor: float = 0.05) -> tuple[float, float]:
    """(threshold, scale) of a white frame: pixels below ``threshold`` are gaps; lit pixels are
    divided by the white and multiplied by ``scale`` (the median lit white value)."""
    if not 0.0 <= white_floor < 1.0:
        raise ValueError(f"white_floor must be in [0, 1), got {white_floor}")
    white_f = np.asarray(white).astype(np.float32)
    if dark is not None:
        white_f -= np.asarray(dark).astype(np.float32)
        np.clip(white_f, 0.0, None, out=white_f)
    top = float(np.percentile(white_f, 99))
    if top <= 0:
        raise ValueError("white frame is dark everywhere (after dark subtraction); expected a lit flat field")
    threshold = white_floor * top
    return threshold, float(np.median(white_f[white_f > threshold]))


def correct_raw(
    raw: np.ndarray,
    dark: np.ndarray | None = None,
    white: np.ndarray | None = None,
    white_floor: float = 0.05,
    white_stats: tuple[float, float] | None = None,
) -> np.ndarray:
    """Dark-subtract and white-normalise a raw frame; returns float32, never modifies inputs.

    Parameters
    ----------
    raw : ndarray (H, W)
    dark : ndarray (H, W), optional
        Dark frame; ``raw - dark`` is clipped at 0 (unsigned integers would otherwise wrap).
    white : ndarray (H, W), optional
        White (radiometry) frame, dark-subtracted the same way; the result is divided by it and
        rescaled by its median over the lit pixels, so intensities stay in raw units.
    white_floor : float
        Pixels whose white value is below this fraction of the white's 99th percentile (the gaps
        between lenslets) are set to 0 instead of being divided by a number close to zero.
    white_stats : (threshold, scale), optional
        From :func:`white_statistics` of the whole white frame; pass it when correcting a band of a
        frame, so that every band uses the frame's statistics.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise ValueError(f"raw must be a 2D frame (H, W), got shape {raw.shape}")
    # float32 holds every 16-bit count exactly and halves the working set of a 2048 x 2048 frame
    out = raw.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"raw contains {int((~np.isfinite(out)).sum())} NaN or inf pixels; expected finite values")
    dark_f = None
    if dark is not None:
        dark_f = _calibration_frame("dark", dark, out.shape)
        brighter = float(np.mean(dark_f > out))
        if brighter > 0.5:
            warnings.warn(f"the dark frame is brighter than the raw frame on {100 * brighter:.1f} % of the pixels: is "
                          "it the right dark frame (or the raw and dark swapped)?", stacklevel=2)
        out -= dark_f
        np.clip(out, 0.0, None, out=out)
    if white is not None:
        white_f = _calibration_frame("white", white, out.shape)
        if dark_f is not None:
            not_brighter = float(np.mean(dark_f >= white_f))
            if not_brighter > 0.5:
                warnings.warn(f"the dark frame is at least as bright as the white frame on {100 * not_brighter:.1f} % "
                              "of the pixels: are the white and dark frames swapped?", stacklevel=2)
        threshold, scale = white_stats if white_stats is not None else white_statistics(white_f, dark_f, white_floor)
        if dark_f is not None:
            white_f -= dark_f
            np.clip(white_f, 0.0, None, out=white_f)
        lit = white_f > threshold
        white_f[~lit] = 1.0
        out /= white_f
        out *= scale
        out[~lit] = 0.0
    return out


@dataclass(frozen=True)
class LfcCalibration:
    """What napari-vlfe reads from a napari-LF ``.lfc`` file (HDF5), without unpickling anything."""

    setup: OpticalSetup
    n_s: int
    n_t: int
    n_u: int
    n_v: int
    pitch_x_px: float
    pitch_y_px: float
    rotation_deg: float
    reverse_coefficients: np.ndarray
    dark_frame: np.ndarray | None
    num_z_slices: int
    um_per_z_slice: float
    white_frame_name: str = ""  # /geometry calibration_image_filename: the radiometry frame it was fitted on


def read_lfc(path: str | os.PathLike, device_shape_px: tuple[int, int] | None = None) -> LfcCalibration:
    """Read geometry and optics from napari-LF's ``.lfc`` calibration (HDF5 attributes only).

    The ``psf_db`` dataset is a Python pickle and is never read. The linear terms of napari-LF's
    ``reverseCoefficients`` (lenslet index -> pixel) give the lattice vectors.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"napari-LF calibration not found: {path}")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path.name}: not a readable HDF5 .lfc file: {exc}") from None
    with h5:
        problems = []
        for group in ("geometry", "optics"):
            if group not in h5:
                problems.append(f"/{group}: missing group")
        if problems:
            raise ValueError(f"{path.name}: " + "; ".join(problems))
        geo, opt = h5["geometry"].attrs, h5["optics"].attrs
        need_geo = ["ns", "nt", "nu", "nv"]
        need_opt = ["objective_magnification", "objective_na", "medium_index", "ulens_pitch", "ulens_focal_length",
                    "pixel_size", "center_wavelength"]
        problems += [f"/geometry attribute {k}: missing" for k in need_geo if k not in geo]
        problems += [f"/optics attribute {k}: missing" for k in need_opt if k not in opt]
        if "reverseCoefficients" not in h5["geometry"]:
            problems.append("/geometry/reverseCoefficients: missing dataset")
        if problems:
            raise ValueError(f"{path.name}: " + "; ".join(problems))
        def integer(attrs, key, where, low=1):
            value = attrs[key]
            try:
                number = float(np.asarray(value).item())
            except (TypeError, ValueError):
                raise ValueError(f"{path.name}: {where} attribute {key} must be a whole number >= {low}, "
                                 f"got {value!r}") from None
            if not number.is_integer() or number < low:
                raise ValueError(f"{path.name}: {where} attribute {key} must be a whole number >= {low}, "
                                 f"got {np.asarray(value).item()!r}")
            return int(number)

        def number(attrs, key, where, default=None):
            value = attrs.get(key, default) if default is not None else attrs[key]
            try:
                result = float(np.asarray(value).item())
            except (TypeError, ValueError):
                raise ValueError(f"{path.name}: {where} attribute {key} must be a number, got {value!r}") from None
            if not np.isfinite(result) or result <= 0:
                raise ValueError(f"{path.name}: {where} attribute {key} must be a positive finite number, got {value!r}")
            return result

        n_s, n_t = integer(geo, "ns", "/geometry"), integer(geo, "nt", "/geometry")
        n_u, n_v = integer(geo, "nu", "/geometry"), integer(geo, "nv", "/geometry")
        reverse = np.asarray(h5["geometry/reverseCoefficients"])
        if reverse.ndim != 2 or reverse.shape[0] != 2 or reverse.shape[1] < 3 or not np.issubdtype(reverse.dtype, np.number):
            raise ValueError(f"{path.name}: /geometry/reverseCoefficients must be a (2, >= 3) array of numbers, "
                             f"got shape {reverse.shape} and dtype {reverse.dtype}")
        reverse = reverse.astype(np.float64)
        if not np.all(np.isfinite(reverse)):
            raise ValueError(f"{path.name}: /geometry/reverseCoefficients contains NaN or inf")
        dark = np.array(h5["radiometry/dark_frame"]) if "radiometry/dark_frame" in h5 else None
        if dark is not None and (dark.ndim != 2 or not np.issubdtype(dark.dtype, np.number)):
            raise ValueError(f"{path.name}: /radiometry/dark_frame must be a 2D image, got shape {dark.shape}")
        rs = h5["rayspread"].attrs if "rayspread" in h5 else {}
        pixel = number(opt, "pixel_size", "/optics")
        shape = device_shape_px or (dark.shape if dark is not None else (n_t * 16, n_s * 16))
        try:
            side = OpticalSide(
                objective=Objective(number(opt, "objective_magnification", "/optics"), number(opt, "objective_na", "/optics"),
                                    number(opt, "medium_index", "/optics"),
                                    number(opt, "tubelens_focal_length", "/optics", default=200.0)),
                microlens_array=MicrolensArray(number(opt, "ulens_pitch", "/optics"),
                                               number(opt, "ulens_focal_length", "/optics")),
                device=PixelDevice(pixel, int(shape[1]), int(shape[0]), "camera"),
                wavelength_nm=number(opt, "center_wavelength", "/optics"),
                name="imaging",
            )
        except ValueError as exc:
            raise ValueError(f"{path.name}: {exc}") from None
        step_s = reverse[:, 1]  # d(pixel x, pixel y) / d s
        step_t = reverse[:, 2]
        rotation = np.degrees(0.5 * (np.arctan2(step_s[1], step_s[0]) + np.arctan2(-step_t[0], step_t[1])))
        return LfcCalibration(
            setup=OpticalSetup(imaging=side, description=f"from napari-LF calibration {path.name}"),
            n_s=n_s, n_t=n_t, n_u=n_u, n_v=n_v,
            pitch_x_px=float(np.hypot(*step_s)), pitch_y_px=float(np.hypot(*step_t)), rotation_deg=float(rotation),
            reverse_coefficients=reverse, dark_frame=dark,
            num_z_slices=integer(rs, "num_z_slices", "/rayspread", low=0) if "num_z_slices" in rs else 0,
            um_per_z_slice=number(rs, "um_per_z_slice", "/rayspread") if "um_per_z_slice" in rs else 0.0,
            white_frame_name=str(np.asarray(geo.get("calibration_image_filename", "")).item() or ""),
        )


# -- finding the frames of a recording (napari-LF's folder layout) ------------------------------

_WHITE_HINTS = ("radiometry", "white", "flat")
_DARK_HINTS = ("dark",)


def _named_frame(folder: Path, named: str, exclude: Path | None = None) -> Path | None:
    """The file metadata names, or one with its stem and any raw-image extension, in ``folder``."""
    stem = Path(named).stem
    for candidate in [folder / named] + [folder / (stem + suffix) for suffix in RAW_SUFFIXES]:
        if candidate.is_file() and candidate != exclude:
            return candidate
    return None


def _find_frame(folder: Path, raw_path: Path, named: str | None, hints: tuple[str, ...], what: str):
    """The frame metadata names (any image extension), else the first image whose name holds a hint.
    Returns (path or None, what was looked for)."""
    tried = []
    if named:
        found = _named_frame(folder, named, exclude=raw_path)
        if found is not None:
            return found, ""
        tried.append(f"{named!r} (named in metadata.txt, any of {', '.join(RAW_SUFFIXES)})")
    images = [f for f in sorted(folder.iterdir()) if f.is_file() and f.suffix.lower() in RAW_SUFFIXES and f != raw_path]
    for other in images:
        if any(h in other.name.lower() for h in hints):
            return other, ""
    tried.append(f"an image ({', '.join(RAW_SUFFIXES)}) whose name contains {' or '.join(repr(h) for h in hints)}")
    return None, f"no {what} frame in {folder}: looked for " + "; then ".join(tried)


def find_raw_beside(metadata_path: str | os.PathLike) -> Path | None:
    """The raw frame napari-LF's metadata names (or a single non-white, non-dark image) beside it."""
    from napari_vlfe.core.optics.setup_io import napari_lf_hints

    metadata_path = Path(metadata_path)
    folder = metadata_path.parent
    named = napari_lf_hints(metadata_path).get("raw")
    found = _named_frame(folder, named) if named else None
    if found is not None:
        return found
    images = frames_in_folder(folder)
    return images[0] if len(images) == 1 else None


def frames_in_folder(folder: str | os.PathLike) -> list[Path]:
    """The light-field frames of a folder, in name order: its images that are not white or dark frames
    by name (``*radiometry*``, ``*white*``, ``*flat*``, ``*dark*``)."""
    return [f for f in sorted(Path(folder).iterdir()) if f.is_file() and f.suffix.lower() in RAW_SUFFIXES
            and not any(h in f.name.lower() for h in _WHITE_HINTS + _DARK_HINTS)]
