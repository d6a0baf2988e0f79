"""The paper's prior effect (section 5.1, Fig. 6): test F and its mitigations F2 and F3.

Test F simulates synchrotron with the model-4 index map (mean about -3) and fits it with the
prior beta_s = -2.5 +- 0.5.  In low signal-to-noise pixels the posterior mean index returns the
prior (-2.5); Q/U-common indices (F2) raise the signal-to-noise and pull it toward the truth, and
adding WMAP K and C-BASS (F3) recovers the truth.  Summarized by the *pull*
``mean(posterior - truth) / mean(prior mean - truth)`` (1: prior-dominated, 0: the truth) in bins
of the true synchrotron signal-to-noise at 30 GHz per pixel and Stokes parameter.

The truth per pixel is measured from the simulated synchrotron component itself (two channels,
an exact power law); the skies come from the simulator (fgbias.sky.simulate) with its shipped
real-sky templates, seed 1, r = 0.  Nside 8 in the default suite (4 times the signal-to-noise per
pixel of Nside 16, the same trends), Nside 16 as in the paper under ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import get_case
from fgbias.separation import separate
from fgbias.units import cmb_to_rj

BINS = [(0.0, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, np.inf)]


def _prior_effect(case_id: str, nside: int) -> list[dict]:
    from fgbias.sky.simulate import simulate

    case = get_case(case_id)
    sky = simulate(case, r=0.0, seed=1, nside=nside)
    obs = sky.observation
    i30, i44 = obs.names.index("P030"), obs.names.index("P044")
    s30 = sky.components["synchrotron"][i30] * cmb_to_rj(30.0)  # uK_RJ
    s44 = sky.components["synchrotron"][i44] * cmb_to_rj(44.0)
    truth = np.log(s44 / s30) / np.log(44.0 / 30.0)  # (2, npix), exact for a power law
    snr = np.abs(s30) / (obs.sigma[i30] * cmb_to_rj(30.0))
    res = separate(obs, case.model, n_samples=0)
    key = "synchrotron_beta" if case.model.qu_common else "synchrotron_beta_Q"
    post = res.beta_mean[key]  # Q (or common) index map
    prior = case.model.synchrotron.beta.mean
    rows = []
    for lo, hi in BINS:
        sel = (snr[0] >= lo) & (snr[0] < hi)
        rows.append({"bin": (lo, hi), "n": int(sel.sum()), "posterior": float(post[sel].mean()),
                     "truth": float(truth[0, sel].mean()),
                     "pull": float(np.mean(post[sel] - truth[0, sel]) / np.mean(prior - truth[0, sel])),
                     "std": float(res.beta_std[key][sel].mean())})
    return rows


def _print(tag, table):
    print(f"\n{tag}: S/N(30 GHz) bin, pixels, mean posterior beta_s(Q), mean truth, pull, mean posterior std")
    for r in table:
        print(f"  [{r['bin'][0]:g}, {r['bin'][1]:g}) n={r['n']:5d}  {r['posterior']:+.3f}  {r['truth']:+.3f}  "
              f"{r['pull']:.3f}  {r['std']:.3f}")


def _check(nside):
    tables = {cid: _prior_effect(cid, nside) for cid in ("F", "F2", "F3", "2")}
    for cid, t in tables.items():
        _print(f"test {cid}, Nside {nside}", t)
    f, f2, f3, base = (tables[k] for k in ("F", "F2", "F3", "2"))
    # F: low signal-to-noise pixels return the prior, -2.5 (within 0.05: the prior sigma / 10)
    assert abs(f[0]["posterior"] - (-2.5)) < 0.05 and f[0]["pull"] > 0.9
    # the baseline's prior (-3 +- 0.3) is returned there too: the effect is the prior's, not the sky's
    assert abs(base[0]["posterior"] - (-3.0)) < 0.05
    # F2: Q/U-common indices pull toward the truth wherever the data say anything (S/N >= 1)
    for k in (1, 2, 3):
        assert f2[k]["pull"] < f[k]["pull"] - 0.03
    # F3: WMAP K + C-BASS recover the truth: small pulls, posterior within 0.1 of the truth
    assert f3[1]["pull"] < 0.3 and f3[2]["pull"] < 0.05 and f3[3]["pull"] < 0.05
    for k in (1, 2, 3):
        assert abs(f3[k]["posterior"] - f3[k]["truth"]) < 0.1
    return tables


def test_prior_effect_nside8():
    _check(8)


@pytest.mark.slow
def test_prior_effect_nside16():
    _check(16)
