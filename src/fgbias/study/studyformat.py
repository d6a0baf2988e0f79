"""The study file format ``fgbias-study/1``: its keys, and the writer of a resolved study file.

The keys, their types and what they mean are :data:`KEYS`, the one map between a study file and
:class:`fgbias.study.paper.StudyConfig` (the reader is :mod:`fgbias.study.studyfile`, whose
docstring documents the format).  This module imports no other module of the study, so that the
study's run (:mod:`fgbias.study.paper`) can write ``study.resolved.toml`` with
:func:`study_toml` without an import cycle; the defaults come from the configuration's own
class (``type(cfg)()``).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

FORMAT = "fgbias-study/1"


@dataclass(frozen=True)
class Key:
    """One key of the format: where it lives, what it sets, its type and its documentation."""

    section: str  #: "" for the top level
    name: str
    field: str | None  #: the StudyConfig field it sets (None: the file's own format, name, description)
    kind: str  #: str, bool, int, float, list[str], list[float] or table
    doc: str  #: one line for the resolved file's comment (meaning, units, allowed values)


#: The format, in the order the resolved file is written: the one map from the file to StudyConfig.
KEYS: tuple[Key, ...] = (
    Key("", "format", None, "str", f"the format of this file: {FORMAT}"),
    Key("", "name", "name", "str", "the study's name (default: the file's stem)"),
    Key("", "description", "description", "str", "what the study is for (default: empty)"),
    Key("", "quick", "quick", "bool", "a reduced run, for a first look (the report says so); --quick sets it "
                                     "with nside 8 and samples 100"),
    Key("", "share_exact_work", "share_exact_work", "bool",
        "one separation per (case, realization) translated to every input r, one r factorization per sky "
        "(exact sampler; fgbias.separation.shift); false: every (case, r) cell from scratch, the reference route"),
    Key("sky", "instrument", "instrument", "list[str]", "presets or instrument TOML files observing every case; "
                                                        "[] = each case's own channels (the paper's Planck)"),
    Key("sky", "r_inputs", "r_inputs", "list[float]", "input tensor-to-scalar ratios of the skies (dimensionless, "
                                                      "0 <= r < 10)"),
    Key("sky", "seed", "seed", "int", "base seed of the skies and the separation (integer >= 0)"),
    Key("sky", "realizations", "realizations", "int", "independent CMB and noise realizations per case (>= 1)"),
    Key("sky", "nside", "nside", "int", "HEALPix Nside of the maps (a power of two, 4-64)"),
    Key("cases", "ids", "cases", "list[str]", "case ids (fgbias tests) or case TOML files; each case's baseline "
                                              "must be among them"),
    Key("separation", "sampler", "sampler", "str", "exact (grid quadrature) or gibbs"),
    Key("separation", "samples", "samples", "int", "posterior draws (>= 0 for exact, >= 1 for gibbs)"),
    Key("separation", "options", "separation_options", "table",
        "keyword arguments of fgbias.separation.separate: n_chains, burn_in (gibbs), sim_draws (response_sim)"),
    Key("likelihood", "noise", "noise", "list[str]", "hand-offs (fgbias.separation.handoff): the first gives the "
                                                     "table, figures and tau, the others an r column each"),
    Key("likelihood", "tau", "tau", "float", "the fixed optical depth of the r likelihood (dimensionless, "
                                             "0.03-0.2: the shipped spectra)"),
    Key("likelihood", "tau_likelihood", "tau_likelihood", "bool", "also run the tau likelihood (false: r only)"),
    Key("likelihood", "tau_at", "tau_at", "str", "the skies of the tau likelihood (at fixed r = r_in): table = the "
                                                 "largest input r only, the one the table's tau column reads; every = "
                                                 "each input r"),
    Key("likelihood", "joint", "joint", "bool", "also the joint posterior of r, the indices and the CMB map of every "
                                                "cell (a Gibbs chain, no hand-off; per-pixel indices, exact sampler), "
                                                "as the hand-off \"joint\" of ensemble.md"),
    Key("likelihood", "joint_options", "joint_options", "table", "the joint chain's settings: iterations (kept per "
                                                                  "chain), burn_in, chains (defaults 80, 25, 2)"),
    Key("outputs", "pairs", "pairs", "list[str]", "pairs X:Y of a case and its mitigated twin on the same maps: "
                                                  "paired bias statistics in paired.json / paired.md (not in the "
                                                  "fingerprint)"),
    Key("outputs", "compare", "compare", "list[str]", "pairs X:Y of two models of one sky (e.g. a case and the "
                                                      "same with the curvature fitted): chi2 and evidence compared "
                                                      "in comparison.json / comparison.md, beside every case against "
                                                      "its baseline on the same sky (not in the fingerprint)"),
    Key("outputs", "residual", "residual", "bool", "with >= 3 realizations, the coherent residual of each (case, r): "
                                                   "the ensemble mean of m - CMB, its chi2 and the ML r shift it "
                                                   "predicts, in ensemble.json / ensemble.md (not in the fingerprint)"),
    Key("outputs", "pairs_given", "pairs_given", "table", "for some X of a pair, the bias of X (sigma) at which the "
                                                          "twin's bias is predicted by the ensemble's regression"),
)

SECTIONS: tuple[str, ...] = tuple(dict.fromkeys(k.section for k in KEYS if k.section))

#: separate()'s keyword arguments that a study file may set (all integers), with their least
#: value; the study sets the sampler, samples, seed and reference sky itself, and a grid
#: object has no TOML form
SEPARATION_OPTIONS: dict[str, int] = {"n_chains": 1, "burn_in": 0, "sim_draws": 2}


# --------------------------------------------------------------------------- writing


def _bare(key: str) -> str:
    return key if key and all(c.isalnum() and c.isascii() or c in "_-" for c in key) else _string(key)


def _string(s: str) -> str:
    # a JSON string is a TOML basic string, but for DEL, which TOML wants escaped
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _value(v) -> str:
    """``v`` as a TOML value (the types of a study file; a table inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-trip form: 0.1, 0.0, 1e-05 (all valid TOML floats)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_bare(str(k))} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {v!r}")


