"""Run a graph of :class:`~fgbias.study.tasks.Task` s on one of several executors, with caching.

:func:`run_tasks` orders the tasks topologically, takes every task whose result is already in
the :class:`~fgbias.study.cache.ResultCache`, and submits the others as soon as their
dependencies are finished.  Each task runs in the worker-side entry point :func:`execute_task`,
which writes the result into a temporary folder of the cache and renames it into place whole,
so a run killed at any moment loses at most the tasks that were running, and the next run
resumes from there.

Executors (all behind the :class:`concurrent.futures.Executor` interface):

``serial``  in this process, one task at a time (the default for ``workers=1``; for debugging).
``local``   a process pool of ``workers`` processes (default ``min(cpus, 2)``), started with
            the ``spawn`` method: a forked child would inherit BLAS thread pools and locks of
            the parent in an undefined state.
``dask``    a ``dask.distributed`` cluster: the one at ``scheduler`` ("tcp://HOST:PORT"), or a
            LocalCluster of ``workers`` single-threaded worker processes started for this run.
``mpi``     ``mpi4py.futures.MPIPoolExecutor``; launch the program under
            ``mpiexec -n N python -m mpi4py.futures -m fgbias ...`` (rank 0 runs the driver).

Reproducibility contract
------------------------
Results are identical bit for bit whichever executor and however many workers, because:

- a task function is a pure function of its parameters and its input files (seeds come from
  the parameters; see :mod:`fgbias.study.tasks`), and gets its parameters after the same JSON
  round trip in every executor;
- every task runs with BLAS limited to ``blas_threads`` threads (default 1) whatever the
  executor: several tasks at once on the cores would otherwise each start one BLAS thread per
  core (oversubscription, much slower), and a threaded BLAS may sum in a thread-count
  dependent order, so a fixed count also keeps the last bits independent of the machine;
- the order in which tasks finish never reaches a result: a task sees only its own inputs.

Only ``_result.json`` differs between runs (it records timings, host and pid).  With a remote
executor the workers must see the cache folder under the same path (shared filesystem) and
run the same fgbias version: the key is computed by the driver from its own code.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import copy
import heapq
import json
import logging
import multiprocessing
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import fgbias
from fgbias.atomic import OutputExistsError, atomic_directory, discard
from fgbias.errors import FgbiasError
from fgbias.study.cache import Result, ResultCache, validate_entry, write_record
from fgbias.study.tasks import Task, import_function

__all__ = ["EXECUTORS", "compute_in_cache", "default_workers", "end_with_parent", "execute_task", "resolve_executor",
           "run_tasks", "stage_timings", "topological_order"]

logger = logging.getLogger("fgbias.study")

EXECUTORS = ("serial", "local", "dask", "mpi")
#: Seconds to wait for a Dask scheduler before declaring it unreachable.
DASK_CONNECT_TIMEOUT_S = 5.0
_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def default_workers() -> int:
    """min(CPUs available to this process, 2)."""
    try:
        ncpu = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        ncpu = os.cpu_count() or 1
    return max(1, min(ncpu, 2))


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _blas_limit(blas_threads: int | None) -> contextlib.AbstractContextManager:
    # BLAS and the separation's own threads (fgbias.threads: one setting for both)
    from fgbias.threads import limit_threads

    return limit_threads(blas_threads)


def execute_task(
    func: str,
    params: dict,
    input_paths: dict[str, str],
    cache_root: str,
    key: str,
    name: str,
    *,
    blas_threads: int | None = 1,
    parent_pid: int | None = None,
) -> tuple[str, dict, dict]:
    """Worker-side entry point: compute one task into ``cache_root/key``.

    Imports ``func`` by name, runs it in a fresh temporary folder of the cache, writes the
    manifest and ``_result.json`` last, and renames the folder to ``cache_root/key``.  If
    another worker has already published the same key, its (intact) result is kept and ours
    is dropped -- both are identical by the reproducibility contract.

    Parameters
    ----------
    func : str
        ``"module:function"`` of the task function.
    params : dict
        Its parameters (JSON-serializable).
    input_paths : dict of str to str
        Dependency key -> result folder, in dependency order.
    cache_root, key, name : str
        Cache folder, task key and task label.
    blas_threads : int or None
        BLAS threads while the task runs (None: leave the library default).
    parent_pid : int, optional
        The driver's pid, given when this worker is the driver's child (local pool, Dask
        LocalCluster): the worker then ends when the driver dies (:func:`end_with_parent`).

    Returns
    -------
    (key, summary, timings)
    """
    if parent_pid is not None:
        end_with_parent(parent_pid)
    from fgbias.memory import keep_freed_memory

    keep_freed_memory()  # in every worker of every executor (fgbias.memory); once per process
    fn = import_function(func)
    final = Path(cache_root) / key
    inputs = {dep: Path(p) for dep, p in input_paths.items()}
    for _attempt in range(2):
        try:
            with atomic_directory(final) as workdir:
                started, t0 = _now(), time.perf_counter()
                with _blas_limit(blas_threads):
                    summary = fn(copy.deepcopy(params), dict(inputs), workdir)
                seconds = time.perf_counter() - t0
                if not isinstance(summary, dict):
                    raise TypeError(f"task function {func} returned {type(summary).__name__}, expected a dict")
                try:
                    summary = json.loads(json.dumps(summary))
                except (TypeError, ValueError) as err:
                    raise TypeError(f"task function {func} returned a summary that is not JSON: {err}") from None
                timings = {
                    "seconds": seconds,
                    "started": started,
                    "finished": _now(),
                    "host": socket.gethostname(),
                    "pid": os.getpid(),
                }
                write_record(
                    workdir,
                    {
                        "key": key,
                        "name": name,
                        "func": func,
                        "params": params,
                        "deps": list(input_paths),
                        "fgbias_version": fgbias.__version__,
                        "summary": summary,
                        "timings": timings,
                    },
                )
            return key, summary, timings
        except OutputExistsError as err:
            if err.path != final:
                raise
            record = validate_entry(final, key)
            if record is not None:
                return key, record["summary"], record.get("timings", {})
            discard(final)  # a broken entry in the way: drop it and compute again
    raise FgbiasError(f"task {name!r}: cannot publish its result at {final}")


def compute_in_cache(cache: ResultCache, task: Task, *, blas_threads: int | None = 1) -> Result:
    """Compute ``task`` in this process and store it in ``cache`` (its dependencies must be there).

    Returns the cached result, without computing, if it is already there.  (Here rather than a
    method of the cache, which is the lower layer and must not import its executors.)
    """
    if (hit := cache.get(task)) is not None:
        return hit
    inputs: dict[str, str] = {}
    for dep in task.deps:
        if cache.load(dep) is None:
            raise FgbiasError(f"task {task.name!r}: dependency {dep} is not in the cache {cache.root}")
        inputs[dep] = str(cache.path(dep))
    key, summary, timings = execute_task(
        task.func, task.params, inputs, str(cache.root), task.key, task.name, blas_threads=blas_threads
    )
    return Result(key=key, path=cache.path(key), summary=summary, timings=timings)


def topological_order(tasks: Sequence[Task]) -> list[Task]:
    """The distinct tasks (by key) in dependency order, ties kept in the given order.

    Raises
    ------
    FgbiasError
        A task depends on a key that is not among the tasks, or the dependencies form a cycle.
    """
    by_key: dict[str, Task] = {}
    for t in tasks:
        by_key.setdefault(t.key, t)
    index = {k: i for i, k in enumerate(by_key)}
    missing_deps = {k: 0 for k in by_key}
    dependents: dict[str, list[str]] = {k: [] for k in by_key}
    for k, t in by_key.items():
        for d in dict.fromkeys(t.deps):
            if d not in by_key:
                raise FgbiasError(f"task {t.name!r} depends on {d}, which is not among the tasks to run")
            missing_deps[k] += 1
            dependents[d].append(k)
    ready = [index[k] for k, n in missing_deps.items() if n == 0]
    heapq.heapify(ready)
    keys = list(by_key)
    order: list[Task] = []
    while ready:
        k = keys[heapq.heappop(ready)]
        order.append(by_key[k])
        for child in dependents[k]:
            missing_deps[child] -= 1
            if missing_deps[child] == 0:
                heapq.heappush(ready, index[child])
    if len(order) < len(by_key):
        stuck = [by_key[k].name for k, n in missing_deps.items() if n > 0]
        more = f" and {len(stuck) - 3} more" if len(stuck) > 3 else ""
        raise FgbiasError(f"dependency cycle among tasks: {', '.join(stuck[:3])}{more}")
    return order


class _SerialExecutor(cf.Executor):
    """Runs each submitted call at once, in this process."""

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> cf.Future:
        fut: cf.Future = cf.Future()
        fut.set_running_or_notify_cancel()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as err:  # noqa: BLE001 -- handed to the caller through the future
            fut.set_exception(err)
        return fut


#: Seconds between two checks of the parent-watch thread of a worker.
PARENT_WATCH_S = 0.5
_watched_parent: int | None = None


def _parent_gone(parent_pid: int) -> bool:
    # reparented (to init or a subreaper) means the parent has exited, whatever it was
    return os.getppid() != parent_pid


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(PARENT_WATCH_S)
        if _parent_gone(parent_pid):
            os._exit(1)  # no clean-up to do: the atomic writes leave only temporaries, swept later


def end_with_parent(parent_pid: int) -> None:
    """Make this worker process end when its parent process ``parent_pid`` dies.

    A driver killed by SIGKILL (or by the out-of-memory killer) cannot stop its workers, which
    would otherwise go on computing as orphans.  On Linux the kernel sends this process SIGKILL
    when its parent dies (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread also checks
    every :data:`PARENT_WATCH_S` seconds that the parent is still ``parent_pid`` and exits if
    not.  Idempotent; a no-op when ``parent_pid`` is this process (the serial executor).
    """
    global _watched_parent
    if parent_pid == os.getpid() or _watched_parent == parent_pid:
        return
    _watched_parent = parent_pid
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the thread below
            pass
    if _parent_gone(parent_pid):  # died before the prctl took effect
        os._exit(1)
    import threading

    threading.Thread(target=_watch_parent, args=(parent_pid,), name="fgbias-parent-watch", daemon=True).start()


def _init_local_worker(blas_threads: int | None, parent_pid: int | None = None) -> None:
    # Before the worker loads numpy/scipy, so that even a BLAS loaded later in a task honours it.
    if blas_threads is not None:
        from fgbias.threads import worker_environment

        os.environ.update(worker_environment(blas_threads))
    import signal

    # Ctrl-C reaches the whole process group: the driver alone handles it (and ends the workers),
    # so that the user sees one line instead of one traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the driver's SIGTERM ends a worker at once
    # a worker spawned inside _signals_deferred inherits the blocked mask: lift it
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    if parent_pid is not None:
        end_with_parent(parent_pid)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back (delivered right after) while a task is submitted.

    A process pool spawns its workers inside ``submit``; an interrupt raised half-way through
    a spawn closes the pipe the new worker is reading its start-up data from, and that worker
    prints a traceback of its own after the driver's one line.  Our handler defers the
    interrupt to the end of the submit (fgbias.errors.interrupts_deferred: whichever thread
    the kernel gave the signal to); the signal mask, blocked in the main thread for the few
    milliseconds of a submit, also holds back Python's own SIGINT handler where ours is not
    installed (an API caller), as far as the kernel delivers to the main thread.
    """
    import signal

    from fgbias.errors import interrupts_deferred

    sigs = {signal.SIGINT, signal.SIGTERM}
    with interrupts_deferred():
        try:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        except (AttributeError, OSError, ValueError):  # pragma: no cover - no POSIX signal masks
            yield
            return
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _forget_wakeup(pool: cf.ProcessPoolExecutor) -> None:
    """Keep the interpreter's exit hook away from a pool whose workers were terminated.

    On Python 3.11, ``concurrent.futures``' atexit hook writes to the wake-up pipe of every
    pool's manager thread; after a terminated pool's manager has closed that pipe the write
    fails and a traceback follows the one-line interrupt message.  The manager thread ends by
    itself once it sees the dead workers, so dropping it from the hook's table loses nothing.
    """
    import concurrent.futures.process as cfp

    thread = getattr(pool, "_executor_manager_thread", None)
    with contextlib.suppress(AttributeError, TypeError, KeyError):
        cfp._threads_wakeups.pop(thread, None)


def _terminate_pool(pool: cf.ProcessPoolExecutor, grace_s: float = 3.0) -> None:
    """End the worker processes of ``pool`` now (SIGTERM, then SIGKILL after ``grace_s``).

    ``shutdown(wait=False)`` alone lets every running task go on to its end, so an interrupted
    run would keep computing (and the interpreter would wait for it at exit).
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        with contextlib.suppress(OSError, AttributeError, ValueError):
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        with contextlib.suppress(OSError, AttributeError, ValueError, AssertionError):
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)


@contextlib.contextmanager
def _quiet_logger(name: str, level: int = logging.WARNING) -> Iterator[None]:
    """Raise a chatty library logger to ``level`` for the duration (its INFO lines about
    cluster start-up and shutdown would drown the study's own log)."""
    lg = logging.getLogger(name)
    old = lg.level
    if lg.getEffectiveLevel() < level:
        lg.setLevel(level)
    try:
        yield
    finally:
        lg.setLevel(old)


@contextlib.contextmanager
def _open_executor(
    kind: str, workers: int, scheduler: str | None, blas_threads: int | None, connect_timeout: float
) -> Iterator[tuple[cf.Executor, int, str]]:
    """Yield (executor, how many tasks to keep submitted, description, parent pid for the workers).

    The last item is this process's pid where the workers are its children (they are told to
    end with it), None where they are not (serial, a remote scheduler, MPI).
    """
    if kind == "serial":
        yield _SerialExecutor(), 1, "serial", None
    elif kind == "local":
        pool = cf.ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_local_worker,
            initargs=(blas_threads, os.getpid()),
        )
        ok = False
        try:
            # Two per worker so that no worker idles while the driver hands out the next task.
            yield pool, 2 * workers, f"local process pool, {workers} workers", os.getpid()
            ok = True
        finally:
            if not ok:  # interrupted (or a bug in the driver): stop the workers, do not wait for them
                _terminate_pool(pool)
            pool.shutdown(wait=ok, cancel_futures=True)
            if not ok:
                _forget_wakeup(pool)
    elif kind == "dask":
        try:
            import distributed
        except ImportError:
            raise FgbiasError("executor 'dask' needs dask.distributed: pip install fgbias[dask]") from None
        with contextlib.ExitStack() as stack:
            stack.enter_context(_quiet_logger("distributed"))
            if scheduler:
                try:
                    client = distributed.Client(scheduler, timeout=connect_timeout, set_as_default=False)
                except (OSError, TimeoutError, ValueError, TypeError) as err:
                    reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
                    raise FgbiasError(f"cannot reach Dask scheduler at {scheduler}: {reason}") from None
                where = f"Dask scheduler {scheduler}"
                parent = None
            else:
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=workers,
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address=None,
                        # No dashboard; the scheduler's small HTTP server (health, metrics) on
                        # a free local port instead of 8787, which another cluster may hold.
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                    )
                )
                client = distributed.Client(cluster, set_as_default=False)
                where = f"Dask LocalCluster, {workers} workers"
                parent = os.getpid()  # the LocalCluster's worker processes are our children
            stack.callback(client.close)
            ex = client.get_executor(pure=False)
            # Dask queues and balances tasks itself: hand it every ready task.
            yield ex, sys.maxsize, where, parent
            ex.shutdown(wait=True)
    elif kind == "mpi":
        try:
            from mpi4py.futures import MPIPoolExecutor
        except ImportError:
            raise FgbiasError(
                "executor 'mpi' needs mpi4py: pip install fgbias[mpi]; "
                "launch under mpiexec -n N python -m mpi4py.futures -m fgbias ..."
            ) from None
        pool = MPIPoolExecutor(max_workers=workers)
        ok = False
        try:
            yield pool, sys.maxsize, "MPI pool", None
            ok = True
        finally:
            pool.shutdown(wait=ok, cancel_futures=True)
    else:  # pragma: no cover -- checked by run_tasks
        raise AssertionError(kind)


