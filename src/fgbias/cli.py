"""The ``fgbias`` command: a thin layer over the Python API.

Every user error (:class:`fgbias.errors.FgbiasError`) becomes one line on stderr,
``fgbias: error: <problem and value>``, and exit status 2, with no traceback; SIGINT and SIGTERM
become one line and status 130 and 143; any other exception is a bug, reported in one line that
names the file holding its traceback (printed too under ``--debug`` or ``FGBIAS_DEBUG=1``). Commands that
write a folder build it under a temporary name and rename it when complete, so a failed run
leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgbias.errors import (FgbiasError, Interrupted, install_signal_handlers, interrupt_behind, report_interrupt,
                           restore_signal_handlers)


class _Commands(typer.core.TyperGroup):
    """The command group; a KeyboardInterrupt inside a command is our interrupt.

    Our handler makes SIGINT raise :class:`Interrupted`, but a library may have put Python's own
    handler back (or raise KeyboardInterrupt itself); typer would turn that into a silent
    status 130.  Converted here, it gets the interrupt's one line like any other.
    """

    def make_context(self, *args, **kwargs):  # the top level's options and eager callbacks
        try:
            return super().make_context(*args, **kwargs)
        except KeyboardInterrupt as exc:
            raise Interrupted(2) from exc  # 2: SIGINT

    def invoke(self, ctx):  # the command itself (and its own options)
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise Interrupted(2) from exc


app = typer.Typer(
    cls=_Commands,
    name="fgbias",
    help="Bias on r and tau from mis-modelled polarized Galactic foregrounds "
    "(Armitage-Caplan et al. 2012): simulate, separate, likelihood, and the paper's study. "
    "Exit status: 0 done, 2 bad input (one line, nothing written), 130/143 interrupted (SIGINT/SIGTERM), "
    "1 internal error (--debug or FGBIAS_DEBUG=1 prints its traceback).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _echo_table(rows: list[dict], columns: list[str]) -> None:
    widths = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in columns}
    typer.echo("  ".join(c.ljust(widths[c]) for c in columns))
    typer.echo("  ".join("-" * widths[c] for c in columns))
    for r in rows:
        typer.echo("  ".join(str(r[c]).ljust(widths[c]) for c in columns))


@app.command("tests")
def tests_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """List the embedded test cases (the paper's Table 1 and its variants)."""
    from fgbias.config import case_ids, get_case

    rows = [get_case(i).summary() for i in case_ids()]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
    else:
        _echo_table(rows, ["id", "name", "simulation", "model"])


@app.command("simulate")
def simulate_cmd(
    test: Annotated[str, typer.Option("--test", help="case id (fgbias tests) or a case TOML file")],
    out: Annotated[Path, typer.Option("--out", help="output folder (must not exist unless --overwrite)")],
    r: Annotated[float, typer.Option("--r", help="tensor-to-scalar ratio of the CMB")] = 0.0,
    seed: Annotated[int, typer.Option("--seed", help="seed of the random streams")] = 0,
    nside: Annotated[Optional[int], typer.Option("--nside", help="HEALPix Nside (power of two, 4-64)")] = None,
    realization: Annotated[int, typer.Option("--realization", help="realization index")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output folder")] = False,
) -> None:
    """Simulate the multi-frequency Q/U sky of one test case and write it to a folder."""
    from fgbias.atomic import check_output
    from fgbias.config import get_case
    from fgbias.sky.simulate import check_run, simulate, write_simulation

    # every input is checked before anything is computed or written
    case = get_case(test)
    check_run(r, seed, realization)
    check_output(out, overwrite, inputs=(Path(test),) if Path(test).suffix == ".toml" else ())
    sky = simulate(case, r=r, seed=seed, nside=nside, realization=realization)
    write_simulation(sky, out, overwrite=overwrite)
    typer.echo(f"wrote {out}: case {case.id}, r = {r:g}, seed {seed}, Nside {sky.nside}, "
               f"{len(sky.observation.channels)} channels, fsky = {sky.mask.mean():.3f}")


def _register_optional() -> None:
    """Commands of later pipeline stages, registered when their modules are present."""
    import importlib

    for module, attr, name in (
        ("fgbias.separation.cli", "separate_cmd", "separate"),
        ("fgbias.likelihood.cli", "likelihood_cmd", "likelihood"),
        ("fgbias.likelihood.joint_cli", "joint_cmd", "joint"),
        ("fgbias.study.cli", "paper_cmd", "paper"),
        ("fgbias.study.cli", "compare_cmd", "compare"),
    ):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(module.rsplit(".", 1)[0]):
                continue
            raise
        app.command(name)(getattr(mod, attr))


@app.command("bench")
def bench_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the results as JSON")] = False,
    quick: Annotated[bool, typer.Option("--quick", help="smaller problems, for a smoke test")] = False,
    only: Annotated[Optional[str], typer.Option("--only", help="comma-separated sections: sky,separation,likelihood,study")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="also write the JSON to this file")] = None,
) -> None:
    """Measure the speed of every stage (the project's benchmark; targets are in the issues)."""
    from fgbias.bench import run_bench

    sections = None if only is None else [s.strip() for s in only.split(",") if s.strip()]
    result = run_bench(sections=sections, quick=quick, progress=not as_json)
    text = json.dumps(result, indent=2)
    if out is not None:
        from fgbias.atomic import atomic_write_text

        atomic_write_text(out, text + "\n")
    if as_json:
        typer.echo(text)
    else:
        from fgbias.bench import format_bench

        typer.echo(format_bench(result))


