"""Records of a closed-loop session: every projected pattern with its time, exposure, targets and
set-up, as a session folder (OME-Zarr arrays + JSON) and as an NWB file.

A loop session folder (``save_loop_session``), written as one set: the folder is built beside its
target and renamed onto it, so a reader sees the old session or the new one, never a mix::

    loop.json                  format, records (one per pattern), set-up, grid, calibration fit
    setup.json                 both optical sides (napari-vlfe/setup)
    lenslet_grid.json          MLA1 on the camera
    calibration_T.npz          T (imaging rays x illumination rays, scipy.sparse)
    patterns.ome.zarr          (t, 1, H, W) uint8, the DMD images as projected
    raw_widefield.ome.zarr     (t, 1, H, W) camera frames under wide-field light
    raw_masked.ome.zarr        (t, 1, H, W) camera frames under each pattern
    zstack_widefield.ome.zarr  (t, z, y, x) reconstructions, um, placed at the grid's origin (NGFF
                               translation), with labels/classes: the E/N/O labels as the loop
                               followed them, an NGFF label image (image-label colours and names)
    zstack_masked.ome.zarr

(Version 1 sessions kept the labels as a plain image, labels.ome.zarr; they are still read.)

NWB (``export_nwb``), from NWB core types only (the decision and its evidence are in
docs/closed_loop.md): the DMD and the camera as ``Device``; one ``OptogeneticStimulusSite``
(excitation wavelength, the light-field illumination path); the patterns as an ``ImageSeries`` in
``stimulus`` (one frame per pattern, timestamped at its display); an ``OptogeneticSeries`` of the
power of each pattern (nominal laser power times the share of the lenslet block's mirrors that are
on); a ``photostimulation`` ``TimeIntervals`` table with one row per pattern (start, stop, pattern
index, exposure, targeted and spared object ids, predicted and measured contrast); and the camera
frames as ``ImageSeries`` in ``acquisition``.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.io.atomic import current_folder, recover_folder, staged_folder

__all__ = ["save_loop_session", "load_loop_session", "LoopSession", "export_nwb", "save_and_export",
           "is_loop_session",
           "save_device_calibration", "load_device_calibration"]

FORMAT = "napari-vlfe/closed-loop"
VERSION = 2
READ_VERSIONS = (1, 2)
LABELS_NAME = "classes"  # the label image of zstack_widefield.ome.zarr
_ARRAYS = ("patterns", "raw_widefield", "raw_masked", "zstack_widefield", "zstack_masked", "labels")


def _read_json(path: Path, what: str) -> dict:
    """A JSON index file as a dict; a bad file is a ValueError that names it."""
    from napari_vlfe.core.optics.setup_io import read_json

    value = read_json(path, what)
    if not isinstance(value, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def is_loop_session(path) -> bool:
    """Whether ``path`` is a closed-loop session folder (its ``loop.json`` names the format); a
    session an overwrite killed between its renames counts (:func:`~napari_vlfe.core.io.atomic.current_folder`)."""
    index = current_folder(path) / "loop.json"
    if not index.is_file():
        return False
    try:
        return json.loads(index.read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def save_loop_session(result, folder, *, started_at: dt.datetime | None = None, description: str = "") -> Path:
    """Write a :class:`~napari_vlfe.core.closed_loop.LoopResult` as a loop session folder; returns it."""
    from scipy import sparse

    from napari_vlfe.core.imaging.calibration import save_lenslet_grid
    from napari_vlfe.core.io.ome_zarr import write_ome_zarr
    from napari_vlfe.core.optics.sampling import OpticalSetup
    from napari_vlfe.core.optics.setup_io import save_setup

    folder = recover_folder(folder)  # an earlier save killed between its renames is finished (or undone) first
    if folder.exists() and not (folder.is_dir() and (is_loop_session(folder) or not any(folder.iterdir()))):
        raise ValueError(f"{folder} exists and is not a loop session (or an empty folder): not overwriting it")
    if not result.records:
        raise ValueError("the loop result holds no iteration")
    started_at = started_at or dt.datetime.now(dt.timezone.utc)
    if started_at.tzinfo is None:
        raise ValueError("started_at must carry a time zone (NWB needs one)")
    setup = result.setup
    grid = result.grid
    with staged_folder(folder) as staging:
        save_setup(OpticalSetup(setup.imaging, setup.illumination), staging / "setup.json")
        save_lenslet_grid(setup.lenslet_grid, staging / "lenslet_grid.json")
        sparse.save_npz(staging / "calibration_T.npz", setup.calibration.matrix.tocsr())
        imaging_pixel_um = setup.imaging.device.pixel_pitch_um / setup.imaging.objective.magnification
        dmd_pixel_um = setup.illumination.device.pixel_pitch_um / setup.illumination.objective.magnification
        interval = float(np.median(np.diff([r.start_s for r in result.records]))) if len(result.records) > 1 else 1.0
        spacing = {"patterns": (1.0, dmd_pixel_um, dmd_pixel_um), "raw_widefield": (1.0, imaging_pixel_um, imaging_pixel_um),
                   "raw_masked": (1.0, imaging_pixel_um, imaging_pixel_um)}
        from napari_vlfe.core.labels import CLASS_RGBA, CLASSES, LABEL_E, LABEL_N

        classes: dict = {value: CLASS_RGBA[value] for value in (LABEL_E, LABEL_N)}
        classes["names"] = {value: CLASSES[value] for value in (LABEL_E, LABEL_N)}
        for name in _ARRAYS:
            if name == "labels":
                continue  # an NGFF label image of the wide-field z-stacks (below)
            data = np.asarray(getattr(result, name))
            if name in spacing:
                data = data[:, None]  # (t, 1, y, x): a plane per time point
            volume = name.startswith("zstack")
            write_ome_zarr(staging / f"{name}.ome.zarr", data, spacing.get(name, grid.spacing_um),
                           time_interval_s=max(interval, 1e-6), pyramid_levels=1, name=name,
                           origin_um=grid.origin_um if volume else None,
                           labels={LABELS_NAME: (np.asarray(result.labels, np.uint8), classes)}
                           if name == "zstack_widefield" else None)
        index = {
            "format": FORMAT, "version": VERSION, "started_at": started_at.isoformat(), "description": description,
            "grid": {"shape": list(grid.shape), "spacing_um": list(grid.spacing_um), "origin_um": list(grid.origin_um)},
            "info": _jsonable(result.info),
            "strategy": setup.strategy, "n_iter": int(setup.n_iter), "measure_n_iter": int(setup.measure_n_iter),
            "effects": [e if isinstance(e, str) else e.name for e in setup.effects],
            "records": [_jsonable(asdict(r)) for r in result.records],
        }
        (staging / "loop.json").write_text(json.dumps(index, indent=2, allow_nan=True) + "\n", encoding="utf-8")
    return folder


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class LoopSession:
    """A saved loop session: its index (records, set-up) and its arrays (lazy dask arrays)."""

    folder: Path
    index: dict
    setup: object
    grid: VolumeGrid

    @property
    def records(self) -> list[dict]:
        return self.index["records"]

    def array(self, name: str):
        """One of the session's arrays at full resolution (a dask array)."""
        from napari_vlfe.core.io.ome_zarr import read_ome_zarr

        if name not in _ARRAYS:
            raise ValueError(f"name must be one of {_ARRAYS}, got {name!r}")
        if name == "labels" and self.index.get("version") != 1:
            from napari_vlfe.core.io.ome_zarr import read_ome_zarr_labels

            data = read_ome_zarr_labels(self.folder / "zstack_widefield.ome.zarr", LABELS_NAME)[0]
        else:
            data = read_ome_zarr(self.folder / f"{name}.ome.zarr").data  # refuses lost chunks, edited shapes
        if data.shape[0] != len(self.records):
            raise ValueError(f"{self.folder}: {name}.ome.zarr holds {data.shape[0]} frames, but loop.json records "
                             f"{len(self.records)} iterations; the session is incomplete")
        return data[:, 0] if name in ("patterns", "raw_widefield", "raw_masked") else data


