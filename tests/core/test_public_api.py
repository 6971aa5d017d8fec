"""One public API: every name a core module lists in ``__all__`` is reachable from its subpackage and
from ``napari_vlfe.core``, is the same object there, and is documented."""

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import napari_vlfe.core

PUBLIC = [m.name for m in pkgutil.walk_packages(napari_vlfe.core.__path__, "napari_vlfe.core.")
          if not any(part.startswith("_") for part in m.name.split(".")) and not m.ispkg]


def _module_names():
    for name in PUBLIC:
        module = importlib.import_module(name)
        yield name, module, list(getattr(module, "__all__", []))


def test_every_public_module_names_its_public_objects():
    assert len(PUBLIC) > 40
    for name, module, names in _module_names():
        assert names, f"{name} has no __all__"
        missing = [n for n in names if not hasattr(module, n)]
        assert not missing, f"{name}.__all__ names {missing}, which it does not define"
        assert len(set(names)) == len(names), f"{name}.__all__ repeats a name"


def test_every_name_is_reachable_from_its_subpackage_and_from_the_core():
    seen = {}
    for name, module, names in _module_names():
        package = importlib.import_module(name.rpartition(".")[0])
        for public in names:
            obj = getattr(module, public)
            assert getattr(package, public) is obj, f"{package.__name__}.{public}"
            assert getattr(napari_vlfe.core, public) is obj, f"napari_vlfe.core.{public}"
            assert seen.setdefault(public, name) == name, f"{public} is exported by {seen[public]} and {name}"
    assert sorted(seen) == napari_vlfe.core.__all__
    # a name that is also a submodule's would be shadowed by the submodule once it is imported
    submodules = {m.rpartition(".")[2] for m in PUBLIC} | {"optics", "imaging", "illumination", "simulation", "io"}
    assert not set(seen) & submodules


def _doc_comment_before(module, name: str) -> bool:
    """A constant is documented by a ``#:`` comment on the line(s) before its assignment."""
    lines = Path(module.__file__).read_text(encoding="utf-8").splitlines()
    pattern = re.compile(rf"^(?:[\w, ]+, )?{re.escape(name)}(?:, [\w, ]+)?\s*(?::[^=]+)?=")
    for k, line in enumerate(lines):
        if pattern.match(line):
            j = k - 1
            while j >= 0 and lines[j].startswith("#") and not lines[j].startswith("#:"):
                j -= 1
            return j >= 0 and lines[j].startswith("#:")
    return False


def _generated(obj) -> bool:
    """A docstring dataclasses or NamedTuple wrote from the fields ("Name(a, b)"), not a person."""
    return (obj.__doc__ or "").startswith(f"{obj.__name__}(")


def test_every_public_name_is_documented():
    undocumented = []
    for name, module, names in _module_names():
        for public in names:
            obj = getattr(module, public)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                if not (inspect.getdoc(obj) or "").strip() or _generated(obj):
                    undocumented.append(f"{name}.{public}")
            elif callable(obj) and not isinstance(obj, type):
                continue  # a numba dispatcher or another wrapped callable keeps its function's docstring
            elif not _doc_comment_before(module, public):
                undocumented.append(f"{name}.{public} (a constant: '#:' comment before it)")
    assert not undocumented, undocumented


@pytest.mark.parametrize("package", ["optics", "imaging", "illumination", "simulation", "io"])
def test_each_subpackage_lists_its_names(package):
    sub = importlib.import_module(f"napari_vlfe.core.{package}")
    names = [n for m, _, ns in _module_names() if m.startswith(sub.__name__ + ".") for n in ns]
    assert sorted(names) == sub.__all__
    assert set(names) <= set(dir(sub))


@pytest.mark.parametrize("in_memory, twin, except_", [
    ("richardson_lucy", "richardson_lucy_dask", set()),
    ("richardson_lucy", "richardson_lucy_planes_dask", set()),
    ("wave_richardson_lucy", "wave_richardson_lucy_dask", {"model"}),  # a whole frame's operator
    ("focal_stack", "focal_stack_dask", set()),
])
def test_dask_twins_take_the_in_memory_keywords(in_memory, twin, except_):
    """A dask twin is a drop-in: every parameter of the in-memory function, with the same default."""
    ours = inspect.signature(getattr(napari_vlfe.core, in_memory)).parameters
    theirs = inspect.signature(getattr(napari_vlfe.core, twin)).parameters
    for name, parameter in ours.items():
        if name in except_:
            continue
        assert name in theirs, f"{twin} lacks {name}"
        if name != "chunks":  # the twin's own block size
            assert theirs[name].default == parameter.default, f"{twin}({name}=...) differs from {in_memory}"
