"""DMD upload benchmark: HID reports and time per pattern kind through the real driver and the virtual
DLPC900, with and without replies to image chunks, and what showing a stored sequence again costs.

Run: ``.venv/bin/python -m benchmarks.dmd_upload`` (writes docs/dmd_upload.md).

Every count is read from the virtual controller's side (the reports it received, the replies it
sent); times are medians of 3. The full-speed estimate puts one 64-byte report in each 1 ms USB
frame, one direction at a time (the driver waits for each reply before the next message).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.illumination.masks import compute_mask
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.mla2 import Mla2Geometry, mask_to_frame
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.simulation.samples import paper_fig2_grid, random_sphere_labels
from napari_vlfe.device import DLPC900Driver, VirtualBackend, VirtualDLPC900
from napari_vlfe.device import protocol as p
from napari_vlfe.device.frames import mask_to_dmd_frames

from ._common import DOCS, machine

FRAME_S = 1e-3  # a full-speed USB frame: one interrupt report per endpoint
REPEATS = 3


def pattern_kinds() -> dict[str, tuple[np.ndarray, list[int]]]:
    """Frames and exposures of each pattern kind, on the DLP6500 (1080 x 1920)."""
    setup = paper_60x_setup()
    rays = RayBundle.from_side(setup.illumination)
    geometry = Mla2Geometry(rays, (1080, 1920), setup.illumination.lenslet_pitch_px)
    grid = paper_fig2_grid(setup.imaging, setup.illumination)
    index = geometry.pixel_rays()
    masks = {fraction: compute_mask(random_sphere_labels(grid, fraction, seed=1), grid, rays, "S2",
                                    predict=False).mask for fraction in (0.0016, 0.1225)}
    kinds = {
        "binary S2 mask, sparse scene": (mask_to_frame(masks[0.0016], geometry, 0.5, index)[None], [10_000]),
        "binary S2 mask, dense scene": (mask_to_frame(masks[0.1225], geometry, 0.5, index)[None], [10_000]),
    }
    # a continuous mask: the dense scene's S2 rays at random grey levels, 6 bit planes of one 10 ms exposure
    grey = masks[0.1225] * np.random.default_rng(2).random(masks[0.1225].shape).astype(np.float32)
    frames, exposures = mask_to_dmd_frames(grey, rays, (1080, 1920), exposure_us=10_000, bit_depth=6)
    kinds["grey mask, 6 bit planes (dense scene)"] = (frames, [int(e) for e in exposures])
    many = np.stack([mask_to_frame(compute_mask(random_sphere_labels(grid, 0.1225, seed=100 + k), grid, rays, "S2",
                                                predict=False).mask, geometry, 0.5, index) for k in range(24)])
    kinds["24 binary masks (dense scenes)"] = (many, [10_000] * 24)
    return kinds


def _count(device: VirtualDLPC900, action) -> tuple[float, int, int, int]:
    """(seconds, OUT reports received, IN reports sent, messages) of one action."""
    out0, msg0 = device.reports_received, device.messages_received
    replies0 = sum(1 for _, flags, _ in device.log if flags & p.FLAG_REPLY)
    start = time.perf_counter()
    action()
    seconds = time.perf_counter() - start
    replies = sum(1 for _, flags, _ in device.log if flags & p.FLAG_REPLY) - replies0
    return seconds, device.reports_received - out0, replies, device.messages_received - msg0


def measure_kind(frames: np.ndarray, exposures: list[int], chunk_replies: bool) -> dict:
    device = VirtualDLPC900()
    times, counts = [], None
    with DLPC900Driver(backend=VirtualBackend(device), timeout_ms=50, chunk_replies=chunk_replies) as driver:
        for k in range(REPEATS):
            name = f"kind{k}"
            seconds, out, replies, messages = _count(
                device, lambda n=name: driver.upload_sequence(frames, exposures, name=n))
            times.append(seconds)
            counts = (out, replies, messages)
            driver.forget_sequence(name)
        driver.upload_sequence(frames, exposures, name="stored")
        driver.upload_sequence(np.zeros_like(frames[:1]), [10_000], name="other")
        show_times, show = [], None
        for _ in range(REPEATS):
            seconds, out, replies, messages = _count(device, lambda: driver.select_sequence("stored"))
            show_times.append(seconds)
            show = (out, replies, messages)
        driver.start()
        assert all(np.array_equal(a, b) for a, b in zip(device.displayed_sequence(), frames))
    out, replies, messages = counts
    return {"patterns": len(frames), "out": out, "in": replies, "messages": messages,
            "virtual_s": statistics.median(times), "full_speed_s": (out + replies) * FRAME_S,
            "show_out": show[0], "show_in": show[1], "show_virtual_s": statistics.median(show_times),
            "show_full_speed_s": (show[0] + show[1]) * FRAME_S}


def main(docs=DOCS) -> str:
    kinds = pattern_kinds()
    rows, results = [], {}
    for name, (frames, exposures) in kinds.items():
        for replies in (True, False):
            r = measure_kind(frames, exposures, replies)
            results[(name, replies)] = r
            rate = (r["out"] + r["in"]) / r["virtual_s"]
            rows.append([name, "yes" if replies else "no (error code per image)", f"{r['patterns']}",
                         f"{r['out']:,}", f"{r['in']:,}", f"{r['virtual_s']:.3f}", f"{rate:,.0f}",
                         f"{r['full_speed_s']:.2f}", f"{r['show_out'] + r['show_in']}",
                         f"{r['show_full_speed_s'] * 1e3:.0f}",
                         f"{r['full_speed_s'] / r['show_full_speed_s']:,.0f}x"])
    table = format_markdown_table(
        ["pattern kind", "chunk replies", "patterns", "OUT reports", "IN reports", "virtual path (s)",
         "virtual reports/s", "full-speed HID (s)", "stored: reports", "stored: full-speed (ms)",
         "saved by storing"], rows)
    dense = results[("binary S2 mask, dense scene", True)]
    dense_off = results[("binary S2 mask, dense scene", False)]
    text = "\n".join([
        "# DMD uploads: reports, time, and what stored sequences save", "",
        f"Generated by `python -m benchmarks.dmd_upload` on {machine()}. Each pattern kind is uploaded as a "
        "pattern-on-the-fly sequence through `DLPC900Driver` and pyusb to the virtual DLPC900 "
        f"(`device/virtual.py`, which decodes every image); counts are the reports the controller received "
        f"(OUT) and the replies it sent (IN); times are medians of {REPEATS}. \"Virtual path\" is this "
        "machine's encoder, pyusb and the virtual controller's decoder without a USB wire; \"full-speed HID\" "
        f"puts each report in its own {FRAME_S * 1e3:g} ms USB frame, one direction at a time, as the DLPC900's full-speed "
        "HID interface allows (the driver waits for each reply before the next message). \"Stored\" is "
        "`select_sequence` on a sequence uploaded earlier under a name (its images kept in the controller's "
        "pattern memory, another sequence uploaded after it): the display mode, one LUT definition per "
        "pattern and the LUT configuration, no image data.", "",
        table, "",
        f"A dense binary mask takes {dense['full_speed_s']:.2f} s at full speed with a reply to every chunk and "
        f"{dense_off['full_speed_s']:.2f} s without (one error-code read per image instead); showing it again "
        f"from the pattern memory takes {dense['show_out'] + dense['show_in']} reports, "
        f"{dense['show_full_speed_s'] * 1e3:.0f} ms. Bit planes of one grey mask share one 24-bit image, so a "
        "grey mask costs about what its planes' encoded bytes cost, not six uploads.", "",
        f"The pattern memory holds {p.DMD_MODELS[1].max_lut_entries} binary patterns in 24-bit images "
        f"({p.DMD_MODELS[1].max_images} on the DLP6500); `show_frames` "
        "(the dock's upload and the Micro-Manager SLM) recognises frames it uploaded before and forgets the "
        "least recently shown sequence when a new one does not fit. Sequences stay in the controller's RAM: "
        "a power cycle clears them (flash storage needs a firmware image, not done here).", "",
    ])
    return str(write_text_atomic(docs / "dmd_upload.md", text))


if __name__ == "__main__":
    print(f"wrote {main()}")
