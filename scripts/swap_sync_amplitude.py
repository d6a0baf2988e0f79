"""One-ingredient swap: test F's bias with the synchrotron template scaled.

The paper (section 5) states that an index too shallow by 0.5, pivoting at 30 GHz, over-predicts
the synchrotron by "of order 0.1 uK" (antenna temperature) at 100 GHz; on our sky (WMAP 9-year K
band, Nside 16, the 74% mask) the same number is 0.126 uK_RJ.  If test F's bias (+2.8 sigma with
the response hand-off against the paper's +2.1) comes from a brighter synchrotron, scaling our
template by 0.1 / 0.126 = 0.79 must bring it down to the paper's; if it does not, the amplitude
is not the cause.

Runs tests 2 and F with the scaled template (cases ``2s`` and ``Fs``: everything else as in
Table 1) through the ordinary study machinery (cache, executors), r = 0.1, N realizations, and
prints the paired bias with its standard error next to the unscaled ensemble's.

Usage::

    python scripts/swap_sync_amplitude.py OUT_DIR [--scale 0.79] [--realizations 10] [--workers 2] [--nside 16] [--tau]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def write_template(path: Path, scale: float) -> None:
    """The shipped 23 GHz synchrotron Q/U (uK_RJ, Nside 64, RING) times ``scale``, as FITS."""
    import healpy as hp

    from fgbias.sky.templates import shipped

    q, u = (scale * shipped(n, 64) for n in ("SYNC_Q23", "SYNC_U23"))
    hp.write_map(str(path), [q, u], column_names=["Q", "U"], column_units=["uK_RJ", "uK_RJ"],
                 extra_header=[("TUNIT", "uK_RJ"), ("FREQ", 23.0), ("COMMENT", f"fgbias shipped SYNC x {scale:g}")],
                 overwrite=True, dtype=np.float64)


def register(template: Path) -> tuple[str, str]:
    """Add cases 2s and Fs (tests 2 and F with the scaled template) to the embedded registry."""
    from fgbias import config

    cases = config._embedded()
    for cid, base in (("2", None), ("F", "2")):
        data = cases[cid].model_dump(mode="json", exclude_none=True)
        data["id"] = cid + "s"
        data["baseline"] = None if base is None else base + "s"
        data["name"] = cases[cid].name + ", synchrotron x scale"
        data["simulation"]["synchrotron"]["template_fits"] = str(template)
        cases[cid + "s"] = config.case_from_dict(data, f"swap case {cid}s")
    return "2s", "Fs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--scale", type=float, default=0.79)
    ap.add_argument("--realizations", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--nside", type=int, default=16)
    ap.add_argument("--tau", action="store_true", help="also the tau likelihood (at r = 0.1)")
    args = ap.parse_args()
    from fgbias.study.paper import StudyConfig, run_paper

    args.out.mkdir(parents=True, exist_ok=True)
    template = args.out.resolve().parent / f"{args.out.name}_sync_x{args.scale:g}.fits"
    write_template(template, args.scale)
    ids = register(template)
    cfg = StudyConfig(cases=ids, realizations=args.realizations, r_inputs=(0.1,), noise=("response",),
                      tau_likelihood=args.tau, nside=args.nside)
    res = run_paper(args.out, cfg, executor="local", workers=args.workers, progress=False)
    row = {r["case"]: r for r in res["rows"]}["Fs"]
    out = {"scale": args.scale, "realizations": args.realizations, "bias_sigma": row["r_bias_sigma"],
           "bias_sigma_se": row["r_bias_sigma_se"], "r_mean": row["r_mean"], "r_mean_se": row.get("r_mean_se"),
           "r_sigma": row["r_sigma"], "baseline_r_mean": {r["case"]: r for r in res["rows"]}["2s"]["r_mean"],
           "tau_bias_sigma": row.get("tau_bias_sigma"), "tau_bias_sigma_se": row.get("tau_bias_sigma_se")}
    print(json.dumps(out, indent=1))
    (args.out / "swap_summary.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
