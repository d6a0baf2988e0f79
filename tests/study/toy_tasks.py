"""Toy task functions for the executor tests: small, seeded, BLAS-using, writing .npy files.

Two side channels that do not enter any result (they are read from the environment, not from
the parameters, so the task keys do not see them):

``FGBIAS_TOY_LOG``    path of a file to which every task execution appends its label (one line),
                      to count executions across processes.
``FGBIAS_TOY_BLOCK``  ``"<label>:<path>"``: the task with that label writes half a file and
                      then waits while ``<path>`` exists, so a test can kill a run mid-task.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from fgbias.errors import FgbiasError
from fgbias.study.tasks import Task

MODULE = __name__


def _rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))


def _log_and_maybe_block(label: str, workdir: Path) -> None:
    log = os.environ.get("FGBIAS_TOY_LOG")
    if log:
        # O_APPEND writes of one short line are atomic across processes.
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{label}\n".encode())
        finally:
            os.close(fd)
    block = os.environ.get("FGBIAS_TOY_BLOCK", "")
    blocked_label, _, path = block.partition(":")
    if blocked_label == label and path:
        (workdir / "partial.npy").write_bytes(b"\x93NUMPY half-written")
        deadline = time.monotonic() + 60.0
        while os.path.exists(path) and time.monotonic() < deadline:
            time.sleep(0.02)


def _load(inputs: dict[str, Path], name: str) -> list[np.ndarray]:
    return [np.load(p / name) for p in inputs.values()]


def make(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """A seeded Gaussian vector x.npy."""
    _log_and_maybe_block(params["label"], workdir)
    x = _rng(params["seed"]).standard_normal(params["n"])
    np.save(workdir / "x.npy", x)
    return {"mean": float(x.mean())}


def combine(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Stack the inputs' x into a matrix and Cholesky-factor its Gram matrix (BLAS/LAPACK)."""
    _log_and_maybe_block(params["label"], workdir)
    m = np.concatenate(_load(inputs, "x.npy")).reshape(params["rows"], -1)
    gram = m @ m.T + m.shape[1] * np.eye(m.shape[0])
    chol = np.linalg.cholesky(gram)
    np.save(workdir / "x.npy", np.linalg.solve(chol, m).ravel())
    (workdir / "sub").mkdir()
    np.save(workdir / "sub" / "chol.npy", chol)
    return {"logdet": float(2 * np.log(np.diag(chol)).sum())}


def transform(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Input x plus seeded noise."""
    _log_and_maybe_block(params["label"], workdir)
    (x,) = _load(inputs, "x.npy")
    y = x + params["sigma"] * _rng(params["seed"]).standard_normal(x.shape)
    np.save(workdir / "x.npy", y)
    return {"std": float(y.std())}


def finalize(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Sum of the sorted inputs' x (sorted so the sum does not depend on input order)."""
    _log_and_maybe_block(params["label"], workdir)
    xs = _load(inputs, "x.npy")
    total = np.sort(np.concatenate(xs)).sum()
    np.save(workdir / "total.npy", np.array([total]))
    return {"total": float(total), "n_inputs": len(xs)}


def fail(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Raise the exception named in params, after writing a file (that must not survive)."""
    _log_and_maybe_block(params["label"], workdir)
    np.save(workdir / "junk.npy", np.zeros(3))
    if params["kind"] == "fgbias":
        raise FgbiasError(f"bad toy value: {params['value']}")
    raise ValueError(f"toy bug {params['value']}")


def die(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Kill the worker process outright (as the OOM killer would)."""
    _log_and_maybe_block(params["label"], workdir)
    os._exit(3)


def build_dag(seed: int = 0) -> list[Task]:
    """Six tasks: a0, a1 -> b -> c; a1 -> d; (b, c, d) -> e.  Listed out of order on purpose."""
    f = lambda name: f"{MODULE}:{name}"  # noqa: E731
    a0 = Task("make/i=0", f("make"), {"label": "a0", "seed": seed + 1, "n": 400})
    a1 = Task("make/i=1", f("make"), {"label": "a1", "seed": seed + 2, "n": 400})
    b = Task("combine", f("combine"), {"label": "b", "rows": 8}, deps=(a0.key, a1.key))
    c = Task("transform/of=b", f("transform"), {"label": "c", "seed": seed + 3, "sigma": 0.5}, deps=(b.key,))
    d = Task("transform/of=a1", f("transform"), {"label": "d", "seed": seed + 4, "sigma": 2.0}, deps=(a1.key,))
    e = Task("finalize", f("finalize"), {"label": "e"}, deps=(b.key, c.key, d.key))
    return [e, c, d, b, a1, a0]


def labels(tasks: list[Task]) -> dict[str, str]:
    """label -> key."""
    return {t.params["label"]: t.key for t in tasks}