def _absolute(value: str) -> str:
    """A ``.toml`` path made absolute, so that the resolved copy names the same file from anywhere."""
    return str(Path(value).expanduser().resolve()) if value.endswith(".toml") else value


def _default_note(key: Key, defaults) -> str:
    """``; default X`` from the StudyConfig class itself (the defaults live in one place)."""
    if key.field is None or key.field in ("name", "description"):
        return ""
    v = getattr(defaults, key.field)
    if key.field in ("pairs_given", "joint_options"):
        v = dict(v)
    return f"; default {_value([] if v is None else v)}"


def study_toml(cfg, name: str | None = None, description: str | None = None) -> str:
    """``cfg`` as a study file with every key explicit (what ``study.resolved.toml`` holds).

    :func:`fgbias.study.studyfile.load_study` of the text gives back ``cfg`` (presets, case ids and absolute paths
    unchanged; relative file paths become absolute).

    Parameters
    ----------
    cfg : fgbias.study.paper.StudyConfig
    name, description : str, optional
        Default: ``cfg.name`` and ``cfg.description``.
    """
    values = {("", "format"): FORMAT, ("", "name"): cfg.name if name is None else name,
              ("", "description"): cfg.description if description is None else description}
    for key in KEYS:
        if key.field is not None and key.field not in ("name", "description"):
            v = getattr(cfg, key.field)
            if key.field == "instrument":
                v = [] if v is None else list(v)
            if key.field in ("cases", "instrument"):
                v = [_absolute(x) for x in v]
            if key.field in ("pairs_given", "joint_options"):
                v = dict(v)
            values[(key.section, key.name)] = v
    lines = [f"# fgbias study file, format {FORMAT}: every key explicit (keys, units and defaults:",
             "# the docstring of fgbias.study.studyfile). r and tau are dimensionless.",
             "# Run it with `fgbias paper --study THIS_FILE --out DIR`; flags given override its keys.", ""]
    defaults = type(cfg)()
    section = ""
    for key in KEYS:
        if key.section != section:
            section = key.section
            lines += ["", f"[{section}]"]
        v = values[(key.section, key.name)]
        lines += [f"# {key.doc}{_default_note(key, defaults)}", f"{key.name} = {_value(v)}"]
    text = "\n".join(lines) + "\n"
    # the layout is written by hand: make sure it is TOML that reads back to these very values
    expect: dict = {}
    for key in KEYS:
        v = values[(key.section, key.name)]
        v = list(v) if isinstance(v, tuple) else v
        (expect.setdefault(key.section, {}) if key.section else expect)[key.name] = v
    if tomllib.loads(text) != expect:  # pragma: no cover - a bug in _value
        raise AssertionError(f"study_toml wrote a file that does not read back:\n{text}")
    return text
