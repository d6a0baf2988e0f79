"""Progress bars that appear only on a terminal.

``progress_bar(total, desc)`` is a :class:`tqdm.tqdm` writing to stderr when stderr is a
terminal and a silent stand-in otherwise, so that logs, pipes and the study's workers get no
extra output.  ``FGBIAS_PROGRESS=0`` turns the bars off on a terminal too.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

__all__ = ["progress_bar", "show_progress"]


class _Silent:
    def update(self, n: int = 1) -> None:
        pass


def show_progress() -> bool:
    """True when stderr is a terminal and ``FGBIAS_PROGRESS`` is not ``0``."""
    if os.environ.get("FGBIAS_PROGRESS", "").strip() == "0":
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stream
        return False


@contextlib.contextmanager
def progress_bar(total: int, desc: str, unit: str = "it") -> Iterator:
    """A bar of ``total`` steps on a terminal; an object whose ``update`` does nothing otherwise."""
    if not show_progress():
        yield _Silent()
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)
    try:
        yield bar
    finally:
        bar.close()
