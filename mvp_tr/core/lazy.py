"""Names a package exports but imports only on first use (PEP 562), so importing the package stays light.

Example (in a package's ``__init__.py``)::

    __all__, __getattr__, __dir__ = lazy_exports(__name__, {"pkg.heavy": ("Big", "make_big")})

``pkg.Big`` imports ``pkg.heavy`` the first time it is read, then is an ordinary module attribute.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable, Iterable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, tuple[str, ...]], *,
                 over_submodules: Iterable[str] = ()) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package`` exporting each module's names of ``exports``.

    ``over_submodules``: exported names that are also submodules of ``package`` (a function ``report``
    beside the module ``package/report.py``). Python binds ``package.report`` to the submodule when it is
    first imported, so the name would mean the function or the module by import order; for these names
    the export always wins. The submodule stays importable by its dotted name (``from package.report
    import x``, ``importlib.import_module("package.report")``); ``import package.report as m`` gives
    the export.

    Example:
        >>> names, getattr_, dir_ = lazy_exports("json", {"json.decoder": ("JSONDecodeError",)})
        >>> names, getattr_("JSONDecodeError").__name__
        (['JSONDecodeError'], 'JSONDecodeError')
    """
    where = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where[name]), name)
        setattr(sys.modules[package], name, value)  # resolved once
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(where))

    shadowing = frozenset(over_submodules)
    if shadowing - set(where):
        raise ValueError(f"over_submodules names {sorted(shadowing - set(where))}, which {package} does not export")
    if shadowing:
        _keep_exports_over_submodules(sys.modules[package], shadowing)
    return sorted(where), __getattr__, __dir__


def _keep_exports_over_submodules(module: types.ModuleType, names: frozenset[str]) -> None:
    """Make ``module`` ignore the import system binding a submodule to one of ``names``."""

    class Package(type(module)):
        def __setattr__(self, name, value):
            if name in names and isinstance(value, types.ModuleType):
                return  # importing the submodule: the export keeps the name (it is in sys.modules)
            super().__setattr__(name, value)

    for name in names:
        if isinstance(vars(module).get(name), types.ModuleType):
            delattr(module, name)
    module.__class__ = Package
