"""fgbias.io: writing maps that state their unit, reading any HEALPix map, and the real WMAP
7-year maps of shared/data/wmap7 (Nside 32, I/Q/U in mK_CMB, no unit in their headers), copied
unchanged to tests/data/wmap7 (tests/data/PROVENANCE.md).
"""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits

from fgbias.errors import MapError
from fgbias.io import check_nside, read_map, write_map
from fgbias.sky.mask import user_mask
from fgbias.sky.templates import real_templates

V_BAND = "wmap_band_iqumap_r9_7yr_V_v4_udgraded32.fits"
W_BAND = "wmap_band_iqumap_r9_7yr_W_v4_udgraded32.fits"
MASK = "wmap_temperature_analysis_mask_r9_7yr_v4_udgraded32.fits"


def _qu(nside: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(2, 12 * nside**2))


def _abs_lat(nside: int) -> np.ndarray:
    _, lat = hp.pix2ang(nside, np.arange(12 * nside**2), lonlat=True)
    return np.abs(lat)


def _wmap(test_data, name: str) -> np.ndarray:
    """The raw file content (I, Q, U), read with astropy only: the reference for read_map."""
    with fits.open(test_data / "wmap7" / name) as hdul:
        assert hdul[1].header["ORDERING"].strip() == "RING"
        return np.stack([np.asarray(hdul[1].data.field(k), dtype=np.float64).ravel() for k in range(3)])


# --------------------------------------------------------------------------- writing


def test_write_read_round_trip(tmp_path) -> None:
    qu = _qu(8)
    path = tmp_path / "m.fits"
    write_map(path, qu, "uK_CMB", freq_ghz=143.0, extra={"CHANNEL": "P143"})
    with fits.open(path) as hdul:
        hdr = hdul[1].header
        assert (hdr["BUNIT"], hdr["TUNIT1"], hdr["TUNIT2"]) == ("uK_CMB",) * 3
        assert (hdr["ORDERING"], hdr["COORDSYS"], hdr["POLCCONV"], hdr["NSIDE"]) == ("RING", "G", "COSMO", 8)
        assert hdr["FREQ"] == 143.0 and hdr["CHANNEL"] == "P143"
        assert "DATE" not in hdr  # nothing time-dependent: same content, same bytes
    mf = read_map(path)
    np.testing.assert_array_equal(mf.maps, qu)  # float64 on disk
    assert (mf.unit, mf.nside, mf.freq_ghz, mf.source_nside) == ("uK_CMB", 8, 143.0, 8)
    again = tmp_path / "again.fits"
    write_map(again, qu, "uK_CMB", freq_ghz=143.0, extra={"CHANNEL": "P143"})
    assert path.read_bytes() == again.read_bytes()


def test_write_refuses_an_ambiguous_unit(tmp_path) -> None:
    with pytest.raises(MapError, match="ambiguous unit 'uK'"):
        write_map(tmp_path / "m.fits", _qu(4), "uK")
    assert not (tmp_path / "m.fits").exists()


# --------------------------------------------------------------------------- reading


def test_conversion_on_reading(tmp_path, ref) -> None:
    qu = _qu(4)
    path = tmp_path / "m.fits"
    write_map(path, qu, "mK_CMB", freq_ghz=100.0)
    np.testing.assert_allclose(read_map(path, to_unit="uK_RJ").maps, qu * 1e3 * ref.cmb_to_rj(100.0), rtol=1e-12)
    # a scale change needs the frequency; a prefix change does not
    nofreq = tmp_path / "nofreq.fits"
    write_map(nofreq, qu, "mK_CMB")
    np.testing.assert_allclose(read_map(nofreq, to_unit="uK_CMB").maps, qu * 1e3, rtol=1e-15)
    with pytest.raises(MapError, match="frequency is unknown"):
        read_map(nofreq, to_unit="uK_RJ")
    # the caller's unit overrides the header
    np.testing.assert_allclose(read_map(nofreq, unit="K_CMB", to_unit="uK_CMB").maps, qu * 1e6, rtol=1e-15)


def test_nested_input_is_reordered(tmp_path) -> None:
    qu = _qu(8)
    path = tmp_path / "nest.fits"
    nest = qu[:, hp.nest2ring(8, np.arange(qu.shape[1]))]  # nest[i] = ring value at nested pixel i
    hp.write_map(str(path), list(nest), nest=True, column_units="uK_RJ", dtype=np.float64)
    np.testing.assert_array_equal(read_map(path).maps, qu)


