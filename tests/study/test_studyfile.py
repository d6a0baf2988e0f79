"""Study files (issue 23, item 2): the study as data, its built-ins, its resolved copy, its errors."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from fgbias.cli import main
from fgbias.config import CASE_ORDER, get_case
from fgbias.errors import ConfigError
from fgbias.study import paper
from fgbias.study.paper import StudyConfig, observed_case, quick_config, validate_config
from fgbias.study.studyfile import BUILTIN_STUDIES, FORMAT, KEYS, load_study, study_config, study_toml

# every key with a value other than its default (and name/description with characters to quote)
NON_DEFAULT = StudyConfig(cases=("1", "2", "F"), r_inputs=(0.001, 0.0), tau=0.07, seed=7, realizations=3, nside=8,
                          sampler="gibbs", samples=50, separation_options={"n_chains": 2, "burn_in": 10},
                          quick=True, noise=("response", "marginal"), tau_likelihood=False, instrument=("litebird",),
                          share_exact_work=False, name='my "study"', description="r ≤ 0.001 \\ tab\there\nnew line")


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _same(a: StudyConfig, b: StudyConfig, labels: bool = False) -> None:
    """Equal studies (fingerprint too); ``labels``: also the same name and description."""
    assert a == b and a.fingerprint == b.fingerprint and a.as_dict() == b.as_dict()
    if labels:
        assert (a.name, a.description) == (b.name, b.description)


# --------------------------------------------------------------------------- built-ins


def test_builtin_paper_is_the_default_study():
    cfg = load_study("paper")
    _same(cfg, StudyConfig())  # same fingerprint: the caches of `fgbias paper` stay valid
    assert cfg.cases == tuple(CASE_ORDER) and cfg.instrument is None
    # study_config is what the command line builds: --quick means what it meant
    _same(study_config("paper"), StudyConfig())
    _same(study_config("paper", quick=True), quick_config())
    _same(study_config("paper", quick=True, cases=("1", "C"), nside=4), quick_config(cases=("1", "C"), nside=4))


def test_builtin_litebird_loads_and_validates():
    cfg = load_study("litebird")
    validate_config(cfg)
    reobservable = []
    for c in CASE_ORDER:
        try:
            observed_case(get_case(c), ("litebird",))
            reobservable.append(c)
        except ConfigError:
            pass
    assert cfg.cases == tuple(reobservable) and "F3" not in cfg.cases
    assert cfg.instrument == ("litebird",) and cfg.r_inputs == (0.0, 0.001)
    assert cfg.noise == ("auto",) and cfg.tau_likelihood and cfg.name == "litebird"


def test_builtins_are_listed_shipped_and_named_in_the_help(capsys):
    assert BUILTIN_STUDIES == ("future", "litebird", "paper")
    for name in BUILTIN_STUDIES:
        # package data (hatch ships everything under src/fgbias, as data/instruments.toml)
        assert resources.files("fgbias.data.studies").joinpath(f"{name}.toml").is_file()
    assert main(["paper", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert all(name in help_text for name in BUILTIN_STUDIES) and "--study" in help_text


def test_builtin_files_are_complete():
    """Each built-in spells out every key: it documents the format by example."""
    for name in BUILTIN_STUDIES:
        data = tomllib.loads(resources.files("fgbias.data.studies").joinpath(f"{name}.toml").read_text())
        for key in KEYS:
            assert key.name in (data[key.section] if key.section else data), (name, key)


def test_separation_options_are_arguments_of_separate():
    import inspect

    from fgbias.separation.pipeline import separate
    from fgbias.study.studyformat import SEPARATION_OPTIONS

    assert set(SEPARATION_OPTIONS) <= set(inspect.signature(separate).parameters)


# --------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("cfg", [StudyConfig(), quick_config(), NON_DEFAULT,
                                 StudyConfig(cases=("1",), separation_options={"sim_draws": 8}),
                                 load_study("litebird")], ids=["default", "quick", "non-default", "options", "litebird"])
def test_round_trip(tmp_path, cfg):
    text = study_toml(cfg)
    assert text.startswith("# fgbias study file") and f'format = "{FORMAT}"' in text
    _same(load_study(_write(tmp_path, text)), cfg, labels=True)


def test_minimal_file_takes_the_defaults(tmp_path):
    cfg = load_study(_write(tmp_path, f'format = "{FORMAT}"\n[sky]\nr_inputs = [0, 0.1]\n', "mine.toml"))
    _same(cfg, StudyConfig(name="mine"), labels=True)  # integers stand for floats: 0 is 0.0, same fingerprint
    assert load_study(_write(tmp_path, f'format = "{FORMAT}"\n[sky]\ninstrument = []\n')).instrument is None


def test_instrument_file_relative_to_the_study_file(tmp_path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    presets = resources.files("fgbias.data").joinpath("instruments.toml").read_text()
    litebird = presets[presets.index("[litebird]"):presets.index("[litebird_hft600]")]
    (sub / "mine.toml").write_text(litebird.replace("litebird", "mine"))
    study = _write(sub, f'format = "{FORMAT}"\n[sky]\ninstrument = ["mine.toml"]\n[cases]\nids = ["1"]\n')
    monkeypatch.chdir(tmp_path)  # the path is the study file's, not the working folder's
    cfg = load_study(study)
    assert cfg.instrument == (str(sub / "mine.toml"),)
    _same(load_study(_write(tmp_path, study_toml(cfg), "resolved.toml")), cfg, labels=True)


# --------------------------------------------------------------------------- errors

BASE = load_study("paper")


def _variant(**edits) -> str:
    """The paper study's resolved text with some lines replaced (``old line -> new line``)."""
    text = study_toml(BASE)
    for old, new in edits.values():
        assert old in text, old
        text = text.replace(old, new, 1)
    return text


