"""Threads: one setting for every stage, ``FGBIAS_THREADS``.

``FGBIAS_THREADS=N`` (a positive integer) sets the threads of every stage of a process:

* BLAS/LAPACK (OpenBLAS or MKL, through :mod:`threadpoolctl`): the likelihood's Cholesky
  factorizations and the separation's batched linear algebra;
* the separation's own pool of worker threads (:func:`fgbias.separation.exact.run_exact`).

Unset, both use the cores this process may run on (CPU affinity, not the machine's count: a
batch system's quota is honoured) -- unless ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` /
``MKL_NUM_THREADS`` is set, which then fixes BLAS as usual.  The study (``fgbias paper``) runs
several tasks at once and gives each worker ``blas_threads`` threads (default 1) for both BLAS
and the separation (:func:`limit_threads`), so that ``workers x threads`` never exceeds the
cores (oversubscribed OpenBLAS is several times slower: a Cholesky of n = 4546 took 0.9 s on
one thread and 6.9 s on two while another process was busy).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from fgbias.errors import ConfigError

__all__ = ["ENV", "available_cores", "configure_threads", "limit_threads", "thread_count"]

#: The one environment variable for the threads of every stage.
ENV = "FGBIAS_THREADS"
_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: Set by :func:`limit_threads` (a study worker): wins over the environment.
_override: int | None = None


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _from_env() -> int | None:
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ConfigError(f"{ENV} must be a positive integer (threads per process), got {raw!r}")
    return n


def thread_count() -> int:
    """Threads a stage may use: :func:`limit_threads`' value, else ``FGBIAS_THREADS``, else the cores."""
    if _override is not None:
        return _override
    n = _from_env()
    return available_cores() if n is None else n


def configure_threads(n: int | None = None):
    """Limit BLAS to ``n`` threads (default :func:`thread_count`), once, at start-up.

    Without ``n`` and ``FGBIAS_THREADS``, an explicit ``OMP_NUM_THREADS`` (or OpenBLAS / MKL
    variable) is left to decide.  Returns the :mod:`threadpoolctl` limiter (or None).
    """
    if n is None and _from_env() is None and any(os.environ.get(k) for k in _BLAS_ENV):
        return None
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n or thread_count(), user_api="blas")


@contextlib.contextmanager
def limit_threads(n: int | None) -> Iterator[None]:
    """Within the block, BLAS and the separation use ``n`` threads (None: leave as they are)."""
    global _override
    if n is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    old = _override
    _override = max(1, int(n))
    try:
        with threadpool_limits(limits=_override):
            yield
    finally:
        _override = old


def worker_environment(n: int) -> dict[str, str]:
    """Environment of a worker process that must use ``n`` threads for everything."""
    return {ENV: str(n), **{k: str(n) for k in (*_BLAS_ENV, "BLIS_NUM_THREADS")}}