def load_loop_session(folder) -> LoopSession:
    """Open a loop session folder (read only; one an overwrite killed between its renames is found
    where it lies: :func:`~napari_vlfe.core.io.atomic.current_folder`)."""
    from napari_vlfe.core.optics.setup_io import load_setup

    folder = current_folder(folder)
    if not is_loop_session(folder):
        raise ValueError(f"{folder} is not a napari-vlfe loop session (no loop.json of format {FORMAT!r})")
    index = _read_json(folder / "loop.json", "loop session index")
    if index.get("version") not in READ_VERSIONS:
        raise ValueError(f"{folder}: loop session version {index.get('version')!r}; this napari-vlfe reads "
                         f"{', '.join(map(str, READ_VERSIONS))}")
    g = index["grid"]
    grid = VolumeGrid(tuple(g["shape"]), tuple(g["spacing_um"]), tuple(g["origin_um"]))
    return LoopSession(folder, index, load_setup(folder / "setup.json"), grid)


def _decoded(session: LoopSession, name: str) -> np.ndarray:
    """A session array in memory; a chunk that cannot be decoded (truncated) is a ValueError naming it."""
    data = session.array(name)
    try:
        return np.asarray(data)
    except MemoryError:
        raise
    except Exception as exc:  # zarr's codecs raise RuntimeError and others for a truncated chunk
        raise ValueError(f"{session.folder / (name + '.ome.zarr')}: a chunk cannot be decoded (truncated or "
                         f"corrupt?): {exc}") from exc


