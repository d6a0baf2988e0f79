"""Batched small linear algebra: the amplitude posterior given the spectral parameters.

For one element (pixel and Stokes parameter) with data ``d`` (C channels, uK_RJ), inverse noise
variances ``w`` and mixing matrix ``A(beta)`` (C x K), a flat prior on the amplitudes ``a``
gives the Gaussian conditional posterior ``a | beta, d ~ N(M^-1 b, M^-1)`` with::

    M = A^T W A,   b = A^T W d,   chi2_min = d^T W d - b^T M^-1 b

and the marginal likelihood (the amplitudes integrated out under a prior of unit density, the
convention of :mod:`fgbias.separation.exact`)::

    ln L(beta) = -chi2_min / 2 - ln|M| / 2 + (K - C) ln(2 pi) / 2 + sum_c ln w_c / 2

Everything here works on millions of (element, grid point) pairs at once.  ``K`` is at most 5
and the matrices are stored "struct of arrays": one contiguous array per matrix entry, so every
step of the closed-form Cholesky factorization and triangular solves is an elementwise numpy
operation over the whole batch (no Python loop over pixels, no explicit inverse).  The CMB is
the *last* amplitude (see :meth:`SeparationModel.columns`), so from ``L`` (``M = L L^T``) and
``y = L^-1 b`` its conditional mean is ``y_K / L_KK`` and its conditional variance
``1 / L_KK^2``.
"""

from __future__ import annotations

import numpy as np

LN2PI = float(np.log(2.0 * np.pi))


def _full(col: np.ndarray, rank: int) -> np.ndarray:
    """A column as (U or 1, n_1 or 1, ..., n_R or 1, C)."""
    col = np.asarray(col, dtype=float)
    if col.ndim == 1:
        return col.reshape((1,) * (rank + 1) + col.shape)
    if col.ndim != rank + 2:
        raise ValueError(f"column of shape {col.shape} does not have {rank} grid axes")
    return col


def _pair(ck: np.ndarray, cl: np.ndarray, wT: np.ndarray) -> np.ndarray:
    """``sum_c ck[..., c] w[c, p] cl[..., c]`` on the union of the grid axes of ck and cl.

    Columns that depend on disjoint grid axes (synchrotron on beta_s, dust on beta_d) give an
    outer product, done as one batched matrix product (BLAS) instead of an elementwise sum
    over every grid point: this is what makes the tensor grids cheap.
    """
    u, c, pw = wT.shape
    rank = ck.ndim - 2
    sk, sl = ck.shape[1:-1], cl.shape[1:-1]
    out_shape = tuple(max(x, y) for x, y in zip(sk, sl))
    if any(x > 1 and y > 1 for x, y in zip(sk, sl)):
        prod = ck * cl
        s = prod.shape[1:-1]
        prod = np.broadcast_to(prod, (u,) + s + (c,)).reshape(u, -1, c)
        if pw == 1:
            r = np.einsum("ugc,uc->ug", prod, wT[:, :, 0])[..., None]
        else:
            r = np.matmul(prod, wT)
        return r.reshape((u,) + s + (pw,))
    gk, gl = int(np.prod(sk, dtype=int)), int(np.prod(sl, dtype=int))
    a = ck.reshape(ck.shape[0], gk, 1, c) * np.swapaxes(wT, 1, 2)[:, None, :, :]
    a = a.reshape(u, gk * pw, c)
    bl = np.broadcast_to(cl.reshape(cl.shape[0], gl, c), (u, gl, c))
    r = np.matmul(a, np.swapaxes(bl, 1, 2)).reshape((u,) + sk + (pw,) + sl)
    perm = [0] + [x for d in range(rank) for x in (1 + d, rank + 2 + d)] + [rank + 1]
    return r.transpose(perm).reshape((u,) + out_shape + (pw,))


