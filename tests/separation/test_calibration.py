"""Calibration of the exact sampler over many independent pixel realizations (matched model).

Synthetic skies (fgbias.separation.synthetic) at Nside 16 (32 for patches): per pixel and Stokes parameter an
independent CMB, power-law synchrotron and dust with log-uniform amplitudes (0.3-30 uK_RJ at
30 GHz, 0.1-30 uK_RJ at 353 GHz: low to high signal-to-noise), indices drawn from the model's
own priors (beta_s ~ N(-3, 0.3), beta_d ~ N(1.5, 0.5), truncated to the +-5 sigma support), and
white noise at the Planck Nside-16 levels.  Test 1's model.  For a correct posterior:

* the standardized residuals ``z = (mean - truth) / sigma`` have mean 0 and variance 1
  (``E[(truth - mean)^2 / var] = 1`` exactly when the truth is drawn from the prior) -- checked
  within 3 standard errors;
* the central 68% and 95% credible intervals -- from the posterior CDF of each element
  (:meth:`SeparationResult.cmb_cdf`, the exact mixture of Gaussians over the grid: the
  posterior is not Gaussian, so mean +- sigma would not be a 68% interval) -- cover the truth at
  their nominal rates within 2 standard errors (issue 3);
* the posterior mean chi2 per unit averages to the number of data values per unit (7, 14 or
  28) within 3 standard errors.

Standard errors are computed from unit-level averages (the elements of a patch share their
indices, so they are not independent realizations): ``std(per-unit mean) / sqrt(n_units)``, which
for one element per unit is the usual ``sqrt(p (1 - p) / N)`` etc.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import ModelConfig
from fgbias.separation import separate
from fgbias.separation.synthetic import synthetic_sky

#: (Nside, sky options, model options).  The patch cases have 4 pixels per patch, hence 4 times
#: fewer independent units at the same Nside; they run at Nside 32 to keep 6144 of them.  The
#: patch default is the Jeffreys amplitude prior (issue 9); the paper's flat prior is kept.
CASES = {
    "per_pixel": (16, dict(), dict()),
    "qu_common": (16, dict(qu_common_beta=True), dict(qu_common=True)),
    "patch_4pix": (32, dict(beta_nside=16), dict(nside_beta=16)),
    "patch_4pix_flat": (32, dict(beta_nside=16), dict(nside_beta=16, amplitude_prior="flat")),
}


@pytest.mark.parametrize("name", [pytest.param(k, marks=pytest.mark.slow) if k.startswith("patch") else k for k in CASES])
def test_calibration(name):
    nside, sky_opts, model_opts = CASES[name]
    sky = synthetic_sky(nside, seed=21, **sky_opts)
    model = ModelConfig(**model_opts)
    res = separate(sky.observation, model, n_samples=0)
    assert res.model.amplitude_prior.name == ("flat" if name in ("per_pixel", "qu_common", "patch_4pix_flat") else "jeffreys")
    sd = np.sqrt(res.cmb.covariance.variance)
    z = ((res.cmb.mean - sky.cmb) / sd).ravel()
    n = z.size
    # PIT of the truth under each element's posterior, in unit layout (U, P)
    geom = res.geometry
    pit = res.cmb_cdf(sky.cmb).reshape(-1)[geom.elem_index]
    n_units = geom.n_units

    def unit_se(values):
        """Standard error of the mean of per-element values (U, P), clustered by unit."""
        return float(np.std(values.mean(axis=1)) / np.sqrt(n_units))

    inside = {p: np.abs(pit - 0.5).reshape(n_units, -1) < p / 2 for p in (0.68, 0.95)}
    cover = {p: float(v.mean()) for p, v in inside.items()}
    se = {p: unit_se(v.astype(float)) for p, v in inside.items()}
    z_u = ((res.cmb.mean.reshape(-1) - sky.cmb.reshape(-1)) / sd.reshape(-1))[geom.elem_index]
    se_mean, se_var = unit_se(z_u), unit_se(z_u**2)
    chi2 = res.chi2
    chi2_z = (chi2.mean() - res.n_data_per_unit) / (chi2.std() / np.sqrt(chi2.size))
    print(f"\ncalibration [{name}] N = {n} in {n_units} units: z mean {z.mean():+.4f} ({z.mean() / se_mean:+.2f} SE), "
          f"z var {np.mean(z**2):.4f} ({(np.mean(z**2) - 1) / se_var:+.2f} SE); "
          f"68% coverage {cover[0.68]:.4f} ({(cover[0.68] - 0.68) / se[0.68]:+.2f} SE), "
          f"95% coverage {cover[0.95]:.4f} ({(cover[0.95] - 0.95) / se[0.95]:+.2f} SE); "
          f"mean chi2/unit {chi2.mean():.3f} vs {res.n_data_per_unit} ({chi2_z:+.2f} SE)")
    assert abs(z.mean()) < 3 * se_mean
    assert abs(np.mean(z**2) - 1) < 3 * se_var
    for p in cover:
        assert abs(cover[p] - p) < 2 * se[p]
    assert abs(chi2_z) < 3
    assert np.all((pit >= 0) & (pit <= 1))
