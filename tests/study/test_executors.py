"""The generic execution layer: keys, cache integrity, executors, resuming, atomic writes.

The reference for "identical results" is always an independent one: the sha256 of the files
on disk, hashed here (not taken from the manifests the code under test wrote), compared
between executors, worker counts and interrupted/uninterrupted runs.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from fgbias import atomic
from fgbias.atomic import (
    OutputExistsError,
    atomic_directory,
    atomic_write_bytes,
    atomic_write_json,
    sweep_stale,
)
from fgbias.errors import FgbiasError
from fgbias.study import tasks as tasks_mod
from fgbias.study.cache import RESULT_FILE, ResultCache, read_summary
from fgbias.study.executors import compute_in_cache, execute_task, run_tasks, topological_order
from fgbias.study.tasks import Task

from . import toy_tasks
from .toy_tasks import build_dag, labels


def tree_digests(folder: Path) -> dict[str, str]:
    """sha256 of every file under folder except the run record (which holds timings)."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != RESULT_FILE
    }


def all_digests(results: dict) -> dict[str, dict[str, str]]:
    return {k: tree_digests(r.path) for k, r in results.items()}


def hidden_entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name.startswith("."))


@pytest.fixture
def toy_log(tmp_path, monkeypatch):
    """Execution log shared by all processes (workers inherit the environment)."""
    log = tmp_path / "executions.log"
    log.touch()
    monkeypatch.setenv("FGBIAS_TOY_LOG", str(log))
    monkeypatch.delenv("FGBIAS_TOY_BLOCK", raising=False)
    return lambda: log.read_text().split()


def toy_func(name: str) -> str:
    return f"{toy_tasks.__name__}:{name}"


# --------------------------------------------------------------------------- keys and tasks


def test_key_depends_on_params_deps_and_code(tmp_path, monkeypatch):
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    src = mod_dir / "fgbias_toy_keymod.py"
    src.write_text("def f(params, inputs, workdir):\n    return {}\n")
    monkeypatch.syspath_prepend(str(mod_dir))
    tasks_mod.source_hash.cache_clear()
    t = Task("x", "fgbias_toy_keymod:f", {"a": 1, "b": [1, 2]})
    assert len(t.key) == 20 and all(ch in "0123456789abcdef" for ch in t.key)
    # Same content under another label or dict order: same key; tuples normalize to lists.
    assert Task("other label", "fgbias_toy_keymod:f", {"b": (1, 2), "a": 1}).key == t.key
    assert Task("x", "fgbias_toy_keymod:f", {"a": 2, "b": [1, 2]}).key != t.key
    assert Task("x", "fgbias_toy_keymod:f", {"a": 1, "b": [1, 2]}, deps=(t.key,)).key != t.key
    # Editing the module that holds the function invalidates the key.
    src.write_text("def f(params, inputs, workdir):\n    return {'edited': True}\n")
    tasks_mod.source_hash.cache_clear()
    assert Task("x", "fgbias_toy_keymod:f", {"a": 1, "b": [1, 2]}).key != t.key
    tasks_mod.source_hash.cache_clear()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"func": "no_colon"}, "module:function"),
        ({"func": "mod:1bad"}, "module:function"),
        ({"params": {"x": object()}}, "not JSON-serializable"),
        ({"params": {"x": float("nan")}}, "not JSON-serializable"),
    ],
)
def test_bad_task_definitions(kwargs, match):
    base = {"name": "t", "func": toy_func("make"), "params": {}}
    with pytest.raises(FgbiasError, match=match):
        Task(**{**base, **kwargs})


def test_topological_order_cycles_and_missing_deps():
    dag = build_dag()
    order = topological_order(dag)
    pos = {t.key: i for i, t in enumerate(order)}
    assert len(order) == 6 and all(pos[d] < pos[t.key] for t in order for d in t.deps)
    with pytest.raises(FgbiasError, match="not among the tasks"):
        topological_order(dag[:-1])  # a0 missing
    # A cycle cannot arise from content keys; build one with hand-made keys.
    x = _with_key(Task("x", toy_func("make"), {"label": "x"}, deps=("k_y",)), "k_x")
    y = _with_key(Task("y", toy_func("make"), {"label": "y"}, deps=("k_x",)), "k_y")
    with pytest.raises(FgbiasError, match="dependency cycle among tasks: x, y") as info:
        topological_order([x, y, *dag])
    assert "\n" not in str(info.value)


