"""Independent references for the separation tests.

``brute``: the posterior of one unit by brute force -- the mixing matrix built directly from
:mod:`fgbias.sed` and :func:`fgbias.units.cmb_to_rj` (not from ``fgbias.separation.model``),
``numpy.linalg.solve`` / ``slogdet`` on every node of a dense regular grid over the prior support,
plain Riemann-trapezoid sums.  ``observation_from``: an Observation built from given per-pixel
uK_RJ data (for replicating one pixel or patch over a map).
"""

from __future__ import annotations

from types import SimpleNamespace

import healpy as hp
import numpy as np
import pytest
from scipy.special import ndtr

from fgbias import sed
from fgbias.instrument import load_instrument
from fgbias.observation import Observation
from fgbias.units import cmb_to_rj


def mixing_default(nu: np.ndarray, theta: np.ndarray, fixed: dict) -> np.ndarray:
    """(G, C, 3) [CMB, synchrotron PL at 30 GHz, dust PL or MBB at 353 GHz] from fgbias.sed.

    ``theta`` columns follow ``fixed['free']`` (a list among 'bs', 'bd', 'td').
    """
    g = theta.shape[0]
    vals = {k: np.full(g, v) for k, v in fixed.items() if k != "free"}
    for j, name in enumerate(fixed["free"]):
        vals[name] = theta[:, j]
    cmb = np.broadcast_to(cmb_to_rj(nu), (g, nu.size))
    sync = sed.power_law(nu[None, :], 30.0, vals["bs"][:, None])
    if "td" in vals:
        dust = sed.modified_blackbody(nu[None, :], 353.0, vals["bd"][:, None], vals["td"][:, None])
    else:
        dust = sed.power_law(nu[None, :], 353.0, vals["bd"][:, None])
    return np.stack([cmb, sync, dust], axis=-1)


def brute_force(nu, d, sigma, priors, fixed, n=401, mixing=mixing_default, volume_power=1.0, box=None):
    """Posterior moments of one unit on a dense grid.

    ``volume_power`` is the power ``c`` of ``|M|^(-c/2)`` left by integrating out the amplitudes:
    1 under a flat amplitude prior, 0 under the conditional Jeffreys prior ``|M|^(1/2)`` (the
    amplitude integral is then ``(2 pi)^(K/2) exp(-chi2_min/2)`` per element, by the Gaussian integral).

    Parameters
    ----------
    nu : (C,) GHz; d, sigma : (P, C) uK_RJ, the unit's elements
    priors : list of (mean, sigma, lo, hi), one per free parameter
    fixed : dict, see :func:`mixing_default`
    n : nodes per axis on [lo, hi]
    box : list of (lo, hi), optional
        Integrate over this box instead of the prior support (a narrow posterior's region; the
        prior keeps its normalization over the support, and the moments are right wherever the
        posterior mass outside the box is negligible).
    """
    axes = [np.linspace(lo, hi, n) for _, _, lo, hi in priors] if box is None else [np.linspace(a, b, n) for a, b in box]
    mesh = np.meshgrid(*axes, indexing="ij")
    th = np.stack([m.ravel() for m in mesh], axis=-1)
    A = mixing(nu, th, fixed)
    k, c = A.shape[2], nu.size
    ln_like = np.zeros(th.shape[0])
    cmb_mean = np.zeros((th.shape[0], d.shape[0]))
    cmb_var = np.zeros_like(cmb_mean)
    chi2 = np.zeros(th.shape[0])
    for p in range(d.shape[0]):
        w = 1.0 / sigma[p] ** 2
        M = np.einsum("gck,c,gcl->gkl", A, w, A)
        b = np.einsum("gck,c->gk", A, w * d[p])
        x = np.linalg.solve(M, b[..., None])[..., 0]
        _, logdet = np.linalg.slogdet(M)
        c2 = np.sum(w * d[p] ** 2) - np.einsum("gk,gk->g", b, x)
        ln_like += -0.5 * c2 - 0.5 * volume_power * logdet + 0.5 * (k - c) * np.log(2 * np.pi) + 0.5 * np.sum(np.log(w))
        chi2 += c2
        cmb_mean[:, p] = x[:, 0]
        cmb_var[:, p] = np.linalg.solve(M, np.broadcast_to(np.eye(k)[0], (th.shape[0], k))[..., None])[:, 0, 0]
    ln_prior = np.zeros(th.shape[0])
    for j, (mu, s, lo, hi) in enumerate(priors):
        norm = s * np.sqrt(2 * np.pi) * (ndtr((hi - mu) / s) - ndtr((lo - mu) / s))
        ln_prior += -0.5 * ((th[:, j] - mu) / s) ** 2 - np.log(norm)
    lnp = ln_like + ln_prior
    # trapezoid weights on the dense grid
    wq = np.ones(th.shape[0])
    for j, ax in enumerate(axes):
        w1 = np.full(n, ax[1] - ax[0])
        w1[[0, -1]] *= 0.5
        wq *= w1[np.unravel_index(np.arange(th.shape[0]), (n,) * len(axes))[j]]
    top = lnp.max()
    mass = np.exp(lnp - top) * wq
    z = mass.sum()
    pw = mass / z
    mean = pw @ cmb_mean
    var = pw @ cmb_var + pw @ (cmb_mean - mean) ** 2
    bmean = pw @ th
    bvar = pw @ (th - bmean) ** 2
    marg = [np.exp(lnp - top).reshape((n,) * len(axes)) for _ in axes]
    marginals = []
    for j in range(len(axes)):
        other = tuple(a for a in range(len(axes)) if a != j)
        m = marg[j]
        for a in sorted(other, reverse=True):
            m = np.trapezoid(m, axes[a], axis=a)
        m = m / np.trapezoid(m, axes[j])
        marginals.append((axes[j], m))
    return SimpleNamespace(cmb_mean=mean, cmb_var=var, beta_mean=bmean, beta_sd=np.sqrt(bvar),
                           log_evidence=np.log(z) + top, chi2_mean=pw @ chi2 + k * d.shape[0], marginals=marginals)


def observation_from(rj_maps: np.ndarray, sigma_rj: np.ndarray, channels) -> Observation:
    """An Observation from uK_RJ maps and sigma (C, 2, npix)."""
    f = cmb_to_rj(np.array([c.freq_ghz for c in channels]))[:, None, None]
    return Observation(channels=tuple(channels), maps=rj_maps / f, sigma=sigma_rj / f)


def patch_of(nside: int, nside_beta: int) -> np.ndarray:
    """Patch (RING pixel at nside_beta) of every map pixel, from the pixel centres (healpy)."""
    theta, phi = hp.pix2ang(nside, np.arange(12 * nside**2))
    return hp.ang2pix(nside_beta, theta, phi)


@pytest.fixture(scope="session")
def sep_ref() -> SimpleNamespace:
    return SimpleNamespace(brute=brute_force, mixing=mixing_default, observation_from=observation_from,
                           patch_of=patch_of, planck=load_instrument("planck").channels)
