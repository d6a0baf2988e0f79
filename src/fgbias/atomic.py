"""Atomic writes: a killed run leaves either the old content or the new, never half of it.

Every temporary is created next to its destination (same directory, hence same filesystem, so
the final :func:`os.replace` / :func:`os.rename` is atomic) under a hidden name::

    .<name>.<tag>-<pid>@<host>-<random>

with tag ``tmp`` (being written), ``old`` (being replaced) or ``trash`` (being deleted).

The pid and an 8-hex-digit host tag let :func:`sweep_stale` tell a temporary of a dead process
on this machine (safe to delete at once) from one that may belong to a live process elsewhere
on a shared filesystem (deleted only when older than a day).  Data are fsync'ed before they
are renamed into place, so the rename never publishes blocks that are not yet on disk.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fgbias.errors import FgbiasError

__all__ = [
    "MARKER",
    "FolderInUseError",
    "OutputExistsError",
    "atomic_directory",
    "check_output",
    "folder_lock",
    "is_fgbias_output",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "discard",
    "fsync_tree",
    "sweep_stale",
]

logger = logging.getLogger("fgbias.atomic")

#: Age (s) beyond which a temporary of a process we cannot check is considered abandoned.
STALE_AFTER_S = 24 * 3600.0

_HOST_TAG = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_TEMP_RE = re.compile(
    r"^\.(?P<base>.+)\.(?P<tag>tmp|old|trash)-(?P<pid>\d+)@(?P<host>[0-9a-f]{8})-[0-9a-z]+$"
)


#: The file every folder published by :func:`atomic_directory` holds: it is what tells
#: ``--overwrite`` that a folder was written by fgbias (and so may be replaced).  Its content is
#: fixed (no time, no pid) so that the cache entries of two runs stay identical.
MARKER = ".fgbias-output"
_MARKER_TEXT = '{"format": "fgbias-output/1", "written_by": "fgbias"}\n'


class OutputExistsError(FgbiasError):
    """The destination of an atomic directory already exists and may not be replaced."""

    def __init__(self, path: Path, reason: str | None = None) -> None:
        super().__init__(reason or f"output folder already exists: {path} (give --overwrite to replace it)")
        self.path = Path(path)


class FolderInUseError(FgbiasError):
    """Another live fgbias process holds the lock of a folder."""


def is_fgbias_output(path: Path | str) -> bool:
    """True if ``path`` is a real folder (not a symlink) that fgbias published (holds :data:`MARKER`)."""
    path = Path(path)
    return path.is_dir() and not path.is_symlink() and (path / MARKER).is_file()


def _nearest_existing(path: Path) -> Path:
    p = path
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        p = p.parent
    return p


def check_output(final_dir: Path | str, overwrite: bool = False, inputs: tuple = ()) -> Path:
    """Refuse, before anything is computed or written, an output folder that cannot be used.

    Checks, without touching the file system:

    * the name is usable and the folder could be created (its nearest existing ancestor is a
      folder this process may write in);
    * the folder does not exist, or ``overwrite`` is given and it is a folder fgbias wrote
      (:func:`is_fgbias_output`) -- never a plain file, a symlink or a user's own folder;
    * with ``overwrite``, it is none of ``inputs`` and contains none of them (replacing it would
      delete what the command reads).

    Parameters
    ----------
    final_dir : Path or str
        The ``--out`` folder.
    overwrite : bool
        ``--overwrite`` was given.
    inputs : tuple of Path
        The command's input paths (folders or files).

    Returns
    -------
    Path
        ``final_dir``.

    Raises
    ------
    OutputExistsError, FgbiasError
        With a one-line message naming the path.
    """
    final = Path(final_dir)
    if final.name in ("", ".", ".."):
        raise FgbiasError(f"not a usable output folder name: {final_dir}")
    resolved = final.resolve()
    for inp in inputs:
        if inp is None:
            continue
        ip = Path(inp).resolve()
        if ip == resolved or resolved in ip.parents:
            raise FgbiasError(f"--out {final} is (or contains) the command's input {inp}; choose another --out")
    if final.exists() or final.is_symlink():
        if not overwrite:
            raise OutputExistsError(final)
        if final.is_symlink():
            raise OutputExistsError(final, f"--out {final} is a symbolic link; --overwrite replaces only a folder "
                                           "that fgbias wrote")
        if not final.is_dir():
            raise OutputExistsError(final, f"--out {final} is a file, not a folder; --overwrite replaces only a "
                                           "folder that fgbias wrote")
        if not is_fgbias_output(final):
            raise OutputExistsError(final, f"--out {final} is a folder that fgbias did not write (no {MARKER}); "
                                           "--overwrite replaces only fgbias output folders: remove it yourself "
                                           "or choose another --out")
    anc = _nearest_existing(final.parent if final.parent != final else final)
    if not anc.is_dir():
        raise FgbiasError(f"cannot create output folder {final}: {anc} is not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise FgbiasError(f"cannot create output folder {final}: no permission to write in {anc}")
    return final


@contextlib.contextmanager
def folder_lock(folder: Path | str, what: str = "folder") -> Iterator[Path]:
    """Hold an exclusive lock on ``folder`` (an ``flock`` on ``folder/.fgbias.lock``).

    The kernel drops the lock when the holder exits, however it dies, so a lock file left by a
    killed run never blocks a later one.  The lock file records the holder's pid and host, for
    the message of the process that is refused.

    Raises
    ------
    FolderInUseError
        Another process holds the lock (raised at once, never waits).
    """
    import fcntl

    folder = Path(folder)
    path = folder / ".fgbias.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise FgbiasError(f"cannot create the lock file {path}: {err.strerror}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = ""
            with contextlib.suppress(OSError, ValueError):
                holder = os.pread(fd, 200, 0).decode().strip()
            raise FolderInUseError(
                f"{what} {folder} is in use by another fgbias process ({holder or 'pid unknown'}); "
                "wait for it to finish or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the flock


def _temp_sibling(path: Path, tag: str) -> Path:
    name = f".{path.name}.{tag}-{os.getpid()}@{_HOST_TAG}-{secrets.token_hex(4)}"
    return path.with_name(name)


def _fsync_path(path: Path) -> None:
    """fsync one file or directory; a filesystem that cannot fsync a directory is tolerated."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as err:  # e.g. EINVAL for directories on some network filesystems
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every regular file and directory under ``root`` (``root`` included)."""
    root = Path(root)
    for dirpath, _dirnames, filenames in os.walk(root):
        for name in filenames:
            p = Path(dirpath, name)
            if p.is_file() and not p.is_symlink():
                _fsync_path(p)
        _fsync_path(Path(dirpath))


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=False)
    else:
        path.unlink(missing_ok=True)


def discard(path: Path | str) -> bool:
    """Delete a file or folder so that no reader ever sees it half-deleted.

    It is first renamed to a hidden ``.trash`` sibling (atomic), then removed; a kill in between
    leaves only the trash, which :func:`sweep_stale` deletes.

    Returns
    -------
    bool
        False if ``path`` did not exist (or another process discarded it first).
    """
    path = Path(path)
    trash = _temp_sibling(path, "trash")
    try:
        os.rename(path, trash)
    except FileNotFoundError:
        return False
    _remove(trash)
    return True


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, replace).

    Parameters
    ----------
    path : Path or str
        Destination; its folder is created if missing.  An existing file is replaced.
    data : bytes
        The complete content.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmp")
    try:
        with open(tmp, "xb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):
        _fsync_path(path.parent)
    return path


def atomic_write_text(path: Path | str, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; see :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: Path | str, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON (sorted keys, trailing newline) to ``path`` atomically."""
    text = json.dumps(obj, indent=indent, sort_keys=True, ensure_ascii=False) + "\n"
    return atomic_write_text(path, text)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        pass
    # A killed process whose parent died too may linger as a zombie until init reaps it
    # (in containers, possibly never): it holds its pid but will write nothing more.
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no procfs: assume alive, the age rule will catch it
    return stat.rpartition(")")[2].split()[:1] not in (["Z"], ["X"])