_register_optional()


#: Where a user reports a bug (named in the one line of an unexpected error).
REPORT_TO = "the fgbias developers (the project's issue tracker)"
#: Environment variable that, like ``--debug``, shows the traceback of an unexpected error.
DEBUG_ENV = "FGBIAS_DEBUG"


def _report_internal_error(exc: BaseException, debug: bool) -> int:
    """The last resort: one line naming the bug and where to report it (traceback on --debug)."""
    import tempfile
    import traceback

    text = "".join(traceback.format_exception(exc))
    where = ""
    try:
        fd, path = tempfile.mkstemp(prefix="fgbias-crash-", suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            fh.write(f"command: {' '.join(map(str, sys.argv))}\n\n{text}")
        where = f"; the traceback is in {path}"
    except OSError:
        pass
    if debug:
        sys.stderr.write(text)
    first = (str(exc).strip().splitlines() or [""])[0]
    typer.echo(f"fgbias: internal error: {type(exc).__name__}: {first} -- this is a bug in fgbias, please "
               f"report it to {REPORT_TO}{where} (rerun with --debug or {DEBUG_ENV}=1 to print it)", err=True)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app and return its exit status.

    * a user error (:class:`FgbiasError`, a bad option): one line and status 2;
    * SIGINT / SIGTERM: one line and status 130 / 143 (128 + the signal), after the clean-up of
      every temporary (no partial output is left);
    * anything else is a bug: one line naming where to report it and the file holding the
      traceback, status 1; ``--debug`` (anywhere on the command line) or ``FGBIAS_DEBUG=1``
      also prints the traceback.
    """
    args = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")
    args = [a for a in args if a != "--debug"]
    old_handlers: dict = {}
    try:
        # the handlers first, then every import inside the try: a signal during an import
        # (python -m fgbias has its handlers from the start) is an interrupt, not a traceback
        old_handlers = install_signal_handlers()
        from fgbias import io
        from fgbias.memory import keep_freed_memory
        from fgbias.threads import configure_threads

        io.COMMAND_LINE = ["fgbias", *args]
        configure_threads()  # FGBIAS_THREADS (fgbias.threads); a bad value is a user error
        keep_freed_memory()  # glibc keeps freed n x n matrices for reuse (fgbias.memory)
        status = app(args=args, standalone_mode=False)
    except FgbiasError as exc:
        typer.echo(f"fgbias: error: {exc}", err=True)
        return exc.exit_code
    except Interrupted as exc:
        return report_interrupt(exc.signum)
    except KeyboardInterrupt:  # a SIGINT delivered before the handler was installed
        return report_interrupt(2)
    except typer.Exit as exc:  # pragma: no cover - typer control flow
        return exc.exit_code
    except Exception as exc:
        signal_exc = interrupt_behind(exc)
        if signal_exc is not None:  # a signal Python wrapped (fgbias.errors.interrupt_behind)
            return report_interrupt(signal_exc.signum)
        # usage errors of the command-line parser (click, vendored by recent typer releases)
        if "click" in type(exc).__module__ and type(exc).__name__ == "NoArgsIsHelpError":
            typer.echo(exc.format_message(), err=True)  # the help itself, not an error line
            return 2
        if "click" in type(exc).__module__ and hasattr(exc, "format_message"):
            typer.echo(f"fgbias: error: {exc.format_message()}", err=True)
            return 2
        if "click" in type(exc).__module__ and type(exc).__name__ == "Abort":
            typer.echo("fgbias: aborted", err=True)
            return 1
        return _report_internal_error(exc, debug)
    finally:
        restore_signal_handlers(old_handlers)
    # typer returns the status of a command that stopped early (typer.Exit, an interrupt it
    # caught itself); dropping it would turn an interrupted run into a success.
    return status if isinstance(status, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