def _with_key(task: Task, key: str) -> Task:
    task.__dict__["key"] = key  # overrides the cached_property, for the cycle test only
    return task


# --------------------------------------------------------------------------- executors


def test_dag_identical_across_executors(tmp_path, toy_log):
    dag = build_dag()
    digests, summaries = {}, {}
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}
    ) as cluster:
        runs = [
            ("serial", "serial", 1, None),
            ("local", "local", 2, None),
            ("dask", "dask", 2, None),  # run_tasks starts its own LocalCluster
            ("dask-scheduler", "dask", None, cluster.scheduler_address),  # joins a running one
        ]
        for label, executor, workers, scheduler in runs:
            cache = ResultCache(tmp_path / label)
            res = run_tasks(dag, cache, executor=executor, workers=workers, scheduler=scheduler, progress=False)
            assert set(res) == {t.key for t in dag}
            assert all(r.path == cache.root / r.key and not r.cached for r in res.values())
            pids = {r.timings["pid"] for r in res.values()}
            assert (pids == {os.getpid()}) == (executor == "serial")  # really ran elsewhere
            digests[label] = all_digests(res)
            summaries[label] = {k: r.summary for k, r in res.items()}
    for label in digests:
        assert digests[label] == digests["serial"], label
        assert summaries[label] == summaries["serial"], label
    assert sorted(toy_log()) == sorted(["a0", "a1", "b", "c", "d", "e"] * len(runs))
    for executor in digests:
        assert hidden_entries(tmp_path / executor) == []


def test_second_run_recomputes_nothing(tmp_path, toy_log):
    dag = build_dag(seed=10)
    cache = ResultCache(tmp_path / "cache")
    first = run_tasks(dag, cache, executor="serial", progress=False)
    n_exec = len(toy_log())
    assert n_exec == 6
    second = run_tasks(dag, cache, executor="local", workers=2, progress=False)
    assert len(toy_log()) == n_exec  # nothing ran
    assert all(r.cached for r in second.values())
    assert all_digests(second) == all_digests(first)
    assert {k: r.summary for k, r in second.items()} == {k: r.summary for k, r in first.items()}
    # the summary is also what the dependency reader sees
    e = labels(dag)["e"]
    assert read_summary(cache.path(e)) == first[e].summary
    # compute_in_cache() of a cached task does not compute either
    assert compute_in_cache(cache, dag[0]).cached and len(toy_log()) == n_exec


