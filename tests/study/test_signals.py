"""Issue 11: interrupts and kills -- exit status, one line, no partial output, no orphan, resumable.

The commands run as real processes (``python -m fgbias ...``) and get real signals.  A killed
or interrupted ``fgbias paper`` must leave no worker process behind within 10 s, whatever the
executor, and its rerun must give exactly the results of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from fgbias.atomic import FolderInUseError, folder_lock
from fgbias.cli import main
from fgbias.study.paper import quick_config, run_paper

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
#: The study of these tests: `fgbias paper --quick --cases 1 --nside 8` (8 tasks of about a second).
ARGS = ["--quick", "--cases", "1", "--nside", "8", "--no-progress"]
CFG = dict(cases=("1",), nside=8, realizations=1, seed=2012, sampler="exact")


class _Reader:
    """Collects a pipe's lines in a thread (so the child never blocks on a full pipe)."""

    def __init__(self, pipe) -> None:
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._run, args=(pipe,), daemon=True)
        self._t.start()

    def _run(self, pipe) -> None:
        for line in iter(pipe.readline, ""):
            self.lines.append(line)

    def text(self) -> str:
        self._t.join(5)
        return "".join(self.lines)


def _start(args: list[str]) -> tuple[subprocess.Popen, _Reader]:
    proc = subprocess.Popen([sys.executable, "-m", "fgbias", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    return proc, _Reader(proc.stderr)


def _wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def _busy(proc: subprocess.Popen, cpu_s: float) -> bool:
    """The process has used ``cpu_s`` of CPU: it is past the interpreter start (handlers set)."""
    try:
        t = psutil.Process(proc.pid).cpu_times()
    except psutil.NoSuchProcess:
        return True
    return t.user + t.system >= cpu_s


def _expected_status(sig: int) -> int:
    return -signal.SIGKILL if sig == signal.SIGKILL else 128 + sig


def _check_message(err: str, sig: int) -> None:
    assert "Traceback" not in err, err
    if sig == signal.SIGKILL:
        return
    last = err.strip().splitlines()[-1]
    word = "interrupted by SIGINT" if sig == signal.SIGINT else "terminated by SIGTERM"
    assert last.startswith("fgbias: ") and word in last, err
    # one line of ours: nothing else of this process after the study's own log lines
    assert sum("fgbias: " in ln and ("interrupted" in ln or "terminated" in ln) for ln in err.splitlines()) == 1


@pytest.fixture(scope="module")
def sim4(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sig") / "sim"
    assert main(["simulate", "--test", "1", "--nside", "4", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("cpu_s", [1.5, 5.0])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_separate_interrupted(sig, cpu_s, sim4, tmp_path):
    outs = tmp_path / "outs"
    outs.mkdir()
    # a Gibbs run of minutes.  After 1.5 s of CPU the command is (on most machines) still
    # importing healpy, astropy and matplotlib, where Python 3.11 wraps the signal's exception
    # in a RuntimeError when it lands in a class body (CI failed on that once, status 1); after
    # 5 s it is sampling.
    proc, err = _start(["separate", sim4, "--out", outs / "SEP", "--sampler", "gibbs", "--samples", "500000",
                        "--chains", "1"])
    _wait_for(lambda: _busy(proc, cpu_s), 60, "the separation to start")
    assert proc.poll() is None
    proc.send_signal(sig)
    assert proc.wait(30) == _expected_status(sig)
    text = err.text()
    assert text.strip().count("\n") == 0, text  # exactly one line
    _check_message(text, sig)
    assert list(outs.iterdir()) == []  # no output, no hidden temporary


class _SignalOnSetName:
    """A descriptor that receives ``sig`` while its owner class is being created."""

    def __init__(self, sig: int) -> None:
        self.sig = sig

    def __set_name__(self, owner, name) -> None:
        signal.raise_signal(self.sig)  # main()'s handler raises Interrupted here


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_inside_a_class_body_is_an_interrupt(sig, tmp_path, capsys, monkeypatch):
    """The CI failure of stop 31, made deterministic: the signal lands in ``__set_name__``.

    Python 3.11 reports it as ``RuntimeError("Error calling __set_name__ ...")`` caused by our
    Interrupted; a wrapper made by hand is checked too, so that the test bites on any Python.
    It must be the interrupt's one line and status, not an internal error with a crash file.
    """
    import tempfile

    import fgbias.config
    from fgbias.errors import Interrupted

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where a crash file would go

    def class_body(*a, **k):
        type("Frame", (), {"equinox": _SignalOnSetName(sig)})
        raise AssertionError("the signal did not arrive")

    def wrapped(*a, **k):
        try:
            raise Interrupted(sig)
        except Interrupted as exc:
            raise RuntimeError("a library's wrapper") from exc

    for broken in (class_body, wrapped):
        monkeypatch.setattr(fgbias.config, "get_case", broken)
        code = main(["simulate", "--test", "1", "--out", str(tmp_path / "D")])
        err = capsys.readouterr().err
        assert code == _expected_status(sig), err
        assert err.strip().count("\n") == 0, err
        _check_message(err, sig)
        assert not (tmp_path / "D").exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith("fgbias-crash-")]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_every_route_of_an_interrupt_ends_in_the_same_line(sig, tmp_path, capsys, monkeypatch):
    """The interrupt reaches the top level as our Interrupted, wrapped in another exception, or
    (SIGINT before the handler) as a KeyboardInterrupt, through fgbias.cli.main or through
    ``python -m fgbias`` (fgbias.__main__).  Each route gives the same one line and 128 + signal:
    one function words it (fgbias.errors.report_interrupt)."""
    import fgbias.__main__ as entry
    import fgbias.config
    from fgbias.errors import Interrupted

    def interrupted(*a, **k):
        raise Interrupted(sig)

    def wrapped(*a, **k):
        try:
            raise Interrupted(sig)
        except Interrupted as exc:
            raise RuntimeError("a library's wrapper") from exc

    def keyboard(*a, **k):
        raise KeyboardInterrupt

    lines = []
    for broken in (interrupted, wrapped) + ((keyboard,) if sig == signal.SIGINT else ()):
        monkeypatch.setattr(fgbias.config, "get_case", broken)
        assert main(["simulate", "--test", "1", "--out", str(tmp_path / "D")]) == _expected_status(sig)
        lines.append(capsys.readouterr().err)
        try:
            broken()
        except BaseException as exc:  # the handler of python -m fgbias, before fgbias.cli exists
            assert entry._interrupt_status(exc) == _expected_status(sig)
        lines.append(capsys.readouterr().err)
    assert entry._interrupt_status(ValueError("a bug")) is None  # a bug is not an interrupt
    assert capsys.readouterr().err == ""
    for err in lines:
        assert err.strip().count("\n") == 0, err
        _check_message(err, sig)
    assert len(set(lines)) == 1, lines
    assert not (tmp_path / "D").exists()


def test_an_interrupt_waits_for_the_end_of_a_submit():
    """The CI-sized guard of a flake seen under load: SIGTERM while the process pool spawned a
    worker inside submit left that worker reading an empty pipe (an EOFError traceback after
    the one line).  The signal mask of the main thread alone does not hold the interrupt back:
    the kernel gives the signal to another thread, and Python still runs the handler in the
    main thread.  Checked twice: the handler called where Python calls it (deterministic), and
    a real signal that another thread takes; the Interrupted must come after the block."""
    import fgbias.errors as errors
    from fgbias.errors import Interrupted, install_signal_handlers, restore_signal_handlers
    from fgbias.study.executors import _signals_deferred

    go = threading.Event()

    def sender() -> None:  # started before the block: its signal mask is not blocked
        go.wait(10)
        os.kill(os.getpid(), signal.SIGTERM)

    old = install_signal_handlers()
    t = threading.Thread(target=sender, daemon=True)
    t.start()
    reached = []
    try:
        with pytest.raises(Interrupted) as info:
            with _signals_deferred():
                signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)  # what CPython does
                reached.append("handler")
        assert info.value.signum == signal.SIGTERM and reached == ["handler"]
        with pytest.raises(Interrupted) as info:
            with _signals_deferred():
                go.set()
                t.join(10)
                # Python bytecode: the handler runs here, in the main thread, once the thread
                # the kernel chose has taken the signal; wait until it has
                deadline = time.monotonic() + 20.0
                while getattr(errors, "_DEFER").pending is None and time.monotonic() < deadline:
                    pass
                reached.append("signal")
        assert info.value.signum == signal.SIGTERM and reached == ["handler", "signal"]
    finally:
        restore_signal_handlers(old)


def test_a_deferral_keeps_no_stale_interrupt():
    """A handler that runs between a deferral's end and its check raises at once; the signal it
    leaves behind must not come again at the next deferral (a run would stop for nothing).
    Outside the main thread nothing is deferred: the handler raises in the main thread."""
    import fgbias.errors as errors
    from fgbias.errors import Interrupted, install_signal_handlers, interrupts_deferred, restore_signal_handlers

    old = install_signal_handlers()
    try:
        errors._DEFER.pending = signal.SIGINT  # held back, its deferral just ended
        with pytest.raises(Interrupted):
            signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)
        errors.interrupt_done()
        with interrupts_deferred():
            pass  # must not raise
        inside, release = threading.Event(), threading.Event()

        def submitter() -> None:
            with interrupts_deferred():
                inside.set()
                release.wait(10)

        t = threading.Thread(target=submitter, daemon=True)
        t.start()
        assert inside.wait(10)
        try:
            with pytest.raises(Interrupted):  # raised here, not held for the other thread
                signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)
        finally:
            release.set()
            t.join(10)
        assert errors._DEFER.depth == 0 and errors._DEFER.pending is None
    finally:
        restore_signal_handlers(old)


def test_the_interrupt_line_without_a_stderr(monkeypatch):
    """With stderr closed (``2>&-``: sys.stderr is None) the status still comes back."""
    from fgbias.errors import report_interrupt

    monkeypatch.setattr(sys, "stderr", None)
    assert report_interrupt(signal.SIGTERM) == 128 + signal.SIGTERM


class _SignalInDel:
    """An object whose finalizer receives ``sig``: Python drops an exception raised there,
    as it does in importlib's module-lock callbacks during an import ("Exception ignored")."""

    def __init__(self, sig: int) -> None:
        self.sig = sig

    def __del__(self) -> None:
        signal.raise_signal(self.sig)


@pytest.fixture
def quick_redelivery(monkeypatch):
    """Re-raise a dropped interrupt after 0.2 s (2 s in use), and record what reaches the
    interpreter's unraisable hook (our dropped Interrupted must not)."""
    import fgbias.errors

    monkeypatch.setattr(fgbias.errors, "REDELIVER_S", 0.2)
    seen: list = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))
    return seen


