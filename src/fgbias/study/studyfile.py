"""Study files: a study (:class:`fgbias.study.paper.StudyConfig`) as a TOML file.

``fgbias paper --study FILE_OR_NAME`` runs the study a file declares; the flags given on the
command line override its keys.  Built-in studies (``src/fgbias/data/studies/*.toml``) are named
without ``.toml``: :data:`BUILTIN_STUDIES`; anything else is a path.  Every run writes
``study.resolved.toml`` beside ``study.json``: the study as run, every key explicit, which
:func:`load_study` reads back to an equal ``StudyConfig`` (same fingerprint, so the same cache).

Format ``fgbias-study/1`` (every key but ``format`` may be left out; it then takes the default
given here, which is :class:`StudyConfig`'s own, so ``load_study("paper") == StudyConfig()``)::

    format = "fgbias-study/1"   # required: the format and its version
    name = "paper"              # default: the file's stem (the resolved copy keeps it)
    description = "..."         # default: ""
    quick = false               # marks a reduced run (the report says so); default false.
                                # ``--quick`` sets it together with nside 8 and samples 100
    share_exact_work = true     # one separation per (case, realization), translated exactly to
                                # every input r, and one r factorization per sky (exact sampler;
                                # fgbias.separation.shift); false: every cell from scratch (the
                                # reference route; it changes the fingerprint, not the numbers)

    [sky]
    instrument = ["litebird"]   # presets or instrument TOML files observing every case;
                                # [] or absent (the default): each case's own channels (Planck).
                                # Only cases on the default channels can be re-observed (F3 cannot)
    r_inputs = [0.0, 0.1]       # input tensor-to-scalar ratios of the skies (dimensionless,
                                # 0 <= r < 10); default [0.0, 0.1]
    seed = 2012                 # base seed of the skies and the separation (integer >= 0)
    realizations = 1            # independent CMB and noise realizations per case (>= 1)
    nside = 16                  # HEALPix Nside of the maps (a power of two, 4-64)

    [cases]
    ids = ["1", "2", "A", ...]  # case ids (``fgbias tests``) or case TOML files; every case's
                                # baseline must be in the study; default fgbias.config.CASE_ORDER

    [separation]
    sampler = "exact"           # "exact" (grid quadrature) or "gibbs"
    samples = 200               # posterior draws (>= 0 for exact, >= 1 for gibbs)
    options = {}                # keyword arguments of fgbias.separation.separate that a file
                                # can hold: n_chains, burn_in (gibbs), sim_draws (response_sim)

    [likelihood]
    noise = ["auto"]            # hand-offs (fgbias.separation.handoff): the first gives the
                                # table, figures and tau; the others an r column each
    tau = 0.1                   # the fixed optical depth of the r likelihood (dimensionless,
                                # within the shipped spectra, 0.03-0.2)
    tau_likelihood = true       # also run the tau likelihood (false: r only, tau columns empty)
    tau_at = "table"            # the skies of the tau likelihood, at fixed r = r_in: "table" (the
                                # default) the largest input r only, the one the table's tau
                                # column reads; "every": each input r (one S(tau, r_in) + N each)

    joint = false               # also the joint posterior of r, the indices and the CMB map of
                                # every cell (fgbias.likelihood.joint; per-pixel indices, exact
                                # sampler): the hand-off "joint" of ensemble.md
    joint_options = {}          # the chain: iterations (kept per chain, default 80), burn_in (25),
                                # chains (2; R-hat needs 2 or more)

    [outputs]                   # what the study writes besides its table (not in the fingerprint)
    pairs = ["F:F2", "G:G2"]    # a case and its mitigated twin on the same maps: paired bias
                                # statistics (fgbias.study.ensemble.paired_statistics) in
                                # paired.json and paired.md; default []
    pairs_given = {F = 2.1}     # for an X of a pair: the bias of X (sigma) at which the twin's is
                                # predicted by the ensemble's regression; default {}
    compare = ["C:Cc"]          # two models of one sky, X the fit under test: Delta chi2, Delta
                                # ln Z and the r bias of X, Y and the evidence's choice
                                # (fgbias.study.ensemble.comparison_statistics) in comparison.json
                                # and comparison.md, beside every case against its baseline where
                                # the two share the sky (always written); default []
    residual = true             # with >= 3 realizations: each (case, r)'s coherent residual, the
                                # ensemble mean of m - CMB, its chi2 and the ML r shift it predicts
                                # (fgbias.likelihood.residual) in ensemble.json / .md; default true

File paths (instrument and case TOML files) are relative to the study file's folder; the
resolved copy names them absolutely.  An unknown section or key, a value of the wrong type or out
of range, or an unknown built-in name is a :class:`~fgbias.errors.ConfigError` (one line naming
the key and the file; exit status 2 on the command line), raised before anything is computed or
written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from importlib import resources
from pathlib import Path

from fgbias.errors import ConfigError
from fgbias.study.paper import StudyConfig, quick_config, resolve_cases, validate_config
from fgbias.study.studyformat import FORMAT, KEYS, SECTIONS, SEPARATION_OPTIONS, Key, study_toml

__all__ = ["BUILTIN_STUDIES", "FORMAT", "KEYS", "cell_folders", "load_study", "study_config", "study_from_dict",
           "study_toml"]


def _builtin_names() -> tuple[str, ...]:
    return tuple(sorted(e.name[:-5] for e in resources.files("fgbias.data.studies").iterdir()
                        if e.name.endswith(".toml")))


#: The built-in studies, by name: ``paper`` (the default of ``fgbias paper``) and ``litebird``.
BUILTIN_STUDIES: tuple[str, ...] = _builtin_names()


# --------------------------------------------------------------------------- reading


def _type_name(value) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "an array",
            dict: "a table"}.get(type(value), type(value).__name__)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _convert(kind: str, value):
    """``value`` as ``kind``; a TypeError naming the expected type otherwise.

    Integers stand for floats (``r_inputs = [0, 0.1]``) but become floats, since the study's
    fingerprint (canonical JSON) tells 0 from 0.0.
    """
    if kind == "str" and isinstance(value, str):
        return value
    if kind == "bool" and isinstance(value, bool):
        return value
    if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind == "float" and _is_number(value):
        return float(value)
    if kind == "list[str]" and isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple(value)
    if kind == "list[float]" and isinstance(value, list) and all(_is_number(v) for v in value):
        return tuple(float(v) for v in value)
    if kind == "table" and isinstance(value, dict):
        return dict(value)
    expected = {"str": "a string", "bool": "true or false", "int": "an integer", "float": "a number",
                "list[str]": "an array of strings", "list[float]": "an array of numbers", "table": "a table"}[kind]
    raise TypeError(f"must be {expected}, got {json.dumps(value, default=str)} ({_type_name(value)})")


def _where(key: Key) -> str:
    return f"[{key.section}] {key.name}" if key.section else f"key {key.name!r}"


def _resolve_path(value: str, base: Path | None) -> str:
    """A ``.toml`` entry relative to the study file's folder made absolute (presets and ids unchanged)."""
    if base is None or not value.endswith(".toml"):
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def _refusal(check, *args) -> str | None:
    """The ConfigError message of ``check(*args)`` (a check borrowed from another module), or None."""
    try:
        check(*args)
    except ConfigError as exc:
        return str(exc)
    return None


