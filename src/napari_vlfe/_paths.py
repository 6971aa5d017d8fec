"""Where the shipped sample data lives, for an installed wheel and for a checkout alike.

The repository keeps the samples at its top level (``sample_data/``: the GUV light field with its
credit, the example scenes); the wheel's build copies them into the package as
``napari_vlfe/sample_data`` (``setup.py``), so an installed package finds them next to its code. An
editable install's package is the checkout's ``src/napari_vlfe``, whose samples are two folders up.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

#: files whose presence marks a complete sample folder
_MARKERS = ("guv/Lightfield_GUVExperim1.tif", "scenes/fig3_S2.json")


def _complete(folder: Path) -> bool:
    return all((folder / marker).is_file() for marker in _MARKERS)


def sample_data_dir() -> Path:
    """The sample folder (``guv/``: GUV light field, dark frame, calibration, setup; ``scenes/``).

    Looked for in this order: ``NAPARI_VLFE_SAMPLE_DATA`` (a lab's own copy, a larger set), the
    installed package's ``sample_data`` (a wheel), the checkout's top-level ``sample_data`` (an
    editable install, or ``src/`` on the path).

    Raises
    ------
    FileNotFoundError
        Where none of these holds the samples; the message names the places looked at.
    """
    env = os.environ.get("NAPARI_VLFE_SAMPLE_DATA")
    if env:
        return Path(env)
    packaged = Path(str(resources.files("napari_vlfe") / "sample_data"))
    package_dir = Path(__file__).resolve().parent
    checkout = package_dir.parents[1] / "sample_data"
    for folder in (packaged, checkout):
        if _complete(folder):
            return folder
    raise FileNotFoundError(f"napari-vlfe's sample data is in neither {packaged} (an installed package) nor "
                            f"{checkout} (a checkout); reinstall the package or set NAPARI_VLFE_SAMPLE_DATA "
                            "to a copy of it")
