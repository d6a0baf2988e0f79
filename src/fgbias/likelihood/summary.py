"""Likelihood curves and their summaries, as the paper reports them.

A :class:`LikelihoodCurve` holds the exact ``ln L`` of one parameter (``r`` or ``tau``) on a
grid, the other held fixed.  Its :meth:`~LikelihoodCurve.summary` gives, with a flat prior on
the physical range (``r >= 0``; for ``tau`` the grid's range):

``mean``, ``sigma``
    posterior mean and standard deviation;
``upper95``
    the 95% posterior quantile (the paper's limit for ``r = 0`` skies);
``interval68``, ``interval95``
    central 68% and 95% posterior intervals (16-84% and 2.5-97.5% quantiles);
``ml``
    the maximum-likelihood value, *not* restricted by the prior (for ``r`` it may be slightly
    negative, which keeps the ML estimator unbiased at ``r = 0``);
``lr_interval68``, ``lr_interval95``
    likelihood-ratio intervals ``{x : 2 (ln L_max - ln L(x)) <= 1, 4}``;
``detection_sigma`` (``r`` only)
    ``sqrt(2 (ln L_max - ln L(0)))`` when ``ml > 0``, else 0: a value above 2 means the lower end
    of ``lr_interval95`` is above 0 (a "2-sigma detection").

Between grid points the curve is interpolated by the exact ``ln L`` when the curve carries it
(the ``r`` likelihood, O(n) per point) and otherwise by a cubic spline of ``ln L`` (the ``tau``
likelihood, exact on the shipped grid of step 0.005, much finer than its width).

:func:`bias_sigma` is the paper's bias: ``(mean_test - mean_baseline) / sigma_test``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import cumulative_trapezoid, trapezoid
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq, minimize_scalar

from fgbias.errors import FgbiasError

__all__ = ["LikelihoodCurve", "LikelihoodSurface", "bias_sigma", "CONTAINED_DLNL"]

#: A posterior is "contained" in its grid when ln L at an open edge is this far below the
#: maximum (density ratio e^-10 = 4.5e-5: the truncated tail changes the mean by < 1e-4 sigma).
CONTAINED_DLNL = 10.0
#: Points of the fine grid on which posterior integrals are evaluated.
FINE_POINTS = 4001


@dataclass(frozen=True, eq=False)
class LikelihoodCurve:
    """Exact ln L of one parameter on a grid.

    Attributes
    ----------
    param : {'r', 'tau'}
    values : ndarray
        Grid of the parameter (dimensionless), increasing.  For ``r`` it may start slightly
        below 0 (where ``S + N`` is still positive definite).
    lnl : ndarray
        Natural log of the Gaussian likelihood, constant ``-n/2 ln 2 pi`` included
        (``-inf`` where ``S + N`` is not positive definite).
    quad : ndarray
        ``m^T (S + N)^-1 m`` at each grid point (chi^2, not divided by ``n``).
    n : int
        Length of the data vector (2 x unmasked pixels).
    fixed : dict
        The parameter held fixed, e.g. ``{'tau': 0.1}``.
    prior_min : float
        Lower edge of the flat prior (0 for ``r``, ``-inf`` for ``tau``).
    timing : dict
        Seconds: ``setup_s`` (factorizations), ``per_point_s``, ``total_s``.
    exact : callable, optional
        ``ln L`` at any values (vectorized), when cheap (the ``r`` likelihood).
    """

    param: str
    values: np.ndarray
    lnl: np.ndarray
    quad: np.ndarray
    n: int
    fixed: dict
    prior_min: float = -math.inf
    timing: dict = field(default_factory=dict)
    exact: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float)
        if v.ndim != 1 or v.size < 3 or np.any(np.diff(v) <= 0):
            raise FgbiasError(f"a {self.param} grid needs >= 3 increasing values, got {v.size}")
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "lnl", np.asarray(self.lnl, dtype=float))
        object.__setattr__(self, "quad", np.asarray(self.quad, dtype=float))

    # --- interpolation -------------------------------------------------------------------
    def _finite(self) -> np.ndarray:
        return np.isfinite(self.lnl)

    def _interpolant(self) -> Callable[[np.ndarray], np.ndarray]:
        if self.exact is not None:
            return lambda x: np.asarray(self.exact(np.atleast_1d(np.asarray(x, dtype=float))))
        ok = self._finite()
        spline = CubicSpline(self.values[ok], self.lnl[ok])
        lo, hi = self.values[ok][0], self.values[ok][-1]

        def f(x):
            x = np.atleast_1d(np.asarray(x, dtype=float))
            out = spline(np.clip(x, lo, hi))
            return np.where((x < lo) | (x > hi), -np.inf, out)

        return f

    def _range(self) -> tuple[float, float]:
        ok = self._finite()
        if ok.sum() < 3:
            raise FgbiasError(f"the {self.param} likelihood is finite at fewer than 3 grid points")
        v = self.values[ok]
        return float(v[0]), float(v[-1])

    def max_likelihood(self) -> tuple[float, float]:
        """(value, ln L) at the maximum of the likelihood over the whole grid range."""
        f = self._interpolant()
        ok = self._finite()
        v, l = self.values[ok], self.lnl[ok]
        i = int(np.argmax(l))
        if 0 < i < v.size - 1:
            res = minimize_scalar(lambda x: -float(f(x)[0]), bounds=(v[i - 1], v[i + 1]), method="bounded",
                                  options={"xatol": 1e-10 * max(1.0, abs(v[i]))})
            if -res.fun >= l[i]:
                return float(res.x), float(-res.fun)
        return float(v[i]), float(l[i])

    def posterior(self) -> np.ndarray:
        """Normalized posterior density (1/unit of the parameter) at the grid values.

        Flat prior on ``[max(prior_min, grid start), grid end]``; zero outside.  Normalized with
        the same interpolant as :meth:`summary`, so it integrates to 1 over the grid.
        """
        fine, dens = self._fine_posterior()
        _, lmax = self.max_likelihood()
        z = trapezoid(dens, fine)
        p = np.exp(np.where(self._finite(), self.lnl - lmax, -np.inf)) / z
        return np.where(self.values >= fine[0], p, 0.0)

    def fine_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """(values, density) of the normalized posterior on a fine grid over the prior range,
        interpolated as in :meth:`summary` (for plots)."""
        fine, dens = self._fine_posterior()
        return fine, dens / trapezoid(dens, fine)

    def _fine_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._range()
        lo = max(lo, self.prior_min)
        if not hi > lo:
            raise FgbiasError(f"the {self.param} grid has no point inside the prior (>= {self.prior_min})")
        fine = np.linspace(lo, hi, FINE_POINTS)
        f = self._interpolant()
        lf = f(fine)
        _, lmax = self.max_likelihood()
        return fine, np.exp(lf - max(lmax, np.max(lf)))

    # --- summaries -----------------------------------------------------------------------
    def _bracket_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Points used to bracket interval ends: the grid itself when ln L is exact between
        points and the grid fine (the r likelihood), else a fine grid of the interpolant."""
        ok = self._finite()
        if self.exact is not None and ok.sum() >= 200:
            return self.values[ok], self.lnl[ok]
        lo, hi = self._range()
        grid = np.linspace(lo, hi, FINE_POINTS)
        return grid, self._interpolant()(grid)

    def _lr_interval(self, dlnl: float, ml: float, lmax: float) -> tuple[list[float], bool]:
        f = self._interpolant()
        grid, lg = self._bracket_grid()
        target = lmax - dlnl
        inside = lg >= target
        g = lambda x: float(f(x)[0]) - target  # noqa: E731
        ends: list[float] = []
        closed = True
        left = np.flatnonzero(~inside & (grid < ml))
        if left.size:
            a, b = grid[left[-1]], min(grid[left[-1] + 1], ml)
            ends.append(float(brentq(g, a, b)) if g(a) < 0 < g(b) else float(b))
        else:
            ends.append(float(grid[0]))
            closed = False
        right = np.flatnonzero(~inside & (grid > ml))
        if right.size:
            a, b = max(grid[right[0] - 1], ml), grid[right[0]]
            ends.append(float(brentq(g, a, b)) if g(a) > 0 > g(b) else float(a))
        else:
            ends.append(float(grid[-1]))
            closed = False
        return ends, closed

    def summary(self) -> dict:
        """Posterior and likelihood summaries (see the module docstring), plus grid and timing."""
        fine, dens = self._fine_posterior()
        z = trapezoid(dens, fine)
        if not (z > 0 and np.isfinite(z)):
            raise FgbiasError(f"the {self.param} posterior cannot be normalized on its grid")
        p = dens / z
        mean = trapezoid(fine * p, fine)
        var = trapezoid((fine - mean) ** 2 * p, fine)
        cdf = cumulative_trapezoid(p, fine, initial=0.0)
        cdf /= cdf[-1]
        # cdf is non-decreasing; np.interp needs strictly increasing xp where it matters
        quant = lambda q: float(np.interp(q, cdf, fine))  # noqa: E731
        ml, lmax = self.max_likelihood()
        lo, hi = self._range()
        f = self._interpolant()
        edge_hi = float(f(hi)[0])
        edge_lo = float(f(max(lo, self.prior_min))[0])
        contained = bool(edge_hi < lmax - CONTAINED_DLNL and
                         (max(lo, self.prior_min) == self.prior_min or edge_lo < lmax - CONTAINED_DLNL))
        lr68, c68 = self._lr_interval(0.5, ml, lmax)
        lr95, c95 = self._lr_interval(2.0, ml, lmax)
        k = int(np.argmin(np.abs(self.values - ml)))
        out = {
            "param": self.param,
            "fixed": dict(self.fixed),
            "mean": float(mean),
            "sigma": float(math.sqrt(max(var, 0.0))),
            "ml": ml,
            "lnl_max": lmax,
            "interval68": [quant(0.16), quant(0.84)],
            "interval95": [quant(0.025), quant(0.975)],
            "lr_interval68": lr68,
            "lr_interval95": lr95,
            "lr_intervals_closed": bool(c68 and c95),
            "contained": contained,
            "n": int(self.n),
            "chi2_per_n_at_ml": float(self.quad[k] / self.n),
            "grid": {"min": float(self.values[0]), "max": float(self.values[-1]), "points": int(self.values.size),
                     "prior_min": None if not math.isfinite(self.prior_min) else float(self.prior_min)},
            "timing": dict(self.timing),
        }
        if self.param == "r":
            out["upper95"] = quant(0.95)
            lnl0 = float(f(0.0)[0]) if lo <= 0.0 <= hi else -math.inf
            out["detection_sigma"] = float(math.sqrt(max(0.0, 2.0 * (lmax - lnl0)))) if ml > 0 and math.isfinite(lnl0) else 0.0
        return out


