"""User-facing errors.

Every problem with the user's input (a config file, a map, a command-line value) raises
:class:`FgbiasError` (or a subclass).  The command-line layer catches it, prints one line
``fgbias: error: <message>`` and exits with status 2, without a traceback.  SIGINT and SIGTERM
raise :class:`Interrupted` (exit status 128 + the signal).  Anything else that escapes is a bug
in fgbias: one line naming where to report it (the traceback with ``--debug``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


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


def interrupt_behind(exc: BaseException | None) -> Interrupted | None:
    """The :class:`Interrupted` that ``exc`` wraps, if any (``exc`` itself included).

    Python can wrap an exception raised at a point it does not expect one: 3.11 turns one
    raised in a descriptor's ``__set_name__`` (which runs while a class body is created, so
    during the imports of astropy, matplotlib, ...) into ``RuntimeError("Error calling
    __set_name__ ...")`` with the signal's exception as its ``__cause__``.  A SIGTERM that
    lands there is still a SIGTERM, not a bug.  Only the explicit causes are followed: an
    error raised *while* an interrupt unwound (its ``__context__``: a clean-up that failed)
    stays an error, since the clean-up may have left something behind.
    """
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, Interrupted):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__
    return None


#: Seconds after which a signal whose exception did not unwind the stack is raised again.
REDELIVER_S = 2.0


class _Watch:
    """Makes sure an interrupt ends the run although Python may drop its exception.

    An exception raised by a signal handler is raised wherever the main thread happens to be,
    and some places drop it: a weakref callback (importlib's module locks, during any import:
    "Exception ignored in ..."), C code that clears errors (a Cython module's ``__init__``,
    ``abc.__subclasscheck__``).  The run would go on as if no signal had come.  So each signal
    also starts a timer; until the command's top level acknowledges the interrupt
    (:func:`interrupt_done`), the timer raises it again in the main thread every
    :data:`REDELIVER_S` seconds -- unless an Interrupted is already unwinding there (it is in
    ``sys.exc_info()`` of every ``finally`` and ``except`` on the way), so that no clean-up is
    cut short.  Exceptions of ours dropped that way are not printed (:func:`_quiet_unraisable`).
    """

    def __init__(self) -> None:
        import threading

        # reentrant: a signal may land while the main thread holds it (arm, done)
        self.lock = threading.RLock()
        self.pending: int | None = None
        self.timer = None
        self.redelivering = False

    def arm(self, signum: int) -> None:
        import threading

        with self.lock:
            self.pending = signum
            if self.timer is not None:
                self.timer.cancel()
            self.timer = threading.Timer(REDELIVER_S, self._redeliver, args=(signum,))
            self.timer.daemon = True
            self.timer.start()

    def _redeliver(self, signum: int) -> None:
        import _thread

        with self.lock:
            if self.pending is None:
                return
            self.redelivering = True
        # runs the Python-level handler in the main thread; does nothing if ours is gone
        _thread.interrupt_main(signum)

    def done(self) -> None:
        with self.lock:
            self.pending = None
            self.redelivering = False
            if self.timer is not None:
                self.timer.cancel()
                self.timer = None


_WATCH = _Watch()


def interrupt_done() -> None:
    """The command's top level has the interrupt: stop raising it again (:class:`_Watch`), and
    forget one still held back (:func:`interrupts_deferred`)."""
    _WATCH.done()
    _DEFER.pending = None


class _Deferral:
    """The state of :func:`interrupts_deferred` (the main thread's; handlers run there)."""

    depth = 0
    pending: int | None = None


_DEFER = _Deferral()


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold back the :class:`Interrupted` of a signal that arrives inside, and raise it at the end.

    For a few statements that must not be cut in the middle: a process pool spawning a worker
    inside ``submit`` writes the worker's start-up data into a pipe, and an exception raised
    between the spawn and that write leaves the new worker reading an empty pipe (it prints a
    traceback of its own after the one line of the interrupt).  Blocking the signals with
    ``pthread_sigmask`` in the main thread is not enough: the kernel then hands a
    process-directed signal to any other thread (a BLAS worker, a pool's manager), and Python
    runs the handler in the main thread all the same.  Our handler
    (:func:`install_signal_handlers`) checks this flag instead, whichever thread took the
    signal.  Under other handlers (an API user's) this does nothing, and outside the main
    thread too (the handler runs there: an interrupt held back for another thread would be
    raised in that thread, not where the command runs).
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _DEFER.depth += 1
    try:
        yield
    finally:
        _DEFER.depth -= 1
        if _DEFER.depth == 0 and _DEFER.pending is not None:
            signum, _DEFER.pending = _DEFER.pending, None
            raise Interrupted(signum)


def report_interrupt(signum: int) -> int:
    """Write the one line of an interrupted command to stderr; its exit status, 128 + ``signum``.

    The single place that words it, for :func:`fgbias.cli.main` and ``python -m fgbias`` (which
    may report before the command-line module could be imported).  Also acknowledges the
    interrupt (:func:`interrupt_done`), so it is not raised again.
    """
    import signal
    import sys

    interrupt_done()
    what = "interrupted" if signum == signal.SIGINT else "terminated"
    try:
        name = signal.Signals(signum).name
    except ValueError:  # not a signal this platform names
        name = f"signal {signum}"
    if sys.stderr is not None:  # None where the command runs with its stderr closed
        try:
            sys.stderr.write(f"fgbias: {what} by {name}; nothing partial was kept\n")
            sys.stderr.flush()
        except (OSError, ValueError):  # a closed or broken stderr: the status still says it
            pass
    return 128 + int(signum)


def _raise_interrupted(signum, _frame) -> None:
    import sys

    if _WATCH.redelivering:
        _WATCH.redelivering = False
        if _WATCH.pending is None:  # acknowledged in the meantime
            return
        if interrupt_behind(sys.exc_info()[1]) is not None:  # unwinding: let the clean-up finish
            _WATCH.arm(signum)
            return
    _WATCH.arm(signum)
    if _DEFER.depth:  # inside interrupts_deferred(): raised when it ends
        _DEFER.pending = signum
        return
    # raised now: one still held back (the handler ran between the end of a deferral and its
    # check) must not come again at the next deferral's end
    _DEFER.pending = None
    raise Interrupted(signum)


def _quiet_unraisable(previous):
    """A ``sys.unraisablehook`` that drops our own Interrupted (it is raised again: _Watch)."""

    def hook(unraisable) -> None:
        if interrupt_behind(unraisable.exc_value) is None:
            previous(unraisable)

    hook.previous = previous
    return hook


def install_signal_handlers() -> dict:
    """Make SIGINT and SIGTERM raise :class:`Interrupted`; returns what it replaced.

    Only the main thread may set handlers; elsewhere this does nothing.  Give the result to
    :func:`restore_signal_handlers` when the command ends.
    """
    import signal
    import sys
    import threading

    old: dict = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, _raise_interrupted)
        except (ValueError, OSError):  # pragma: no cover - exotic embedding
            pass
    old["unraisablehook"] = sys.unraisablehook
    sys.unraisablehook = _quiet_unraisable(sys.unraisablehook)
    return old


def restore_signal_handlers(old: dict) -> None:
    """Undo :func:`install_signal_handlers` (and stop any re-raising of an interrupt)."""
    import signal
    import sys

    interrupt_done()
    for key, handler in old.items():
        if key == "unraisablehook":
            sys.unraisablehook = handler
            continue
        try:
            signal.signal(key, handler)
        except (ValueError, OSError, TypeError):  # pragma: no cover
            pass
