"""``python -m fgbias``: the same as the ``fgbias`` command."""

import sys

if __name__ == "__main__":  # not in a worker process that re-imports this module as __mp_main__
    from fgbias.errors import Interrupted, install_signal_handlers

    # Before the (slow) imports of the command: a Ctrl-C or SIGTERM during start-up also ends
    # in one line and status 128 + signal, not a traceback.
    install_signal_handlers()
    try:
        from fgbias.cli import main
    except Interrupted as exc:
        import signal

        what = "interrupted" if exc.signum == signal.SIGINT else "terminated"
        sys.stderr.write(f"fgbias: {what} by {signal.Signals(exc.signum).name}; nothing partial was kept\n")
        sys.exit(128 + exc.signum)
    sys.exit(main())
