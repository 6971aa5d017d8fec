"""``python -m benchmarks.startup``: how long the package, the core and the CLI take to import, and the
first use of a numba step (a cold interpreter each time; median of several)."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks._common import DOCS, machine
from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.io.atomic import write_text_atomic

CASES = {
    "import napari_vlfe": "import napari_vlfe",
    "import napari_vlfe.core": "import napari_vlfe.core",
    "napari-vlfe --version (CLI start)": "import sys; sys.argv = ['napari-vlfe', '--version']\n"
                                         "from napari_vlfe.cli import main\ntry: main()\nexcept SystemExit: pass",
    "first ray cast (numba kernels from the cache)": (
        "import numpy as np\nfrom napari_vlfe.core import RayBundle, VolumeGrid, paper_60x_setup, raycast_masks\n"
        "labels = np.zeros((3, 8, 8), np.uint8); labels[1, 4, 4] = 1\n"
        "raycast_masks(labels, VolumeGrid((3, 8, 8), (1, 1, 1), (-1, -4, -4)), "
        "RayBundle(paper_60x_setup().illumination, 4, 4, 4))"),
}
TARGET_S = 0.3
# issue 35: the first mask of a session (compute_mask's S2 with its predicted light, the paper-scale
# scene) on an empty numba cache, and after `napari-vlfe warm-up` filled it
FIRST_MASK = (
    "import time\n_start = time.perf_counter()\n"
    "from napari_vlfe.core import RayBundle, paper_60x_setup, compute_mask\n"
    "from napari_vlfe.core.simulation.samples import paper_fig2_grid, random_sphere_labels\n"
    "setup = paper_60x_setup()\ngrid = paper_fig2_grid(setup.imaging, setup.illumination)\n"
    "compute_mask(random_sphere_labels(grid, 0.0016, seed=0), grid, RayBundle.from_side(setup.illumination), 'S2')\n"
    "print(time.perf_counter() - _start)")
WARM_UP = "import sys\nfrom napari_vlfe.cli import main\nsys.exit(main(['warm-up']))"
FIRST_MASK_COLD_S, FIRST_MASK_WARM_S = 3.0, 1.0
# `napari-vlfe info setup.json` against a bare numpy + scipy.ndimage import (issue 35: <= 1.2x)
INFO_BASELINE = "import numpy, scipy.ndimage"
INFO_TARGET_RATIO = 1.2


def _info_code() -> str:
    from napari_vlfe._paths import sample_data_dir

    setup = sample_data_dir() / "guv" / "setup.json"
    return ("import sys; sys.argv = ['napari-vlfe', 'info', " + repr(str(setup)) + "]\n"
            "from napari_vlfe.cli import main\nmain(sys.argv[1:])")


def _cold(code: str, repeats: int) -> float:
    """Median seconds of a fresh interpreter running ``code``, after one untimed run that writes the
    bytecode caches an installed package has (a shell's PYTHONDONTWRITEBYTECODE is dropped for it)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, env=env)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _with_cache(code: str, cache: Path, *, own_clock: bool = False) -> float:
    """Seconds of a fresh interpreter running ``code`` with numba's cache in ``cache``: the wall
    time of the whole process, or (``own_clock``) the seconds the code prints last, from its first
    statement to its end (the interpreter's start and exit apart: numba's exit alone takes ~0.4 s)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["NUMBA_CACHE_DIR"] = str(cache)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, env=env, text=True)
    wall = time.perf_counter() - start
    return float(done.stdout.strip().splitlines()[-1]) if own_clock else wall


def _first_masks(repeats: int) -> list[list[str]]:
    """The first mask on empty caches (each repeat its own), the warm-up on an empty and on a full
    cache, and the first mask after it (medians)."""
    import tempfile

    cold, warm_up, again, warmed = [], [], [], []
    for _ in range(max(1, repeats // 2)):
        with tempfile.TemporaryDirectory() as empty, tempfile.TemporaryDirectory() as filled:
            cold.append(_with_cache(FIRST_MASK, Path(empty), own_clock=True))
            warm_up.append(_with_cache(WARM_UP, Path(filled)))
            again.append(_with_cache(WARM_UP, Path(filled)))
            warmed.append(_with_cache(FIRST_MASK, Path(filled), own_clock=True))
    first_cold, first_warm = statistics.median(cold), statistics.median(warmed)
    return [
        ["first mask (S2 + predicted light, paper scale), empty numba cache", f"{1e3 * first_cold:.0f}", "",
         f"<= {FIRST_MASK_COLD_S:g} s: {'met' if first_cold <= FIRST_MASK_COLD_S else 'not met'}"],
        ["`napari-vlfe warm-up`, empty cache (make runs it after installing)", f"{1e3 * statistics.median(warm_up):.0f}",
         "", ""],
        ["`napari-vlfe warm-up` again, full cache", f"{1e3 * statistics.median(again):.0f}", "", ""],
        ["first mask after the warm-up (kernels loaded)", f"{1e3 * first_warm:.0f}", "",
         f"<= {FIRST_MASK_WARM_S:g} s: {'met' if first_warm <= FIRST_MASK_WARM_S else 'not met'}"],
    ]


def main(repeats: int = 7) -> None:
    baseline = _cold("pass", repeats)  # the interpreter itself
    rows = []
    for name, code in CASES.items():
        total = _cold(code, repeats)
        target = "" if name.startswith("first") else ("met" if total - baseline <= TARGET_S else "not met")
        rows.append([name, f"{1e3 * total:.0f}", f"{1e3 * (total - baseline):.0f}", target])
    numpy_scipy = _cold(INFO_BASELINE, repeats)
    info = _cold(_info_code(), repeats)
    ratio = info / numpy_scipy
    rows.append([f"`{INFO_BASELINE}` (reference)", f"{1e3 * numpy_scipy:.0f}", f"{1e3 * (numpy_scipy - baseline):.0f}",
                 ""])
    rows.append(["napari-vlfe info setup.json (GUV)", f"{1e3 * info:.0f}", f"{1e3 * (info - baseline):.0f}",
                 f"{ratio:.2f}x the reference: {'met' if ratio <= INFO_TARGET_RATIO else 'not met'} "
                 f"(<= {INFO_TARGET_RATIO:g}x)"])
    rows += _first_masks(repeats)
    text = f"""# Start-up time

Generated by `python -m benchmarks.startup` on {machine()}: each line is a fresh interpreter
(`python -c ...`), median of {repeats} after one untimed run (bytecode cached, as installed); "over the interpreter" subtracts a bare `python -c pass`
({1e3 * baseline:.0f} ms). Target: the package, the core and the CLI import in <= {1e3 * TARGET_S:.0f} ms.

The core re-exports its public names lazily (PEP 562): numba, scipy, dask and the kernels load when a
step first needs them, and numba's on-disk cache (`cache=True`) makes that first use a load, not a
compilation, after the first run on a machine. `info` reads the set-up and prints its sampling:
it imports numpy and the optics, not the imaging pipeline, numba or scipy (its target is a ratio to
a bare `{INFO_BASELINE}` measured in the same run).

The first mask's lines run with numba's cache in a directory of their own (`NUMBA_CACHE_DIR`), and
count from the script's first statement (imports included) to the mask, the interpreter's start and
exit apart (at exit numba and LLVM take ~0.4 s to tear down, in every process that used them):
empty, it compiles every kernel the mask needs (the ray cast's, B's, the solvers'); `napari-vlfe
warm-up` compiles them all once, each step in its own process, as `make` does after installing, and
a first mask after it loads them (medians of {max(1, repeats // 2)}).

{format_markdown_table(["what", "wall time (ms)", "over the interpreter (ms)", "target (imports: <= 300 ms)"], rows)}
"""
    print(write_text_atomic(DOCS / "startup.md", text))


if __name__ == "__main__":
    main()
