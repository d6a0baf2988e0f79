"""User-facing errors.

Every problem with the user's input (a config file, a map, a command-line value) raises
:class:`FgbiasError` (or a subclass).  The command-line layer catches it, prints one line
``fgbias: error: <message>`` and exits with status 2, without a traceback.  Anything else
that escapes is a bug in fgbias and keeps its traceback.
"""

from __future__ import annotations


class FgbiasError(Exception):
    """A problem with user input; the message names the problem and the offending value."""

    exit_code = 2


class ConfigError(FgbiasError):
    """Malformed or inconsistent configuration (TOML, presets, command-line options)."""


class MapError(FgbiasError):
    """A map that cannot be used: wrong length, NaN pixels, unknown unit, bad Nside."""
