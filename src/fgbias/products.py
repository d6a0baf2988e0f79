"""The data that flows from the separation to the likelihood: the CMB map and its covariance.

The CMB vector is ``x = [Q_0 .. Q_{Np-1}, U_0 .. U_{Np-1}]`` (RING order, uK_CMB). Its
posterior covariance has a structure fixed by the geometry of the spectral parameters, and
``cmb_cov.h5`` stores it with that structure explicit:

``diagonal``
    Q and U indices independent and one set per pixel (the paper's default): every element of
    x has its own independent posterior, so the covariance is diagonal.
``pixel2x2``
    Q and U share their indices in each pixel (tests F2, G2): a 2x2 block per pixel, coupling
    ``Q_p`` and ``U_p``; stored as ``variance`` and ``qu_covariance``.
``patch``
    Indices shared by the pixels of a patch (Nside_beta < Nside): a dense block per patch (and
    per Stokes parameter when Q and U are independent); stored as ``blocks/<k>/index`` (positions
    in x) and ``blocks/<k>/matrix``.

In every case the file has the dataset ``variance`` of shape (2, Np): the diagonal of the blocks,
for Q and U in map order.

Modes (any kind).  A spectral parameter shared by a region or the whole sky and fitted to it
(:mod:`fgbias.separation.global_fit`) moves every pixel of its region together: its uncertainty
is a correlated error the blocks cannot hold.  It is stored as ``modes`` of shape (k, 2, Np),
uK_CMB, one vector ``v_j`` per region, and the covariance is ``blocks + sum_j v_j v_j^T``.  A file
without ``modes`` has none (every file written before them).

File attributes state ``unit = 'uK_CMB^2'``, ``ordering = 'RING'``, ``vector_order = 'Q then U'``,
``polarization_convention = 'COSMO'``; the ``modes`` dataset states ``unit = 'uK_CMB'``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import h5py
import numpy as np

from fgbias.errors import MapError
from fgbias.io import nside_of_length, read_map, write_map
from fgbias.units import MAP_UNIT, ORDERING, POLARIZATION_CONVENTION

CovKind = Literal["diagonal", "pixel2x2", "patch"]


@dataclass(frozen=True)
class CMBCovariance:
    """Posterior covariance of the CMB Q/U map, with its block structure.

    Attributes
    ----------
    kind : {'diagonal', 'pixel2x2', 'patch'}
    variance : ndarray, shape (2, npix)
        Diagonal, uK_CMB^2.
    qu_covariance : ndarray, shape (npix,), optional
        ``Cov(Q_p, U_p)`` for kind 'pixel2x2'.
    blocks : list of (index, matrix), optional
        For kind 'patch': ``index`` (int array into the 2 Np vector) and the dense block.
    modes : ndarray, shape (k, 2, npix), optional
        Low-rank part in uK_CMB: the covariance is the blocks' plus ``sum_j v_j v_j^T`` (module
        docstring); ``None`` (default) or k = 0: none.
    """

    kind: CovKind
    variance: np.ndarray
    qu_covariance: np.ndarray | None = None
    blocks: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    modes: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.variance.ndim != 2 or self.variance.shape[0] != 2:
            raise MapError(f"covariance variance must have shape (2, npix), got {self.variance.shape}")
        nside_of_length(self.variance.shape[1], "covariance")
        if self.kind == "pixel2x2" and (self.qu_covariance is None or self.qu_covariance.shape != self.variance.shape[1:]):
            raise MapError("a pixel2x2 covariance needs qu_covariance of shape (npix,)")
        if self.kind == "patch" and not self.blocks:
            raise MapError("a patch covariance needs its blocks")
        if self.kind not in ("diagonal", "pixel2x2", "patch"):
            raise MapError(f"unknown covariance kind {self.kind!r}")
        if self.modes is not None:
            m = np.asarray(self.modes)
            if m.ndim != 3 or m.shape[1:] != self.variance.shape or not np.all(np.isfinite(m)):
                raise MapError(f"covariance modes must be finite with shape (k, 2, npix) = (k, {self.variance.shape[0]}, "
                               f"{self.variance.shape[1]}), got {m.shape}")

    @property
    def n_modes(self) -> int:
        """Number of low-rank modes (0 without)."""
        return 0 if self.modes is None else int(np.shape(self.modes)[0])

    def total_variance(self) -> np.ndarray:
        """The full diagonal (2, npix), uK_CMB^2: the blocks' variance plus the modes' ``sum_j v_j^2``."""
        if not self.n_modes:
            return self.variance
        return self.variance + np.sum(np.asarray(self.modes) ** 2, axis=0)

    def mode_matrix(self, pixels: np.ndarray | None = None) -> np.ndarray:
        """The modes as columns (n, k) of ``[Q(pixels), U(pixels)]`` (all pixels by default), uK_CMB."""
        pix = np.arange(self.npix) if pixels is None else np.asarray(pixels)
        if not self.n_modes:
            return np.zeros((2 * pix.size, 0))
        m = np.asarray(self.modes, dtype=np.float64)
        return np.concatenate([m[:, 0, pix], m[:, 1, pix]], axis=1).T

    @property
    def npix(self) -> int:
        return self.variance.shape[1]

    def dense(self, pixels: np.ndarray | None = None) -> np.ndarray:
        """The dense covariance of ``[Q(pixels), U(pixels)]`` (all pixels by default), uK_CMB^2."""
        npix = self.npix
        pix = np.arange(npix) if pixels is None else np.asarray(pixels)
        sel = np.concatenate([pix, pix + npix])  # positions in the full 2 Np vector
        n = sel.size
        if self.kind == "patch":
            pos = np.full(2 * npix, -1)
            pos[sel] = np.arange(n)
            out = np.zeros((n, n))
            for index, mat in self.blocks:
                p = pos[index]
                keep = p >= 0
                out[np.ix_(p[keep], p[keep])] = mat[np.ix_(keep, keep)]
        else:
            out = np.diag(self.variance[:, pix].reshape(-1))
            if self.kind == "pixel2x2":
                k = pix.size
                c = self.qu_covariance[pix]
                out[np.arange(k), np.arange(k) + k] = c
                out[np.arange(k) + k, np.arange(k)] = c
        if self.n_modes:
            v = self.mode_matrix(pix)
            out += v @ v.T
        return out


@dataclass(frozen=True)
class CMBProduct:
    """The separation's CMB: posterior mean map (2, npix) in uK_CMB and its covariance."""

    mean: np.ndarray
    covariance: CMBCovariance
    mask: np.ndarray | None = None

    @property
    def nside(self) -> int:
        return nside_of_length(self.mean.shape[-1])


