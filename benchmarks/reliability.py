"""``python -m benchmarks.reliability``: the bad-input and fault suite, counted by class from the
tests pytest collects, and the silent or hanging cases of the reliability issue with the test that
now holds each (writes docs/reliability.md)."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

from benchmarks._common import DOCS
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.io.atomic import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
CLASSES = {
    "tests/reliability/test_bad_setup_files.py": "set-up files (JSON, napari-LF metadata.txt)",
    "tests/reliability/test_bad_scene_files.py": "scene files and the simulator's bounds",
    "tests/reliability/test_bad_cli.py": "command line (one line, exit 2, no traceback)",
    "tests/reliability/test_bad_lfc_and_frames.py": ".lfc calibrations, raw / dark / white frames",
    "tests/reliability/test_bad_api_and_device.py": "public API and DMD parameters",
    "tests/reliability/test_fuzz_readers.py": "random bytes and JSON into every reader (hypothesis)",
    "tests/core/io/test_session.py": "sessions (SIGKILL during saves, validation on save and load)",
    "tests/device/test_driver.py": "the DMD driver against the virtual DLPC900 (lost replies, unplugs, failed uploads)",
    "tests/core/io/test_atomic.py": "folder and file writes killed at each rename; live writers' folders kept",
    "tests/core/io/test_kills_between_renames.py": "50 overwrites killed between their renames (OME-Zarr, loop sessions)",
    "tests/core/io/test_ome_zarr.py": "OME-Zarr stores: lost chunks, edited shapes",
    "tests/core/io/test_loop_records.py": "loop sessions and their NWB export: lost and truncated chunks",
    "tests/core/imaging/test_series.py": "time series: every multi-page TIFF layout, refusals",
}
SILENT_CASES = [
    ("session save atomic per file, not as a set (mixes after a kill)",
     "test_session.py::test_a_save_killed_at_any_moment_leaves_the_old_or_the_new_session_whole"),
    ("load_session accepts labels of another shape", "test_session.py::test_load_names_the_file_and_the_field"),
    ("save_session accepts a mask of the wrong shape", "test_session.py::test_save_validates_before_writing"),
    ("labels -1 and 258 saved as 255 and 2", "test_session.py::test_save_validates_before_writing"),
    ("a mask with one NaN ray makes every voxel NaN", "test_bad_scene_files.py::test_a_mask_with_one_nan_ray_is_refused"),
    ("scattering extinction NaN passes", "test_bad_scene_files.py::test_scattering_nan_is_refused_in_the_api_too"),
    ("CLI exit 0 with NaN written into *_metrics.json",
     "test_bad_cli.py::test_simulate_nan_extinction_exits_2_and_writes_no_json"),
    ("scene named '../escaped' writes outside --out", "test_bad_cli.py::test_a_scene_name_cannot_write_outside_out"),
    ("mask_to_frame(threshold=nan) gives an all-off frame", "test_bad_api_and_device.py::test_bad_api_input[api-21]"),
    ("scattering blur 1e4 um/um hangs for minutes", "test_bad_scene_files.py::test_a_huge_blur_is_an_error_not_a_hang"),
    # round 2 (issue 34)
    ("start() after a failed upload plays old, new and half-written patterns",
     "test_driver.py::test_start_is_refused_after_a_failed_upload_until_a_complete_one"),
    ("float frames holding NaN upload with every NaN pixel on",
     "test_bad_api_and_device.py::test_bad_device_parameters_send_nothing[device-10]"),
    ("float frames 0.3 / 7.5 uploaded as binary", "test_bad_api_and_device.py::test_bad_api_input[api-30]"),
    ("a NaN or uint16 300 SLM image through setSLMImage shows another grey",
     "test_bad_api_and_device.py::test_slm_images_are_checked_before_pymmcore_plus_casts_them"),
    ("target_feasibility accepts a NaN S2 mask", "test_bad_api_and_device.py::test_bad_api_input[api-40]"),
    ("scale_to_budgets returns NaN for a NaN mask", "test_bad_api_and_device.py::test_bad_api_input[api-39]"),
    ("a mask of 3.0 thresholded by mask_to_frame", "test_bad_api_and_device.py::test_bad_api_input[api-27]"),
    ("a TIFF written page by page read as its first frame (reconstruct exit 0)",
     "test_series.py::test_every_multi_page_layout_is_read_as_its_frames"),
    ("lost OME-Zarr chunks and an edited shape read as zeros",
     "test_ome_zarr.py::test_lost_chunks_and_edited_shapes_are_refused_never_read_as_zeros"),
    ("export-nwb writes a lost pattern chunk as an all-zero pattern",
     "test_loop_records.py::test_export_refuses_a_session_with_a_lost_pattern_chunk"),
    ("killed between the two renames: the record lost under its name (50 kills)",
     "test_kills_between_renames.py::test_ome_zarr_series_overwrites_killed_between_the_renames"),
    ("killed loop-session overwrite between the renames",
     "test_kills_between_renames.py::test_loop_session_overwrites_killed_between_the_renames"),
    ("killed writers' temporary files and staging folders never removed",
     "test_atomic.py::test_a_killed_file_writers_temporary_file_is_removed_by_the_next_write"),
]


def main() -> None:
    import tests.core.io.test_kills_between_renames as kills

    collected = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                                *CLASSES], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    ids = [line for line in collected.splitlines() if "::" in line]
    counts = Counter(line.split("::")[0] for line in ids)
    rows = [[description, f"`{path}`", str(counts.get(path, 0))] for path, description in CLASSES.items()]
    total = sum(counts.get(path, 0) for path in CLASSES)
    names = {line.split("/")[-1] for line in ids}
    silent = [[case, f"`{test}`", "yes" if any(n.startswith(test) for n in names) else "MISSING"]
              for case, test in SILENT_CASES]
    text = f"""# Reliability: bad input, faults and kills

Generated by `python -m benchmarks.reliability` from the tests pytest collects (each case asserts the
error type and that its message names the field or the file). `make test` runs them all.

{format_markdown_table(["class", "tests", "cases"], rows)}

{total} cases in all. The fuzz tests each run 60 random inputs per property (hypothesis): random bytes
as set-up, scene, session and pattern-image files, random JSON as set-ups, scenes and session indexes;
the only exceptions allowed are ValueError (and its subclasses SetupError, SessionError) and
FileNotFoundError, and no NaN comes out.

The kill test saves a 4-mask session over a 3-mask one in a forked child and SIGKILLs it at a random
moment within 1.3 times a save's duration, 60 times; every load afterwards is the whole old or the
whole new session (never a mix), and the next save removes what the killed ones left.

Overwrites killed between their two renames (the old record moved aside, the new one complete but
not yet under the name: the moment that lost records before), {kills.OME_ZARR_TRIALS + kills.LOOP_TRIALS}
times ({kills.OME_ZARR_TRIALS} OME-Zarr series, {kills.LOOP_TRIALS} loop sessions): every read finds the
whole new record where it lies (`current_folder`, read-only), the next write finishes the swap, and
nothing is left beside the record. A write killed at each of its three renames leaves one whole
record (`test_atomic.py`); leftovers carry their writer's process id, so a live writer's are kept
and a dead one's removed (temporary files of single-file writes too).

Command-line errors: every option is checked before any work (counts, finite ranges, memory
sizes, depth strings, options that apply only to a real set-up, output folders before device
work); usage errors, library errors (a garbage Micro-Manager configuration, a calibration T that
is not an npz, corrupt zarr metadata, a truncated chunk) and bad files are one line on stderr with
exit status 2, without pymmcore-plus's discovery log or library warnings before it.

## The silent or hanging cases of both rounds, each now a test

Silent or hanging cases without a test (BAD): {sum(row[2] == "MISSING" for row in silent)} of {len(silent)}.
`make test` runs every one of them.

{format_markdown_table(["case", "test", "collected"], silent)}
"""
    print(write_text_atomic(DOCS / "reliability.md", text))


if __name__ == "__main__":
    main()
