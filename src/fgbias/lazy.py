"""Lazy package exports (PEP 562): names imported from their module on first use.

Packages whose modules pull in healpy or scipy export their public names through
:func:`lazy_exports`, so that ``fgbias --help`` and the command-line registration do not pay for
those imports.  This module imports nothing but the standard library.
"""

from __future__ import annotations

from collections.abc import Callable


def lazy_exports(package: str, names: dict[str, str], public: list[str]) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for ``package``: ``names`` maps an attribute to its module.

    ``public`` is the package's ``__all__`` (listed by ``__dir__`` beside what it defines itself).
    """
    import importlib
    import sys

    def __getattr__(name: str):
        if name in names:
            return getattr(importlib.import_module(names[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(public))

    return __getattr__, __dir__
