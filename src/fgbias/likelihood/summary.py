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
likelihood).  Posterior integrals (trapezoid rule) run over the union of the grid and
:data:`FINE_POINTS` even points of the prior range, so a narrow posterior inside a wide grid is
integrated on the grid's own dense block.

Resolution (issue 21).  At LiteBIRD-class noise ``sigma(r) ~ 4e-4`` and ``sigma(tau) ~ 0.002``
fall below the spacing of the historical grids (5e-4 for r, the shipped step 0.005 for tau),
and the mean, sigma, intervals and detection significance were read off a handful of points.
Every summary therefore states ``grid.points_per_sigma``: the posterior sigma divided by the
largest grid spacing across ``peak +- RESOLUTION_SIGMAS sigma`` (the posterior's mode, on the
prior; for r at the edge ``r = 0`` the window is ``[0, 5 sigma]``, sigma being the width of
the one-sided posterior), and refuses (:class:`~fgbias.errors.FgbiasError`) a curve with fewer
than :data:`MIN_POINTS_PER_SIGMA` = 30.  The producers (:mod:`fgbias.likelihood.pixlike`) add a
dense block about the peak until the criterion holds (:meth:`LikelihoodCurve.refinement`:
spacing ``sigma / per_sigma`` across the peak, the maximum likelihood and the mean +- a few
sigma), in union with their coarse grid, which keeps the tails and the containment check.  The
marginals of a :class:`LikelihoodSurface` are exempt (``min_points_per_sigma=None``): its tau
axis is a cubic spline between one r factorization per tau, and it reports its resolution
without refusing.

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

__all__ = ["LikelihoodCurve", "LikelihoodSurface", "bias_sigma", "block_points", "CONTAINED_DLNL",
           "MIN_POINTS_PER_SIGMA"]