def _sleep_until_interrupted(limit_s: float) -> None:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        time.sleep(0.01)
    raise AssertionError(f"no interrupt within {limit_s} s")


def test_a_dropped_interrupt_is_raised_again(quick_redelivery):
    from fgbias.errors import Interrupted, install_signal_handlers, restore_signal_handlers

    old = install_signal_handlers()
    try:
        t0 = time.monotonic()
        with pytest.raises(Interrupted) as info:
            obj = _SignalInDel(signal.SIGTERM)
            del obj  # the handler's exception is dropped here ...
            _sleep_until_interrupted(10.0)  # ... and raised again by the watch
        assert info.value.signum == signal.SIGTERM
        assert 0.15 < time.monotonic() - t0 < 5.0
    finally:
        restore_signal_handlers(old)
    assert quick_redelivery == []  # silent: the dropped one is not printed


def test_the_watch_lets_a_clean_up_finish(quick_redelivery):
    """While an Interrupted unwinds (a slow ``finally``), it is not raised again."""
    from fgbias.errors import Interrupted, install_signal_handlers, interrupt_done, restore_signal_handlers

    old = install_signal_handlers()
    steps: list[str] = []
    try:
        with pytest.raises(Interrupted):
            try:
                signal.raise_signal(signal.SIGTERM)
            finally:
                time.sleep(1.0)  # five re-deliveries' worth
                steps.append("clean-up done")
        interrupt_done()
        time.sleep(0.5)  # acknowledged: nothing more comes
    finally:
        restore_signal_handlers(old)
    assert steps == ["clean-up done"]


