"""Wall time of the default study with an older code tree beside this one, in one run (issue 23, item 3).

Runs, one after the other on the same machine, each in a fresh temporary folder (no cache): the
default ``fgbias paper`` study with the code of ``OLD_SRC`` (a ``src`` folder of another
checkout, e.g. ``git worktree add /tmp/cf6 cf6feb4`` then ``/tmp/cf6/src``; on PYTHONPATH in a
child process), then with this tree (``fgbias.study.bench._one``), then this tree's default study
with a third input r (0.01).  Prints and writes (``--out``) the wall and per-stage task seconds
of each.  A study runs one version of the code, so this comparison of two trees stays a script.

Usage::

    python scripts/time_study_against.py /tmp/cf6/src --out timing.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from datetime import datetime, timezone

OLD = ("import json, tempfile, time\nfrom pathlib import Path\nfrom fgbias.study.paper import StudyConfig, run_paper\n"
       "with tempfile.TemporaryDirectory() as t:\n    t0 = time.perf_counter()\n"
       "    r = run_paper(Path(t) / 'p', StudyConfig(), progress=False)\n"
       "    print(json.dumps({'wall_s': time.perf_counter() - t0, 'stages': r['timings']['stages']}))\n")


def _stamp() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_src", help="the src folder of the older checkout")
    ap.add_argument("--out", default=None, help="JSON file to write")
    args = ap.parse_args()
    from fgbias.study.bench import THIRD_R, _one
    from fgbias.study.paper import StudyConfig

    out = {}
    start = _stamp()
    p = subprocess.run([sys.executable, "-c", OLD], env={**os.environ, "PYTHONPATH": os.path.abspath(args.old_src)},
                       capture_output=True, text=True, cwd="/", check=True)
    out["old"] = {"start": start, "src": os.path.abspath(args.old_src), **json.loads(p.stdout.strip().splitlines()[-1])}
    print(_stamp(), "old", f"{out['old']['wall_s']:.1f} s", flush=True)
    cfg = StudyConfig()
    out["new"] = {"start": _stamp(), **_one(cfg)}
    print(_stamp(), "new", f"{out['new']['wall_s']:.1f} s", flush=True)
    out["new_third_r"] = {"start": _stamp(), **_one(StudyConfig(r_inputs=tuple(sorted({*cfg.r_inputs, THIRD_R}))))}
    print(_stamp(), "new, third r", f"{out['new_third_r']['wall_s']:.1f} s", flush=True)
    out["new_over_old"] = out["new"]["wall_s"] / out["old"]["wall_s"]
    out["third_r_extra_fraction"] = out["new_third_r"]["wall_s"] / out["new"]["wall_s"] - 1.0
    print(json.dumps({k: out[k] for k in ("new_over_old", "third_r_extra_fraction")}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":  # the study's process pool spawns: guard the entry point
    main()
