"""CMB realizations (fgbias.sky.cmb) against their input spectra and the HEALPix pixel window.

Three complementary checks:

1. harmonic level, no pixelization: ``gaussian_alm`` power (``healpy.alm2cl``) averaged over
   50 draws vs C_ell on every ell up to the band limit 4 Nside;
2. exact, deterministic: a field band-limited at ell <= Nside survives the Q/U synthesis
   with its E/B coefficients multiplied by the polarization pixel window and nothing else
   (``healpy.map2alm`` is exact there to ~1e-10);
3. map level: ``healpy.anafast`` pseudo-spectra of 50 full-sky Q/U CMB maps (zero T map,
   pol=True) vs C_ell w_ell^2, chi^2 over ell = 2..Nside.

Why ell <= Nside and not 2 Nside in (3): the maps carry power up to ell = 4 Nside = 64 but have
only 3072 pixels (< the 4225 a_lm up to 64), so power above 2 Nside aliases into low ell.
Measured with 400 seeds (issue 2 note): at ell = 24..32 the EE pseudo-spectrum is 3-6% high and
BB 17-57% high -- the aliased EE leaks into B, and EE is ~100 times BB -- while for ell <= 16
the bias is <= 1.5% (EE) and <= 4% (BB, at ell = 16), at most 1.2 standard errors of one ell of a
50-seed mean. (anafast's default iter=3 at lmax = 4 Nside is worse: the under-determined
iteration drains power, -17% at ell = 32, so the pseudo-spectra use lmax = 2 Nside.)
That aliasing is a property of pixelized band-limited maps, not of the simulator: the
likelihood works with the exact pixel covariance.

Monte-Carlo error: each estimate of C_ell is a chi^2 with 2 ell + 1 degrees of freedom, so the
mean of n = 50 has variance 2 C_ell^2 / ((2 ell + 1) n) and is close to Gaussian (>= 250 dof);
chi^2 = sum_ell (mean - model)^2 / variance then follows chi^2_(n_ell) and the tests require
p > 1e-3 (seeds fixed, so the outcome is deterministic; measured p-values in the comments).
"""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest
from scipy import stats

from fgbias.sky.cmb import cmb_realization, gaussian_alm, qu_from_eb
from fgbias.spectra import lmax_for_nside, pixel_window, scalar_tensor

NSIDE = 16
LMAX = 4 * NSIDE
NSEED = 50
P_MIN = 1e-3


def _chi2(mean: np.ndarray, model: np.ndarray, lo: int, hi: int, n: int = NSEED) -> tuple[float, int, float]:
    ell = np.arange(lo, hi + 1)
    var = 2.0 * model[lo : hi + 1] ** 2 / ((2 * ell + 1) * n)
    chi2 = float(np.sum((mean[lo : hi + 1] - model[lo : hi + 1]) ** 2 / var))
    dof = hi - lo + 1
    return chi2, dof, float(stats.chi2.sf(chi2, dof))


@pytest.fixture(scope="module")
def spectra():
    scalar, tensor = scalar_tensor(0.1)
    _, wp = pixel_window(NSIDE, LMAX)
    return scalar, tensor, wp


@pytest.fixture(scope="module")
def ensemble():
    """Pseudo-spectra (EE, BB, EB) of the r = 0.1 maps and of (r = 0.1) - (r = 0) per seed."""
    zero = np.zeros(12 * NSIDE**2)
    full, diff = [], []
    for seed in range(NSEED):
        m01 = cmb_realization(NSIDE, 0.1, seed)
        m0 = cmb_realization(NSIDE, 0.0, seed)
        full.append(hp.anafast([zero, *m01], lmax=2 * NSIDE, pol=True)[[1, 2, 4]])
        diff.append(hp.anafast([zero, *(m01 - m0)], lmax=2 * NSIDE, pol=True)[[1, 2, 4]])
    return np.array(full), np.array(diff)


def test_band_limit_is_4_nside() -> None:
    assert lmax_for_nside(NSIDE) == LMAX