#: keywords every export carries (more with ``keywords=``)
NWB_KEYWORDS = ("optogenetics", "volumetric light-field excitation", "light-field microscopy", "DMD",
                "closed loop")
_SEXES = ("M", "F", "U", "O")


def _check_subject(subject: dict | None) -> dict | None:
    """The NWB Subject fields DANDI requires (subject_id, species, sex, age), checked as DANDI does."""
    if subject is None:
        return None
    allowed = {"subject_id", "species", "sex", "age", "description", "strain", "genotype"}
    unknown = set(subject) - allowed
    if unknown:
        raise ValueError(f"subject has unknown fields {sorted(unknown)}; expected some of {sorted(allowed)}")
    subject = {k: str(v) for k, v in subject.items() if v is not None}
    if not subject.get("subject_id") or "/" in subject["subject_id"]:
        raise ValueError(f"subject_id must be a non-empty name without '/', got {subject.get('subject_id')!r}")
    if subject.get("sex", "U") not in _SEXES:
        raise ValueError(f"sex must be one of {_SEXES} (male, female, unknown, other), got {subject['sex']!r}")
    species = subject.get("species")
    if species is not None and not (species.startswith("http://purl.obolibrary.org/obo/NCBITaxon_")
                                    or (len(species.split()) >= 2 and species[0].isupper())):
        raise ValueError(f"species must be a Latin binomial ('Mus musculus') or an NCBI taxonomy URL, got {species!r}")
    age = subject.get("age")
    if age is not None and not (age.startswith("P") and any(c.isdigit() for c in age)):
        raise ValueError(f"age must be an ISO 8601 duration such as 'P90D' or 'P12W', got {age!r}")
    return subject


def _distinct_images(images: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """The distinct images of a stack, in the order first met, and each image's index among them.
    Images are grouped by a hash of their bytes and compared in full within a group: ``np.unique``
    with ``axis=0`` makes each row of a DMD image one structured field (two million of them) and
    took 28 s for ten images."""
    first_of: dict[bytes, list[int]] = {}
    distinct: list[np.ndarray] = []
    shown = np.empty(len(images), np.int64)
    for k, image in enumerate(images):
        group = first_of.setdefault(hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).digest(), [])
        index = next((i for i in group if np.array_equal(distinct[i], image)), None)
        if index is None:
            index = len(distinct)
            distinct.append(image)
            group.append(index)
        shown[k] = index
    return distinct, shown