def test_main_ends_on_a_dropped_interrupt(quick_redelivery, tmp_path, capsys, monkeypatch):
    """A command whose signal was dropped still ends in the interrupt's one line and status."""
    import fgbias.config

    def drops_the_signal(*a, **k):
        obj = _SignalInDel(signal.SIGTERM)
        del obj
        _sleep_until_interrupted(20.0)

    monkeypatch.setattr(fgbias.config, "get_case", drops_the_signal)
    t0 = time.monotonic()
    code = main(["simulate", "--test", "1", "--out", str(tmp_path / "D")])
    err = capsys.readouterr().err
    assert code == _expected_status(signal.SIGTERM), err
    assert time.monotonic() - t0 < 15.0
    assert err.strip().count("\n") == 0, err
    _check_message(err, signal.SIGTERM)
    assert not (tmp_path / "D").exists()
    assert quick_redelivery == []


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "study"
    run_paper(out, quick_config(**CFG), executor="serial", progress=False)
    return out


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _interrupt_paper(sig: int, out: Path, extra: list[str], min_children: int) -> None:
    proc, err = _start(["paper", "--out", out, *ARGS, *extra])
    # wait until the workers exist and the study has started computing
    _wait_for(lambda: proc.poll() is not None or ("computing" in "".join(err.lines)
                                                   and len(_descendants(proc.pid)) >= min_children),
              300, "the study's workers")
    assert proc.poll() is None, err.text()
    kids = _descendants(proc.pid)
    proc.send_signal(sig)
    assert proc.wait(60) == _expected_status(sig)
    _check_message(err.text(), sig)
    # no worker survives its driver by more than 10 s
    _, alive = psutil.wait_procs(kids, timeout=10)
    survivors = []
    for p in alive:
        try:
            if p.status() != psutil.STATUS_ZOMBIE:  # a zombie computes nothing; init reaps it
                survivors.append(" ".join(p.cmdline())[:200])
                p.kill()
        except psutil.Error:
            pass
    assert survivors == [], survivors


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_paper_interrupted_leaves_no_process_and_resumes(sig, reference, tmp_path):
    out = tmp_path / "study"
    _interrupt_paper(sig, out, ["--executor", "local", "--workers", "2"], min_children=2)
    if sig != signal.SIGKILL:  # a driver that could clean up left no partial result
        assert [p.name for p in (out / "cache").iterdir() if p.name.startswith(".")] == []
    # the rerun (a SIGKILL leaves its lock file: it must not block) gives the reference results
    res = run_paper(out, quick_config(**CFG), executor="serial", progress=False)
    assert res["rows"] == json.loads((reference / "table.json").read_text())
    assert (out / "table.json").read_text() == (reference / "table.json").read_text()
    for p in (out / "cache").iterdir():
        assert not p.name.startswith("."), f"leftover temporary {p.name}"


