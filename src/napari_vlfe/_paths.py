"""Where the shipped sample data lives."""

from __future__ import annotations

import os
from pathlib import Path


def sample_data_dir() -> Path:
    """The ``sample_data`` folder shipped with the project.

    ``NAPARI_VLFE_SAMPLE_DATA`` overrides it; otherwise the folder beside ``src/`` of this checkout
    (the project is installed editable by ``make``).
    """
    env = os.environ.get("NAPARI_VLFE_SAMPLE_DATA")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "sample_data"
        if (candidate / "guv").is_dir():
            return candidate
    raise FileNotFoundError(
        "napari-vlfe's sample_data folder was not found; set NAPARI_VLFE_SAMPLE_DATA to its location"
    )