def export_nwb(session, path, *, laser_power_mw: float = 1.0, subject_description: str | None = None,
               subject: dict | None = None, experimenter=None, institution: str | None = None,
               lab: str | None = None, keywords=()) -> Path:
    """Write a loop session (a folder or a :class:`LoopSession`) as an NWB file, atomically.

    ``laser_power_mw``: the laser power at the sample with every mirror on; the power of a pattern
    is that times the share of the lenslet block's mirrors it turns on (give the measured power;
    the default 1 mW is nominal and says so in the file).

    ``subject``: the NWB Subject (``subject_id``, ``species``, ``sex``, ``age`` as an ISO 8601
    duration, optional ``description``, ``strain``, ``genotype``): DANDI requires the first four.
    ``experimenter`` (a name or a list), ``institution``, ``lab`` and ``keywords`` (added to
    :data:`NWB_KEYWORDS`) go into the file's general metadata.

    The DMD patterns are an ``Images`` set (each distinct pattern once) with an ``IndexSeries`` of
    which one was shown when: the NWB model for stimulus templates, whatever the number of patterns.
    """
    from pynwb import NWBHDF5IO, NWBFile
    from pynwb.base import ImageReferences, Images
    from pynwb.epoch import TimeIntervals
    from pynwb.image import GrayscaleImage, ImageSeries, IndexSeries
    from pynwb.ogen import OptogeneticSeries, OptogeneticStimulusSite

    from napari_vlfe.core.io.atomic import atomic_path

    if not (isinstance(laser_power_mw, (int, float)) and np.isfinite(laser_power_mw) and laser_power_mw >= 0):
        raise ValueError(f"laser_power_mw must be a finite power >= 0 mW, got {laser_power_mw!r}")
    subject = _check_subject(subject)
    experimenters = [experimenter] if isinstance(experimenter, str) else list(experimenter or [])
    session = session if isinstance(session, LoopSession) else load_loop_session(session)
    index, setup = session.index, session.setup
    records = session.records
    started_at = dt.datetime.fromisoformat(index["started_at"])
    nwb = NWBFile(
        session_description=index.get("description") or "napari-vlfe closed loop: volumetric light-field excitation",
        identifier=str(uuid.uuid4()), session_start_time=started_at,
        experiment_description=(f"Closed loop (record, reconstruct, select, project, re-record), strategy "
                                f"{index['strategy']}, {len(records)} patterns; {setup.description or ''}").strip(),
        source_script="napari-vlfe export-nwb", source_script_file_name="napari_vlfe/core/io/loop_records.py",
        keywords=list(dict.fromkeys([*NWB_KEYWORDS, *map(str, keywords)])),
        **({"experimenter": experimenters} if experimenters else {}),
        **({"institution": institution} if institution else {}), **({"lab": lab} if lab else {}))
    dmd_shape = index["info"].get("dmd_shape")
    ill, img = setup.illumination, setup.imaging
    dmd = nwb.create_device(name="DMD", description=(
        f"DLPC900-driven DMD {dmd_shape[1]} x {dmd_shape[0]} mirrors behind MLA2 (pitch {ill.microlens_array.pitch_um:g} um, "
        f"f {ill.microlens_array.focal_length_um:g} um), {ill.objective.magnification:g}x/{ill.objective.numerical_aperture:g} "
        f"objective; controller: Texas Instruments DLPC900"))
    camera = nwb.create_device(name="LightFieldCamera", description=(
        f"camera behind MLA1 (pitch {img.microlens_array.pitch_um:g} um, f {img.microlens_array.focal_length_um:g} um), pixel "
        f"{img.device.pixel_pitch_um:g} um"))
    site = OptogeneticStimulusSite(
        name="light_field_excitation", device=dmd, excitation_lambda=float(ill.wavelength_nm),
        description=("4D illumination light field (DMD behind a microlens array) focused into the sample volume; "
                     "patterns computed from E/N/O labels by ray casting through the calibration T"),
        location="sample volume (3D targets, see the photostimulation table)")
    nwb.add_ogen_site(site)
    starts = np.array([r["start_s"] for r in records], dtype=np.float64)
    exposures_s = np.array([r["exposure_ms"] for r in records], dtype=np.float64) / 1000.0
    patterns = _decoded(session, "patterns")
    widefield = max(int(index["info"]["widefield_mirrors"]), 1)  # every mirror behind a lenslet
    power_w = laser_power_mw / 1000.0 * np.array([r["mirrors_on"] for r in records], np.float64) / widefield
    # power on at each display, off at the end of its exposure: two samples per pattern
    times = np.ravel(np.column_stack([starts, starts + exposures_s]))
    data = np.ravel(np.column_stack([power_w, np.zeros_like(power_w)]))
    nwb.add_stimulus(OptogeneticSeries(
        name="excitation_power", data=data, site=site, timestamps=times,
        description=(f"power at the sample: {laser_power_mw:g} mW (with every mirror on"
                     f"{', nominal: not measured' if laser_power_mw == 1.0 else ''}) times each pattern's share of "
                     "the mirrors on; 0 after its exposure")))
    # each distinct pattern once (in the order first shown), and which one was shown when
    distinct, shown = _distinct_images(patterns)
    templates = [GrayscaleImage(name=f"pattern_{k:04d}", data=image,
                                description="a DMD image as displayed (0 off, 255 on)") for k, image in enumerate(distinct)]
    library = Images(name="dmd_patterns", images=templates, description="the distinct DMD images the loop projected",
                     order_of_images=ImageReferences(name="order_of_images", data=templates))
    nwb.add_stimulus_template(library)
    nwb.add_stimulus(IndexSeries(
        name="dmd_pattern_shown", data=np.asarray(shown, np.uint32).ravel(), indexed_images=library, unit="N/A",
        timestamps=starts, description="which image of stimulus_template/dmd_patterns the DMD showed at each time"))
    for name, description in (("raw_widefield", "light field recorded under wide-field light before the pattern"),
                              ("raw_masked", "light field re-recorded under the pattern")):
        frames = _decoded(session, name)
        nwb.add_acquisition(ImageSeries(
            name=name, data=np.clip(np.rint(frames), 0, 65535).astype(np.uint16), unit="camera counts",
            timestamps=starts if name == "raw_masked" else np.maximum(starts - exposures_s, 0.0), device=camera,
            description=description))
    table = TimeIntervals(name="photostimulation", description="one row per projected pattern")
    for column, text in (("pattern_index", "frame of stimulus/dmd_patterns"),
                         ("exposure_ms", "how long the pattern was shown"),
                         ("targeted", "object ids lit (E)"), ("spared", "object ids kept dark (N)"),
                         ("mirrors_on", "mirrors on in the pattern"),
                         ("predicted_contrast", "mean excitation E / N predicted by the simulator"),
                         ("measured_contrast", "E / N from the re-recorded light field"),
                         ("measured_e", "excitation of E, fraction of wide-field"),
                         ("measured_n", "excitation of N, fraction of wide-field"),
                         ("shift_um", "accumulated (z, y, x) motion of the targets, um")):
        table.add_column(name=column, description=text, index=column in ("targeted", "spared"))
    for k, r in enumerate(records):
        table.add_row(start_time=float(starts[k]), stop_time=float(starts[k] + exposures_s[k]), pattern_index=k,
                      exposure_ms=float(r["exposure_ms"]), targeted=[int(i) for i in r["targeted"]],
                      spared=[int(i) for i in r["spared"]], mirrors_on=int(r["mirrors_on"]),
                      predicted_contrast=float(r["predicted_contrast"]), measured_contrast=float(r["measured_contrast"]),
                      measured_e=float(r["measured_e"]), measured_n=float(r["measured_n"]),
                      shift_um=[float(v) for v in r["shift_um"]])
    nwb.add_time_intervals(table)
    if subject is not None or subject_description:
        from pynwb.file import Subject

        fields = dict(subject or {"subject_id": "sample"})
        if subject_description and "description" not in fields:
            fields["description"] = subject_description
        nwb.subject = Subject(**fields)
    path = Path(path)
    with atomic_path(path) as tmp, NWBHDF5IO(str(tmp), "w") as io:
        io.write(nwb)
    return path



