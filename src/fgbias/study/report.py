"""``report.html``: one self-contained page (figures inlined) with the table, provenance and timings."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from fgbias.atomic import atomic_write_text

_CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #bbb;padding:3px 6px;text-align:center}
th{background:#eee}td:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd;margin:6px 0}
pre{background:#f6f6f6;padding:8px;font-size:12px;overflow-x:auto}"""


def _md_table_to_html(md: str) -> str:
    lines = [ln for ln in md.strip().splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    body = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for row in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    return "\n".join(out) + "</table>"


def write_report(out: Path, rows: list[dict], figures: list[str], provenance: dict, timings: dict) -> Path:
    from fgbias.study.paper import table_markdown

    out = Path(out)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>fgbias: the paper's Table 2</title>"
             f"<style>{_CSS}</style></head><body>",
             "<h1>Impact on r of incorrect Galactic foreground modelling</h1>",
             "<p>Reproduction of Armitage-Caplan, Dunkley, Eriksen &amp; Dickinson (2012), Table 2, by fgbias. "
             "Bias in sigma = (mean<sub>test</sub> - mean<sub>baseline</sub>) / sigma<sub>test</sub>; for input "
             "r = 0 the 95% upper limit is given unless the posterior is detached from zero.</p>",
             "<h2>Table 2</h2>", _md_table_to_html(table_markdown(rows))]
    parts.append("<h2>Figures</h2>")
    for name in figures:
        data = base64.b64encode((out / "figures" / name).read_bytes()).decode()
        parts.append(f"<h3>{html.escape(name)}</h3><img alt='{html.escape(name)}' src='data:image/png;base64,{data}'>")
    parts.append("<h2>Timings</h2><pre>" + html.escape(json.dumps(timings, indent=2)) + "</pre>")
    parts.append("<h2>Provenance</h2><pre>" + html.escape(json.dumps(provenance, indent=2, default=str)) + "</pre>")
    parts.append("</body></html>")
    return atomic_write_text(out / "report.html", "\n".join(parts))