def test_paper_killed_with_dask_local_cluster_leaves_no_process(tmp_path):
    pytest.importorskip("distributed")
    _interrupt_paper(signal.SIGKILL, tmp_path / "study", ["--executor", "dask", "--workers", "2"], min_children=2)


# --------------------------------------------------------------------------- the lock


def test_second_run_on_a_folder_in_use_is_refused(tmp_path, capsys):
    out = tmp_path / "study"
    out.mkdir()
    with folder_lock(out, "study folder"):
        rc = main(["paper", "--out", str(out), *ARGS])
        err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "in use" in lines[0] and str(os.getpid()) in lines[0] and "Traceback" not in err
    # nothing was written: no study.json, no cache
    assert sorted(p.name for p in out.iterdir()) == [".fgbias.lock"]


def test_lock_of_a_dead_process_does_not_block(tmp_path):
    out = tmp_path / "study"
    out.mkdir()
    code = ("import sys, time; from fgbias.atomic import folder_lock\n"
            "with folder_lock(sys.argv[1]):\n    print('locked', flush=True); time.sleep(600)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FolderInUseError, match=f"pid {holder.pid}"):
            with folder_lock(out):
                pass
    finally:
        holder.kill()
        holder.wait(10)
    assert (out / ".fgbias.lock").is_file()  # the dead holder's file is still there ...
    with folder_lock(out):  # ... and does not block
        pass