CALIBRATION_FORMAT = "napari-vlfe/calibration-T"


def save_and_export(result, folder, *, description: str = "", separate_process: bool = True) -> tuple[Path, Path]:
    """Save a loop's session into ``folder`` and export its NWB file beside it (``folder.nwb``);
    returns both paths.

    With ``separate_process`` (the default) the work runs in a spawned process: pynwb, hdmf and
    h5py hold Python's GIL for seconds at a time while they build and write the file, which froze a
    GUI thread beside the writing thread (docs/ui_responsiveness.md: 5 s stalls); a process of its
    own holds its own interpreter lock. The result is pickled to it (its arrays, some MB).
    """
    folder = Path(folder)
    if not separate_process:
        session = save_loop_session(result, folder, description=description)
        return session, export_nwb(folder, folder.with_suffix(".nwb"))
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(save_and_export, result, folder, description=description, separate_process=False).result()


def save_device_calibration(measured, lenslet_grid, setup, folder) -> Path:
    """Write a calibration T measured through the devices (a
    :class:`~napari_vlfe.core.closed_loop.DeviceCalibration`) as one set: T, the decoded ray of each
    imaging ray, MLA1's lenslet grid, the set-up, the fitted misalignment and the timings."""
    from scipy import sparse

    from napari_vlfe.core.illumination.structured_light import fit_misalignment
    from napari_vlfe.core.imaging.calibration import save_lenslet_grid
    from napari_vlfe.core.optics.setup_io import save_setup

    folder = recover_folder(folder)  # an earlier save killed between its renames is finished (or undone) first
    if folder.exists() and not (folder.is_dir() and ((folder / "calibration.json").is_file() or not any(folder.iterdir()))):
        raise ValueError(f"{folder} exists and is not a calibration folder (or an empty one): not overwriting it")
    calibration = measured.calibration
    with staged_folder(folder) as staging:
        sparse.save_npz(staging / "calibration_T.npz", calibration.matrix.tocsr())
        np.save(staging / "decoded.npy", calibration.decoded)
        save_lenslet_grid(lenslet_grid, staging / "lenslet_grid.json")
        save_setup(setup, staging / "setup.json")
        index = {"format": CALIBRATION_FORMAT, "version": 1,
                 "imaging_rays": [calibration.imaging.n_directions, calibration.imaging.n_t, calibration.imaging.n_s],
                 "illumination_rays": [calibration.illumination.n_directions, calibration.illumination.n_t,
                                       calibration.illumination.n_s],
                 "fraction_mapped": calibration.fraction_mapped, "fitted_misalignment": _jsonable(asdict(fit_misalignment(calibration))),
                 "n_patterns": measured.n_patterns, "upload_s": measured.upload_s, "capture_s": measured.capture_s,
                 "decode_s": measured.decode_s, "camera_bound_s": measured.camera_bound_s}
        (staging / "calibration.json").write_text(json.dumps(index, indent=2) + "\n", encoding="utf-8")
    return folder