BAD = [
    # (edits, what the one line must name)
    ({"a": ("realizations = 1", "realisations = 1")}, ["unknown key [sky] realisations"]),
    ({"a": ("[cases]", "[case]")}, ["unknown section [case]"]),
    ({"a": ("quick = false", "quick = false\nfast = true")}, ["unknown key 'fast'"]),
    ({"a": ("realizations = 1", 'realizations = "ten"')}, ["[sky] realizations", "integer", '"ten"']),
    ({"a": ("quick = false", "quick = 1")}, ["key 'quick'", "true or false"]),
    ({"a": ('noise = ["auto"]', 'noise = ["auto", "bogus"]')}, ["[likelihood] noise", "bogus"]),
    ({"a": ('noise = ["auto"]', 'noise = "auto"')}, ["[likelihood] noise", "array of strings"]),
    ({"a": ('noise = ["auto"]', "noise = []")}, ["[likelihood] noise"]),
    ({"a": ('ids = ["1"', 'ids = ["Z", "1"')}, ["[cases] ids", "'Z'"]),
    ({"a": ('ids = ["1", "2"', 'ids = ["2"')}, ["baseline case 1"]),
    ({"a": ("realizations = 1", "realizations = 0")}, ["[sky] realizations", "at least 1"]),
    ({"a": ("nside = 16", "nside = 12")}, ["[sky] nside", "12"]),
    ({"a": ("seed = 2012", "seed = -1")}, ["[sky] seed"]),
    ({"a": ("r_inputs = [0.0, 0.1]", "r_inputs = []")}, ["[sky] r_inputs"]),
    ({"a": ("r_inputs = [0.0, 0.1]", 'r_inputs = [0.0, "0.1"]')}, ["[sky] r_inputs", "array of numbers"]),
    ({"a": ("tau = 0.1", "tau = 0.5")}, ["[likelihood] tau", "0.5"]),
    ({"a": ('sampler = "exact"', 'sampler = "mcmc"')}, ["[separation] sampler", "mcmc"]),
    ({"a": ("options = {}", "options = {chains = 4}")}, ["[separation] options", "'chains'"]),
    ({"a": ("options = {}", "options = {sim_draws = 3}")}, ["[separation] options", "sim_draws"]),
    ({"a": ("options = {}", "options = {n_chains = 0}")}, ["[separation] options", "n_chains", ">= 1"]),
    ({"a": ("options = {}", "options = {burn_in = 1.5}")}, ["[separation] options", "burn_in", "1.5"]),
    ({"a": ("options = {}", "options = 3")}, ["[separation] options", "a table"]),
    ({"a": ("instrument = []", 'instrument = ["hubble"]')}, ["[sky] instrument", "hubble"]),
    ({"a": ("instrument = []", 'instrument = ["litebird"]')}, ["case F3"]),  # F3 has channels of its own
    ({"a": ("[sky]", "sky = 3\n[skies]")}, ["[sky] must be a table"]),
    ({"a": ('format = "fgbias-study/1"', 'format = "fgbias-study/2"')}, ["key 'format'", "fgbias-study/2"]),
    ({"a": ('format = "fgbias-study/1"\n', "")}, ["missing key 'format'"]),
    ({"a": ("[sky]", "[sky")}, ["malformed TOML"]),
]


