"""One realization's separated map, its input CMB and covariance, read back from the study's folders.

The study's residual stage (:func:`fgbias.study.stages.residual_task`) and the research scripts
that reread a finished study (``scripts/harmonic_isolation.py``, ``scripts/mode_isolation.py``,
through :func:`fgbias.study.studyfile.cell_folders`) read the same files: the simulation's
``sim/truth/cmb.fits`` and the separation's ``cmb_mean.fits``, hand-off covariance and
``mask.fits``.  Maps are Q, U in uK_CMB (RING); the
covariance in uK_CMB^2 (:mod:`fgbias.products`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgbias.products import CMBCovariance

__all__ = ["Realization", "read_realization"]


@dataclass(frozen=True)
class Realization:
    """One (case, input r, realization) of a study: its separated CMB and what it is compared with.

    Attributes
    ----------
    cmb : ndarray (2, npix)
        The separation's posterior-mean CMB map, uK_CMB.
    truth : ndarray (2, npix)
        The simulation's input CMB, uK_CMB.
    covariance : CMBCovariance
        The hand-off's covariance of ``cmb`` (uK_CMB^2).
    mask : ndarray (npix,)
        The separation's analysis mask (1 = used).
    a_lens : float
        The simulated lensing amplitude (:func:`fgbias.likelihood.cli.simulation_a_lens`).
    """

    cmb: np.ndarray
    truth: np.ndarray
    covariance: CMBCovariance
    mask: np.ndarray
    a_lens: float

    @property
    def residual(self) -> np.ndarray:
        """``cmb - truth`` (2, npix), uK_CMB."""
        return self.cmb - self.truth


def read_realization(simdir: Path, sepdir: Path, handoff: str) -> Realization:
    """Read one realization: ``simdir`` a simulation task's folder (holding ``sim/``), ``sepdir`` a
    separation folder (``cmb_mean.fits``, ...), ``handoff`` the covariance's name."""
    from fgbias.io import read_map
    from fgbias.likelihood.cli import simulation_a_lens
    from fgbias.products import covariance_filename, read_cmb_mean, read_covariance
    from fgbias.units import MAP_UNIT

    sepdir = Path(sepdir)
    return Realization(
        cmb=read_cmb_mean(sepdir / "cmb_mean.fits"),
        truth=read_map(Path(simdir) / "sim" / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps,
        covariance=read_covariance(sepdir / covariance_filename(handoff)),
        mask=read_map(sepdir / "mask.fits", fields=(0,), unit="dimensionless").maps[0],
        a_lens=simulation_a_lens(sepdir)[0])
