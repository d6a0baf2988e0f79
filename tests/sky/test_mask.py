"""The P06-like Galactic mask and user masks (fgbias.sky.mask)."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest

from fgbias.config import MaskSim, case_ids, get_case
from fgbias.errors import MapError
from fgbias.io import write_map
from fgbias.sky.mask import make_mask, p06like_mask, user_mask
from fgbias.sky.simulate import simulate
from fgbias.sky.templates import shipped

NSIDES = [4, 8, 16, 32, 64]


def _abs_lat(nside: int) -> np.ndarray:
    _, lat = hp.pix2ang(nside, np.arange(12 * nside**2), lonlat=True)
    return np.abs(lat)


@pytest.mark.parametrize("nside", NSIDES)
def test_p06like_sky_fraction(nside: int) -> None:
    # P06 removes 26% of the sky. Measured fsky: 0.7396 (Nside 4, 8), 0.7399 (16), 0.7400 (32, 64):
    # the quantization is 1 / N_pix, largest (0.5%) at Nside 4, inside the +-0.01 of the issue
    keep = p06like_mask(nside)
    assert keep.dtype == bool and keep.size == 12 * nside**2
    assert keep.mean() == pytest.approx(0.74, abs=0.01)


@pytest.mark.parametrize("nside", NSIDES)
def test_p06like_removes_the_galactic_plane(nside: int) -> None:
    keep = p06like_mask(nside)
    b = _abs_lat(nside)
    # masked pixels hug the plane; kept pixels are spread over the rest of the sphere
    # (measured mean |b| ~ 11-13 deg masked vs ~ 38 deg kept at every Nside)
    assert b[~keep].mean() < 0.5 * b[keep].mean()
    # most of the |b| < 5 deg strip is removed (measured 95-100%), no pixel above |b| = 70 deg is
    assert (~keep[b < 5]).mean() > 0.9
    assert keep[b > 70].all()
    # the North Polar Spur (l ~ 10-35 deg, b ~ +35..+55 deg), the brightest high-latitude
    # synchrotron feature, is masked as in WMAP's P06 (measured 96-100%), its mirror region in
    # the south is not
    lon, lat = hp.pix2ang(nside, np.arange(keep.size), lonlat=True)
    box = (lon > 10) & (lon < 35) & (np.abs(lat) > 35) & (np.abs(lat) < 55)
    assert (~keep[box & (lat > 0)]).mean() > 0.9
    assert keep[box & (lat < 0)].all()
    # the removed pixels are those where the polarized foreground statistic is highest
    stat = shipped("MASK_STAT", nside)
    assert stat[~keep].min() >= stat[keep].max()


def test_mask_is_the_same_for_every_case() -> None:
    ref = p06like_mask(4)
    for cid in case_ids():
        assert np.array_equal(make_mask(get_case(cid).simulation.mask, 4), ref), cid
    # and through the simulator, for cases with different foregrounds and channels
    for cid in ("1", "A", "D", "F3"):
        assert np.array_equal(simulate(get_case(cid), 0.0, 0, nside=4).mask, ref), cid


def test_other_fsky_and_none() -> None:
    assert p06like_mask(16, 0.5).mean() == pytest.approx(0.5, abs=1 / 3072)
    assert make_mask(MaskSim(kind="none"), 8).all()


def test_user_mask(tmp_path) -> None:
    # a user mask at Nside 32 (1 = keep, |b| > 20 deg), downgraded by averaging and kept where
    # the average exceeds 0.5: it must agree with the same cut made at Nside 16 except on the
    # pixels that straddle the boundary
    hi = (_abs_lat(32) > 20).astype(float)
    path = tmp_path / "mask.fits"
    write_map(path, hi[None], "dimensionless", names=("MASK",))
    got = make_mask(MaskSim(kind="fits", path=str(path)), 16)
    ref = _abs_lat(16) > 20
    assert got.dtype == bool
    assert (got != ref).mean() < 0.05
    bad = tmp_path / "bad.fits"
    write_map(bad, 2.0 * hi[None], "dimensionless", names=("MASK",))
    with pytest.raises(MapError, match="outside"):
        user_mask(str(bad), 16)
    with pytest.raises(MapError, match="needs a path"):
        make_mask(MaskSim(kind="fits"), 16)