def resolve_executor(executor: str, workers: int | None, scheduler: str | None) -> tuple[str, int | None]:
    """The executor kind and worker count to use, or FgbiasError for bad settings (checked
    before anything is computed or written)."""
    if executor not in EXECUTORS:
        raise FgbiasError(f"unknown executor {executor!r} (choose one of {', '.join(EXECUTORS)})")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise FgbiasError(f"the number of workers must be a positive integer, got {workers!r}")
    if scheduler and executor != "dask":
        raise FgbiasError(f"a Dask scheduler address ({scheduler}) needs executor 'dask', not {executor!r}")
    if executor == "mpi":
        return executor, workers  # None: as many as the MPI universe offers
    n = workers if workers is not None else default_workers()
    if executor == "local" and n == 1:
        return "serial", 1
    return executor, n


def stage_timings(tasks: Sequence[Task], results: dict[str, Result]) -> dict[str, dict[str, Any]]:
    """Per stage (first component of the task name): task counts and summed task times.

    Returns
    -------
    dict
        stage -> ``{"tasks", "computed", "cached", "seconds"}``; ``seconds`` sums the task
        function wall times recorded when each result was computed (cached ones included, so
        it is the cost of the stage, not of this run).
    """
    out: dict[str, dict[str, Any]] = {}
    for t in topological_order(tasks):
        r = results.get(t.key)
        if r is None:
            continue
        s = out.setdefault(t.stage, {"tasks": 0, "computed": 0, "cached": 0, "seconds": 0.0})
        s["tasks"] += 1
        s["cached" if r.cached else "computed"] += 1
        s["seconds"] += float(r.timings.get("seconds", 0.0))
    return out