def covariance_filename(handoff: str = "marginal") -> str:
    """File name of the CMB covariance of a hand-off (:mod:`fgbias.separation.handoff`) in a
    separation folder: ``cmb_cov.h5`` for the posterior covariance (``marginal``), else
    ``cmb_cov_<name>.h5``."""
    return "cmb_cov.h5" if handoff == "marginal" else f"cmb_cov_{handoff}.h5"


def write_covariance(path: str | Path, cov: CMBCovariance, attrs: dict | None = None) -> None:
    with h5py.File(path, "w") as h5:
        h5.attrs.update({
            "kind": cov.kind, "unit": "uK_CMB^2", "ordering": ORDERING, "nside": nside_of_length(cov.npix),
            "vector_order": "Q then U: index p is Q of pixel p, index Np + p is U of pixel p",
            "polarization_convention": POLARIZATION_CONVENTION,
        })
        h5.attrs.update(attrs or {})
        h5.create_dataset("variance", data=cov.variance)
        if cov.kind == "pixel2x2":
            h5.create_dataset("qu_covariance", data=cov.qu_covariance)
        if cov.kind == "patch":
            grp = h5.create_group("blocks")
            grp.attrs["count"] = len(cov.blocks)
            for k, (index, mat) in enumerate(cov.blocks):
                g = grp.create_group(f"{k:06d}")
                g.create_dataset("index", data=np.asarray(index, dtype=np.int64))
                g.create_dataset("matrix", data=mat)
        if cov.n_modes:
            d = h5.create_dataset("modes", data=np.asarray(cov.modes, dtype=np.float64))
            d.attrs["unit"] = "uK_CMB"
            d.attrs["meaning"] = "low-rank part: the covariance is the blocks' plus sum_j v_j v_j^T, v_j = modes[j] (Q, U)"


def read_covariance(path: str | Path) -> CMBCovariance:
    p = Path(path)
    if not p.is_file():
        raise MapError(f"covariance file not found: {p}")
    try:
        with h5py.File(p, "r") as h5:
            kind = str(h5.attrs.get("kind", "diagonal"))
            unit = str(h5.attrs.get("unit", "")).strip()
            # a covariance of unknown unit could be in K^2 or mK^2: a silent factor 1e12 in r
            if not unit:
                raise MapError(f"covariance {p} has no unit attribute; expected unit = 'uK_CMB^2'")
            if unit != "uK_CMB^2":
                raise MapError(f"covariance {p} has unit {unit!r}; expected uK_CMB^2")
            variance = np.asarray(h5["variance"])
            qu = np.asarray(h5["qu_covariance"]) if "qu_covariance" in h5 else None
            blocks = []
            if "blocks" in h5:
                for name in sorted(h5["blocks"]):
                    g = h5["blocks"][name]
                    blocks.append((np.asarray(g["index"]), np.asarray(g["matrix"])))
            modes = None
            if "modes" in h5:
                if str(h5["modes"].attrs.get("unit", "")).strip() != "uK_CMB":
                    raise MapError(f"covariance {p}: its modes have unit {h5['modes'].attrs.get('unit', '')!r}; expected uK_CMB")
                modes = np.asarray(h5["modes"])
    except (OSError, KeyError) as exc:
        raise MapError(f"cannot read covariance {p}: {exc}") from None
    return CMBCovariance(kind=kind, variance=variance, qu_covariance=qu, blocks=blocks, modes=modes)


def write_cmb_mean(path: str | Path, mean: np.ndarray) -> None:
    write_map(path, mean, unit=MAP_UNIT, extra={"CONTENT": "CMB posterior mean"})


def read_cmb_mean(path: str | Path) -> np.ndarray:
    return read_map(path, fields=(0, 1), to_unit=MAP_UNIT).maps