#: A posterior is "contained" in its grid when ln L at an open edge is this far below the
#: maximum (density ratio e^-10 = 4.5e-5: the truncated tail changes the mean by < 1e-4 sigma).
CONTAINED_DLNL = 10.0
#: Points of the fine grid on which posterior integrals are evaluated (with the grid's own).
FINE_POINTS = 4001
#: Fewest grid points per posterior sigma, across the peak +- RESOLUTION_SIGMAS sigma, that a
#: summary accepts (issue 21): the trapezoid moments and the interval ends are then accurate to
#: ~1e-3 sigma even where the interpolant is only the grid's own values.
MIN_POINTS_PER_SIGMA = 30.0
#: Half-width, in posterior sigma, of the window in which the resolution is measured.
RESOLUTION_SIGMAS = 5.0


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
    min_points_per_sigma : float or None
        :meth:`summary` refuses a grid with fewer points per posterior sigma about the peak
        (default :data:`MIN_POINTS_PER_SIGMA`); None reports the resolution without refusing.
    grid_info : dict
        How the grid was made (e.g. the refinement blocks); merged into the summary's ``grid``.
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
    min_points_per_sigma: float | None = MIN_POINTS_PER_SIGMA
    grid_info: dict = field(default_factory=dict)
    #: the interpolant on the fine grids and the maximum, computed once (summary, posterior and
    #: refinement all ask for them; the exact r function costs O(n) per point)
    _cache: dict = field(default_factory=dict, init=False, repr=False)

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
        if "ml" not in self._cache:
            self._cache["ml"] = self._max_likelihood()
        return self._cache["ml"]

    def _max_likelihood(self) -> tuple[float, float]:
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

    def _with_grid(self, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, ln L) on the union of FINE_POINTS even points of ``[lo, hi]`` and the grid's own
        finite points inside it: the interpolant only where the grid has no value, so a dense
        block of the grid is used as it is (and costs no interpolant evaluation)."""
        key = ("grid", float(lo), float(hi))
        if key in self._cache:
            return self._cache[key]
        even = np.linspace(lo, hi, FINE_POINTS)
        ok = self._finite()
        v, l = self.values[ok], self.lnl[ok]
        inside = (v > lo) & (v < hi)
        x = np.concatenate([v[inside], even])
        lx = np.concatenate([l[inside], self._interpolant()(even)])
        x, first = np.unique(x, return_index=True)  # sorted; a grid value wins over an equal even one
        self._cache[key] = (x, lx[first])
        return self._cache[key]

    def _fine_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._range()
        lo = max(lo, self.prior_min)
        if not hi > lo:
            raise FgbiasError(f"the {self.param} grid has no point inside the prior (>= {self.prior_min})")
        fine, lf = self._with_grid(lo, hi)
        _, lmax = self.max_likelihood()
        return fine, np.exp(lf - max(lmax, np.max(lf)))

    # --- summaries -----------------------------------------------------------------------
    def _bracket_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Points used to bracket interval ends: the grid itself when ln L is exact between
        points and the grid fine (the r likelihood), else the grid and a fine even grid of the
        interpolant."""
        ok = self._finite()
        if self.exact is not None and ok.sum() >= 200:
            return self.values[ok], self.lnl[ok]
        lo, hi = self._range()
        return self._with_grid(lo, hi)

    def _moments(self) -> dict:
        """Posterior mean, sigma, cdf and maximum likelihood (no resolution check)."""
        fine, dens = self._fine_posterior()
        z = trapezoid(dens, fine)
        if not (z > 0 and np.isfinite(z)):
            raise FgbiasError(f"the {self.param} posterior cannot be normalized on its grid")
        p = dens / z
        mean = float(trapezoid(fine * p, fine))
        var = float(trapezoid((fine - mean) ** 2 * p, fine))
        ml, lmax = self.max_likelihood()
        return {"fine": fine, "p": p, "mean": mean, "sigma": math.sqrt(max(var, 0.0)), "ml": ml, "lnl_max": lmax}

    def resolution(self, mom: dict | None = None) -> dict:
        """Grid points per posterior sigma across the peak +- RESOLUTION_SIGMAS sigma.

        Returns ``points_per_sigma`` (sigma over the largest spacing of the grid points that
        span the window; 0 for a vanishing sigma), ``window`` and ``peak`` (the posterior mode:
        the maximum likelihood, moved onto the prior and the grid range).
        """
        mom = self._moments() if mom is None else mom
        lo, hi = self._range()
        lo = max(lo, self.prior_min)
        sd = mom["sigma"]
        peak = min(max(mom["ml"], lo), hi)
        a, b = max(lo, peak - RESOLUTION_SIGMAS * sd), min(hi, peak + RESOLUTION_SIGMAS * sd)
        v = self.values[self._finite()]
        i0 = max(0, int(np.searchsorted(v, a, side="right")) - 1)
        i1 = min(v.size - 1, int(np.searchsorted(v, b, side="left")))
        spacing = float(np.max(np.diff(v[i0:i1 + 1]))) if i1 > i0 else math.inf
        pps = sd / spacing if sd > 0 and spacing > 0 else 0.0
        return {"points_per_sigma": float(pps), "window": [float(a), float(b)], "peak": float(peak)}

    def refinement_block(self, per_sigma: float, half_width: float,
                         domain: tuple[float, float] = (-math.inf, math.inf),
                         max_points: int = 20000, accept: float | None = None) -> tuple[float, float, float] | None:
        """``(start, stop, step)`` of the block that resolves the posterior, or None if the grid
        already has ``accept`` points per sigma (default :data:`MIN_POINTS_PER_SIGMA`, or the
        curve's own minimum if higher).  A caller whose points are cheap asks for a margin, so
        that a block placed with a width measured on a coarse grid is redone on its own; one
        that only scouts the posterior (``per_sigma`` of a few) asks for less.

        The block spans ``[min(peak, ml, mean) - w, max(peak, ml, mean) + w]`` with ``w =
        half_width * max(sigma, s_lr)`` (``s_lr``: half-width of the likelihood-ratio 68%
        interval, wider than the one-sided posterior of r near 0, and what the maximum
        likelihood and the likelihood-ratio intervals need), at spacing ``sigma / per_sigma``
        (coarser if that would take more than ``max_points``), clipped to the grid range and to
        ``domain``.
        """
        mom = self._moments()
        need = max(MIN_POINTS_PER_SIGMA, self.min_points_per_sigma or 0.0) if accept is None else accept
        res = self.resolution(mom)
        if res["points_per_sigma"] >= need:
            return None
        sd, ml, mean = mom["sigma"], mom["ml"], mom["mean"]
        lr, _ = self._lr_interval(0.5, ml, mom["lnl_max"])
        s_lr = 0.5 * (lr[1] - lr[0])
        ok = self._finite()
        v = self.values[ok]
        if not sd > 0:  # the posterior sits between two points: resolve the intervals about the peak
            i = int(np.argmax(self.lnl[ok]))
            sd = 0.5 * float(v[min(i + 1, v.size - 1)] - v[max(i - 1, 0)]) / RESOLUTION_SIGMAS
        w = half_width * max(sd, s_lr)
        a = max(min(res["peak"], ml, mean) - w, float(v[0]), domain[0])
        b = min(max(res["peak"], ml, mean) + w, float(v[-1]), domain[1])
        if not b > a:
            return None
        return float(a), float(b), float(max(sd / per_sigma, (b - a) / max_points))

    def refinement(self, per_sigma: float, half_width: float, domain: tuple[float, float] = (-math.inf, math.inf),
                   max_points: int = 20000, accept: float | None = None) -> np.ndarray:
        """Values to add to the grid so that it resolves the posterior (:meth:`refinement_block`,
        :func:`block_points`); empty if it already does."""
        blk = self.refinement_block(per_sigma, half_width, domain, max_points, accept)
        return np.empty(0) if blk is None else block_points(self.values, *blk)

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
        """Posterior and likelihood summaries (see the module docstring), plus grid and timing.

        Raises FgbiasError when the grid has fewer than ``min_points_per_sigma`` points per
        posterior sigma about the peak (module docstring, "Resolution").
        """
        mom = self._moments()
        fine, p, mean, ml, lmax = mom["fine"], mom["p"], mom["mean"], mom["ml"], mom["lnl_max"]
        sd = mom["sigma"]
        res = self.resolution(mom)
        need = self.min_points_per_sigma
        if need is not None and not res["points_per_sigma"] >= need:
            raise FgbiasError(
                f"the {self.param} grid has {res['points_per_sigma']:.3g} points per posterior sigma "
                f"(sigma = {sd:.3g}) across {self.param} = {res['window'][0]:.4g}..{res['window'][1]:.4g} "
                f"(the peak +- {RESOLUTION_SIGMAS:g} sigma), fewer than {need:g}: its mean, sigma and "
                f"intervals would be read off too few points; use the automatic grid or a finer one"
                + (" (--r-max with more --points)" if self.param == "r" else ""))
        cdf = cumulative_trapezoid(p, fine, initial=0.0)
        cdf /= cdf[-1]
        # cdf is non-decreasing; np.interp needs strictly increasing xp where it matters
        quant = lambda q: float(np.interp(q, cdf, fine))  # noqa: E731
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
            "sigma": float(sd),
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
                     "prior_min": None if not math.isfinite(self.prior_min) else float(self.prior_min),
                     "points_per_sigma": res["points_per_sigma"], "resolution_window": res["window"],
                     "min_points_per_sigma": None if need is None else float(need), **self.grid_info},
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
        # the marginals report their resolution but do not refuse it (module docstring)
        if param == "r":
            lm = np.log(trapezoid(np.exp(lf - ref), fine, axis=0)) + ref
            return LikelihoodCurve("r", self.r, lm, np.full(self.r.size, np.nan), self.n,
                                   {"tau": "marginalized"}, prior_min=0.0, timing=dict(self.timing),
                                   min_points_per_sigma=None)
        if param == "tau":
            lm = np.log(trapezoid(np.exp(self.lnl - ref), self.r, axis=1)) + ref
            return LikelihoodCurve("tau", self.tau, lm, np.full(self.tau.size, np.nan), self.n,
                                   {"r": "marginalized"}, timing=dict(self.timing), min_points_per_sigma=None)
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


def block_points(values: np.ndarray, start: float, stop: float, step: float) -> np.ndarray:
    """The points to add to the grid ``values`` so that no spacing on ``[start, stop]`` exceeds
    ``step``: ``start``, ``stop`` (unless already grid points) and, in every interval wider
    than ``step``, the fewest evenly spaced points that split it.

    Intervals already fine enough get nothing, so a second block with a slightly smaller step
    (a width measured more accurately) adds points only where they are missing, and no point
    lands next to an existing one (the grid's own points, e.g. exact nodes, are kept).
    """
    values = np.asarray(values, dtype=float)
    inside = values[(values > start) & (values < stop)]
    ends = [x for x in (start, stop) if not np.any(values == x)]
    knots = np.unique(np.concatenate([inside, [start, stop]]))
    width = np.diff(knots)
    parts = np.maximum(1, np.ceil(width / step * (1.0 - 1e-12)).astype(int))
    fill = [knots[i] + width[i] * np.arange(1, parts[i]) / parts[i] for i in np.flatnonzero(parts > 1)]
    return np.unique(np.concatenate([np.asarray(ends, dtype=float), *fill])) if (ends or fill) else np.empty(0)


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