def test_gaussian_alm_power(spectra) -> None:
    scalar, _, _ = spectra
    ee, bb = [], []
    for seed in range(NSEED):
        rng = np.random.default_rng(seed)
        ee.append(hp.alm2cl(gaussian_alm(scalar.ee, LMAX, rng)))
        bb.append(hp.alm2cl(gaussian_alm(scalar.bb, LMAX, rng)))
    # every ell 2..64, no pixelization involved (measured: EE chi2 62/63, BB 70/63)
    for name, mean, model in (("EE", np.mean(ee, 0), scalar.ee), ("BB", np.mean(bb, 0), scalar.bb)):
        chi2, dof, p = _chi2(mean, model, 2, LMAX)
        assert p > P_MIN, f"{name}: chi2 = {chi2:.1f} for {dof} ell, p = {p:.2g}"


def test_pixel_window_applied_exactly() -> None:
    rng = np.random.default_rng(7)
    cl = np.zeros(LMAX + 1)
    cl[2 : NSIDE + 1] = 1.0  # band-limited at Nside: map2alm is exact (to ~1e-10) there
    alm_e, alm_b = gaussian_alm(cl, LMAX, rng), gaussian_alm(cl, LMAX, rng)
    qu = qu_from_eb(alm_e, alm_b, NSIDE, LMAX)
    rec = hp.map2alm([np.zeros(qu.shape[1]), *qu], lmax=NSIDE, pol=True, iter=5)
    _, wp = pixel_window(NSIDE, LMAX)
    idx = hp.Alm.getidx(LMAX, *hp.Alm.getlm(NSIDE))
    for got, alm in ((rec[1], alm_e), (rec[2], alm_b)):
        ref = hp.almxfl(alm[idx], wp[: NSIDE + 1])
        np.testing.assert_allclose(got, ref, atol=1e-7 * np.abs(ref).max())


def test_pseudo_spectra_match_input(spectra, ensemble) -> None:
    scalar, tensor, wp = spectra
    full, _ = ensemble
    models = {"EE": (scalar.ee + 0.1 * tensor.ee)[: LMAX + 1] * wp**2,
              "BB": (scalar.bb + 0.1 * tensor.bb)[: LMAX + 1] * wp**2}
    # measured (seeds 0..49): EE chi2 10.6/15 (p 0.78), BB 18.6/15 (p 0.23)
    for k, name in enumerate(("EE", "BB")):
        chi2, dof, p = _chi2(full[:, k].mean(0), models[name], 2, NSIDE)
        assert p > P_MIN, f"{name}: chi2 = {chi2:.1f} for {dof} ell, p = {p:.2g}"
    # the test has power: r = 0.1 B modes are detected (the r = 0 BB model gives chi2 ~ 8e8)
    chi2, dof, p = _chi2(full[:, 1].mean(0), scalar.bb[: LMAX + 1] * wp**2, 2, NSIDE)
    assert p < 1e-12
    # and a 20% amplitude error would be seen (measured p ~ 1e-30)
    chi2, dof, p = _chi2(full[:, 0].mean(0), 1.2 * models["EE"], 2, NSIDE)
    assert p < 1e-6
    # E and B are uncorrelated: EB cross-spectrum variance C_EE C_BB / ((2l+1) n)
    ell = np.arange(2, NSIDE + 1)
    sig = np.sqrt(models["EE"][2 : NSIDE + 1] * models["BB"][2 : NSIDE + 1] / ((2 * ell + 1) * NSEED))
    chi2_eb = float(np.sum((full[:, 2].mean(0)[2 : NSIDE + 1] / sig) ** 2))
    assert stats.chi2.sf(chi2_eb, ell.size) > P_MIN  # measured 22.2/15


def test_r_changes_only_the_tensor_part(spectra, ensemble) -> None:
    _, tensor, wp = spectra
    # the tensor field scales as sqrt(r) on its own stream and the scalar part cancels exactly:
    # (r = 0.4) - (r = 0) = 2 [(r = 0.1) - (r = 0)]
    m0, m01, m04 = (cmb_realization(NSIDE, r, 11) for r in (0.0, 0.1, 0.4))
    d = m01 - m0
    assert np.abs(d).max() > 0.01  # uK: the tensor part is there
    np.testing.assert_allclose(m04 - m0, 2.0 * d, atol=1e-12 * np.abs(m0).max())
    # and the difference carries the tensor spectra only (a different scalar stream would add
    # EE ~ 100 times larger; measured dEE chi2 22.1/15, dBB 18.0/15)
    _, diff = ensemble
    for k, cl in ((0, tensor.ee), (1, tensor.bb)):
        chi2, dof, p = _chi2(diff[:, k].mean(0), 0.1 * cl[: LMAX + 1] * wp**2, 2, NSIDE)
        assert p > P_MIN, f"{'EB'[k]}: chi2 = {chi2:.1f} for {dof} ell, p = {p:.2g}"