def run_tasks(
    tasks: Sequence[Task],
    cache: ResultCache,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    *,
    blas_threads: int | None = 1,
    connect_timeout: float = DASK_CONNECT_TIMEOUT_S,
) -> dict[str, Result]:
    """Bring every task's result into ``cache``, computing only what is missing.

    Parameters
    ----------
    tasks : sequence of Task
        The graph; every dependency key must be the key of one of them.
    cache : ResultCache
        Where results are found and stored.
    executor : {"serial", "local", "dask", "mpi"}
        See the module docstring.  ``"local"`` with one worker runs serially.
    workers : int, optional
        Worker processes for ``local`` and a Dask LocalCluster (default ``min(cpus, 2)``), the
        pool size for ``mpi`` (default: all spare ranks); ignored with a ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler, e.g. ``"tcp://HOST:8786"`` (executor ``dask``).
    progress : bool
        Show one progress bar over the tasks on stderr.
    blas_threads : int or None
        BLAS threads per task (module docstring); None leaves the library default.
    connect_timeout : float
        Seconds to wait for the Dask scheduler.

    Returns
    -------
    dict
        task key -> :class:`Result`, for every task.

    Raises
    ------
    FgbiasError
        Bad executor settings, a missing dependency or a cycle, an unreachable scheduler, a
        worker that died, or a task that raised FgbiasError (named in the message).  Any
        other exception of a task is re-raised as is, with the task named in a note.  Tasks
        running at the time of a failure are finished and stored first; nothing new starts.
    """
    t_start = time.perf_counter()
    order = topological_order(tasks)
    kind, nworkers = resolve_executor(executor, workers, scheduler)
    cache.sweep()

    results: dict[str, Result] = {}
    todo: list[Task] = []
    for t in order:
        hit = cache.get(t)
        if hit is None:
            todo.append(t)
        else:
            results[t.key] = hit
    n_cached = len(results)
    logger.info("%d tasks: %d found in %s, %d to compute", len(order), n_cached, cache.root, len(todo))

    if todo:
        try:
            _compute(todo, results, cache, kind, nworkers, scheduler, progress, blas_threads, connect_timeout,
                     len(order))
        except BaseException:
            # interrupted: the workers are ended by now, so their unfinished temporaries can go
            with contextlib.suppress(Exception):
                cache.sweep()
            raise

    for stage, s in stage_timings(order, results).items():
        logger.info(
            "stage %s: %d tasks (%d computed, %d cached), %.2f s of task time",
            stage, s["tasks"], s["computed"], s["cached"], s["seconds"],
        )
    logger.info(
        "finished %d tasks (%d computed, %d reused) in %.2f s wall",
        len(order), len(order) - n_cached, n_cached, time.perf_counter() - t_start,
    )
    return results


