"""One thread setting for every stage, progress bars only on a terminal, light start-up."""

from __future__ import annotations

import subprocess
import sys

import pytest

from fgbias import threads
from fgbias.errors import ConfigError
from fgbias.progress import progress_bar, show_progress


def test_fgbias_threads_sets_blas_and_the_separation(monkeypatch):
    from threadpoolctl import threadpool_info

    from fgbias.separation.exact import _threads

    monkeypatch.setenv(threads.ENV, "1")
    assert threads.thread_count() == 1 and _threads() == 1
    limiter = threads.configure_threads()
    try:
        assert all(d["num_threads"] == 1 for d in threadpool_info() if d["user_api"] == "blas")
    finally:
        limiter.restore_original_limits()
    monkeypatch.delenv(threads.ENV)
    assert threads.thread_count() == threads.available_cores()


@pytest.mark.parametrize("bad", ["0", "-2", "two", "1.5"])
def test_bad_thread_count_is_a_one_line_error(monkeypatch, capsys, bad):
    from fgbias.cli import main

    monkeypatch.setenv(threads.ENV, bad)
    with pytest.raises(ConfigError, match="FGBIAS_THREADS must be a positive integer"):
        threads.thread_count()
    assert main(["tests"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fgbias: error: FGBIAS_THREADS") and err.count("\n") == 1


def test_limit_threads_wins_over_the_environment(monkeypatch):
    from fgbias.separation.exact import _threads

    monkeypatch.setenv(threads.ENV, "2")
    with threads.limit_threads(1):
        assert threads.thread_count() == 1 and _threads() == 1
    assert threads.thread_count() == 2
    env = threads.worker_environment(1)
    assert env[threads.ENV] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"


def test_study_workers_get_one_thread_for_everything(monkeypatch):
    # the local executor's worker initializer: every stage of a worker then uses blas_threads
    from fgbias.study import executors

    for var in (threads.ENV, "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    executors._init_local_worker(1)
    assert threads.thread_count() == 1
    monkeypatch.delenv(threads.ENV)


def test_progress_is_silent_off_a_terminal(capsys, monkeypatch):
    monkeypatch.delenv("FGBIAS_PROGRESS", raising=False)
    assert not show_progress()  # pytest captures stderr: not a terminal
    with progress_bar(3, "work") as bar:
        for _ in range(3):
            bar.update(1)
    assert capsys.readouterr().err == ""


def test_progress_bar_on_a_terminal(monkeypatch, capsys):
    monkeypatch.delenv("FGBIAS_PROGRESS", raising=False)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert show_progress()
    with progress_bar(2, "tau likelihood", unit="tau") as bar:
        bar.update(2)
    assert "tau likelihood" in capsys.readouterr().err
    monkeypatch.setenv("FGBIAS_PROGRESS", "0")
    assert not show_progress()


def test_command_start_up_imports_no_heavy_library():
    # what makes ``fgbias --help`` and ``fgbias tests`` slow: healpy, matplotlib, scipy, astropy
    code = ("import sys; from fgbias.cli import main; main(['tests']); "
            "heavy = [m for m in ('healpy', 'matplotlib', 'scipy', 'astropy') if m in sys.modules]; "
            "print('HEAVY', heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out


def test_exact_separation_prints_nothing_off_a_terminal_and_a_bar_on_one(capsys, monkeypatch):
    from fgbias.config import ModelConfig
    from fgbias.separation import separate
    from fgbias.separation.synthetic import synthetic_sky

    monkeypatch.delenv("FGBIAS_PROGRESS", raising=False)
    obs = synthetic_sky(2, seed=41).observation
    separate(obs, ModelConfig(), n_samples=0)
    out = capsys.readouterr()
    assert out.err == "" and out.out == ""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    separate(obs, ModelConfig(), n_samples=0)
    assert "separation" in capsys.readouterr().err


def test_study_bar_only_on_a_terminal(tmp_path, capsys, monkeypatch):
    """``fgbias paper`` off a terminal prints its log lines but no task bar (issue 10, item 4)."""
    from fgbias.cli import main

    monkeypatch.delenv("FGBIAS_PROGRESS", raising=False)
    args = ["paper", "--quick", "--cases", "1", "--r-inputs", "0", "--no-tau", "--executor", "serial"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert "fgbias tasks" not in capsys.readouterr().err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert "fgbias tasks" in capsys.readouterr().err
