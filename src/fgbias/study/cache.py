"""The result store: one folder per task key, trusted only when complete and intact.

Layout::

    <root>/<key>/            files the task wrote (sub-folders allowed)
    <root>/<key>/_result.json  written last: summary, task name, func, params, key, timings and
                               a manifest (size and sha256 of every other file)

An entry is built in a hidden temporary sibling and renamed into place whole
(:func:`fgbias.atomic.atomic_directory`), so ``<root>/<key>`` either does not exist or holds
everything.  :meth:`ResultCache.get` still checks every entry against its manifest before
using it: an entry whose ``_result.json`` is missing or unreadable, names another key, or lists
a file that is missing, of the wrong size or of the wrong sha256 (truncated, edited, bit rot) is
moved aside, deleted and reported as absent, so the task is computed again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fgbias.atomic import atomic_write_json, discard, sweep_stale
from fgbias.errors import FgbiasError

if TYPE_CHECKING:
    from fgbias.study.tasks import Task

__all__ = ["RESULT_FILE", "Result", "ResultCache", "read_summary", "validate_entry", "write_record"]

logger = logging.getLogger("fgbias.study")

RESULT_FILE = "_result.json"
FORMAT = "fgbias-result/1"
_CHUNK = 1 << 20


@dataclass
class Result:
    """A finished task result.

    Attributes
    ----------
    key : str
        The task key.
    path : Path
        The result folder ``<cache root>/<key>`` (read it, never write to it).
    summary : dict
        What the task function returned (after a JSON round trip).
    timings : dict
        ``seconds`` (task function wall time), ``started``/``finished`` (UTC ISO 8601),
        ``host`` and ``pid`` of the worker that computed it.
    cached : bool
        True when this run found it in the cache instead of computing it.
    """

    key: str
    path: Path
    summary: dict
    timings: dict = field(default_factory=dict)
    cached: bool = False


def file_digest(path: Path) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def build_manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{relative posix path: {"size": bytes, "sha256": hex}}`` of every file under ``folder``.

    Raises
    ------
    FgbiasError
        The folder holds ``_result.json`` (reserved) or something that is neither a regular
        file nor a folder (a symlink would make the entry depend on what lies outside it).
    """
    manifest: dict[str, dict[str, Any]] = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames.sort()
        for name in [*filenames, *dirnames]:
            p = Path(dirpath, name)
            if p.is_symlink() or not (p.is_file() or p.is_dir()):
                raise FgbiasError(f"task output must be regular files and folders, got {p.name!r}")
        for name in sorted(filenames):
            p = Path(dirpath, name)
            rel = p.relative_to(folder).as_posix()
            if rel == RESULT_FILE:
                raise FgbiasError(f"task wrote {RESULT_FILE!r}, a name reserved for the result record")
            manifest[rel] = {"size": p.stat().st_size, "sha256": file_digest(p)}
    return manifest


def write_record(folder: Path, record: dict[str, Any]) -> dict[str, Any]:
    """Add the manifest of ``folder`` to ``record`` and write it as ``folder/_result.json``.

    Call this last: the record is what marks the folder as complete.
    """
    record = {"format": FORMAT, **record, "manifest": build_manifest(folder)}
    atomic_write_json(folder / RESULT_FILE, record)
    return record


def validate_entry(folder: Path, key: str) -> dict[str, Any] | None:
    """The parsed ``_result.json`` of ``folder`` if the entry is complete and intact, else None.

    Checks: the record parses, has this format and key, and every file of its manifest exists
    inside the folder with the recorded size and sha256.
    """
    try:
        record = json.loads((folder / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("format") != FORMAT or record.get("key") != key:
        return None
    manifest = record.get("manifest")
    if not isinstance(manifest, dict) or not isinstance(record.get("summary"), dict):
        return None
    root = folder.resolve()
    for rel, meta in manifest.items():
        p = (folder / rel).resolve()
        if root not in p.parents or not isinstance(meta, dict):
            return None
        try:
            if not p.is_file() or p.stat().st_size != meta.get("size"):
                return None
            if file_digest(p) != meta.get("sha256"):
                return None
        except OSError:
            return None
    return record


def read_summary(result_dir: Path | str) -> dict[str, Any]:
    """The summary a task returned, read from its result folder (e.g. an ``inputs`` value)."""
    path = Path(result_dir) / RESULT_FILE
    try:
        return json.loads(path.read_text(encoding="utf-8"))["summary"]
    except (OSError, ValueError, KeyError) as err:
        raise FgbiasError(f"cannot read the task result record {path}: {err}") from None


def _result_from_record(key: str, path: Path, record: dict[str, Any], cached: bool) -> Result:
    return Result(key=key, path=path, summary=record["summary"], timings=record.get("timings", {}), cached=cached)


class ResultCache:
    """Finished task results under ``root``, one folder per task key.

    Parameters
    ----------
    root : Path or str
        Cache folder (created if missing).  With a remote executor (a Dask cluster, MPI ranks
        on other nodes) it must be on a filesystem every worker sees under the same path.
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).expanduser().resolve()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise FgbiasError(f"cannot create the result cache folder {self.root}: {err.strerror}") from None

    def __repr__(self) -> str:
        return f"ResultCache({str(self.root)!r})"

    def path(self, key: str) -> Path:
        """The folder of the result with this key (which may not exist)."""
        return self.root / key

    def load(self, key: str) -> Result | None:
        """The intact result stored under ``key``; a corrupt or partial entry is discarded."""
        folder = self.path(key)
        if not folder.exists():
            return None
        record = validate_entry(folder, key)
        if record is None:
            logger.warning("discarding corrupt or partial cache entry %s", folder)
            discard(folder)
            return None
        return _result_from_record(key, folder, record, cached=True)

    def get(self, task: Task) -> Result | None:
        """The cached result of ``task``, or None (also when a corrupt entry was discarded)."""
        return self.load(task.key)

    def __contains__(self, task: Task) -> bool:
        return self.get(task) is not None

    def sweep(self) -> list[Path]:
        """Remove temporaries left in the cache by killed workers (:func:`fgbias.atomic.sweep_stale`)."""
        swept = sweep_stale(self.root)
        if swept:
            logger.info("removed %d leftover temporaries from %s", len(swept), self.root)
        return swept
