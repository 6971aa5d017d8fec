import copy
import json

import pytest

from napari_vlfe import sample_data_dir


@pytest.fixture(scope="session")
def setup_dict():
    return json.loads((sample_data_dir() / "guv" / "setup.json").read_text())


@pytest.fixture(scope="session")
def scene_dict():
    return json.loads((sample_data_dir() / "scenes" / "fig3_S2.json").read_text())


def edited(data: dict, path: str, value):
    """A deep copy of ``data`` with ``path`` ('a.b.c'; '-' deletes) set to ``value``."""
    out = copy.deepcopy(data)
    keys = path.split(".")
    node = out
    for key in keys[:-1]:
        node = node[int(key)] if isinstance(node, list) else node[key]
    last = keys[-1]
    if value is DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return out


class _Delete:
    """The sentinel "remove this field"; its repr names it (test ids must be the same in every
    process: pytest-xdist's workers compare what they collected)."""

    def __repr__(self):
        return "DELETE"


DELETE = _Delete()
