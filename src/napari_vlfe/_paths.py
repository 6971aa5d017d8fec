"""Where the shipped sample data lives: inside the package, so an installed wheel has it too."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def sample_data_dir() -> Path:
    """The ``sample_data`` folder of the installed package (GUV light field, example scenes).

    ``NAPARI_VLFE_SAMPLE_DATA`` points elsewhere (a lab's own copy, a larger set).
    """
    env = os.environ.get("NAPARI_VLFE_SAMPLE_DATA")
    if env:
        return Path(env)
    folder = Path(str(resources.files("napari_vlfe") / "sample_data"))
    if not (folder / "guv").is_dir():
        raise FileNotFoundError(f"napari-vlfe's sample data is missing from {folder}; reinstall the package "
                                "or set NAPARI_VLFE_SAMPLE_DATA to a copy of it")
    return folder
