"""End-to-end benchmark: wall time of the full default ``fgbias paper`` run, per stage.

Target (issue 5): <= 15 minutes on the 2-core reference machine at Nside 16. ``quick=True``
times the ``--quick`` run instead.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path


def run(quick: bool = False) -> dict:
    from fgbias.study.paper import StudyConfig, quick_config, run_paper

    cfg = quick_config() if quick else StudyConfig()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_paper(Path(tmp) / "paper", cfg, progress=False)
        wall = time.perf_counter() - t0
    return {"config": "quick (Nside 8)" if quick else "default (Nside 16)", "cases": len(cfg.cases),
            "wall_s": wall, "tasks_wall_s": res["timings"]["tasks_wall_s"],
            "figures_wall_s": res["timings"]["figures_wall_s"], "stages": res["timings"]["stages"]}
