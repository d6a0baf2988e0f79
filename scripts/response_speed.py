"""The response hand-off's node sums, old (three-operand einsums) against new (batched matrix
products), side by side in one process on the same posteriors (issue 10's rule: a new path is
measured beside the old one).

The old ``fgbias.separation.response`` is read from git (``--old REV``, default 097c1c8, the last
commit with the einsum form) into a module of its own; both are run on the same separations and
compared element by element.  Usage::

    FGBIAS_THREADS=1 python scripts/response_speed.py [--old REV] [--repeat 3]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def old_module(rev: str):
    src = subprocess.run(["git", "show", f"{rev}:src/fgbias/separation/response.py"], check=True,
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1]).stdout
    path = Path(tempfile.mkdtemp()) / "response_old.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("response_old", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="097c1c8")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    from fgbias.config import get_case
    from fgbias.separation import response as new
    from fgbias.separation import separate
    from fgbias.sky.simulate import simulate

    old = old_module(a.old)
    rows = []
    for cid, nb in (("F4", None), ("1", 2), ("1", None)):
        case = get_case(cid)
        model = case.model if nb is None else case.model.model_copy(update={"nside_beta": nb})
        sky = simulate(case, 0.1, 2012, realization=0)
        res = separate(sky.observation, model, n_samples=0)
        args = (res.model, res.unit_data, res.posterior, 4_000_000)
        times = {}
        for tag, mod in (("old", old), ("new", new)):
            ts = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                out = mod._over_grids(*args)
                ts.append(time.perf_counter() - t0)
            times[tag] = (min(ts), out)
        rel = [float(np.max(np.abs(x - y)) / max(np.max(np.abs(x)), 1e-300))
               for x, y in zip(times["old"][1], times["new"][1])]
        row = {"case": cid, "nside_beta": res.geometry.nside_beta, "units": int(res.geometry.n_units),
               "old_s": times["old"][0], "new_s": times["new"][0], "ratio": times["old"][0] / times["new"][0],
               "max_rel_diff": max(rel)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
