"""BLAS threads: use the cores this process may run on, once, at start-up.

OpenBLAS and MKL pick a thread count from the machine, not from the CPU affinity or the cgroup
quota a batch system gives the job; oversubscription then slows the dense linear algebra of the
likelihood several-fold. An explicit ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` /
``MKL_NUM_THREADS`` wins. Worker processes of the study executors set 1 thread each instead.
"""

from __future__ import annotations

import os

_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def configure_threads(n: int | None = None):
    """Limit BLAS to ``n`` threads (default: the available cores unless the environment says)."""
    if n is None and any(os.environ.get(k) for k in _ENV):
        return None
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n or available_cores(), user_api="blas")