def _compute(
    todo: list[Task],
    results: dict[str, Result],
    cache: ResultCache,
    kind: str,
    workers: int | None,
    scheduler: str | None,
    progress: bool,
    blas_threads: int | None,
    connect_timeout: float,
    n_total: int,
) -> None:
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    index = {t.key: i for i, t in enumerate(todo)}
    waiting = {t.key: sum(1 for d in dict.fromkeys(t.deps) if d not in results) for t in todo}
    dependents: dict[str, list[str]] = {}
    for t in todo:
        for d in dict.fromkeys(t.deps):
            if d not in results:
                dependents.setdefault(d, []).append(t.key)
    ready = [index[k] for k, n in waiting.items() if n == 0]
    heapq.heapify(ready)

    bar = tqdm(
        total=n_total, initial=len(results), desc="fgbias tasks", unit="task",
        file=sys.stderr, disable=not progress, dynamic_ncols=True,
    )
    # Log lines go through tqdm.write so that they do not tear the bar; only loggers that
    # print (the root, or "fgbias" if the application gave it its own handler).
    fg_logger = logging.getLogger("fgbias")
    printing = [logging.root, *([fg_logger] if fg_logger.handlers else [])]
    redirect = logging_redirect_tqdm(loggers=printing) if progress else contextlib.nullcontext()
    failure: tuple[Task, BaseException] | None = None
    opened = _open_executor(kind, workers or 0, scheduler, blas_threads, connect_timeout)
    with bar, redirect, opened as (ex, capacity, where, parent_pid):
        logger.info("computing %d tasks on %s", len(todo), where)
        running: dict[cf.Future, Task] = {}
        while True:
            while failure is None and ready and len(running) < capacity:
                t = todo[heapq.heappop(ready)]
                inputs = {d: str(results[d].path) for d in t.deps}
                with _signals_deferred():
                    fut = ex.submit(
                        execute_task, t.func, t.params, inputs, str(cache.root), t.key, t.name,
                        blas_threads=blas_threads, parent_pid=parent_pid,
                    )
                running[fut] = t
            if not running:
                break
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: index[running[f].key]):
                t = running.pop(fut)
                if fut.cancelled():
                    continue
                err = fut.exception()
                if err is not None:
                    if failure is None:
                        failure = (t, err)
                        for other in running:
                            other.cancel()
                    else:
                        logger.error("task %s also failed: %s", t.name, err)
                    continue
                key, summary, timings = fut.result()
                results[key] = Result(key=key, path=cache.path(key), summary=summary, timings=timings)
                logger.debug("done %s in %.2f s", t.name, float(timings.get("seconds", 0.0)))
                bar.set_postfix_str(t.name, refresh=False)
                bar.update(1)
                for child in dependents.get(key, ()):
                    waiting[child] -= 1
                    if waiting[child] == 0:
                        heapq.heappush(ready, index[child])

    if failure is not None:
        t, err = failure
        not_run = sum(1 for x in todo if x.key not in results) - 1
        logger.error("task %s failed; %d tasks not computed (finished ones are kept)", t.name, not_run)
        if isinstance(err, FgbiasError):
            raise FgbiasError(f"task {t.name!r} failed: {err}") from err
        if isinstance(err, BrokenProcessPool):
            msg = f"a worker process died (out of memory or killed?) while running task {t.name!r}"
            raise FgbiasError(msg) from err
        err.add_note(f"in fgbias task {t.name!r} (key {t.key})")
        raise err