def test_kill_midway_then_resume(tmp_path, toy_log, monkeypatch):
    dag = build_dag(seed=20)
    keys = labels(dag)
    ref = run_tasks(dag, ResultCache(tmp_path / "ref"), executor="serial", progress=False)

    cache_root = tmp_path / "cache"
    block = tmp_path / "block"
    block.touch()
    toy_root = Path(toy_tasks.__file__).parents[len(toy_tasks.__name__.split(".")) - 1]
    env = {
        **os.environ,
        "FGBIAS_TOY_BLOCK": f"d:{block}",
        "PYTHONPATH": os.pathsep.join([str(toy_root), os.environ.get("PYTHONPATH", "")]),
    }
    script = textwrap.dedent(
        f"""
        import sys
        from {toy_tasks.__name__} import build_dag
        from fgbias.study.cache import ResultCache
        from fgbias.study.executors import run_tasks
        run_tasks(build_dag(seed=20), ResultCache(sys.argv[1]), executor="local", workers=2, progress=False)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(cache_root)], env=env, start_new_session=True)
    try:
        done_first = [keys[k] for k in ("a0", "a1", "b", "c")]
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            finished = all((cache_root / k / RESULT_FILE).is_file() for k in done_first)
            d_running = any(p.name.startswith(f".{keys['d']}.tmp-") for p in cache_root.glob(".*"))
            if finished and d_running:
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        else:
            pytest.fail("the first tasks did not finish in time")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker processes
        proc.wait()
    # Killed: d is half-written in a temporary, e never started, nothing under their keys.
    assert not (cache_root / keys["d"]).exists() and not (cache_root / keys["e"]).exists()
    assert any(name.startswith(f".{keys['d']}.tmp-") for name in hidden_entries(cache_root))
    block.unlink()

    before = len(toy_log())
    res = run_tasks(dag, ResultCache(cache_root), executor="local", workers=2, progress=False)
    assert sorted(toy_log()[before:]) == ["d", "e"]  # only the unfinished tasks ran
    assert {r.cached for k, r in res.items() if k not in (keys["d"], keys["e"])} == {True}
    assert all_digests(res) == all_digests(ref)
    assert hidden_entries(cache_root) == []  # the killed temporary was swept, not used
    assert "partial.npy" not in tree_digests(res[keys["d"]].path)


@pytest.mark.parametrize("damage", ["truncate", "flip_byte", "delete_file", "no_record", "bad_record", "wrong_key"])
def test_corrupt_entry_is_recomputed(tmp_path, toy_log, damage):
    dag = build_dag(seed=30)
    keys = labels(dag)
    cache = ResultCache(tmp_path / "cache")
    first = run_tasks(dag, cache, executor="serial", progress=False)
    good = all_digests(first)
    entry = cache.path(keys["b"])
    target = entry / "sub" / "chol.npy"
    if damage == "truncate":
        target.write_bytes(target.read_bytes()[:-7])
    elif damage == "flip_byte":  # same size: only the sha256 can tell
        data = bytearray(target.read_bytes())
        data[-1] ^= 0x01
        target.write_bytes(bytes(data))
    elif damage == "delete_file":
        target.unlink()
    elif damage == "no_record":
        (entry / RESULT_FILE).unlink()
    elif damage == "bad_record":
        (entry / RESULT_FILE).write_text('{"format": "fgbias-result/1", "key": ')
    elif damage == "wrong_key":
        rec = json.loads((entry / RESULT_FILE).read_text())
        rec["key"] = keys["a0"]
        (entry / RESULT_FILE).write_text(json.dumps(rec))
    before = len(toy_log())
    second = run_tasks(dag, cache, executor="serial", progress=False)
    # Only the damaged entry is recomputed: the others are intact and keyed by b's key.
    assert toy_log()[before:] == ["b"]
    assert not second[keys["b"]].cached
    assert all_digests(second) == good
    assert hidden_entries(cache.root) == []


def test_failing_task_keeps_finished_results(tmp_path, toy_log):
    dag = build_dag(seed=40)
    keys = labels(dag)
    bug = Task("fail/bug", toy_func("fail"), {"label": "bug", "kind": "bug", "value": 7}, deps=(keys["a0"],))
    user = Task("fail/user", toy_func("fail"), {"label": "user", "kind": "fgbias", "value": -1})
    cache = ResultCache(tmp_path / "cache")
    with pytest.raises(ValueError, match="toy bug 7") as info:
        run_tasks([*dag, bug], cache, executor="serial", progress=False)
    assert any("fail/bug" in note for note in getattr(info.value, "__notes__", []))
    assert not cache.path(bug.key).exists() and hidden_entries(cache.root) == []
    assert cache.get(dag[-1]) is not None  # a0 finished before the failure and is kept
    with pytest.raises(FgbiasError, match="task 'fail/user' failed: bad toy value: -1") as info:
        run_tasks([user], cache, executor="local", workers=2, progress=False)
    assert "\n" not in str(info.value)


def test_dead_worker_is_a_clear_error(tmp_path, toy_log):
    dag = build_dag(seed=45)
    dying = Task("die", toy_func("die"), {"label": "die"})
    cache = ResultCache(tmp_path / "cache")
    with pytest.raises(FgbiasError, match="worker process died .* task 'die'"):
        run_tasks([dying, *dag], cache, executor="local", workers=2, progress=False)
    assert not cache.path(dying.key).exists()
    # The next run computes what is missing (the dead task's temporary is swept).
    res = run_tasks(dag, cache, executor="local", workers=2, progress=False)
    assert set(res) == {t.key for t in dag} and hidden_entries(cache.root) == []


def test_concurrent_duplicate_keeps_existing(tmp_path, toy_log):
    (a0,) = [t for t in build_dag(seed=50) if t.params["label"] == "a0"]
    root = tmp_path / "cache"
    root.mkdir()
    first = execute_task(a0.func, a0.params, {}, str(root), a0.key, a0.name)
    mtime = (root / a0.key / RESULT_FILE).stat().st_mtime_ns
    second = execute_task(a0.func, a0.params, {}, str(root), a0.key, a0.name)
    assert second == first and toy_log() == ["a0"]  # found published: not recomputed
    assert (root / a0.key / RESULT_FILE).stat().st_mtime_ns == mtime


# --------------------------------------------------------------------------- bad settings


def test_unreachable_scheduler_fails_fast(tmp_path, toy_log):
    cache = ResultCache(tmp_path / "cache")
    t0 = time.monotonic()
    with pytest.raises(FgbiasError, match=r"^cannot reach Dask scheduler at tcp://127\.0\.0\.1:1: ") as info:
        run_tasks(build_dag(seed=60), cache, executor="dask", scheduler="tcp://127.0.0.1:1", progress=False)
    assert time.monotonic() - t0 < 10.0  # the default connect timeout is 5 s
    assert "\n" not in str(info.value)
    assert toy_log() == [] and list(cache.root.iterdir()) == []


@pytest.mark.skipif(importlib.util.find_spec("mpi4py") is not None, reason="mpi4py is installed")
def test_mpi_without_mpi4py(tmp_path):
    match = r"executor 'mpi' needs mpi4py: pip install fgbias\[mpi\]; launch under mpiexec"
    with pytest.raises(FgbiasError, match=match):
        run_tasks(build_dag(seed=70), ResultCache(tmp_path / "cache"), executor="mpi", progress=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"executor": "threads"}, "unknown executor 'threads'"),
        ({"workers": 0}, "positive integer, got 0"),
        ({"executor": "local", "scheduler": "tcp://h:1"}, "needs executor 'dask'"),
    ],
)
def test_bad_executor_settings(tmp_path, kwargs, match):
    with pytest.raises(FgbiasError, match=match):
        run_tasks(build_dag(seed=80), ResultCache(tmp_path / "cache"), progress=False, **kwargs)


# --------------------------------------------------------------------------- atomic writes


def test_atomic_directory_exception_leaves_nothing(tmp_path):
    final = tmp_path / "out"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_directory(final) as tmp:
            (tmp / "table.json").write_text("{}")
            (tmp / "figures").mkdir()
            (tmp / "figures" / "a.png").write_bytes(b"\x89PNG")
            assert tmp.parent == tmp_path and tmp.name.startswith(".out.tmp-")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_publish_and_overwrite(tmp_path):
    final = tmp_path / "deep" / "out"
    with atomic_directory(final) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (final / "a.txt").read_text() == "one"
    with pytest.raises(OutputExistsError, match="output folder already exists"):
        with atomic_directory(final) as tmp:
            pytest.fail("must refuse before the block runs")
    with pytest.raises(RuntimeError):
        with atomic_directory(final, overwrite=True) as tmp:
            (tmp / "b.txt").write_text("two")
            raise RuntimeError
    # the old one is untouched; every published folder carries fgbias's marker
    assert sorted(p.name for p in final.iterdir()) == [atomic.MARKER, "a.txt"]
    with atomic_directory(final, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("two")
    assert sorted(p.name for p in final.iterdir()) == [atomic.MARKER, "b.txt"]
    assert hidden_entries(final.parent) == []


def test_atomic_write_files(tmp_path):
    p = tmp_path / "sub" / "x.json"
    atomic_write_json(p, {"b": 1, "a": [1.5, None]})
    assert json.loads(p.read_text()) == {"a": [1.5, None], "b": 1}
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")  # fails mid-write: the old content stays
    assert json.loads(p.read_text()) == {"a": [1.5, None], "b": 1}
    assert sorted(q.name for q in p.parent.iterdir()) == ["x.json"]


def test_sweep_restores_interrupted_replacement(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    tag = f"{dead.pid}@{atomic._HOST_TAG}-0a1b2c3d"
    old = tmp_path / f".out.old-{tag}"  # killed between "rename old aside" and "rename new in"
    old.mkdir()
    (old / "keep.txt").write_text("computed")
    tmp = tmp_path / f".out.tmp-{tag}"  # and the new copy that never made it
    tmp.mkdir()
    live = tmp_path / f".other.tmp-{os.getppid()}@{atomic._HOST_TAG}-0a1b2c3d"  # a live process
    live.mkdir()
    swept = sweep_stale(tmp_path)
    assert sorted(p.name for p in swept) == sorted([old.name, tmp.name])
    assert (tmp_path / "out" / "keep.txt").read_text() == "computed"
    assert hidden_entries(tmp_path) == [live.name]
