"""Heap policy: freed memory stays in the process, so large arrays are not paged in again.

The pixel likelihood allocates and frees many n x n matrices (165 MB each at Nside 16, 2.6 GB at
Nside 32) and the signal geometry many k x k temporaries.  glibc serves every allocation above
its mmap threshold (at most 32 MB) with a fresh ``mmap`` and returns it with ``munmap`` when it
is freed, so each new matrix is paged in again: the kernel zeroes it page by page, and on a
virtual machine that hands free memory back to its host each page may also have to be faulted
in by the host.  On the 2-core reference VM, Nside 16, the benchmark map, one process, two runs
each (wall seconds, kernel CPU seconds in brackets):

==========================  ===========================  ===========================
stage                       glibc default                freed memory kept (here)
==========================  ===========================  ===========================
signal geometry             1.02 (0.14), 1.18 (0.17)     4.28 (3.30), 0.91 (0.04)
r likelihood, first call    3.85 (1.44), 4.44 (1.25)     5.47 (2.89), 3.48 (1.15)
tau likelihood              3.24 (0.03), 3.74 (0.04)     3.07 (0.00), 2.99 (0.00)
r likelihood, again         3.46 (1.06), 4.07 (1.39)     2.30 (0.00), 2.24 (0.00)
==========================  ===========================  ===========================

The first touch of new memory is slow either way and varies from run to run (the 4.28 s); what
the policy removes is the cost of every later matrix, which is what a study worker or an
ensemble pays: ``fgbias paper`` (32 cells, 2 workers) went from 6 min 20 s with 3 min of kernel
CPU to 4 min 32 s with 37 s, together with the other changes of issue 10 (measured in one
session, the same machine).

:func:`keep_freed_memory` turns ``mmap`` off for the heap (``M_MMAP_MAX = 0``) and raises the
threshold above which freed memory at the top of the heap is returned (``M_TRIM_THRESHOLD``,
2 GiB): a freed matrix is then reused by the next one of its size, as in any long-running
numerical code.  The cost is a resident size that stays at the process's peak (0.94 GB against
0.93 GB for the runs above); the peak itself is what the code allocates.

Transparent huge pages are turned off for numpy's arrays with it (numpy asks the kernel for huge
pages on large arrays unless told otherwise; ``FGBIAS_HUGEPAGES=1`` keeps numpy's default).  On the
reference VM the first touch of a fresh 165 MB array takes 0.85-1.15 s with them and 0.06 s without,
and that first touch is what a single command pays.  Measured side by side with ``fgbias bench
--only likelihood`` (issue 10, one session, huge pages on / off): signal geometry 3.99 / 1.07 s,
r likelihood first call 4.83 / 2.55 s, again 2.83 / 2.48 s, tau 3.21 / 3.12 s, again 2.71 / 2.89 s,
dense r 14.5 / 10.6 s.  An earlier session had measured factorizations 5-15% slower without them
(medians of 5 at Nside 16, 0.32-0.33 against 0.30-0.32 s) and ``fgbias paper`` 274 against 265 s
(one run each); the study's side-by-side of this session is in the issue note and docs/choices.md.
``NUMPY_MADVISE_HUGEPAGE`` set in the environment is respected as it is.

It is applied by the command line (:func:`fgbias.cli.main`) and by every study task (each
executor's worker), not on import: a library should not change its host's allocator.  API users
call it themselves.  ``FGBIAS_KEEP_MEMORY=0`` leaves glibc's defaults (the setting is inherited
by the study's workers).  Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["ENV", "HUGEPAGES_ENV", "keep_freed_memory"]

#: ``FGBIAS_KEEP_MEMORY=0`` keeps glibc's defaults.
ENV = "FGBIAS_KEEP_MEMORY"
# mallopt parameters (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: Free memory at the top of the heap above this is returned to the system (mallopt takes an int).
TRIM_THRESHOLD_BYTES = 2**31 - 1

_applied: bool | None = None


#: ``FGBIAS_HUGEPAGES=1`` leaves numpy's transparent-huge-page requests on.
HUGEPAGES_ENV = "FGBIAS_HUGEPAGES"


def _no_huge_pages() -> None:
    """Stop numpy asking for transparent huge pages, here and in child processes (module docstring).

    Not where the user chose: ``NUMPY_MADVISE_HUGEPAGE`` set, or ``FGBIAS_HUGEPAGES=1``.
    """
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ or os.environ.get(HUGEPAGES_ENV, "").strip() == "1":
        return
    os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"  # the study's worker processes read it at import
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # pragma: no cover - numpy < 2 keeps it elsewhere; older ones lack it
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return
    _set_madvise_hugepage(False)


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse (once per process); True if it is now in effect.

    Does nothing (returns False) with ``FGBIAS_KEEP_MEMORY=0`` or without glibc's ``mallopt``.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(ENV, "").strip() == "0":
        return False
    _no_huge_pages()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _applied