@dataclass(frozen=True, eq=False)
class LikelihoodSurface:
    """Exact ln L on an (r, tau) grid, with its marginals.

    Attributes
    ----------
    r, tau : ndarray
        Grids (r >= 0; tau on the shipped spectra grid).
    lnl : ndarray, shape (tau.size, r.size)
    n : int
    timing : dict
    """

    r: np.ndarray
    tau: np.ndarray
    lnl: np.ndarray
    n: int
    timing: dict = field(default_factory=dict)

    def _fine_tau(self) -> tuple[np.ndarray, np.ndarray]:
        # cubic spline along tau (the shipped grid is coarse), on a fine tau grid
        fine = np.linspace(self.tau[0], self.tau[-1], max(201, 4 * self.tau.size))
        if self.tau.size >= 4:
            lf = CubicSpline(self.tau, self.lnl, axis=0)(fine)
        else:
            lf = np.stack([np.interp(fine, self.tau, col) for col in self.lnl.T], axis=1)
        return fine, lf

    def marginal(self, param: str) -> LikelihoodCurve:
        """Marginal likelihood of ``param`` (the other integrated with a flat prior)."""
        ref = float(np.max(self.lnl))
        fine, lf = self._fine_tau()
        if param == "r":
            lm = np.log(trapezoid(np.exp(lf - ref), fine, axis=0)) + ref
            return LikelihoodCurve("r", self.r, lm, np.full(self.r.size, np.nan), self.n,
                                   {"tau": "marginalized"}, prior_min=0.0, timing=dict(self.timing))
        if param == "tau":
            lm = np.log(trapezoid(np.exp(self.lnl - ref), self.r, axis=1)) + ref
            return LikelihoodCurve("tau", self.tau, lm, np.full(self.tau.size, np.nan), self.n,
                                   {"r": "marginalized"}, timing=dict(self.timing))
        raise FgbiasError(f"unknown parameter {param!r}: expected 'r' or 'tau'")

    def fine_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """(tau_fine, density (tau_fine.size, r.size)): the posterior spline-interpolated in tau."""
        fine, lf = self._fine_tau()
        p = np.exp(lf - np.max(lf))
        return fine, p / trapezoid(trapezoid(p, self.r, axis=1), fine)

    def posterior(self) -> np.ndarray:
        """Normalized 2-D posterior density on the grid (flat prior, r >= 0)."""
        ref = float(np.max(self.lnl))
        fine, lf = self._fine_tau()
        z = trapezoid(trapezoid(np.exp(lf - ref), self.r, axis=1), fine)
        return np.exp(self.lnl - ref) / z

    def summary(self) -> dict:
        sr = self.marginal("r").summary()
        st = self.marginal("tau").summary()
        fine, lf = self._fine_tau()
        p = np.exp(lf - np.max(lf))
        p /= trapezoid(trapezoid(p, self.r, axis=1), fine)
        cov = trapezoid(trapezoid(p * (self.r[None, :] - sr["mean"]), self.r, axis=1) * (fine - st["mean"]), fine)
        i, j = np.unravel_index(int(np.argmax(self.lnl)), self.lnl.shape)
        for s in (sr, st):
            s.pop("chi2_per_n_at_ml", None)
            s.pop("timing", None)
        return {
            "param": "r,tau",
            "r": sr,
            "tau": st,
            "correlation": float(cov / (sr["sigma"] * st["sigma"])),
            "ml_grid": {"r": float(self.r[j]), "tau": float(self.tau[i]), "lnl": float(self.lnl[i, j])},
            "n": int(self.n),
            "grid": {"r": {"min": float(self.r[0]), "max": float(self.r[-1]), "points": int(self.r.size)},
                     "tau": {"min": float(self.tau[0]), "max": float(self.tau[-1]), "points": int(self.tau.size)}},
            "timing": dict(self.timing),
        }


def _get(summary, key: str) -> float:
    if isinstance(summary, LikelihoodCurve):
        summary = summary.summary()
    try:
        return float(summary[key])
    except (KeyError, TypeError) as exc:
        raise FgbiasError(f"summary has no {key!r}: {exc}") from None


def bias_sigma(test_summary, baseline_summary) -> float:
    """The paper's bias: ``(mean_test - mean_baseline) / sigma_test``.

    Parameters
    ----------
    test_summary, baseline_summary : dict or LikelihoodCurve
        Summaries (:meth:`LikelihoodCurve.summary`) of the mismatched test and its baseline.
    """
    sigma = _get(test_summary, "sigma")
    if not sigma > 0:
        raise FgbiasError(f"test sigma must be positive to express a bias in sigma, got {sigma}")
    return (_get(test_summary, "mean") - _get(baseline_summary, "mean")) / sigma
