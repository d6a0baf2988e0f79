"""``python -m fgbias``: the same as the ``fgbias`` command."""

import sys


def _interrupt_status(exc: BaseException) -> "int | None":
    """128 + the signal if ``exc`` is (or wraps) an interrupt, after its one line; else None."""
    import signal

    from fgbias.errors import interrupt_behind, report_interrupt

    if isinstance(exc, KeyboardInterrupt):  # a SIGINT before our handler was set
        return report_interrupt(int(signal.SIGINT))
    signal_exc = interrupt_behind(exc)
    return None if signal_exc is None else report_interrupt(signal_exc.signum)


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
