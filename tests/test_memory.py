"""The heap policy (fgbias.memory): freed large arrays stay resident for reuse, unless turned off."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

_PROBE = r"""
import json, sys
import numpy as np
from fgbias.memory import keep_freed_memory

def rss():
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) * 1024 for l in fh if l.startswith("VmRSS"))

applied = keep_freed_memory()
base = rss()
a = np.ones(25_000_000)  # 200 MB, far above glibc's largest mmap threshold (32 MB)
touched = rss()
del a
b = np.ones(25_000_000)  # reuses the freed block when it was kept
again = rss()
del b
print(json.dumps({"applied": applied, "kept": rss() - base, "grown": touched - base, "again": again - base}))
"""


def _probe(env_value: str | None) -> dict:
    env = dict(os.environ)
    env.pop("FGBIAS_KEEP_MEMORY", None)
    if env_value is not None:
        env["FGBIAS_KEEP_MEMORY"] = env_value
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux") or not os.path.exists("/proc/self/status"),
                    reason="glibc / procfs only")
def test_freed_arrays_stay_resident_and_the_setting_turns_it_off():
    kept = _probe(None)
    default = _probe("0")
    assert kept["applied"] is True and default["applied"] is False
    assert kept["grown"] > 150e6 and default["grown"] > 150e6
    # with the policy the 200 MB stay in the process after the free (and the second array reuses
    # them: no further growth); with glibc's defaults they go back at once
    assert kept["kept"] > 150e6
    assert kept["again"] < kept["grown"] + 20e6
    assert default["kept"] < 50e6


_HUGE = r"""
import json, os
import numpy as np
from numpy._core.multiarray import _set_madvise_hugepage
from fgbias.memory import keep_freed_memory

keep_freed_memory()
state = _set_madvise_hugepage(True)  # returns the previous setting
print(json.dumps({"numpy_madvise": bool(state), "env": os.environ.get("NUMPY_MADVISE_HUGEPAGE")}))
"""


@pytest.mark.parametrize("extra, want", [({}, False), ({"FGBIAS_HUGEPAGES": "1"}, True),
                                         ({"NUMPY_MADVISE_HUGEPAGE": "1"}, True)])
def test_huge_pages_off_unless_asked_for(extra, want):
    """The policy turns numpy's huge-page requests off (first touch of a fresh n x n matrix: 1 s
    with them on the reference VM, 0.06 s without), and passes that on to child processes; a
    user's FGBIAS_HUGEPAGES=1 or NUMPY_MADVISE_HUGEPAGE is respected."""
    env = {k: v for k, v in os.environ.items() if k not in ("FGBIAS_KEEP_MEMORY", "FGBIAS_HUGEPAGES",
                                                             "NUMPY_MADVISE_HUGEPAGE")}
    env.update(extra)
    out = subprocess.run([sys.executable, "-c", _HUGE], capture_output=True, text=True, env=env, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["numpy_madvise"] is want
    if not extra:
        assert got["env"] == "0"