def sweep_stale(parent: Path | str, base: str | None = None, *, max_age_s: float = STALE_AFTER_S) -> list[Path]:
    """Remove temporaries left in ``parent`` by killed writers.

    A temporary is removed when its process ran on this host and is gone, or when it is older
    than ``max_age_s`` (a process on another host sharing the filesystem cannot be checked).
    A ``.old`` copy whose destination is missing -- a replacement killed between its two
    renames -- is renamed back to its destination rather than deleted, so nothing is lost.

    Parameters
    ----------
    parent : Path or str
        Folder to sweep (not recursive).
    base : str, optional
        Only temporaries of this destination name.
    max_age_s : float
        Age in seconds after which any temporary counts as abandoned.

    Returns
    -------
    list of Path
        The temporaries removed or restored.
    """
    parent = Path(parent)
    swept: list[Path] = []
    if not parent.is_dir():
        return swept
    now = time.time()
    for entry in sorted(parent.iterdir()):
        m = _TEMP_RE.match(entry.name)
        if m is None or (base is not None and m["base"] != base):
            continue
        try:
            age = now - entry.lstat().st_mtime
        except FileNotFoundError:
            continue
        ours = m["host"] == _HOST_TAG
        if ours and int(m["pid"]) == os.getpid():
            continue
        if not ((ours and not _pid_alive(int(m["pid"]))) or age > max_age_s):
            continue
        dest = parent / m["base"]
        try:
            if m["tag"] == "old" and not dest.exists():
                os.rename(entry, dest)
                logger.warning("restored %s from an interrupted replacement", dest)
            else:
                _remove(entry)
        except FileNotFoundError:  # another sweeper got there first
            continue
        swept.append(entry)
    return swept


