"""DMD pattern encoding benchmark: time to pack and encode 1920 x 1080 binary patterns, the encoded size
against two independent encoders, HID reports per image and the upload time they imply.

Run: ``.venv/bin/python -m benchmarks.dmd_encoding`` (writes docs/dmd_benchmark.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.illumination.masks import compute_mask
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.mla2 import Mla2Geometry, mask_to_frame
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.simulation.samples import paper_fig2_grid, random_sphere_labels
from napari_vlfe.device import protocol as p

from ._common import DOCS, machine, measure

# Full-speed USB HID: one 64-byte interrupt report per 1 ms frame and direction.
REPORT_PERIOD_S = 1e-3
GOLDEN = Path(__file__).resolve().parents[1] / "tests" / "data" / "dlpc900-golden"
TARGET_MS = {"mask": 20.0, "random": 40.0, "24 masks": 60.0}


def reports_for(blob_size: int) -> int:
    """HID reports to upload one image: the init message, chunks of at most 504 bytes (each one
    message of header + command + count + data), and one reply report per message."""
    chunks = -(-blob_size // p.MAX_IMAGE_CHUNK)
    per_chunk = -(-(4 + 2 + 2 + p.MAX_IMAGE_CHUNK) // p.REPORT_SIZE)
    return 1 + 1 + chunks * (per_chunk + 1)


def runs_and_line_copies_size(image: np.ndarray) -> int:
    """Size of the stream of a repeat-only encoder with whole-line copies, the scheme of mcSIM's
    DLP6500 driver and of this project's first version (written here, separately, for the count)."""
    packed = (image[..., 0].astype(np.uint32) << 16) | (image[..., 1].astype(np.uint32) << 8) | image[..., 2]
    size = 3  # end of image
    for y in range(packed.shape[0]):
        row = packed[y]
        if y > 0 and np.array_equal(row, packed[y - 1]):
            size += 2 + (1 if row.size < 128 else 2)
            continue
        starts = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
        lengths = np.diff(np.append(starts, row.size))
        size += int(np.sum(np.where(lengths < 128, 1, 2))) + 3 * lengths.size
    return size


def main() -> None:
    setup = paper_60x_setup()
    rays = RayBundle.from_side(setup.illumination)
    geometry = Mla2Geometry(rays, (1080, 1920), setup.illumination.lenslet_pitch_px)
    grid = paper_fig2_grid(setup.imaging, setup.illumination)
    index = geometry.pixel_rays()
    cases = {}
    for name, fraction in (("S2 mask, sparse scene (0.16 %)", 0.0016), ("S2 mask, dense scene (12.25 %)", 0.1225)):
        mask = compute_mask(random_sphere_labels(grid, fraction, seed=1), grid, rays, "S2", predict=False).mask
        cases[name] = (mask_to_frame(mask, geometry, 0.5, index)[None], TARGET_MS["mask"])
    cases["random pixels (worst case)"] = (np.random.default_rng(0).random((1, 1080, 1920)) > 0.5, TARGET_MS["random"])
    # 24 different masks: S2 of 24 dense scenes drawn with different seeds
    cases["24 different S2 masks in one image (dense)"] = (np.stack([
        mask_to_frame(compute_mask(random_sphere_labels(grid, 0.1225, seed=100 + k), grid, rays, "S2",
                                   predict=False).mask, geometry, 0.5,
                      index) for k in range(24)]), TARGET_MS["24 masks"])
    stored = np.load(GOLDEN / "twentyfour_patterns_1920x1080_patterns.npz")
    golden_patterns = np.unpackbits(stored["patterns"], axis=-1, count=int(stored["shape"][-1])).astype(bool)
    cases["24 reference patterns (dlpc900-golden)"] = (golden_patterns, None)
    golden_blob = (GOLDEN / "twentyfour_patterns_1920x1080.splash").read_bytes()
    rows, verdicts = [], []
    for name, (frames, target) in cases.items():
        image = p.pack_patterns(frames)
        _, t_pack, _ = measure(lambda f=frames: p.pack_patterns(f), 5)
        blob, t_total, _ = measure(lambda f=frames: p.splash_image(p.pack_patterns(f)), 5)
        body = len(blob) - 48
        runs = runs_and_line_copies_size(image)
        golden = f"{len(golden_blob) - 48:,}" if target is None else "-"
        n_reports = reports_for(len(blob))
        rows.append([name, f"{frames.shape[0]}", f"{1e3 * t_pack:.1f}", f"{1e3 * t_total:.1f}", f"{body:,}",
                     f"{runs:,}", golden, f"{100 * len(blob) / (1920 * 1080 * 3):.2f} %", f"{n_reports:,}",
                     f"{n_reports * REPORT_PERIOD_S:.2f}"])
        if target is not None:
            verdicts.append(f"{name}: {1e3 * t_total:.1f} ms against {target:g} ms, "
                            f"{'met' if 1e3 * t_total <= target else 'not met'}; stream {body:,} bytes against "
                            f"{runs:,} for repeats and line copies ({'no larger' if body <= runs else 'LARGER'})")
    per_chunk = -(-(4 + 2 + 2 + p.MAX_IMAGE_CHUNK) // p.REPORT_SIZE)
    golden_body = len(golden_blob) - 48
    ours_golden = int(rows[-1][4].replace(",", ""))
    text = f"""# DMD pattern encoding

Generated by `python -m benchmarks.dmd_encoding` on {machine()}; times are medians of 5 after a
warm-up. A pattern image packs up to 24 binary patterns (pattern k in bit k of the 24-bit pixel value,
DLPU018) into a 1920 x 1080 24-bit image, compressed with the DLPC900's enhanced run-length encoding
behind the 48-byte header (a numba kernel packs in parallel over rows; another encodes the lines in
parallel, choosing per pixel a copy from the line above, a repeat or an uncompressed run). Masks: S2 of
the paper-scale scenes through MLA2 (300 um lenslets, {setup.illumination.lenslet_pitch_px:.2f} DMD pixels
each) on the DLP6500's 1920 x 1080 mirrors, and the 24 patterns of the independent reference set
(`tests/data/dlpc900-golden`).

{format_markdown_table(["frames", "patterns", "pack (ms)", "pack + encode (ms)", "encoded bytes",
                        "repeats + line copies (bytes)", "reference encoder (bytes)", "of raw 24-bit", "HID reports",
                        "upload at USB 1.1 HID (s)"], rows)}

Against the targets (encode <= {TARGET_MS['mask']:g} ms for sparse and dense masks, <= {TARGET_MS['random']:g} ms for
random pixels, <= {TARGET_MS['24 masks']:g} ms to pack and encode 24 masks; streams no larger than a repeat-and-copy
encoder):

""" + "\n".join(f"- {v}" for v in verdicts) + f"""

On the reference set the stream is {ours_golden:,} bytes against the independent encoder's {golden_body:,}
({100 * ours_golden / golden_body:.1f} %). "Repeats + line copies" is the size of a stream that uses only
repeats and whole-line copies (mcSIM's DLP6500 driver and this project's first version), counted by a
separate function in the benchmark. Reports: each {p.MAX_IMAGE_CHUNK}-byte chunk of image data travels as
one message of {per_chunk} reports of {p.REPORT_SIZE} bytes plus one reply report; full-speed HID moves one
report per {1e3 * REPORT_PERIOD_S:g} ms, which gives the upload column.
"""
    write_text_atomic(DOCS / "dmd_benchmark.md", text)
    print(text)


if __name__ == "__main__":
    main()