def normal_equations(cols: list[np.ndarray], wT: np.ndarray, wdT: np.ndarray, rank: int):
    """``M`` (lower triangle) and ``b`` for every unit, grid point and element.

    Parameters
    ----------
    cols : list of K arrays, each (C,) or (U or 1, n_1 or 1, ..., n_R or 1, C)
        Mixing-matrix columns (solver order); a column spans only the grid axes it depends on.
    wT : ndarray (U, C, Pw)
        Inverse noise variances, channels before elements.
    wdT : ndarray (U, C, P)
        ``w * d``, channels before elements.
    rank : int
        Number of grid axes R.

    Returns
    -------
    M : dict (k, l) -> ndarray (U, *grid_kl, Pw) for k >= l (broadcastable to the full grid)
    b : list of ndarray (U, *grid_k, P)
    """
    cols = [_full(c, rank) for c in cols]
    u, c, p = wdT.shape
    M = _normal_matrix(cols, wT)
    b = []
    for col in cols:
        s = col.shape[1:-1]
        flat = np.broadcast_to(col.reshape(col.shape[0], -1, c), (u, int(np.prod(s, dtype=int)), c))
        b.append(np.matmul(flat, wdT).reshape((u,) + s + (p,)))
    return M, b


def _normal_matrix(cols: list[np.ndarray], wT: np.ndarray) -> dict:
    """The lower triangle ``(k, l) -> A_k^T W A_l`` (k >= l) of full-rank columns."""
    return {(i, j): _pair(cols[i], cols[j], wT) for i in range(len(cols)) for j in range(i + 1)}


def log_det_normal(cols: list[np.ndarray], wT: np.ndarray, rank: int) -> np.ndarray:
    """``ln|A^T W A|`` alone (U, *grid, Pw), NaN or -inf where it is singular (see :func:`normal_equations`)."""
    cols = [_full(c, rank) for c in cols]
    M = _normal_matrix(cols, wT)
    with np.errstate(invalid="ignore", divide="ignore"):
        L, _ = cholesky(M, len(cols))
        return log_det(L, len(cols))


def cholesky(M: dict, k: int):
    """Closed-form Cholesky ``M = L L^T`` of a batch of K x K matrices (struct of arrays).

    Returns ``L`` as a dict (i, j) -> array for i >= j, and ``inv_diag[i] = 1 / L_ii``.
    A matrix that is not positive definite gives NaN (its grid point is then discarded).
    """
    L: dict = {}
    inv_diag = []
    for j in range(k):
        s = M[j, j]
        for m in range(j):
            s = s - L[j, m] * L[j, m]
        with np.errstate(invalid="ignore"):
            ljj = np.sqrt(s)
        L[j, j] = ljj
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / ljj
        inv_diag.append(inv)
        for i in range(j + 1, k):
            s = M[i, j]
            for m in range(j):
                s = s - L[i, m] * L[j, m]
            L[i, j] = s * inv
    return L, inv_diag


def forward(L: dict, inv_diag: list, b: list) -> list:
    """Solve ``L y = b`` (b: list of K arrays)."""
    y = []
    for i in range(len(b)):
        s = b[i]
        for m in range(i):
            s = s - L[i, m] * y[m]
        y.append(s * inv_diag[i])
    return y


def backward(L: dict, inv_diag: list, y: list) -> list:
    """Solve ``L^T x = y``."""
    k = len(y)
    x = [None] * k
    for i in range(k - 1, -1, -1):
        s = y[i]
        for m in range(i + 1, k):
            s = s - L[m, i] * x[m]
        x[i] = s * inv_diag[i]
    return x


def log_det(L: dict, k: int) -> np.ndarray:
    out = 0.0
    for i in range(k):
        out = out + np.log(L[i, i])
    return 2.0 * out


