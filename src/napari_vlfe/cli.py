"""Command line: ``napari-vlfe`` (or ``python -m napari_vlfe``)."""

from __future__ import annotations

import argparse
import os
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

    setup = load_setup(_input_file(args.setup, "set-up"))
    if setup.description:
        print(setup.description)
        print()
    print(sampling_table_text(setup))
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
    contrast = result.metrics["contrast"]
    metrics = {**result.metrics, "contrast": None if contrast == float("inf") else contrast,
               "timings_s": result.timings_s, "effects": [e.name for e in scene.effects]}
    # allow_nan=False: a NaN anywhere is a bug to report, not a file that is not JSON
    write_text_atomic(out / f"{stem}_metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    if result.raw is not None:
        write_tiff(out / f"{stem}_rerecorded_raw.tif", result.raw, "YX")
    print(f"{scene.name}: mean illumination E {result.metrics['mean_e']:.4g}, N {result.metrics['mean_n']:.4g}, "
          f"contrast {format_contrast(contrast)}; wrote {out}")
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
    """Run a command; bad input and OS errors are one line on stderr and exit status 2, no traceback."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, OSError, OverflowError, KeyError, MemoryError) as exc:
        message = str(exc).replace("\n", "; ") or type(exc).__name__
        if isinstance(exc, KeyError):
            message = f"missing field {exc}"
        print(f"napari-vlfe {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"napari-vlfe {args.command}: interrupted", file=sys.stderr)
        return 130
