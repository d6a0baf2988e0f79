"""The conditional bias of one unit's posterior-mean CMB over noise alone, and what removes it.

One pixel's noise-free sky (foregrounds of a study simulation; CMB 0) is replicated over every
unit of an Nside-16 map (3072 pixels x Q, U: 6144 independent noise draws of the same unit) and
separated with a case's model and variants of its synchrotron index prior:

* ``model``: the case's own prior;
* ``centred``: the same width, centred on the pixel's true index (no shrinkage towards a wrong mean);
* ``wide``: N(mean, 3) bounded to -4.5..-2 (the 2w swap of docs/litebird.md);
* ``jeffreys``: the Jeffreys amplitude prior instead of the flat one;
* ``qu_common``: one index for Q and U;
* ``bootstrap``: the model's posterior mean less its bias estimated at the unit's own fit (GLS
  amplitudes at the posterior-mean indices; one antithetic pair of noise draws about that fitted
  sky, separated again): a parametric-bootstrap bias correction (also prints its scatter, as a
  ratio to the uncorrected one).

Prints the mean of the posterior-mean CMB in units of its scatter (the unit's bias in sigma;
standard error 1/sqrt(3072)), for Q and U (the ``qu_common`` variant pairs each pixel's Q and U).  What a study cannot express: noise alone about one
fixed unit (a study redraws the CMB and the whole sky), many thousand times.

    python scripts/unit_bias_mc.py SIMDIR CASE PIXEL[,PIXEL...]

``SIMDIR`` is a study simulation folder (``.../simulation/sim``, with ``truth/``).  Measured on
test 2's LiteBIRD sky (docs/litebird.md section 4): pixel 1957 Q (index -3.15, 2.1 uK at 40 GHz)
+0.30 sigma, centred -0.01, wide +0.00 (prior shrinkage); pixel 100 Q (index -2.99, 0.32 uK at
40 GHz) -0.23, centred -0.22, wide -0.41 (the posterior mean where the index is prior-dominated).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fgbias.config import get_case, load_toml
from fgbias.instrument import combine
from fgbias.io import read_map
from fgbias.observation import Observation
from fgbias.separation import separate
from fgbias.separation.exact import UnitData, run_exact
from fgbias.units import MAP_UNIT


def with_sync_prior(model, **update):
    s = model.synchrotron
    return model.model_copy(update={"synchrotron": s.model_copy(update={"beta": s.beta.model_copy(update=update)})})


def bootstrap_corrected(res, rng) -> np.ndarray:
    """Posterior-mean CMB less its bias at the fit: (U, P) uK_CMB (units of the exact sampler)."""
    sm, data, post = res.model, res.unit_data, res.posterior
    w = np.swapaxes(data.wT, 1, 2)  # (U, Pw, C) inverse variances, 1/uK_RJ^2
    d = np.swapaxes(data.wdT, 1, 2) / w  # (U, P, C) data, uK_RJ
    a_mix = sm.mixing_matrix(post.beta_mean)  # (U, C, K), CMB first
    m = np.einsum("uck,uc,ucl->ukl", a_mix, w[:, 0], a_mix)
    a = np.linalg.solve(m[:, None], np.einsum("uck,upc,upc->upk", a_mix, w, d)[..., None])[..., 0]
    sky = np.einsum("uck,upk->upc", a_mix, a)
    n = rng.standard_normal(sky.shape) / np.sqrt(w)
    mean_sim = sum(run_exact(sm, UnitData.build(sky + sgn * n, w), post.settings).cmb_mean for sgn in (1, -1)) / 2
    return post.cmb_mean - (mean_sim - a[..., 0])


def main() -> None:
    simdir, case_id, pixels = Path(sys.argv[1]), sys.argv[2], [int(p) for p in sys.argv[3].split(",")]
    case = get_case(case_id)
    resolved = load_toml(simdir / "config.resolved.toml")
    inst = combine(list(resolved["simulation"]["instrument"]))
    cmb = read_map(simdir / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    fg = np.array([read_map(simdir / "truth" / c.name / "total.fits", to_unit=MAP_UNIT).maps - cmb for c in inst.channels])
    beta_true = read_map(simdir / "truth" / "beta_synchrotron.fits", fields=(0,), unit="dimensionless").maps[0]
    sigma = np.array([c.sigma_pix(16) for c in inst.channels])
    base = case.model
    for pix in pixels:
        variants = {"model": base, "centred": with_sync_prior(base, mean=float(beta_true[pix])),
                    "wide": with_sync_prior(base, sigma=3.0, bounds=[-4.5, -2.0]),
                    "jeffreys": base.model_copy(update={"amplitude_prior": "jeffreys"}),
                    "qu_common": base.model_copy(update={"qu_common": True}), "bootstrap": base}
        rows, scale = {}, {}
        for name, model in variants.items():
            rng = np.random.default_rng(pix)
            maps = np.broadcast_to(fg[:, :, pix][:, :, None], (len(sigma), 2, 3072)).copy()
            sig = np.broadcast_to(sigma[:, None, None], maps.shape).copy()
            obs = Observation(channels=inst.channels, maps=maps + sig * rng.standard_normal(maps.shape), sigma=sig)
            res = separate(obs, model, sampler="exact", n_samples=0, seed=pix)
            m = res.cmb.mean
            if name == "bootstrap":  # per pixel and Stokes: units are Q of every pixel, then U
                m = bootstrap_corrected(res, rng).reshape(2, -1)
            scale[name] = m.std(axis=1)
            rows[name] = m.mean(axis=1) / (scale["model"] if name == "bootstrap" else m.std(axis=1))
        for st, stokes in enumerate("QU"):
            print(f"pixel {pix} {stokes}: index {beta_true[pix]:.3f}, synchrotron at {inst.channels[0].name} "
                  f"{fg[0, st, pix]:+.3f} uK_CMB; bias/sigma " + ", ".join(f"{k} {v[st]:+.3f}" for k, v in rows.items())
                  + f" (+- {1 / np.sqrt(3072):.3f}); bootstrap scatter x{scale['bootstrap'][st] / scale['model'][st]:.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