@pytest.mark.parametrize("nside", [3, 12, 0, 2.5])
def test_bad_nside(nside) -> None:
    with pytest.raises(MapError, match="power of two"):
        check_nside(nside)


def test_bad_maps(tmp_path) -> None:
    good = tmp_path / "good.fits"
    write_map(good, _qu(8), "uK_RJ")
    with pytest.raises(MapError, match="Nside 8; it cannot be upgraded to Nside 16"):
        read_map(good, nside=16)
    with pytest.raises(MapError, match="not found"):
        read_map(tmp_path / "absent.fits")
    junk = tmp_path / "junk.fits"
    junk.write_text("not a FITS file")
    with pytest.raises(MapError, match="cannot read HEALPix map"):
        read_map(junk)
    # wrong length: a table that is not 12 Nside^2 long, written with astropy (healpy would refuse)
    short = tmp_path / "short.fits"
    cols = [fits.Column(name=n, format="D", array=np.ones(1000), unit="uK_RJ") for n in ("Q", "U")]
    fits.BinTableHDU.from_columns(cols).writeto(short)
    with pytest.raises(MapError, match="has 1000 pixels, which is not 12 Nside"):
        read_map(short)
    one = tmp_path / "one.fits"
    write_map(one, _qu(4)[:1], "uK_RJ", names=("Q",))
    with pytest.raises(MapError, match="1 field"):
        read_map(one, fields=(0, 1))
    # NaN and UNSEEN pixels
    for value, name in ((np.nan, "nan.fits"), (hp.UNSEEN, "unseen.fits")):
        bad = _qu(4)
        bad[1, 17] = value
        write_map(tmp_path / name, bad, "uK_RJ")
        with pytest.raises(MapError, match=r"1 non-finite pixel values .* first at index \(1, 17\)"):
            read_map(tmp_path / name)
    # no unit anywhere
    nounit = tmp_path / "nounit.fits"
    hp.write_map(str(nounit), list(_qu(4)), dtype=np.float64)
    with pytest.raises(MapError, match="missing unit"):
        read_map(nounit)


# --------------------------------------------------------------------------- real WMAP maps


def test_wmap_needs_a_unit(test_data) -> None:
    for band in (V_BAND, W_BAND):
        with pytest.raises(MapError) as info:
            read_map(test_data / "wmap7" / band, fields=(1, 2))
        assert "missing unit" in str(info.value) and band in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("band,freq", [(V_BAND, 61.0), (W_BAND, 94.0)])
def test_wmap_conversion_and_downgrade(test_data, ref, band: str, freq: float) -> None:
    path = test_data / "wmap7" / band
    raw = _wmap(test_data, band)
    factor = 1e3 * ref.cmb_to_rj(freq)  # mK_CMB -> uK_RJ, astropy
    full = read_map(path, fields=(1, 2), unit="mK_CMB", to_unit="uK_RJ", freq_ghz=freq)
    assert (full.nside, full.unit) == (32, "uK_RJ")
    # float32 file values times a float64 factor: 1e-10 is generous float64 rounding
    np.testing.assert_allclose(full.maps, raw[1:] * factor, rtol=1e-10)
    low = read_map(path, fields=(1, 2), unit="mK_CMB", to_unit="uK_RJ", freq_ghz=freq, nside=16)
    assert (low.nside, low.source_nside, low.freq_ghz) == (16, 32, freq)
    # documented downgrade: the mean of the 4 sub-pixels (NESTED children 4p..4p+3 of parent p)
    parents = hp.ring2nest(16, np.arange(12 * 16**2))
    children = hp.nest2ring(32, 4 * parents[:, None] + np.arange(4)[None, :])
    np.testing.assert_allclose(low.maps, raw[1:, children].mean(axis=-1) * factor, rtol=1e-10, atol=1e-12)