def _int_options_problem(v: dict, least: dict[str, int]) -> str | None:
    """The problem with a table of integer options whose names and least values are ``least``."""
    for opt, val in v.items():
        if opt not in least:
            return f"has an unknown option {opt!r} (known: {', '.join(least)})"
        if isinstance(val, bool) or not isinstance(val, int) or val < least[opt]:
            return f"{opt} must be an integer >= {least[opt]}, got {json.dumps(val, default=str)}"
    return None


def _check_value(key: Key, v, fields: dict) -> str | None:
    """The problem with the (typed) value of ``key``, or None; ranges and names, before any run."""
    if key.name == "format" and v != FORMAT:
        return f"must be {FORMAT!r} (the format this fgbias reads), got {v!r}"
    if key.field == "realizations" and v < 1:
        return f"must be at least 1, got {v}"
    if key.field == "seed" and v < 0:
        return f"must be a non-negative integer, got {v}"
    if key.field == "nside" and not (4 <= v <= 64 and v & (v - 1) == 0):
        return f"must be a power of two from 4 to 64, got {v}"
    if key.field == "r_inputs":
        if not v or any(not (0 <= x < 10) for x in v):
            return f"must be one or more values in [0, 10), got {list(v)}"
        if len(set(v)) != len(v):
            return f"must be distinct, got {list(v)}"
    if key.field == "tau":
        from fgbias.spectra import tau_range

        lo, hi = tau_range()
        if not (math.isfinite(v) and lo <= v <= hi):
            return f"must be in {lo:g}..{hi:g} (the shipped spectra), got {v}"
    if key.field == "sampler" and v not in ("exact", "gibbs"):
        return f"must be exact or gibbs, got {v!r}"
    if key.field == "samples":
        least = 0 if fields.get("sampler", StudyConfig.sampler) == "exact" else 1
        if v < least:
            return f"must be >= {least} for the {fields.get('sampler', StudyConfig.sampler)} sampler, got {v}"
    if key.field == "cases":
        from fgbias.config import get_case

        if not v:
            return "must name one or more cases, got []"
        if len(set(v)) != len(v):
            return f"must be distinct, got {list(v)}"
        for cid in v:
            if (problem := _refusal(get_case, cid)):
                return problem
    if key.field == "noise":
        from fgbias.separation.handoff import check_handoff_name

        if not v or len(set(v)) != len(v):
            return f"must be one or more distinct hand-offs, got {list(v)}"
        for name in v:
            if (problem := _refusal(check_handoff_name, name)):
                return problem
    if key.field == "instrument" and v:
        from fgbias.instrument import combine

        return _refusal(combine, list(v))
    if key.field == "joint_options":
        from fgbias.study.paper import JOINT_LEAST

        return _int_options_problem(v, JOINT_LEAST)
    if key.field == "pairs_given":
        for case, val in v.items():
            if not _is_number(val) or not math.isfinite(val):
                return f"{case} must be a finite bias in sigma, got {json.dumps(val, default=str)}"
    if key.field == "separation_options":
        if (problem := _int_options_problem(v, SEPARATION_OPTIONS)):
            return problem
        if "sim_draws" in v:
            from fgbias.separation.handoff import check_sim_draws

            return _refusal(check_sim_draws, v["sim_draws"])
    return None


