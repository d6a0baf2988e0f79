"""Table 2 from a multi-realization study folder, every number with its realization error.

Reads ``table.json`` and ``ensemble.json`` of a ``fgbias paper --realizations N`` folder and
prints (or writes) a Markdown table:

* r (input 0.1): the realization mean of the posterior mean +- its standard error, and the mean
  posterior sigma, for the study's first hand-off and for each other one;
* bias (sigma): the realization mean of the paired bias ``(mean_test - mean_baseline) / sigma_test``
  +- its standard error, for each hand-off, beside the paper's;
* r (input 0): the realization mean of the posterior mean +- SE, the mean 95% upper limit and the
  fraction of realizations detached from zero (0 outside the 1-sigma likelihood-ratio interval);
* tau (input 0.1): the realization mean +- SE of the posterior mean and the paired bias +- SE;
* paper vs ours: the paper's Table 2 comes from one simulation per test, so its bias is one draw
  from a distribution whose width is our realization scatter of the paired bias (``SE sqrt(N)``);
  ``z = (paper - our mean) / sqrt(scatter^2 + SE^2)`` says whether that draw is plausible.

Usage::

    python scripts/table2_summary.py STUDY_DIR [--alt OTHER_STUDY_DIR] [--out FILE.md]

``--alt``: the other hand-offs' columns from another study folder on the same seeds (e.g. one
with fewer realizations and ``--noise response,marginal``); its realization count is stated.

r and tau are dimensionless; sigma is the posterior standard deviation of one realization.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _pm(mean, se, nd=3):
    if mean is None:
        return "—"
    return f"{mean:.{nd}f}" + (f" ± {se:.{nd}f}" if se is not None else "")


def _bias(mean, se):
    if mean is None:
        return "---"
    return f"{mean:+.2f}" + (f" ± {se:.2f}" if se is not None else "")


def _paper_bias(v):
    return "—" if v is None else str(v)


def _z(paper, mean, se, n):
    """(paper - mean) / sqrt(scatter^2 + se^2) for a paper value like '+2.1' (None if not numeric)."""
    try:
        p = float(str(paper).replace("−", "-"))
    except (TypeError, ValueError):
        return "—"
    if mean is None or se is None:
        return "—"
    scatter = se * math.sqrt(n)
    return f"{(p - mean) / math.sqrt(scatter**2 + se**2):+.1f}"


def load(folder: Path) -> tuple[list[dict], dict]:
    rows = json.loads((folder / "table.json").read_text())
    ens = json.loads((folder / "ensemble.json").read_text())
    groups = ens if isinstance(ens, list) else ens.get("groups", [])
    by = {(g["case"], float(g["r_input"]), g["noise"]): g for g in groups}
    return rows, by


def merge_alt(rows: list[dict], ens: dict, alt_rows: list[dict], alt_ens: dict) -> int:
    """Copy the other hand-offs' columns of ``alt_rows`` into ``rows``; returns their realizations."""
    alt = {(r["case"], float(r["r_input"])): r for r in alt_rows}
    for row in rows:
        other = alt.get((row["case"], float(row["r_input"])))
        if other is None:
            continue
        for noise, cols in other["by_noise"].items():
            if noise != row["noise"]:
                row["by_noise"][noise] = cols
                g = alt_ens.get((row["case"], float(row["r_input"]), noise))
                if g is not None:
                    ens[(row["case"], float(row["r_input"]), noise)] = g
    return alt_rows[0]["realizations"] if alt_rows else 0


def markdown(rows: list[dict], ens: dict, alt_realizations: int | None = None) -> str:
    noises = list(rows[0]["by_noise"]) if rows else []
    primary = rows[0]["noise"] if rows else None
    alts = [n for n in noises if n != primary]
    n_real = rows[0]["realizations"] if rows else 0
    by = {(r["case"], float(r["r_input"])): r for r in rows}
    ids = list(dict.fromkeys(r["case"] for r in rows))
    head = ["Test", f"r (r=0.1): {primary}", "paper", f"bias (σ): {primary}", "paper"]
    for a in alts:
        head += [f"r (r=0.1): {a}", f"bias (σ): {a}"]
    head += ["paper − ours (z)", f"r (r=0): {primary}", "detached", "paper", f"τ: {primary}", "paper",
             "τ bias (σ)", "paper"]
    alt_note = (f" The {', '.join(alts)} columns: the first {alt_realizations} of those realizations."
                if alts and alt_realizations and alt_realizations != n_real else "")
    out = [f"Realizations per cell: {n_real}. Values: realization mean ± standard error of that mean; "
           "σ is the mean posterior width of one realization." + alt_note, "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cid in ids:
        r1, r0 = by.get((cid, 0.1)), by.get((cid, 0.0))
        ref = r1 or r0
        cells = [f"({cid}) {ref['name']}"]

        def r_cell(noise, row, r_in):
            g = ens.get((cid, r_in, noise))
            if row is None or g is None:
                return "—"
            return f"{_pm(g['r_mean'], g.get('r_mean_se'))} (σ {g['sigma_mean']:.3f})"

        if r1 is not None:
            cells += [r_cell(primary, r1, 0.1),
                      _pm(r1["paper_r_mean"], r1["paper_r_sigma"]) if r1["paper_r_mean"] is not None else "—",
                      _bias(r1["r_bias_sigma"], r1["r_bias_sigma_se"]), _paper_bias(r1["paper_r_bias_sigma"])]
            for a in alts:
                c = r1["by_noise"][a]
                cells += [r_cell(a, r1, 0.1), _bias(c["r_bias_sigma"], c["r_bias_sigma_se"])]
            cells.append(_z(r1["paper_r_bias_sigma"], r1["r_bias_sigma"], r1["r_bias_sigma_se"], n_real))
        else:
            cells += ["—"] * (5 + 2 * len(alts))
        if r0 is not None:
            g0 = ens.get((cid, 0.0, primary))
            det = (f"{r0['r_detached_fraction']:.1f}" if r0.get("r_detached_fraction") is not None
                   else ("yes" if r0["r_detached"] else "no"))
            paper0 = (_pm(r0["paper_r_mean"], r0["paper_r_sigma"]) if r0["paper_r_mean"] is not None
                      else (f"< {r0['paper_r_upper95']:.2f}" if r0["paper_r_upper95"] is not None else "—"))
            cells += [f"{_pm(g0['r_mean'], g0.get('r_mean_se')) if g0 else '—'} (< {r0['r_upper95']:.3f})", det, paper0]
        else:
            cells += ["—", "—", "—"]
        tau_row = r1 or r0  # the paper's tau column: skies at r = 0.1 and tau = 0.1
        cells += [_pm(tau_row.get("tau_mean"), tau_row.get("tau_mean_se")),
                  _pm(tau_row.get("paper_tau_mean"), tau_row.get("paper_tau_sigma")),
                  _bias(tau_row.get("tau_bias_sigma"), tau_row.get("tau_bias_sigma_se")),
                  _paper_bias(tau_row.get("paper_tau_bias_sigma"))]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--alt", type=Path)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows, ens = load(args.folder)
    n_alt = merge_alt(rows, ens, *load(args.alt)) if args.alt else None
    text = markdown(rows, ens, n_alt)
    if args.out:
        args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
