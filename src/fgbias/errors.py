"""User-facing errors.

Every problem with the user's input (a config file, a map, a command-line value) raises
:class:`FgbiasError` (or a subclass).  The command-line layer catches it, prints one line
``fgbias: error: <message>`` and exits with status 2, without a traceback.  SIGINT and SIGTERM
raise :class:`Interrupted` (exit status 128 + the signal).  Anything else that escapes is a bug
in fgbias: one line naming where to report it (the traceback with ``--debug``).
"""

from __future__ import annotations


class FgbiasError(Exception):
    """A problem with user input; the message names the problem and the offending value."""

    exit_code = 2


class ConfigError(FgbiasError):
    """Malformed or inconsistent configuration (TOML, presets, command-line options)."""


class MapError(FgbiasError):
    """A map that cannot be used: wrong length, NaN pixels, unknown unit, bad Nside."""


class NumericalError(FgbiasError):
    """A result that cannot be made reliable (a posterior the sampler's grid cannot resolve, say).

    Not the user's input and not a crash: one line naming what failed and where, exit status 3,
    and nothing is written.  (Input errors keep status 2, bugs status 1.)
    """

    exit_code = 3


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived: unwinds the stack (so every ``finally`` and temporary-folder
    clean-up runs) and becomes exit status 128 + signal number in :func:`fgbias.cli.main`.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` swallows it, and
    not a KeyboardInterrupt, so that the command-line library does not turn it into a return
    code of its own.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = int(signum)


def _raise_interrupted(signum, _frame) -> None:
    raise Interrupted(signum)


def install_signal_handlers() -> dict:
    """Make SIGINT and SIGTERM raise :class:`Interrupted`; returns the previous handlers.

    Only the main thread may set handlers; elsewhere this does nothing.
    """
    import signal
    import threading

    old: dict = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, _raise_interrupted)
        except (ValueError, OSError):  # pragma: no cover - exotic embedding
            pass
    return old