def test_wmap_polarization_is_physical(test_data) -> None:
    """Orders of magnitude of the real V-band polarization at Nside 16 (61 GHz, uK_RJ).

    Measured (issue 2 note): at |b| > 50 deg the median polarized intensity is 3.1 uK (5.6 uK at
    Nside 32) and halving the resolution divides the Q/U variance by 3.35 -- close to the 4 of
    white noise averaged over 4 sub-pixels, a bit less because of the sky signal: high latitudes
    are noise dominated at a few uK, not tens (the CMB E modes give ~0.3 uK, the foregrounds
    ~0.7 uK there). In the plane the data correlate with the foreground templates scaled to
    61 GHz (r = 0.80 in Q at |b| < 10 deg), which checks the polarization convention (COSMO in
    both): a flipped U or a swapped Q/U would destroy the correlation.
    """
    path = test_data / "wmap7" / V_BAND
    v16 = read_map(path, fields=(1, 2), unit="mK_CMB", to_unit="uK_RJ", freq_ghz=61.0, nside=16).maps
    v32 = read_map(path, fields=(1, 2), unit="mK_CMB", to_unit="uK_RJ", freq_ghz=61.0).maps
    hi16, hi32 = _abs_lat(16) > 50, _abs_lat(32) > 50
    p_hi = np.median(np.hypot(*v16[:, hi16]))
    assert 1.0 < p_hi < 10.0
    var_ratio = np.var(v16[:, hi16]) / np.var(v32[:, hi32])
    assert 0.25 <= var_ratio < 0.4
    assert np.abs(v16[:, hi16].mean(axis=1)).max() < 0.5  # no offset: means of ~700 pixels of ~3 uK
    t = real_templates(16)
    pred = t.sync_qu * (61.0 / 23.0) ** -3.0 + t.dust_qu * (61.0 / 353.0) ** 1.5
    plane = _abs_lat(16) < 10
    corr_q = np.corrcoef(v16[0, plane], pred[0, plane])[0, 1]
    corr_u = np.corrcoef(v16[1, plane], pred[1, plane])[0, 1]
    assert corr_q > 0.6 and corr_u > 0.3  # measured 0.80, 0.54
    p_plane = np.median(np.hypot(*v16[:, plane]))
    assert 3.0 < p_plane < 20.0  # measured 5.3 uK_RJ


def test_units_and_resolutions_agree(test_data, ref, tmp_path) -> None:
    """The same sky written in K_RJ at Nside 64, and in MJy/sr, reads back as the mK_CMB original."""
    path = test_data / "wmap7" / V_BAND
    raw = _wmap(test_data, V_BAND)[1:]
    up = np.asarray(hp.ud_grade(raw, 64))  # each Nside-32 pixel repeated 4 times
    krj = tmp_path / "v_krj64.fits"
    write_map(krj, up * 1e-3 * ref.cmb_to_rj(61.0), "K_RJ", freq_ghz=61.0)
    mjy = tmp_path / "v_mjysr.fits"
    mjysr_per_krj = (ref.cmb_to_rj(61.0) * 1e-3) * 2 * 1.380649e-23 * (61e9) ** 2 / 299792458.0**2 / 1e-20
    write_map(mjy, raw * mjysr_per_krj, "MJy/sr", freq_ghz=61.0)
    want = read_map(path, fields=(1, 2), unit="mK_CMB", to_unit="uK_RJ", freq_ghz=61.0, nside=16).maps
    np.testing.assert_allclose(read_map(krj, to_unit="uK_RJ", nside=16).maps, want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(read_map(mjy, to_unit="uK_RJ", nside=16).maps, want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(read_map(mjy, to_unit="mK_CMB").maps, raw, rtol=1e-10, atol=1e-14)


def test_wmap_mask_is_dimensionless(test_data) -> None:
    path = test_data / "wmap7" / MASK
    with pytest.raises(MapError, match="missing unit"):
        read_map(path, fields=(0,))
    mf = read_map(path, fields=(0,), unit="dimensionless")
    assert mf.unit == "dimensionless" and mf.nside == 32
    assert set(np.unique(mf.maps)) == {0.0, 1.0}
    assert mf.maps.mean() == pytest.approx(0.62, abs=0.005)  # README: 62% kept
    # as a user mask at Nside 16: kept where more than half of the 4 sub-pixels are (so a
    # half-masked pixel is dropped: 57% kept of the 62%)
    keep = user_mask(str(path), 16)
    parents = hp.ring2nest(16, np.arange(12 * 16**2))
    children = hp.nest2ring(32, 4 * parents[:, None] + np.arange(4)[None, :])
    assert keep.dtype == bool
    np.testing.assert_array_equal(keep, mf.maps[0][children].mean(axis=1) > 0.5)
    assert 0.55 < keep.mean() < 0.62
    # a temperature mask too removes the Galactic plane
    assert _abs_lat(16)[~keep].mean() < _abs_lat(16)[keep].mean()
