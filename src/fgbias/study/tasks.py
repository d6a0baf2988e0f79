"""Tasks: one idempotent unit of the study, named by a hash of everything its result depends on.

A :class:`Task` names a pure top-level function by import path (``"package.module:function"``),
so any worker -- another process, a Dask worker, an MPI rank -- can run it from the name alone.
Its :attr:`Task.key` hashes the function name, the parameters, the keys of its dependencies
(hence, transitively, their parameters and code) and the code version, so a result stored
under that key can be reused by any later run that would compute the same thing.

Task-function contract (see also :mod:`fgbias.study.executors`)::

    def f(params: dict, inputs: dict[str, Path], workdir: Path) -> dict

- ``params``: the task's parameters after a JSON round trip (tuples arrive as lists).
- ``inputs``: dependency key -> that dependency's finished result folder (read only), in the
  order of :attr:`Task.deps`.  The dependency's summary is in ``<folder>/_result.json``
  (:func:`fgbias.study.cache.read_summary`).
- ``workdir``: a fresh, empty folder; write every output file there (sub-folders allowed,
  ``_result.json`` is reserved).  Do not write anywhere else.
- Return a small JSON-serializable summary dict.
- Be a pure function of (``params``, the input files): randomness only from generators seeded
  from ``params``, no global state, no dependence on time, host, worker count or file-system
  order.  That is what makes results identical bit for bit whatever the executor.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fgbias
from fgbias.errors import FgbiasError

__all__ = ["Task", "TaskFunction", "canonical_json", "import_function", "source_hash"]

TaskFunction = Callable[[dict, dict[str, Path], Path], dict]

#: Length of a task key in hex digits (80 bits: collisions are not a practical concern).
KEY_LENGTH = 20


def canonical_json(obj: Any) -> str:
    """The canonical JSON text of ``obj`` (sorted keys, no whitespace, no NaN/inf)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _split_func(func: str) -> tuple[str, str]:
    module, sep, name = func.partition(":")
    if not sep or not module or not name.isidentifier():
        raise FgbiasError(f"task function must be given as 'module:function', got {func!r}")
    return module, name


def import_function(func: str) -> TaskFunction:
    """Import the function named ``"module:function"``."""
    module, name = _split_func(func)
    try:
        mod = importlib.import_module(module)
    except ImportError as err:
        raise FgbiasError(f"cannot import task module {module!r}: {err}") from err
    try:
        fn = getattr(mod, name)
    except AttributeError:
        raise FgbiasError(f"task module {module!r} has no function {name!r}") from None
    if not callable(fn):
        raise FgbiasError(f"task function {func!r} is not callable")
    return fn


@functools.lru_cache(maxsize=None)
def source_hash(module: str) -> str:
    """sha256 (hex) of a module's source file, or of every ``.py`` file of a package.

    Parameters
    ----------
    module : str
        Dotted module or package name; located without being executed (parent packages are
        imported, as :func:`importlib.util.find_spec` requires).
    """
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError) as err:
        raise FgbiasError(f"cannot locate module {module!r}: {err}") from err
    if spec is None or spec.origin is None or not Path(spec.origin).is_file():
        raise FgbiasError(f"cannot locate the source of module {module!r}")
    h = hashlib.sha256()
    if spec.submodule_search_locations:  # a package: every .py file below it, in a fixed order
        for loc in spec.submodule_search_locations:
            base = Path(loc)
            for path in sorted(base.rglob("*.py")):
                h.update(path.relative_to(base).as_posix().encode() + b"\0")
                h.update(path.read_bytes() + b"\0")
    else:
        h.update(Path(spec.origin).read_bytes())
    return h.hexdigest()


@dataclass(frozen=True)
class Task:
    """One unit of work: ``func(params, inputs, workdir)``, keyed by its inputs and code.

    Parameters
    ----------
    name : str
        Human label, ``"stage/field=value/..."``; the part before the first ``/`` is the
        stage used for timing summaries.  Not part of the key.
    func : str
        ``"module:function"`` of a pure top-level task function (module docstring).
    params : dict
        JSON-serializable parameters (normalized by a JSON round trip on construction).
    deps : tuple of str
        Keys of the tasks whose results this one reads.
    code_deps : tuple of str
        Extra modules or packages whose source enters the key, for a task function that is a
        thin wrapper around code elsewhere (e.g. ``("fgbias.sky",)``).  The module holding
        ``func`` always does.
    """

    name: str
    func: str
    params: dict = field(default_factory=dict)
    deps: tuple[str, ...] = ()
    code_deps: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _split_func(self.func)
        if not isinstance(self.params, dict):
            raise FgbiasError(f"task {self.name!r}: params must be a dict, got {type(self.params).__name__}")
        try:
            normalized = json.loads(canonical_json(self.params))
        except (TypeError, ValueError) as err:
            raise FgbiasError(f"task {self.name!r}: params are not JSON-serializable: {err}") from None
        object.__setattr__(self, "params", normalized)
        object.__setattr__(self, "deps", tuple(str(d) for d in self.deps))
        object.__setattr__(self, "code_deps", tuple(self.code_deps))

    @property
    def stage(self) -> str:
        """The first component of :attr:`name`."""
        return self.name.split("/", 1)[0]

    @functools.cached_property
    def code_version(self) -> dict[str, Any]:
        """fgbias version plus the source hashes of the task's module and :attr:`code_deps`."""
        modules = sorted({_split_func(self.func)[0], *self.code_deps})
        return {"fgbias": fgbias.__version__, "modules": {m: source_hash(m) for m in modules}}

    @functools.cached_property
    def key(self) -> str:
        """Content hash of func, params, dependency keys and code version (20 hex digits)."""
        payload = {"func": self.func, "params": self.params, "deps": list(self.deps), "code": self.code_version}
        return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:KEY_LENGTH]
