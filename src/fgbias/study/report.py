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
pre{background:#f6f6f6;padding:8px;font-size:12px;overflow-x:auto}
table.run th{text-align:left;background:#f3f3f3}table.run td{text-align:left}
.warn{background:#fff3cd;border:1px solid #e0c060;padding:6px 10px}"""


def _md_table_to_html(md: str) -> str:
    lines = [ln for ln in md.strip().splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    body = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for row in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    # what follows the table (a note on the marked rows) as paragraphs
    notes = [ln.strip() for ln in md.strip().splitlines() if ln.strip() and not ln.startswith("|")]
    return "\n".join(out) + "</table>" + "".join(f"<p>{html.escape(n)}</p>" for n in notes)


def _tasks_line(stages: dict) -> str:
    n = sum(int(s.get("tasks", 0)) for s in stages.values())
    computed = sum(int(s.get("computed", 0)) for s in stages.values())
    cpu = sum(float(s.get("seconds", 0.0)) for s in stages.values())
    return (f"{n} ({computed} computed in this run, {n - computed} taken from the cache); "
            f"{cpu:.0f} s of task time for all results")


def run_summary(config: dict, timings: dict, provenance: dict) -> list[tuple[str, str]]:
    """What was run, as (label, value) rows for the first screen of the report.

    The hand-off from the separation to the likelihood is the study configuration's ``noise``
    (the hand-offs of :mod:`fgbias.separation.handoff`, the first one giving the table); a study
    without that key used the marginal posterior covariance of the separation.
    """
    def fmt_s(x) -> str:
        if x is None:
            return "unknown"
        x = float(x)
        return f"{x:.0f} s" if x < 120 else f"{x / 60:.1f} min"

    quick = bool(config.get("quick"))
    cases = config.get("cases") or []
    noise = config.get("noise") or ["marginal"]
    noise = [noise] if isinstance(noise, str) else list(noise)
    what = {"auto": "auto (response_sim where the indices are on patches, response per pixel)"}
    handoff = what.get(noise[0], noise[0]) + (" (table, figures, tau)" + "; also " + ", ".join(noise[1:]) + " (r columns)"
                                              if len(noise) > 1 else "")
    rows = [
        ("Run", "QUICK (reduced: for a first look, not the paper's resolution)" if quick else "full"),
        ("Nside (maps)", str(config.get("nside", "?"))),
        ("Cases", f"{len(cases)}: " + ", ".join(map(str, cases))),
        ("Input r", ", ".join(f"{r:g}" for r in config.get("r_inputs", []))),
        ("Input tau", f"{config.get('tau', '?')}"),
        ("Realizations", f"{config.get('realizations', '?')} (seed {config.get('seed', '?')})"),
        ("Sampler", f"{config.get('sampler', '?')}, {config.get('samples', '?')} samples"),
        ("Hand-off to the likelihood", handoff),
        ("Executor", f"{timings.get('executor', '?')}" + (f", {timings['workers']} workers" if timings.get("workers") else "")),
        ("Wall time of this run", f"{fmt_s(timings.get('total_wall_s'))} (tasks {fmt_s(timings.get('tasks_wall_s'))}, "
                                  f"figures {fmt_s(timings.get('figures_wall_s'))})"),
        ("Tasks", _tasks_line(timings.get("stages") or {})),
        ("fgbias", f"{provenance.get('version', '?')}, commit {provenance.get('git_commit') or 'unknown'}"),
        ("Finished (UTC)", str(provenance.get("created_utc", "?"))),
    ]
    return rows


def write_report(out: Path, rows: list[dict], figures: list[str], provenance: dict, timings: dict,
                 table_md: str, config: dict | None = None, captions: dict | None = None) -> Path:
    """Write ``out/report.html``: what was run first, then the table, figures, timings, provenance.

    Parameters
    ----------
    out : Path
        The study folder (figures are read from ``out/figures``).
    rows : list of dict
        The table rows (:func:`fgbias.study.paper.aggregate`).
    figures : list of str
        Figure file names, in display order.
    provenance, timings : dict
        Shown in full at the end.
    table_md : str
        The table as Markdown (:func:`fgbias.study.paper.table_markdown`; passed in so that this
        module does not import the study that calls it).
    config : dict, optional
        The study configuration (``StudyConfig.as_dict()``); default: provenance's ``study``.
    captions : dict, optional
        Figure name -> caption.
    """
    out = Path(out)
    config = config if config is not None else provenance.get("study", {})
    captions = captions or {}
    quick = bool(config.get("quick"))
    summary = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
                      for k, v in run_summary(config, timings, provenance))
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>fgbias: the paper's Table 2</title>"
             f"<style>{_CSS}</style></head><body>",
             "<h1>Impact on r of incorrect Galactic foreground modelling</h1>",
             "<p>Reproduction of Armitage-Caplan, Dunkley, Eriksen &amp; Dickinson (2012), Table 2, by fgbias.</p>"]
    if quick:
        parts.append(f"<p class='warn'><b>Quick run</b> at Nside {html.escape(str(config.get('nside')))}: "
                     "the numbers are a smoke test, not comparable one to one with the paper (Nside 16).</p>")
    parts += ["<h2>What was run</h2>", f"<table class='run'>{summary}</table>",
              "<h2>Table 2</h2>",
              "<p>Bias in sigma = (mean<sub>test</sub> - mean<sub>baseline</sub>) / sigma<sub>test</sub>; for input "
              "r = 0 the 95% upper limit is given unless the posterior is detached from zero. "
              "'ours' is this run, 'paper' the published value.</p>",
              _md_table_to_html(table_md)]
    parts.append("<h2>Figures</h2>")
    for name in figures:
        data = base64.b64encode((out / "figures" / name).read_bytes()).decode()
        cap = captions.get(name)
        parts.append(f"<h3>{html.escape(name)}</h3>" + (f"<p>{html.escape(cap)}</p>" if cap else "")
                     + f"<img alt='{html.escape(name)}' src='data:image/png;base64,{data}'>")
    parts.append("<h2>Timings</h2><pre>" + html.escape(json.dumps(timings, indent=2)) + "</pre>")
    parts.append("<h2>Provenance</h2><pre>" + html.escape(json.dumps(provenance, indent=2, default=str)) + "</pre>")
    parts.append("</body></html>")
    return atomic_write_text(out / "report.html", "\n".join(parts))
