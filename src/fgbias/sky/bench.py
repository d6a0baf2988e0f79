"""Benchmark of the simulator: one default sky (test 1, Nside 16, 7 channels)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def run(quick: bool = False) -> dict:
    from fgbias.config import get_case
    from fgbias.sky.simulate import simulate, write_simulation

    simulate(get_case("1"), 0.1, 0)  # warm the template and spectra caches
    t0 = time.perf_counter()
    sky = simulate(get_case("1"), 0.1, 1)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_simulation(sky, Path(tmp) / "sim")
    t2 = time.perf_counter()
    return {"nside": sky.nside, "channels": len(sky.observation.channels),
            "simulate_s": t1 - t0, "write_s": t2 - t1}