def study_from_dict(data: dict, source: str, base: Path | None = None, name: str = "study") -> StudyConfig:
    """The StudyConfig a parsed study file declares (validated in full).

    Parameters
    ----------
    data : dict
        The file's TOML, parsed.
    source : str
        Names the file in error messages (``study file PATH`` or ``built-in study NAME``).
    base : Path, optional
        The study file's folder, against which relative ``.toml`` paths are taken.
    name : str
        The study's name where the file gives none (its stem).

    Raises
    ------
    ConfigError
        One line naming ``source`` and the key, for any unknown, mistyped or bad value.
    """
    def fail(msg: str):
        raise ConfigError(f"{source}: {msg}")

    known = {(k.section, k.name): k for k in KEYS}
    top = {k.name for k in KEYS if not k.section}
    for sec, value in data.items():
        if sec in SECTIONS:
            if not isinstance(value, dict):
                fail(f"[{sec}] must be a table, got {json.dumps(value, default=str)} ({_type_name(value)})")
            for name_ in value:
                if (sec, name_) not in known:
                    fail(f"unknown key [{sec}] {name_} (known: "
                         f"{', '.join(k.name for k in KEYS if k.section == sec)})")
        elif sec not in top:
            what = f"section [{sec}]" if isinstance(value, dict) else f"key {sec!r}"
            fail(f"unknown {what} (top-level keys: {', '.join(sorted(top))}; sections: {', '.join(SECTIONS)})")
    if "format" not in data:
        fail(f"missing key 'format' (a study file begins with format = {json.dumps(FORMAT)})")
    fields: dict = {"name": name}
    for key in KEYS:
        table = data.get(key.section, {}) if key.section else data
        if key.name not in table:
            continue
        try:
            v = _convert(key.kind, table[key.name])
        except TypeError as exc:
            fail(f"{_where(key)} {exc}")
        if key.field in ("cases", "instrument"):
            v = tuple(_resolve_path(x, base) for x in v)
        problem = _check_value(key, v, fields)
        if problem:
            # our own checks read on from the key ("[sky] nside must be ..."); the messages of
            # the checks borrowed from other modules are sentences of their own
            fail(f"{_where(key)} {problem}" if problem.startswith(("must", "has")) else f"{_where(key)}: {problem}")
        if key.field == "instrument" and not v:
            v = None  # [] and absent alike: the cases' own channels (StudyConfig's None)
        if key.field is not None:
            fields[key.field] = v
    try:
        # what needs two keys together: each case's baseline, the cases an instrument can re-observe
        resolve_cases(fields.get("cases", StudyConfig().cases), fields.get("instrument"))
    except ConfigError as exc:
        fail(f"[cases] ids{' with [sky] instrument' if fields.get('instrument') else ''}: {exc}")
    try:
        cfg = StudyConfig(**fields)
        validate_config(cfg)  # the study's own checks, as for a study built from flags
    except ConfigError as exc:
        fail(str(exc))
    return cfg


