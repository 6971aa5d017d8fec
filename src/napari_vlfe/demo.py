"""The headless demo: every stage built so far, run on the shipped sample, written to ``out/``.

``make demo`` and ``napari-vlfe demo`` run :func:`run_demo`. Each stage writes its files and adds
a section to ``out/report.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._paths import sample_data_dir
from ._tables import format_markdown_table, sampling_rows, sampling_table_text
from .core._atomic import write_text_atomic
from .core.progress import ProgressCallback, report


@dataclass
class DemoContext:
    out: Path
    progress: ProgressCallback = None
    sections: list[str] = field(default_factory=list)
    timings: list[tuple[str, float]] = field(default_factory=list)
    state: dict = field(default_factory=dict)

    def section(self, title: str, body: str) -> None:
        self.sections.append(f"## {title}\n\n{body.strip()}\n")


def _stage_setup(ctx: DemoContext) -> None:
    from .core.setup_io import load_setup

    guv = sample_data_dir() / "guv"
    setup = load_setup(guv / "setup.json")
    ctx.state["setup"] = setup
    print(setup.description)
    print(sampling_table_text(setup))
    header, rows = sampling_rows(setup)
    ctx.section("Optical set-up and sampling (GUV sample)", setup.description + "\n\n" + format_markdown_table(header, rows))


def _stage_raw_nominal_grid(ctx: DemoContext) -> None:
    import tifffile

    from ._figures import raw_with_grid

    guv = sample_data_dir() / "guv"
    raw = tifffile.imread(guv / "Lightfield_GUVExperim1.tif").astype(np.float32)
    side = ctx.state["setup"].imaging
    pitch = side.lenslet_pitch_px
    # The nominal grid: pitch m/p from the optics, no rotation, centred on the sensor.
    n_y, n_x = int(raw.shape[0] // pitch), int(raw.shape[1] // pitch)
    cy, cx = (raw.shape[0] - 1) / 2, (raw.shape[1] - 1) / 2
    xs = cx + (np.arange(n_x) - (n_x - 1) / 2) * pitch
    ys = cy + (np.arange(n_y) - (n_y - 1) / 2) * pitch
    centres = np.stack(np.meshgrid(xs, ys), axis=-1)
    path = raw_with_grid(raw, centres, pitch, f"GUV raw light field with the nominal lenslet grid (m/p = {pitch:.3f} px)",
                         ctx.out / "raw_nominal_grid.png")
    ctx.section("Raw image", f"Raw GUV frame {raw.shape[1]} x {raw.shape[0]} px with the nominal {n_x} x {n_y} lenslet "
                f"grid (pitch m/p = {pitch:.3f} px): `{path.name}`.")


STAGES = [
    ("optical set-up", _stage_setup),
    ("raw image and nominal grid", _stage_raw_nominal_grid),
]


def run_demo(out: Path, progress: ProgressCallback = None) -> Path:
    """Run every demo stage; returns the path of the Markdown report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out=out, progress=progress)
    for i, (name, stage) in enumerate(STAGES):
        report(progress, i, len(STAGES), f"demo: {name}")
        start = time.perf_counter()
        stage(ctx)
        ctx.timings.append((name, time.perf_counter() - start))
    report(progress, len(STAGES), len(STAGES), "demo: done")
    timing_rows = [[name, f"{seconds:.3f}"] for name, seconds in ctx.timings]
    ctx.section("Run time", format_markdown_table(["stage", "seconds"], timing_rows))
    text = "# napari-vlfe demo report\n\nSample: GUV light field (credit MBL / napari-LF, BSD-3).\n\n" + "\n".join(ctx.sections)
    return write_text_atomic(out / "report.md", text)