def test_seeds_and_realizations() -> None:
    a = cmb_realization(8, 0.1, 3)
    np.testing.assert_array_equal(a, cmb_realization(8, 0.1, 3))
    for other in (cmb_realization(8, 0.1, 4), cmb_realization(8, 0.1, 3, realization=1)):
        # independent Gaussian fields: correlation ~ N(0, 1/sqrt(dof)); 0.5 is far out
        assert abs(np.corrcoef(a.ravel(), other.ravel())[0, 1]) < 0.5
        assert not np.array_equal(a, other)


def test_lensing_amplitude_scales_the_scalar_b_modes_only() -> None:
    """Issue 21: ``a_lens`` multiplies the lensed scalar BB the skies are drawn from, E unchanged.

    The normal deviates do not depend on it, so with one seed the maps obey exactly
    ``m(a) = m(0) + sqrt(a) [m(1) - m(0)]`` (the synthesis is linear and ``m(0)`` is the E part).
    Over an ensemble the B part ``m(a) - m(0)`` has the pseudo-spectrum ``a C_l^BB w_l^2`` at
    ``ell <= Nside`` (chi^2 as in the tests above).  (The BB pseudo-spectrum of the full maps would
    not do at Nside 8: the pixelization's E-to-B leakage there is of the size of the lensing BB.)
    """
    nside = 8
    m1, m03, m0 = (cmb_realization(nside, 0.0, 5, a_lens=a) for a in (1.0, 0.3, 0.0))
    np.testing.assert_allclose(m03, m0 + np.sqrt(0.3) * (m1 - m0), rtol=0, atol=1e-12 * np.abs(m1).max())
    # tensors are not scaled: at r > 0 the difference of two lensing amplitudes is the lensing B alone
    t1, t0 = (cmb_realization(nside, 0.1, 5, a_lens=a) for a in (1.0, 0.0))
    np.testing.assert_allclose(t1 - t0, m1 - m0, rtol=0, atol=1e-12 * np.abs(m1).max())
    zero = np.zeros(12 * nside**2)
    b_part = [cmb_realization(nside, 0.0, 100 + i, a_lens=0.3) - cmb_realization(nside, 0.0, 100 + i, a_lens=0.0)
              for i in range(NSEED)]
    mean_bb = np.mean([hp.anafast([zero, *b], lmax=2 * nside)[2] for b in b_part], axis=0)
    _, wp = pixel_window(nside, 2 * nside)
    model = 0.3 * scalar_tensor(0.1)[0].bb[: 2 * nside + 1] * wp**2
    chi2, dof, p = _chi2(mean_bb, model, 2, nside)
    assert p > P_MIN, (chi2, dof, p)  # measured: chi2 = 10.5 for 7 dof, p = 0.16
    assert abs(np.mean(mean_bb[2:nside + 1] / model[2:nside + 1]) - 1) < 0.1
    from fgbias.errors import ConfigError

    with pytest.raises(ConfigError, match="A_lens must be a finite number >= 0"):
        cmb_realization(nside, 0.0, 5, a_lens=-1.0)


def test_simulate_draws_the_case_lensing_amplitude() -> None:
    """``simulation.cmb.a_lens`` of the case reaches the CMB of ``simulate``."""
    from fgbias.config import case_from_dict, get_case
    from fgbias.sky.simulate import simulate

    data = get_case("1").model_dump()
    data["simulation"]["cmb"]["a_lens"] = 0.3
    sky = simulate(case_from_dict(data), r=0.0, seed=3, nside=4)
    np.testing.assert_array_equal(sky.cmb, cmb_realization(4, 0.0, 3, tau=0.1, a_lens=0.3))
    assert sky.observation.meta["a_lens"] == 0.3