class Conditional:
    """The amplitude posterior ``a | beta, d`` for a batch of units x grid points x elements.

    Arrays it returns have shape (U, *grid, P) (or Pw for quantities that depend on the noise
    only), with ``rank`` grid axes.

    Parameters
    ----------
    cols : list of K arrays (C,) or (U or 1, *grid, C)
        Mixing-matrix columns in solver order (CMB last), see :func:`normal_equations`.
    wT, wdT : ndarray (U, C, Pw), (U, C, P)
    dwd : ndarray (U, P)
        ``d^T W d`` per element.
    sum_ln_w : ndarray (U, Pw)
        ``sum_c ln w_c`` per element.
    """

    def __init__(self, cols, wT, wdT, dwd, sum_ln_w, rank: int = 1):
        self.k = len(cols)
        self.c = wT.shape[1]
        self.rank = rank
        M, b = normal_equations(cols, wT, wdT, rank)
        # a singular M (degenerate SEDs) gives NaN/inf, which the callers turn into zero density
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            self.L, self.inv_diag = cholesky(M, self.k)
            self.y = forward(self.L, self.inv_diag, b)
        self.dwd = dwd
        self.sum_ln_w = sum_ln_w
        self.pw = wT.shape[2]

    def chi2_min(self) -> np.ndarray:
        """(U, *grid, P) ``d^T W d - b^T M^-1 b``: chi2 at the conditional best-fit amplitudes."""
        q = self.y[0] * self.y[0]
        for i in range(1, self.k):
            q = q + self.y[i] * self.y[i]
        return self._grid(self.dwd) - q

    def _grid(self, a: np.ndarray) -> np.ndarray:
        """A per-unit (U, P) array with singleton grid axes inserted."""
        return a.reshape((a.shape[0],) + (1,) * self.rank + a.shape[1:])

    def log_det(self) -> np.ndarray:
        """(U, *grid, Pw) ``ln|M|`` (NaN or -inf where M is singular)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return log_det(self.L, self.k)

    def log_like_elements(self, chi2: np.ndarray | None = None, volume_power: float = 1.0) -> np.ndarray:
        """(U, *grid, P) marginal log-likelihood of each element (amplitudes integrated out).

        ``volume_power`` is the ``c`` of :mod:`fgbias.separation.amplitude_prior`: the amplitude
        prior ``|M|^((1 - c)/2)``, 1 for the flat prior of unit density (the default).
        """
        chi2 = self.chi2_min() if chi2 is None else chi2
        ld = self.log_det()  # (U, *grid, Pw)
        const = 0.5 * ((self.k - self.c) * LN2PI + self._grid(self.sum_ln_w))
        # (0.5 * 1.0) is exactly 0.5: the flat prior's value is unchanged; and with c = 0 the
        # product 0 * ln|M| stays NaN where M is singular (no density there either way)
        return -0.5 * chi2 - (0.5 * volume_power) * ld + const

    def cmb_mean(self) -> np.ndarray:
        """(U, *grid, P) conditional posterior mean of the CMB amplitude (uK_CMB)."""
        return self.y[-1] * self.inv_diag[-1]

    def cmb_var(self) -> np.ndarray:
        """(U, *grid, Pw) conditional posterior variance of the CMB amplitude (uK_CMB^2)."""
        return self.inv_diag[-1] * self.inv_diag[-1]

    def draw(self, z: list) -> list:
        """Amplitudes ``M^-1 b + L^-T z`` for standard normal ``z`` (list of K arrays (U, *grid, P))."""
        return backward(self.L, self.inv_diag, [yi + zi for yi, zi in zip(self.y, z)])

    def mean(self) -> list:
        """Conditional mean of every amplitude (solver order)."""
        return backward(self.L, self.inv_diag, self.y)


def prepare_data(d: np.ndarray, w: np.ndarray):
    """Per-unit arrays the kernel needs, from d (U, P, C) and w (U, Pw, C)."""
    wT = np.ascontiguousarray(np.swapaxes(w, 1, 2))
    wdT = np.ascontiguousarray(np.swapaxes(w * d, 1, 2))
    dwd = np.einsum("upc,upc->up", w * d, d) if w.shape[1] == d.shape[1] else np.einsum("upc,uc,upc->up", d, w[:, 0], d)
    sum_ln_w = np.log(w).sum(axis=-1)
    return wT, wdT, dwd, sum_ln_w
