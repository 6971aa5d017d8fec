"""Lazy re-exports (PEP 562): a package offers every public name of its modules without importing them.

A public module (no leading underscore in its path) names its public objects in ``__all__``; the
package's table of names is read from those lists in the modules' source (the ``__all__`` line,
not an import), once, on the first name asked for. So ``import napari_vlfe.core`` costs nothing,
the first use of a name imports the one module that defines it (numba kernels, scipy and dask load
only when a step that needs them runs), and a new public module or name is exported without a
second list to keep: the package's table cannot drift from its modules.
"""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

_ALL = re.compile(r"^__all__\s*=\s*(\[.*?\])", re.S | re.M)


def module_names(path: Path) -> list[str]:
    """The names in a module's ``__all__``, read from its source (empty without one)."""
    match = _ALL.search(path.read_text(encoding="utf-8"))
    return list(ast.literal_eval(match.group(1))) if match else []


def public_modules(folder: Path, recursive: bool) -> list[str]:
    """The public modules under ``folder`` as dotted names relative to it (``"optics.rays"``)."""
    paths = sorted(folder.rglob("*.py") if recursive else folder.glob("*.py"))
    modules = []
    for path in paths:
        parts = path.relative_to(folder).with_suffix("").parts
        if not any(part.startswith("_") for part in parts):
            modules.append(".".join(parts))
    return modules


def export_table(folder: Path, recursive: bool) -> dict[str, str]:
    """{public name: module relative to the package}; a name two modules export is an error."""
    table: dict[str, str] = {}
    for module in public_modules(folder, recursive):
        for name in module_names(folder.joinpath(*module.split(".")).with_suffix(".py")):
            if name in table:
                raise ImportError(f"{name!r} is exported by both {table[name]!r} and {module!r}")
            table[name] = module
    return table


def lazy_exports(package: str, package_file: str, *, recursive: bool = False):
    """``__getattr__`` and ``__dir__`` for a package (its ``__name__`` and ``__file__``): every name
    in the ``__all__`` of its public modules (and, with ``recursive``, of its subpackages' modules);
    ``__all__`` itself is their sorted list."""
    folder = Path(package_file).parent
    cache: dict[str, dict[str, str]] = {}

    def table() -> dict[str, str]:
        if "table" not in cache:
            cache["table"] = export_table(folder, recursive)
        return cache["table"]

    def __getattr__(name: str):
        if name == "__all__":
            return sorted(table())
        module = table().get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        importlib.import_module(package).__dict__[name] = value  # later look-ups skip this function
        return value

    def __dir__():
        return sorted(set(table()) | set(importlib.import_module(package).__dict__))

    return __getattr__, __dir__
