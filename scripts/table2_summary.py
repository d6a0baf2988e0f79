"""Table 2 of a multi-realization study with another study's hand-off columns merged in.

A study with two or more realizations writes ``table_realizations.md`` itself (every number with
its realization error: :func:`fgbias.study.ensemble.realization_markdown`).  What stays here is
what one study cannot express: the other hand-offs' columns taken from a *second* study folder on
the same seeds (e.g. one with fewer realizations and ``--noise response,marginal``), whose
realization count is stated.

Usage::

    python scripts/table2_summary.py STUDY_DIR [--alt OTHER_STUDY_DIR] [--out FILE.md]

r and tau are dimensionless; sigma is the posterior standard deviation of one realization.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fgbias.study.ensemble import realization_markdown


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--alt", type=Path)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows, ens = load(args.folder)
    note = ""
    if args.alt:
        n_alt = merge_alt(rows, ens, *load(args.alt))
        alts = [n for n in rows[0]["by_noise"] if n != rows[0]["noise"]] if rows else []
        if alts and n_alt != rows[0]["realizations"]:
            note = f"The {', '.join(alts)} columns: the first {n_alt} of those realizations."
    text = realization_markdown(rows, list(ens.values()), note)
    if args.out:
        args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
