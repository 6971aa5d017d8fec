"""The import rules of CONTRIBUTING.md that import-linter does not state.

import-linter (``make lint``, contracts in ``pyproject.toml``) checks the layers over every import,
lazy ones inside functions included. Two rules are about something else, and are held here:

* what a module loads **when it is imported** (module-level imports, followed through the package):
  the npe2 modules napari loads for a reader, a writer or a sample must not load Qt or numba, and
  the package, the core and the CLI start without the heavy libraries;
* each core subpackage's "May import" line says exactly what the layers contract allows it, so the
  docstring a newcomer reads cannot drift from the rule that is enforced.

Both are read from the source (``ast``), so they run in a second, before anything is imported.
"""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
GUI = {"qtpy", "PyQt5", "PyQt6", "PySide2", "PySide6", "magicgui", "vispy", "napari", "superqt"}
KERNELS = {"numba", "llvmlite"}
HEAVY = KERNELS | {"scipy", "dask", "distributed", "skimage", "tifffile", "h5py", "matplotlib", "zarr", "pandas"}


def _file(module: str) -> Path | None:
    base = SRC.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _load_time_imports(module: str) -> set[str]:
    """The modules ``module`` imports when it is imported: its module-level statements (and those
    of the classes, ifs, trys and withs there), not function bodies nor ``if TYPE_CHECKING:``."""
    path = _file(module)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()

    def visit(statements):
        for node in statements:
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
                found.add(base)
                # "from package import submodule" imports the submodule
                found.update(f"{base}.{alias.name}" for alias in node.names if _file(f"{base}.{alias.name}"))
            elif isinstance(node, ast.If):
                if not _is_type_checking(node.test):
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, (ast.Try, ast.With, ast.ClassDef)):
                visit(node.body)
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
                visit(getattr(node, "orelse", []))
                visit(getattr(node, "finalbody", []))

    visit(ast.parse(path.read_text(encoding="utf-8")).body)
    return found


def loaded_on_import(module: str) -> set[str]:
    """Every top-level package (outside napari_vlfe) importing ``module`` loads, through the
    project's own modules (a module's parent packages are imported first)."""
    seen, external, todo = set(), set(), [module]
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            prefix = ".".join(parts[:k])
            if prefix in seen:
                continue
            seen.add(prefix)
            if prefix.split(".")[0] != "napari_vlfe":
                external.add(prefix.split(".")[0])
            elif _file(prefix) is not None:
                todo.extend(_load_time_imports(prefix))
    return external


def _npe2_modules() -> list[str]:
    """The modules napari's manifest names for readers, writers and sample data (not widgets)."""
    manifest = (SRC / "napari_vlfe" / "napari.yaml").read_text(encoding="utf-8")
    modules = sorted(set(re.findall(r"python_name:\s*([\w.]+):", manifest)))
    return [m for m in modules if ".widgets" not in m]


def test_the_manifest_names_its_modules():
    assert set(_npe2_modules()) == {"napari_vlfe._reader", "napari_vlfe._writer", "napari_vlfe._sample_data"}


@pytest.mark.parametrize("module", _npe2_modules() + ["napari_vlfe._layers"])
def test_npe2_modules_load_no_qt_and_no_numba(module):
    """napari imports these to read a file or list a sample: no GUI toolkit, and no numba kernels
    (a reader never waits for a JIT compiler; a step that needs the kernels loads them itself)."""
    assert loaded_on_import(module) & (GUI | KERNELS) == set()


@pytest.mark.parametrize("module", ["napari_vlfe", "napari_vlfe.core", "napari_vlfe.cli", "napari_vlfe.core.optics",
                                    "napari_vlfe.core.labels", "napari_vlfe.core.illumination.masks"])
def test_the_package_core_and_cli_start_light(module):
    assert loaded_on_import(module) & (GUI | HEAVY) == set()


def test_the_load_time_walk_sees_what_it_should():
    """The walk above is not vacuous: the ray cast loads numba, the widgets load Qt."""
    assert "numba" in loaded_on_import("napari_vlfe.core.illumination.raycast")
    assert {"magicgui", "qtpy"} <= loaded_on_import("napari_vlfe.widgets._common")


# -- the subpackages' "May import" lines against the layers contract --------------------------------

def _core_layers() -> list[list[str]]:
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]
    (contract,) = [c for c in config["contracts"] if c["id"] == "core-layers"]
    return [[f"core.{m.strip()}" for m in re.split(r"[:|]", layer)] for layer in contract["layers"]]


def _allowed(module: str) -> set[str]:
    """What the layers contract lets ``module`` (e.g. ``core.imaging``) import: every layer below its own."""
    layers = _core_layers()
    index = next(k for k, layer in enumerate(layers) if module in layer)
    return {m for layer in layers[index + 1:] for m in layer}


def _stated(docstring: str) -> dict[str, set[str]]:
    """{subject (``""``: the package): the modules its "may import" sentence names}."""
    text = " ".join(docstring.split())
    out = {}
    for match in re.finditer(r"((?:``\w+``(?:, | and )?)*)[^`]*?[Mm]ay import:((?:\s*``[\w.]+``,?(?: and)?)+)", text):
        subjects = re.findall(r"``(\w+)``", match.group(1)) or [""]
        for subject in subjects:
            out[subject] = set(re.findall(r"``([\w.]+)``", match.group(2)))
    return out


@pytest.mark.parametrize("package", ["optics", "imaging", "illumination", "simulation"])
def test_each_subpackage_states_the_layers_it_may_import(package):
    docstring = ast.get_docstring(ast.parse(_file(f"napari_vlfe.core.{package}").read_text()))
    assert _stated(docstring) == {"": _allowed(f"core.{package}")}


def test_the_files_package_states_its_layers_module_by_module():
    docstring = ast.get_docstring(ast.parse(_file("napari_vlfe.core.io").read_text()))
    stated = _stated(docstring)
    assert stated["session"] == stated["loop_records"] == _allowed("core.io.session")
    assert stated["ome_zarr"] == stated["volume_io"] == _allowed("core.io.ome_zarr")
    assert "``atomic`` may import nothing of the project" in " ".join(docstring.split())

