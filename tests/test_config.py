"""Configuration: the embedded cases against the paper's Table 1, TOML round trips, validation
messages, instruments as data and the random streams.

Reference for the cases: the paper's Table 1 (../shared/paper): what each test simulates and
what its model assumes. Reference for the noise levels: the Planck Bluebook Table 1.1 numbers,
restated in tests/sky/test_simulate.py.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from fgbias import config, units
from fgbias.config import CASE_ORDER, EXTRA_CASES, FUTURE_CASES, Prior, case_from_dict, case_ids, dump_toml, get_case, load_toml, with_overrides
from fgbias.errors import ConfigError
from fgbias.instrument import combine, instrument_from_dict, load_instrument, preset_names
from fgbias.seeds import STREAMS, stable_hash, stream
from fgbias.units import pixel_side_arcmin

# --------------------------------------------------------------------------- cases


def test_every_table1_case_is_embedded() -> None:
    assert case_ids() == CASE_ORDER + EXTRA_CASES + FUTURE_CASES
    assert EXTRA_CASES == ["F5", "G5", "H5", "I5"]
    assert FUTURE_CASES == ["C1", "Cc", "C1c", "V", "VT", "VT2", "L", "BT"]
    assert CASE_ORDER == ["1", "2", "A", "B", "C", "D", "E", "F", "G", "H", "I", "F2", "G2", "F3", "F4", "H4"]


def test_cases_simulate_what_table1_says() -> None:
    s = {cid: get_case(cid).simulation for cid in case_ids()}
    for cid, sim in s.items():
        assert sim.nside == 16 and sim.mask.kind == "p06like" and sim.mask.fsky == 0.74, cid
        assert sim.cmb.tau == 0.1 and sim.dust.pol_fraction == 0.04, cid
    # synchrotron: uniform -3, or the model-4 map for 2 and the prior-mismatch tests on its sky
    for cid in ("1", "A", "B", "C", "D", "E", "H", "I", "H4", "H5", "I5", *FUTURE_CASES):
        assert s[cid].synchrotron.beta == -3.0, cid
    # F5-I5 simulate exactly what F-I do (only the model learns its priors)
    for cid in ("F", "G", "H", "I"):
        assert s[cid + "5"] == s[cid], cid
    for cid in ("2", "F", "G", "F2", "G2", "F3", "F4", "F5", "G5"):
        assert s[cid].synchrotron.beta == "model4", cid
    assert s["C"].synchrotron.model == "curved_power_law" and s["C"].synchrotron.curvature == -0.3
    assert s["C"].synchrotron.nu0_ghz == 23.0
    assert s["Cc"] == s["C"] and s["C1c"] == s["C1"] and s["C1"].synchrotron.curvature == -0.1
    assert s["VT"] == s["V"] == s["VT2"] and s["BT"] == s["B"]
    # dust: power law 1.5 at 353 GHz, two-component (FDS99 model 7) for A and B
    for cid in case_ids():
        d = s[cid].dust
        if cid in ("A", "B", "BT"):
            assert d.model == "two_component"
            assert (d.alpha1, d.alpha2, d.f1, d.q1_over_q2, d.t2_k) == (1.5, 2.6, 0.0309, 11.2, 16.4)
        elif cid in ("V", "VT", "VT2", "L"):  # issue 22: the d1 maps, and a line-of-sight spread about them
            assert (d.model, d.beta, d.temperature_k) == ("mbb" if cid != "L" else "mbb_los", "d1", "d1"), cid
            assert (d.los_sigma_t_k, d.los_sigma_beta) == ((3.0, 0.1) if cid == "L" else (0.0, 0.0)), cid
        else:
            assert (d.model, d.beta, d.nu0_ghz) == ("power_law", 1.5, 353.0), cid
    # extra components, 1% polarized: free-free in D, spinning dust in E
    assert [c for c in case_ids() if s[c].freefree.enabled] == ["D"]
    assert [c for c in case_ids() if s[c].spinning_dust.enabled] == ["E"]
    assert s["D"].freefree.pol_fraction == s["E"].spinning_dust.pol_fraction == 0.01
    assert s["D"].freefree.beta == -2.14
    # channels: Planck only, F3 adds WMAP K and C-BASS
    assert all(s[c].instrument == ["planck"] for c in case_ids() if c != "F3")
    assert s["F3"].instrument == ["planck", "wmap_k", "cbass"]


def test_cases_model_what_table1_says() -> None:
    m = {cid: get_case(cid).model for cid in case_ids()}
    sync = {cid: (mm.synchrotron.beta.mean, mm.synchrotron.beta.sigma) for cid, mm in m.items()}
    dust = {cid: (mm.dust.beta.mean, mm.dust.beta.sigma) for cid, mm in m.items()}
    assert sync["F"] == sync["F2"] == sync["F3"] == (-2.5, 0.5)
    assert sync["G"] == sync["G2"] == (-2.8, 0.5)
    assert dust["H"] == (2.0, 0.5) and dust["I"] == (1.7, 0.5)
    for cid in ("1", "2", "A", "B", "C", "D", "E", "H", "I"):
        assert sync[cid] == (-3.0, 0.3), cid
    assert m["B"].dust.sed == "mbb" and m["B"].dust.temperature_k == 16.4
    assert m["F2"].qu_common and m["G2"].qu_common and not m["F"].qu_common
    # F4, H4: F and H with indices on Nside-4 patches (issue 9); every other case per pixel
    assert sync["F4"] == sync["F"] and dust["H4"] == dust["H"] and sync["H4"] == sync["H"]
    assert m["F4"].nside_beta == m["H4"].nside_beta == 4
    assert all(mm.nside_beta is None and mm.amplitude_prior == "auto" for c, mm in m.items() if c not in ("F4", "H4"))
    # F5-I5: F-I with the priors learned from the data, starting from F-I's; every other case fixed
    for cid in ("F", "G", "H", "I"):
        assert m[cid + "5"].index_prior == "empirical_bayes", cid
        assert m[cid + "5"].model_copy(update={"index_prior": "fixed"}) == m[cid], cid
        assert get_case(cid + "5").baseline == get_case(cid).baseline
    assert all(mm.index_prior == "fixed" for c, mm in m.items() if c not in EXTRA_CASES)
    assert all(mm.freefree is None and mm.spinning_dust is None for mm in m.values())


@pytest.mark.parametrize("cid", CASE_ORDER)
def test_resolved_toml_round_trip(cid: str) -> None:
    case = with_overrides(get_case(cid), nside=8)
    text = dump_toml(case, extra={"r": 0.1, "seed": 3, "realization": 0})
    data = tomllib.loads(text)
    assert data.pop("run") == {"r": 0.1, "seed": 3, "realization": 0}
    assert case_from_dict(data) == case
    assert data["simulation"]["nside"] == 8


def test_defaults_fill_a_minimal_case(tmp_path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('id = "mine"\nname = "my case"\n[simulation.dust]\nbeta = 1.6\n')
    case = get_case(str(path))
    assert case.simulation.dust.beta == 1.6
    assert case.simulation.synchrotron == get_case("1").simulation.synchrotron
    assert case.model.synchrotron.beta == Prior(mean=-3.0, sigma=0.3)
    assert Prior(mean=-3.0, sigma=0.3).support == (-4.5, -1.5)


@pytest.mark.parametrize(
    "data,words",
    [
        ({"simulation": {"dust": {"betta": 1.5}}}, ["unknown key 'simulation.dust.betta'"]),
        ({"simulation": {"nside": 12}}, ["simulation.nside", "power of two", "12"]),
        ({"simulation": {"nside": 128}}, ["simulation.nside", "128"]),
        ({"simulation": {"nside": 2}}, ["simulation.nside", "2"]),
        ({"simulation": {"nside": "abc"}}, ["simulation.nside", "'abc'"]),
        ({"simulation": {"dust": {"pol_fraction": 1.5}}}, ["pol_fraction", "1.5"]),
        ({"simulation": {"freefree": {"pol_fraction": -0.1}}}, ["freefree.pol_fraction", "-0.1"]),
        ({"simulation": {"dust": {"temperature_k": -3.0}}}, ["dust.temperature_k", "greater than 0", "-3"]),
        ({"simulation": {"dust": {"model": "three"}}}, ["dust.model", "'three'"]),
        ({"simulation": {"synchrotron": {"beta": "model5"}}}, ["synchrotron.beta", "'model4'", "'model5'"]),
        ({"simulation": {"mask": {"fsky": 0.0}}}, ["fsky", "0.0"]),
        ({"model": {"dust": {"beta": {"mean": 1.5, "sigma": -0.5}}}}, ["model.dust.beta.sigma", "positive", "-0.5"]),
        ({"model": {"dust": {"beta": {"mean": 1.5, "sigma": 0.5, "bounds": [2.0, 3.0]}}}}, ["exclude", "1.5"]),
        ({"model": {"dust": {"beta": {"mean": 1.5}}}}, ["missing key 'model.dust.beta.sigma'"]),
        ({"model": {"nside_beta": 3}}, ["nside_beta", "3"]),
        # issue 21: the lensing amplitude of the simulated CMB
        ({"simulation": {"cmb": {"a_lens": -0.1}}}, ["simulation.cmb.a_lens", "finite number >= 0", "-0.1"]),
        ({"simulation": {"cmb": {"a_lens": float("nan")}}}, ["simulation.cmb.a_lens", "finite number >= 0", "nan"]),
        ({"simulation": {"cmb": {"a_lens": float("inf")}}}, ["simulation.cmb.a_lens", "inf"]),
        ({"simulation": {"cmb": {"a_lens": "half"}}}, ["simulation.cmb.a_lens", "'half'"]),
    ],
)
def test_validation_messages(data, words) -> None:
    with pytest.raises(ConfigError) as info:
        case_from_dict({"id": "x", "name": "x", **data}, "my.toml")
    msg = str(info.value)
    assert "\n" not in msg and "my.toml" in msg
    for w in words:
        assert w in msg, msg
    # no pydantic union-branch tags leak into the message
    assert "function-after" not in msg and ".float" not in msg


def test_missing_id_and_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="missing key 'id'"):
        case_from_dict({"name": "x"}, "x.toml")
    with pytest.raises(ConfigError, match="not found"):
        load_toml(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("x = [\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        get_case(str(bad))
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_toml(binary)
    with pytest.raises(ConfigError, match="unknown test id 'Z'"):
        get_case("Z")


# --------------------------------------------------------------------------- instruments


def test_presets() -> None:
    assert {"planck", "wmap_k", "cbass"} <= set(preset_names())
    planck = load_instrument("planck")
    assert planck.freqs_ghz == [30.0, 44.0, 70.0, 100.0, 143.0, 217.0, 353.0]
    # depth = Delta T / T x T_CMB x FWHM (Bluebook), e.g. 2.8e-6 x 2.7255e6 uK x 33' at 30 GHz
    assert planck.channels[0].depth_uk_arcmin == pytest.approx(2.8e-6 * 2.7255e6 * 33.0, rel=1e-12)
    # white noise: sigma per pixel scales as 1 / pixel side, i.e. doubles with Nside
    ch = planck.channels[4]
    assert ch.sigma_pix(32) == pytest.approx(2 * ch.sigma_pix(16), rel=1e-12)
    wk = load_instrument("wmap_k").channels[0]
    assert wk.sigma_pix(16) == pytest.approx(1.4, rel=1e-12)
    assert wk.sigma_pix(8) == pytest.approx(0.7, rel=1e-12)
    f3 = combine(["planck", "wmap_k", "cbass"])
    assert [c.name for c in f3.channels][:2] == ["CBASS", "WMAP_K"]  # sorted by frequency


@pytest.mark.parametrize("preset,top_ghz", [("litebird_hft500", 500.0), ("litebird_hft600", 600.0)])
def test_extended_litebird_presets_follow_their_rule(preset, top_ghz) -> None:
    """The extended presets are the baseline's bands with the rule of docs/choices.md applied,
    recomputed here from the ``litebird`` preset: bands above 195 GHz at 195 (nu/195)^s GHz with
    s = ln(top/195)/ln(402/195), the same depth in uK_RJ arcmin, the beam as 1/nu."""
    base, ext = load_instrument("litebird"), load_instrument(preset)
    assert len(ext.channels) == len(base.channels) == 15
    s = np.log(top_ghz / 195.0) / np.log(402.0 / 195.0)
    for b, e in zip(base.channels, ext.channels):
        if b.freq_ghz <= 195.0:
            assert e == b
            continue
        nu = 195.0 * (b.freq_ghz / 195.0) ** s
        assert e.freq_ghz == pytest.approx(nu, abs=0.05)  # the file rounds to 0.1 GHz
        assert e.fwhm_arcmin == pytest.approx(b.fwhm_arcmin * b.freq_ghz / e.freq_ghz, abs=0.05)
        rj = e.depth_uk_arcmin * units.cmb_to_rj(e.freq_ghz)
        assert rj == pytest.approx(b.depth_uk_arcmin * units.cmb_to_rj(b.freq_ghz), rel=1e-4)
    assert ext.channels[-1].freq_ghz == top_ghz


def test_user_instrument_toml(tmp_path) -> None:
    # a LiteBIRD-like instrument needs no code: depth in uK_CMB arcmin
    path = tmp_path / "lb.toml"
    path.write_text('description = "toy"\n'
                    'channels = [{name = "L100", freq_ghz = 100.0, depth_uk_arcmin = 12.0},\n'
                    '            {name = "L140", freq_ghz = 140.0, depth_uk_arcmin = 10.0, fwhm_arcmin = 30.0}]\n')
    inst = load_instrument(str(path))
    assert inst.names == ["L100", "L140"]
    assert inst.channels[0].sigma_pix(16) == pytest.approx(12.0 / pixel_side_arcmin(16), rel=1e-12)
    case = case_from_dict({"id": "lb", "name": "lb", "simulation": {"instrument": [str(path)]}})
    assert combine(case.simulation.instrument).names == ["L100", "L140"]


@pytest.mark.parametrize(
    "channel,words",
    [
        ({"name": "X", "freq_ghz": 100.0, "depth_uk_arcmin": -5.0}, ["channel X", "negative", "-5.0"]),
        ({"name": "X", "freq_ghz": 100.0, "sigma_pix_uk": float("nan")}, ["channel X", "nan"]),
        ({"name": "X", "freq_ghz": 100.0, "sigma_pix_uk": 0.0}, ["channel X", "zero", "0.0"]),
        ({"name": "X", "freq_ghz": -1.0, "depth_uk_arcmin": 5.0}, ["frequency", "-1.0"]),
        ({"name": "X", "freq_ghz": 100.0}, ["exactly one noise level"]),
        ({"name": "X", "freq_ghz": 100.0, "depth_uk_arcmin": 5.0, "sigma_pix_uk": 1.0}, ["exactly one noise level"]),
        ({"name": "X", "freq_ghz": 100.0, "delta_t_over_t": 1e-6}, ["fwhm_arcmin"]),
        ({"name": "X", "freq_ghz": 100.0, "depth": 5.0}, ["unknown key 'depth'"]),
        ({"freq_ghz": 100.0, "depth_uk_arcmin": 5.0}, ["lacks 'name'"]),
    ],
)
def test_bad_channels(channel, words) -> None:
    with pytest.raises(ConfigError) as info:
        instrument_from_dict("mine", {"channels": [channel]})
    for w in words:
        assert w in str(info.value)


def test_bad_instruments(tmp_path) -> None:
    with pytest.raises(ConfigError, match="duplicate"):
        instrument_from_dict("d", {"channels": [{"name": "A", "freq_ghz": 1.0, "depth_uk_arcmin": 1.0}] * 2})
    with pytest.raises(ConfigError, match="unknown instrument 'lightbird'"):
        load_instrument("lightbird")
    with pytest.raises(ConfigError, match="not found"):
        load_instrument(str(tmp_path / "none.toml"))
    with pytest.raises(ConfigError, match="duplicate channel names"):
        combine(["planck", "planck"])


# --------------------------------------------------------------------------- random streams


def test_streams() -> None:
    a = stream(3, "noise", 0, "P030").standard_normal(5)
    np.testing.assert_array_equal(a, stream(3, "noise", 0, "P030").standard_normal(5))
    others = [stream(4, "noise", 0, "P030"), stream(3, "noise", 1, "P030"), stream(3, "noise", 0, "P044"),
              stream(3, "cmb_scalar", 0, "P030")]
    for g in others:
        assert not np.array_equal(a, g.standard_normal(5))
    # the key is (stream id, realization, crc32 of the channel name) under SeedSequence(seed):
    # reproduce one draw from numpy alone, so the streams of saved simulations never change
    import zlib

    key = (STREAMS["noise"], 0, zlib.crc32(b"P030"))
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(3, spawn_key=key))).standard_normal(5)
    np.testing.assert_array_equal(a, ref)
    assert stable_hash("P030") == zlib.crc32(b"P030")
    with pytest.raises(KeyError):
        stream(0, "nonsense")
    assert len(set(STREAMS.values())) == len(STREAMS)


def test_nside_helper_bounds() -> None:
    for n in (4, 8, 16, 32, 64):
        assert config._check_nside(n, 4, 64) == n
    for n in (0, 3, 12, 128):
        with pytest.raises(ValueError):
            config._check_nside(n, 4, 64)


def test_lensing_amplitude_defaults_to_one_and_round_trips() -> None:
    """Issue 21: ``simulation.cmb.a_lens`` (1 = no delensing) is set in the case, validated, and
    written to the resolved TOML, from which it loads back."""
    import tomllib

    assert get_case("1").simulation.cmb.a_lens == 1.0
    case = case_from_dict({"id": "x", "name": "x", "simulation": {"cmb": {"a_lens": 0.3}}}, "my.toml")
    assert case.simulation.cmb.a_lens == 0.3
    text = dump_toml(case)
    assert tomllib.loads(text)["simulation"]["cmb"]["a_lens"] == 0.3
    assert case_from_dict(tomllib.loads(text)) == case
    assert case_from_dict({"id": "x", "name": "x", "simulation": {"cmb": {"a_lens": 0}}}).simulation.cmb.a_lens == 0.0