def load_device_calibration(folder):
    """(lenslet_grid, CalibrationResult) of a folder written by :func:`save_device_calibration`."""
    from scipy import sparse

    from napari_vlfe.core.illumination.structured_light import CalibrationResult
    from napari_vlfe.core.imaging.calibration import load_lenslet_grid
    from napari_vlfe.core.optics.rays import RayBundle
    from napari_vlfe.core.optics.setup_io import load_setup

    folder = current_folder(folder)
    index_path = folder / "calibration.json"
    if not index_path.is_file():
        raise ValueError(f"{folder} holds no calibration.json (write one with napari-vlfe calibrate-devices)")
    index = _read_json(index_path, "calibration index")
    if index.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{index_path} is not a napari-vlfe calibration (format {index.get('format')!r})")
    setup = load_setup(folder / "setup.json")
    bundles = []
    for key, side in (("imaging_rays", setup.imaging), ("illumination_rays", setup.illumination)):
        counts = index.get(key)
        if not (isinstance(counts, list) and len(counts) == 3 and all(isinstance(n, int) for n in counts)):
            raise ValueError(f"{index_path}: {key} must be [directions per axis, lenslet rows, lenslet columns], "
                             f"got {counts!r}")
        bundles.append(RayBundle(side, *counts))
    imaging, illumination = bundles
    try:
        matrix = sparse.load_npz(folder / "calibration_T.npz").tocsr()
    except FileNotFoundError:
        raise
    except Exception as exc:  # numpy and zipfile raise many types for a file that is not a sparse npz
        raise ValueError(f"{folder / 'calibration_T.npz'}: not a sparse matrix written by calibrate-devices "
                         f"(truncated or another file?): {exc}") from exc
    if matrix.shape != (imaging.n_rays, illumination.n_rays):
        raise ValueError(f"{folder}: T is {matrix.shape}; the rays it names are {imaging.n_rays} x {illumination.n_rays}")
    return load_lenslet_grid(folder / "lenslet_grid.json"), CalibrationResult(
        matrix, np.load(folder / "decoded.npy"), illumination, imaging)
