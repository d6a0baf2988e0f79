"""The ``fgbias`` command: a thin layer over the Python API.

Every user error (:class:`fgbias.errors.FgbiasError`) becomes one line on stderr,
``fgbias: error: <problem and value>``, and exit status 2, with no traceback. Commands that
write a folder build it under a temporary name and rename it when complete, so a failed run
leaves nothing behind.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgbias.errors import FgbiasError

app = typer.Typer(
    name="fgbias",
    help="Bias on r and tau from mis-modelled polarized Galactic foregrounds "
    "(Armitage-Caplan et al. 2012): simulate, separate, likelihood, and the paper's study.",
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
    from fgbias.config import get_case
    from fgbias.sky.simulate import simulate, write_simulation

    case = get_case(test)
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
        ("fgbias.study.cli", "paper_cmd", "paper"),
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


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit status 2."""
    from fgbias import io
    from fgbias.threads import configure_threads

    io.COMMAND_LINE = ["fgbias", *(sys.argv[1:] if argv is None else argv)]
    try:
        configure_threads()  # FGBIAS_THREADS (fgbias.threads); a bad value is a user error
        app(args=argv, standalone_mode=False)
    except FgbiasError as exc:
        typer.echo(f"fgbias: error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        typer.echo("fgbias: interrupted", err=True)
        return 130
    except typer.Exit as exc:  # pragma: no cover - typer control flow
        return exc.exit_code
    except Exception as exc:
        # usage errors of the command-line parser (click, vendored by recent typer releases)
        if "click" in type(exc).__module__ and hasattr(exc, "format_message"):
            typer.echo(f"fgbias: error: {exc.format_message()}", err=True)
            return 2
        if "click" in type(exc).__module__ and type(exc).__name__ == "Abort":
            typer.echo("fgbias: aborted", err=True)
            return 1
        raise
    return 0


def _entry() -> None:  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
