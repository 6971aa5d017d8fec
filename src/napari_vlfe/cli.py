"""Command line: ``napari-vlfe`` (or ``python -m napari_vlfe``)."""

from __future__ import annotations

import argparse
import sys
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


def _cmd_info(args) -> int:
    from napari_vlfe._tables import sampling_table_text
    from napari_vlfe.core.optics.setup_io import load_setup

    setup = load_setup(args.setup)
    if setup.description:
        print(setup.description)
        print()
    print(sampling_table_text(setup))
    return 0


def _cmd_demo(args) -> int:
    from napari_vlfe.demo import run_demo

    report = run_demo(Path(args.out), progress=None if args.quiet else _tqdm_progress())
    print(f"demo written to {Path(args.out).resolve()} (report: {report})")
    return 0


def _cmd_simulate(args) -> int:
    import json

    from napari_vlfe._figures import volume_montage
    from napari_vlfe.core.grid import Volume
    from napari_vlfe.core.io.atomic import write_text_atomic
    from napari_vlfe.core.io.volume_io import write_ome_tiff, write_tiff
    from napari_vlfe.core.metrics import format_contrast
    from napari_vlfe.core.simulation.engine import simulate
    from napari_vlfe.core.simulation.scene import load_scene

    scene = load_scene(args.scene)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = simulate(scene, rerecord=args.rerecord, progress=None if args.quiet else _tqdm_progress())
    illumination = Volume(result.illumination, scene.grid, "illumination")
    write_ome_tiff(illumination, out / f"{scene.name}_illumination.ome.tif", f"{scene.name}: illumination")
    labels = Volume(result.labels.astype("float32"), scene.grid, "labels")
    volume_montage({"E (1) / N (2)": labels, "illumination": illumination}, out / f"{scene.name}_illumination.png",
                   title=f"{scene.name}: mask {scene.mask if isinstance(scene.mask, str) else 'array'}, effects "
                         f"{[e.name for e in scene.effects] or ['geometric']}")
    metrics = {**result.metrics, "contrast": None if result.metrics["contrast"] == float("inf") else result.metrics["contrast"],
               "timings_s": result.timings_s, "effects": [e.name for e in scene.effects]}
    write_text_atomic(out / f"{scene.name}_metrics.json", json.dumps(metrics, indent=2) + "\n")
    if result.raw is not None:
        write_tiff(out / f"{scene.name}_rerecorded_raw.tif", result.raw, "YX")
    contrast = format_contrast(result.metrics["contrast"])
    print(f"{scene.name}: mean illumination E {result.metrics['mean_e']:.4g}, N {result.metrics['mean_n']:.4g}, "
          f"contrast {contrast}; wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="napari-vlfe", description="Volumetric light-field excitation tools.")
    parser.add_argument("--version", action="version", version=f"napari-vlfe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print the sampling of both sides of an optical set-up")
    info.add_argument("setup", help="set-up JSON (napari-vlfe) or napari-LF metadata.txt")
    info.set_defaults(func=_cmd_info)
    demo = sub.add_parser("demo", help="run the headless pipeline on the shipped sample")
    demo.add_argument("--out", default="out", help="output folder (default: out)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(func=_cmd_demo)
    simulate = sub.add_parser("simulate", help="simulate a scene: illumination volume, metrics, figures")
    simulate.add_argument("scene", help="scene JSON (format napari-vlfe/scene)")
    simulate.add_argument("--out", default="out/simulation", help="output folder (default: out/simulation)")
    simulate.add_argument("--rerecord", action="store_true", help="also render the re-recorded raw light field")
    simulate.add_argument("--quiet", action="store_true", help="no progress bars")
    simulate.set_defaults(func=_cmd_simulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"napari-vlfe {args.command}: error: {exc}", file=sys.stderr)
        return 2