@pytest.mark.parametrize("edits,expected", BAD, ids=[str(i) for i in range(len(BAD))])
def test_bad_study_file_is_one_line_naming_the_key_and_file(tmp_path, edits, expected):
    path = _write(tmp_path, _variant(**edits))
    with pytest.raises(ConfigError) as info:
        load_study(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg, msg
    for part in expected:
        assert part in msg, (part, msg)


def test_unknown_builtin_and_missing_file():
    with pytest.raises(ConfigError, match=r"unknown built-in study 'papr'.*litebird, paper"):
        load_study("papr")
    with pytest.raises(ConfigError, match="not found"):
        load_study("no/such/study.toml")


# --------------------------------------------------------------------------- the command line


def _fake_run(monkeypatch) -> list:
    """Replace the study's run by one that records its configuration."""
    seen = []

    def fake(out, cfg, **kw):
        seen.append(cfg)
        return {"timings": {"tasks_wall_s": 0.0, "figures_wall_s": 0.0, "stages": {}}, "figures": []}

    monkeypatch.setattr(paper, "run_paper", fake)
    return seen


@pytest.mark.parametrize("args,expected", [
    ([], StudyConfig()),
    (["--quick"], quick_config()),
    (["--quick", "--cases", "1,C", "--nside", "4"], quick_config(cases=("1", "C"), nside=4)),
    (["--realizations", "3", "--seed", "5", "--sampler", "gibbs", "--no-tau", "--noise", "response,marginal",
      "--r-inputs", "0,0.01", "--instrument", "litebird", "--cases", "1,2"],
     StudyConfig(cases=("1", "2"), realizations=3, seed=5, sampler="gibbs", tau_likelihood=False,
                 noise=("response", "marginal"), r_inputs=(0.0, 0.01), instrument=("litebird",))),
    (["--study", "paper", "--tau"], StudyConfig()),
    (["--study", "litebird", "--cases", "1,2", "--no-tau"],
     dataclasses.replace(load_study("litebird"), cases=("1", "2"), tau_likelihood=False)),
], ids=["none", "quick", "quick-small", "all-flags", "study-paper", "litebird-overrides"])
def test_cli_builds_the_study_flags_override(monkeypatch, tmp_path, args, expected):
    """Without --study, ``fgbias paper`` builds what it always built (same StudyConfig, same
    fingerprint); only the flags given override the study file's keys."""
    seen = _fake_run(monkeypatch)
    assert main(["paper", "--out", str(tmp_path / "out"), "--no-progress", *args]) == 0
    _same(seen[0], expected)


def test_cli_bad_study_file_exits_2_with_one_line(tmp_path, capsys):
    bad = _write(tmp_path, _variant(a=("realizations = 1", 'realizations = "ten"')))
    for study in (str(bad), "papr"):
        out = tmp_path / "out"
        rc = main(["paper", "--study", study, "--out", str(out), "--quick", "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith("fgbias: error: "), err
        assert "Traceback" not in err and not out.exists()
    assert "[sky] realizations" not in err  # the last one was the unknown built-in


def test_run_writes_the_resolved_study(tmp_path, capsys):
    """A quick study from a study file: ``study.resolved.toml`` beside ``study.json`` loads back to
    the study that ran, and running it again from there computes nothing."""
    study = _write(tmp_path, study_toml(StudyConfig(cases=("1",), tau_likelihood=False, name="tiny")), "tiny.toml")
    out = tmp_path / "out"
    args = ["paper", "--out", str(out), "--quick", "--nside", "4", "--executor", "serial", "--no-progress"]
    assert main([*args, "--study", str(study)]) == 0
    capsys.readouterr()
    resolved = out / "study.resolved.toml"
    cfg = load_study(resolved)
    ran = json.loads((out / "study.json").read_text())
    assert cfg.as_dict() == ran["config"] and cfg.fingerprint == ran["fingerprint"]
    _same(cfg, dataclasses.replace(load_study(study), nside=4, samples=100, quick=True), labels=True)
    assert cfg.name == "tiny" and not cfg.tau_likelihood
    assert main(["paper", "--out", str(out), "--executor", "serial", "--no-progress", "--study", str(resolved)]) == 0
    stages = [ln for ln in capsys.readouterr().out.splitlines() if " tasks (" in ln]
    assert stages and all("(0 computed," in ln for ln in stages), stages


def test_case_file_in_a_study_runs_keyed_by_its_id(tmp_path):
    """A case TOML named in a study is keyed by the id it declares (table, ensemble, cells)."""
    text = resources.files("fgbias.data.cases").joinpath("case_C.toml").read_text()
    case = tmp_path / "my_c.toml"
    case.write_text(text.replace('id = "C"', 'id = "Cx"'))
    study = _write(tmp_path, f'format = "{FORMAT}"\n[sky]\nnside = 4\nr_inputs = [0.1]\n'
                             f'[cases]\nids = ["1", "my_c.toml"]\n[separation]\nsamples = 100\n'
                             f'[likelihood]\ntau_likelihood = false\n', "s.toml")
    out = tmp_path / "out"
    assert main(["paper", "--study", str(study), "--out", str(out), "--executor", "serial", "--no-progress"]) == 0
    rows = json.loads((out / "table.json").read_text())
    assert [r["case"] for r in rows] == ["1", "Cx"] and rows[1]["r_bias_sigma"] is not None
    assert [s["case"] for s in json.loads((out / "ensemble.json").read_text())] == ["1", "Cx"]


def test_case_file_baseline_is_another_case_file(tmp_path):
    """A case file's baseline names the id another case file declares (not its path): both in
    the study resolve; the baseline left out is one clear line."""
    from fgbias.errors import ConfigError
    from fgbias.study.paper import resolve_cases

    text = resources.files("fgbias.data.cases").joinpath("case_2.toml").read_text()
    (tmp_path / "base.toml").write_text(text.replace('id = "2"', 'id = "2z"'))
    text = resources.files("fgbias.data.cases").joinpath("case_C.toml").read_text()
    (tmp_path / "mis.toml").write_text(text.replace('id = "C"', 'id = "Cz"').replace('baseline = "1"', 'baseline = "2z"'))
    cases = resolve_cases([str(tmp_path / "base.toml"), str(tmp_path / "mis.toml")])
    assert [c.id for c in cases] == ["2z", "Cz"] and cases[1].baseline == "2z"
    with pytest.raises(ConfigError, match="needs its baseline case 2z"):
        resolve_cases(["1", str(tmp_path / "mis.toml")])


def test_builtin_future_loads_and_validates():
    """The future-mission study (issue 22): every Table-1 case LiteBIRD can re-observe but the
    patch variants, the new mismatches and their fitted extensions, at r = 0, 0.001 and 0.01, each
    extension compared with its simple fit on the same sky."""
    cfg = load_study("future")
    validate_config(cfg)
    assert cfg.instrument == ("litebird",) and cfg.r_inputs == (0.0, 0.001, 0.01) and cfg.name == "future"
    assert {"C1", "V", "L", "Cc", "C1c", "VT", "VT2", "BT"} <= set(cfg.cases)
    for pair in cfg.compare:
        x, y = (get_case(c) for c in pair.split(":"))
        assert x.simulation == y.simulation, pair


def test_a_parameter_per_region_is_checked_before_anything_runs(monkeypatch):
    """A case with global_nside (one value per region): regions finer than the map, another
    sampler or the joint posterior (also for a sky-wide fit) are refused by the study's
    validation, with one line."""
    from fgbias.errors import ConfigError

    cfg = quick_config(cases=("1", "VT2"), instrument=("litebird",))
    validate_config(cfg)
    with pytest.raises(ConfigError, match="set sampler"):
        validate_config(quick_config(cases=("1", "VT2"), sampler="gibbs", samples=10))
    for fitted in ("VT2", "Cc"):  # per region or sky-wide: the joint chain would hold it fixed
        with pytest.raises(ConfigError, match=f"case {fitted}: the joint posterior holds the fitted"):
            validate_config(quick_config(cases=("1", fitted), joint=True))
    vt2 = get_case("VT2")
    fine = vt2.model_copy(update={"model": vt2.model.model_copy(update={"global_nside": 16})})  # above Nside 8
    from fgbias.study import paper

    monkeypatch.setattr(paper, "resolve_cases", lambda ids, inst: [get_case("1"), fine])
    with pytest.raises(ConfigError, match="above its parameters' Nside 8"):
        validate_config(quick_config(cases=("1", "VT2")))
    # a sky whose dust temperature is averaged over regions finer than the map
    dust = vt2.simulation.dust.model_copy(update={"temperature_nside": 16})
    warm = vt2.model_copy(update={"simulation": vt2.simulation.model_copy(update={"dust": dust})})
    monkeypatch.setattr(paper, "resolve_cases", lambda ids, inst: [get_case("1"), warm])
    with pytest.raises(ConfigError, match="temperature_nside 16 is above the study's Nside 8"):
        validate_config(quick_config(cases=("1", "VT2")))
