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


def _stage_guv_imaging(ctx: DemoContext) -> None:
    from ._figures import perspective_montage, raw_with_grid, volume_montage
    from .core.calibration import save_lenslet_grid
    from .core.lightfield import perspective_views
    from .core.pipeline import DEFAULT_RL_ITERATIONS, open_raw_lightfield, reconstruct
    from .core.volume_io import write_ome_tiff

    sample = open_raw_lightfield(sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif")
    side = sample.setup.imaging
    result = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, progress=ctx.progress)
    grid = result.lenslet_grid
    save_lenslet_grid(grid, ctx.out / "guv_lenslet_grid.json")
    raw_with_grid(sample.white.astype(np.float32), grid.centres_xy(), grid.pitch_px,
                  f"GUV white image with the fitted grid: pitch {grid.pitch_x_px:.3f} x {grid.pitch_y_px:.3f} px, "
                  f"rotation {grid.rotation_deg:+.3f} deg, residual {grid.residual_px:.3f} px",
                  ctx.out / "guv_calibration.png", rotation_deg=grid.rotation_deg)
    raw_with_grid(sample.raw.astype(np.float32), grid.centres_xy(), grid.pitch_px,
                  "GUV raw light field with the fitted lenslet grid", ctx.out / "guv_raw_grid.png",
                  rotation_deg=grid.rotation_deg)
    perspective_montage(perspective_views(result.lightfield), ctx.out / "guv_perspective_views.png",
                        title="GUV perspective views L[v, u], every 2nd direction (blank: outside the NA)")
    write_ome_tiff(result.focal_stack, ctx.out / "guv_focal_stack.ome.tif", "GUV focal stack")
    write_ome_tiff(result.zstack, ctx.out / "guv_zstack.ome.tif", "GUV z-stack")
    # a finer display stack: 1 um planes, 2 pixels per lenslet (as napari-LF's 10-slice example)
    fine = reconstruct(sample.raw, side, white=sample.white, dark=sample.dark, lenslet_grid=grid,
                       depths_um=np.arange(-7.0, 7.5, 1.0), supersample=2)
    write_ome_tiff(fine.zstack, ctx.out / "guv_zstack_fine.ome.tif", "GUV z-stack, 1 um planes")
    volume_montage({"focal stack": fine.focal_stack, "z-stack": fine.zstack}, ctx.out / "guv_zstack_montage.png",
                   title="GUV: focal stack and Richardson-Lucy z-stack (1 um planes, 2 px per lenslet)")
    ctx.state["guv"] = result
    t = result.timings_s
    ctx.section("GUV imaging pipeline (real data)", f"""
Lenslet grid from the white image: pitch {grid.pitch_x_px:.3f} px (x) and {grid.pitch_y_px:.3f} px (y),
rotation {grid.rotation_deg:+.3f} deg, {grid.n_s} x {grid.n_t} lenslets, centroid residual {grid.residual_px:.3f} px
over {grid.n_lenslets_fitted} lenslets (napari-LF 0.1.7 on the same image: 15.40 px, -0.116 deg).
Light field {result.lightfield.shape} (V, U, T, S); focal stack {result.focal_stack.data.shape} at
{result.focal_stack.grid.spacing_um[0]:.2f} um spacing (S) over the focusable range; z-stack by
{DEFAULT_RL_ITERATIONS} Richardson-Lucy iterations.

Times (s): calibrate {t["calibrate"]:.3f}, decode {t["decode"]:.3f}, refocus {t["refocus"]:.3f}, deconvolve {t["deconvolve"]:.3f}.

Files: `guv_lenslet_grid.json`, `guv_calibration.png`, `guv_raw_grid.png`, `guv_perspective_views.png`,
`guv_focal_stack.ome.tif`, `guv_zstack.ome.tif`, `guv_zstack_fine.ome.tif`, `guv_zstack_montage.png`.
""")


def _stage_synthetic_imaging(ctx: DemoContext) -> None:
    import tifffile

    from ._figures import volume_montage
    from .core.pipeline import reconstruct
    from .core.samples import microsphere_sample
    from .core.volume_io import write_ome_tiff

    sample = microsphere_sample()
    for name, frame in (("raw", sample.raw), ("white", sample.white), ("dark", sample.dark)):
        from .core._atomic import atomic_path

        with atomic_path(ctx.out / f"microspheres_{name}.tif") as tmp:
            tifffile.imwrite(tmp, frame)
    result = reconstruct(sample.raw, sample.side, white=sample.white, dark=sample.dark, progress=ctx.progress)
    truth = sample.truth
    write_ome_tiff(truth, ctx.out / "microspheres_truth.ome.tif", "microspheres: ground truth")
    write_ome_tiff(result.zstack, ctx.out / "microspheres_zstack.ome.tif", "microspheres: z-stack")
    volume_montage({"truth": truth, "focal stack": result.focal_stack, "z-stack": result.zstack},
                   ctx.out / "microspheres_montage.png",
                   title="Synthetic 10-20 um microspheres, 60x/1.2 NA water, 250 um lenslets: truth, focal stack, z-stack")
    from .core.metrics import scaled_relative_error

    err_fs = scaled_relative_error(result.focal_stack.data, truth.data)
    err_zs = scaled_relative_error(result.zstack.data, truth.data)
    ctx.state["microspheres"] = (sample, result)
    ctx.section("Synthetic microspheres (known volume)", f"""
Raw frame {sample.raw.shape[1]} x {sample.raw.shape[0]} px rendered by the forward model (Poisson and read noise);
the pipeline recovers the lenslet grid (pitch {result.lenslet_grid.pitch_px:.3f} px, true {sample.lenslet_grid.pitch_px:.3f} px).
Relative error against the truth (after the best intensity scale): focal stack {err_fs:.3f}, z-stack {err_zs:.3f}.
Files: `microspheres_raw.tif` (with `_white`, `_dark`), `microspheres_truth.ome.tif`, `microspheres_zstack.ome.tif`,
`microspheres_montage.png`.
""")


STAGES = [
    ("optical set-up", _stage_setup),
    ("raw image and nominal grid", _stage_raw_nominal_grid),
    ("GUV imaging", _stage_guv_imaging),
    ("synthetic microspheres", _stage_synthetic_imaging),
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