def load_study(path_or_name: str | Path) -> StudyConfig:
    """The study of a built-in name (:data:`BUILTIN_STUDIES`) or of a study file.

    A name without ``.toml`` and without a folder is a built-in one; anything else is a path.

    Raises
    ------
    ConfigError
        An unknown built-in name, a missing or malformed file, or a bad key (one line naming it).
    """
    from fgbias.config import load_toml

    s = str(path_or_name)
    if not isinstance(path_or_name, Path) and not s.endswith(".toml") and "/" not in s and "\\" not in s:
        if s not in BUILTIN_STUDIES:
            raise ConfigError(f"unknown built-in study {s!r}: the built-in studies are {', '.join(BUILTIN_STUDIES)}, "
                              f"or give a study file (.toml)")
        text = resources.files("fgbias.data.studies").joinpath(f"{s}.toml").read_text()
        return study_from_dict(tomllib.loads(text), f"built-in study {s!r}", name=s)
    p = Path(s).expanduser()
    data = load_toml(p)  # one line for a missing, undecodable or malformed file
    return study_from_dict(data, f"study file {p}", base=p.resolve().parent, name=p.stem)


def quick_fields() -> dict:
    """What ``--quick`` changes: the fields where :func:`quick_config` differs from StudyConfig()
    (nside 8, samples 100, quick), so that its meaning stays defined in one place."""
    q, d = quick_config(), StudyConfig()
    return {f.name: getattr(q, f.name) for f in dataclasses.fields(StudyConfig) if getattr(q, f.name) != getattr(d, f.name)}


def study_config(study: str | Path = "paper", quick: bool = False, **overrides) -> StudyConfig:
    """The study of ``fgbias paper``: ``study``'s, reduced by ``quick``, then the flags given.

    ``overrides`` are StudyConfig fields; None means "not given" and keeps the study's value.
    With the default study, this is what ``fgbias paper`` has always built (``StudyConfig(**kw)``
    or ``quick_config(**kw)``), so its fingerprint, and every existing cache, is unchanged.
    """
    cfg = load_study(study)
    given = {**(quick_fields() if quick else {}), **{k: v for k, v in overrides.items() if v is not None}}
    return dataclasses.replace(cfg, **given) if given else cfg


def cell_folders(study_dir: Path, case: str, r: float) -> list[tuple[Path, Path]]:
    """(simulation folder, separation folder) of every realization of one (case, input r) of the
    finished study in ``study_dir`` (its ``study.resolved.toml`` and ``cache/``), in realization order.

    Tasks are found by their keys, which hash the code: read a study with the commit that made it
    (its ``provenance.json``), else the tasks are reported missing.
    """
    from fgbias.study.cache import ResultCache
    from fgbias.study.paper import build_tasks

    study_dir = Path(study_dir)
    _, cells = build_tasks(load_study(study_dir / "study.resolved.toml"))
    cache = ResultCache(study_dir / "cache")
    mine = sorted((c for c in cells if c.case == case and abs(c.r - float(r)) < 1e-12), key=lambda c: c.realization)
    if not mine:
        raise ConfigError(f"{study_dir}: no cell of case {case} at input r {r:g}")
    out = []
    for c in mine:
        sim, sep = cache.load(c.simulate.key), cache.load(c.separate.key)
        if sim is None or sep is None:
            raise ConfigError(f"{study_dir}: the tasks of {c.separate.name} are not in its cache; was the study made "
                              f"by another commit? (provenance.json names it)")
        out.append((sim.path, sep.path / "separation"))
    return out
