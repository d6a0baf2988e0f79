"""``python -m fgbias``: the same as the ``fgbias`` command."""

import sys


def _interrupt_status(exc: BaseException) -> "int | None":
    """128 + the signal if ``exc`` is (or wraps) an interrupt, after its one line; else None."""
    import signal

    if isinstance(exc, KeyboardInterrupt):  # a SIGINT before our handler was set
        signum = int(signal.SIGINT)
    else:
        from fgbias.errors import interrupt_behind, interrupt_done

        signal_exc = interrupt_behind(exc)
        if signal_exc is None:
            return None
        interrupt_done()
        signum = signal_exc.signum
    what = "interrupted" if signum == signal.SIGINT else "terminated"
    sys.stderr.write(f"fgbias: {what} by {signal.Signals(signum).name}; nothing partial was kept\n")
    return 128 + signum


def run() -> None:
    """The ``fgbias`` command (console script) and ``python -m fgbias``.

    The handlers come before the (slow) imports of the command: a Ctrl-C or SIGTERM during
    start-up also ends in one line and status 128 + signal, not a traceback -- also where Python
    wrapped the signal's exception in another (a RuntimeError from __set_name__:
    fgbias.errors.interrupt_behind), and in the few statements of fgbias.cli.main outside its
    own handler.  This module imports nothing heavy, so the console script starts here rather
    than at fgbias.cli (whose typer import would come before any handler).
    """
    try:
        from fgbias.errors import install_signal_handlers

        install_signal_handlers()
        from fgbias.cli import main

        status = main()
    except BaseException as exc:
        status = _interrupt_status(exc)
        if status is None:
            raise
    sys.exit(status)


if __name__ == "__main__":  # not in a worker process that re-imports this module as __mp_main__
    run()
