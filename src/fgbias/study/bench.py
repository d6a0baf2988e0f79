"""End-to-end benchmark: wall time of the default ``fgbias paper`` run, per stage.

Targets: issue 5, <= 15 minutes on the 2-core reference machine at Nside 16; issue 23, the
shared route (one separation and one r factorization per sky: ``StudyConfig.share_exact_work``)
at <= 55% of cf6feb4's wall, and a third input r costing <= 15% more wall.  Measured side by side
in one run: the default study by the shared route, by the per-cell route of the same code, and
the default study with a third input r (0.01) by the shared route.  ``quick=True`` times the
``--quick`` run (Nside 8) the same way.  Each study runs in a fresh temporary folder (no cache).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

#: the third input r of the "adding an input r" measurement
THIRD_R = 0.01


def _one(cfg) -> dict:
    from fgbias.study.paper import run_paper

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_paper(Path(tmp) / "paper", cfg, progress=False)
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "tasks_wall_s": res["timings"]["tasks_wall_s"],
            "figures_wall_s": res["timings"]["figures_wall_s"], "stages": res["timings"]["stages"],
            "r_inputs": list(cfg.r_inputs), "share_exact_work": cfg.share_exact_work}


def run(quick: bool = False) -> dict:
    from dataclasses import replace

    from fgbias.study.paper import StudyConfig, quick_config

    cfg = quick_config() if quick else StudyConfig()
    shared = _one(cfg)
    per_cell = _one(replace(cfg, share_exact_work=False))
    third = _one(replace(cfg, r_inputs=tuple(sorted({*cfg.r_inputs, THIRD_R}))))
    return {"config": "quick (Nside 8)" if quick else "default (Nside 16)", "cases": len(cfg.cases),
            # the default route's numbers at the top level, as before the routes were compared
            "wall_s": shared["wall_s"], "tasks_wall_s": shared["tasks_wall_s"],
            "figures_wall_s": shared["figures_wall_s"], "stages": shared["stages"],
            "routes": {"shared": shared, "per_cell": per_cell, f"shared_3_r_inputs": third},
            "shared_over_per_cell": shared["wall_s"] / per_cell["wall_s"],
            "third_r_extra_fraction": third["wall_s"] / shared["wall_s"] - 1.0}