def _publish(tmp: Path, final: Path, overwrite: bool) -> None:
    if final.exists() or final.is_symlink():
        if not overwrite:
            raise OutputExistsError(final)
        aside = _temp_sibling(final, "old")
        os.rename(final, aside)
        try:
            os.rename(tmp, final)
        except BaseException:
            os.rename(aside, final)
            raise
        _remove(aside)
    else:
        try:
            # POSIX rename onto an *empty* directory succeeds (harmless); onto a non-empty one,
            # created since the check above by a concurrent writer, it fails.
            os.rename(tmp, final)
        except OSError as err:
            if err.errno in (errno.ENOTEMPTY, errno.EEXIST):
                raise OutputExistsError(final) from None
            raise
    with contextlib.suppress(OSError):
        _fsync_path(final.parent)


@contextlib.contextmanager
def atomic_directory(final_dir: Path | str, overwrite: bool = False, inputs: tuple = ()) -> Iterator[Path]:
    """Build a directory under a temporary name and publish it whole, or not at all.

    The caller writes into the yielded temporary directory (a hidden sibling of ``final_dir``,
    hence on the same filesystem).  When the ``with`` block ends normally its content is
    fsync'ed and the directory is renamed to ``final_dir``; when it raises (or the process is
    killed) ``final_dir`` is untouched and the temporary is removed (or swept by the next
    :func:`atomic_directory` / :func:`sweep_stale` on that folder).

    Parameters
    ----------
    final_dir : Path or str
        Destination folder; its parent is created if missing.
    overwrite : bool
        Replace an existing ``final_dir``, if fgbias wrote it (:func:`check_output`): the old one
        is renamed aside, the new one renamed in, then the old one deleted (a kill between the
        two renames is repaired by :func:`sweep_stale`, which restores the old copy).
    inputs : tuple of Path
        The command's inputs, which ``final_dir`` may neither be nor contain.

    The published folder holds the marker :data:`MARKER` (written last, before the rename).

    Yields
    ------
    Path
        The temporary directory to write into.

    Raises
    ------
    OutputExistsError
        ``final_dir`` exists (checked before and after the block) and ``overwrite`` is false,
        or may not be replaced (:func:`check_output`).
    FgbiasError
        ``final_dir`` cannot be created (read-only or impossible path).
    """
    final = Path(final_dir)
    check_output(final, overwrite, inputs)
    tmp = _temp_sibling(final, "tmp")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale(final.parent, final.name)
        tmp.mkdir()
    except OSError as err:
        raise FgbiasError(f"cannot create output folder {final}: {err.strerror or err}") from None
    try:
        yield tmp
        (tmp / MARKER).write_text(_MARKER_TEXT)
        fsync_tree(tmp)
        if overwrite:
            check_output(final, overwrite, inputs)  # it may have changed while we computed
        _publish(tmp, final, overwrite)
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise
