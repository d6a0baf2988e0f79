"""One separation for every input r: the exact posterior translates with the CMB (issue 23).

Derivation
----------
Per element ``e`` (pixel and Stokes parameter) the data are ``d_e = A(beta) a_e + n_e`` with the
CMB as one column of ``A`` whose entries do not depend on ``beta`` (1 in every channel, maps in
uK_CMB).  Two skies that differ only by their CMB, ``d'_e = d_e + delta_e u`` (``u`` the CMB
column, ``delta`` the difference of the input CMB maps, uK_CMB), then have

* the same marginal index posterior: ``chi2_min,e(beta) = min_a |d_e - A a|^2_W`` is unchanged,
  since the shift is absorbed by ``a_cmb -> a_cmb + delta_e``, and every amplitude prior of
  :mod:`fgbias.separation.amplitude_prior` (flat, Jeffreys ``|A^T W A|^(1/2)``) depends on
  ``beta`` only, so the index prior, the hierarchical (empirical-Bayes) fit and the learned
  priors, which see the data only through that posterior, are unchanged too;
* conditional amplitudes ``a_e | beta ~ N(M^-1 b, M^-1)`` whose CMB mean moves by exactly
  ``delta_e`` and whose covariance does not move.

So the CMB posterior mean moves by ``delta``, its posterior covariance (hand-off ``marginal``)
and every response covariance (``response``: the derivative of the mean with respect to the
data, which the translation leaves alone; ``response_sim``: the spread of separations of noise
drawn about the noise-free sky, each of which translates) stay, and so do the index maps, the
per-unit chi^2 and ln evidence.  An exact-sampler draw ``(beta_i, a_i)`` made with the same
generator stream becomes ``(beta_i, a_i + delta)``.  Measured on landed main (cf6feb4), test 1,
seed 101, r_in = 0 and 0.1 separated from scratch: the two mean maps differ by the input CMB
difference to 2e-10 uK (rms of that difference 0.077 uK), the covariances agree to 5e-10
relative.

What it needs: the exact sampler (:func:`shift_exact`), whose moments, covariances and index
maps are deterministic functions of the index posterior, so that the translation reproduces them
to rounding; a Gibbs chain is the translated one only in distribution (its index draws of one
iteration condition the next, so a rounding-level difference in one inverse-CDF draw gives another
chain), so each r keeps its own Gibbs run.  The exact sampler's own draws (``chain.h5``) invert a
CDF on the grid too; they are translated as drawn and the study reads only the moments.  And the
same noise, foregrounds, mask and seeds in both skies: the study's simulation task draws them from
streams that do not depend on r (:mod:`fgbias.sky.cmb`), and ``fgbias.study.stages`` checks the
two skies differ by their CMB alone before it translates.

Files: :func:`write_shifted` copies a separation folder (:mod:`fgbias.separation.result`) with
``cmb_mean.fits`` and the CMB draws of ``chain.h5`` translated, every other file byte for byte,
and ``separation.json`` extended by a ``derived`` record that names the rule and the shift.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np

from fgbias.io import write_json
from fgbias.products import read_cmb_mean, write_cmb_mean

__all__ = ["shift_exact", "write_shifted", "SHIFT_RULE"]

SHIFT_RULE = ("exact translation: the separation of the sky at another input r with the CMB mean "
              "map and draws moved by the difference of the input CMB maps (fgbias.separation.shift)")


def shift_exact(sampler: str) -> tuple[bool, str]:
    """Whether a separation made with ``sampler`` serves every input r by translation, and why.

    Every model of :class:`fgbias.config.ModelConfig` carries the CMB as a column of ones with an
    amplitude prior that depends on the indices only (module docstring); the sampler decides.
    """
    if sampler == "exact":
        return True, "exact sampler: the posterior translates with the CMB"
    return False, (f"{sampler} sampler: its chain is the translated one only in distribution, so each "
                   f"input r keeps its own run")


def write_shifted(src: Path, dst: Path, delta: np.ndarray, record: dict) -> dict:
    """Copy the separation folder ``src`` into the existing folder ``dst``, CMB moved by ``delta``.

    Parameters
    ----------
    src, dst : Path
        A folder written by :func:`fgbias.separation.result.write_separation`, and the target.
    delta : ndarray (2, npix)
        The difference of the input CMB maps, target sky minus source sky (Q, U; uK_CMB, RING).
    record : dict
        What to say in ``separation.json["derived"]`` besides the rule and the shift's size
        (e.g. the input r of both skies).

    Returns
    -------
    dict
        The ``derived`` record written.
    """
    src, dst = Path(src), Path(dst)
    delta = np.asarray(delta, dtype=np.float64)
    mean = read_cmb_mean(src / "cmb_mean.fits")
    if delta.shape != mean.shape:
        raise ValueError(f"CMB shift has shape {delta.shape}, the separation's map {mean.shape}")
    for path in sorted(src.iterdir()):
        if path.name in ("cmb_mean.fits", "chain.h5", "separation.json"):
            continue
        if path.is_dir():
            shutil.copytree(path, dst / path.name)
        else:
            shutil.copy2(path, dst / path.name)
    write_cmb_mean(dst / "cmb_mean.fits", mean + delta)
    shutil.copy2(src / "chain.h5", dst / "chain.h5")
    with h5py.File(dst / "chain.h5", "r+") as h5:
        if "cmb" in h5:
            draws = h5["cmb"]
            # the draws were stored as float32: translate in float64, store as before
            draws[...] = (np.asarray(draws[...], dtype=np.float64) + delta[None, None]).astype(draws.dtype)
            h5.attrs["derived"] = SHIFT_RULE
    summary = json.loads((src / "separation.json").read_text())
    # the source folder named there is the other sky's; timings and settings are the base's
    source = summary.pop("source", None)
    derived = {"rule": SHIFT_RULE, **record, **({"source_of_base": source} if source else {}),
               "timings": "those of the separation translated here (timings_s)", "cmb_shift_rms_uK": float(np.sqrt(np.mean(delta ** 2))),
               "cmb_shift_max_uK": float(np.max(np.abs(delta))), "units": "uK_CMB"}
    summary["derived"] = derived
    write_json(dst / "separation.json", summary)
    return derived
