"""Random streams.

All randomness in fgbias comes from :class:`numpy.random.Generator` objects built on
``SeedSequence(seed, spawn_key=(stream, realization, *extra))``. A stream is named by *what* it
draws, never by the test case that asks for it, so that:

* the same seed gives bit-identical maps;
* the CMB and the noise of a given (seed, realization) are the same in every test case, as
  in the paper, which holds everything fixed but the model-sky mismatch;
* adding a channel (test F3 adds WMAP K and C-BASS) leaves the noise of the other channels
  unchanged, because each channel's stream is keyed by a stable hash of its name;
* the scalar and tensor parts of the CMB have their own streams, so r = 0 and r = 0.1
  simulations share the scalar CMB exactly.
"""

from __future__ import annotations

import zlib

import numpy as np

#: Stream identifiers (the first element of the spawn key). Never renumber: it would change
#: every simulation made so far.
STREAMS = {
    "cmb_scalar": 1,
    "cmb_tensor": 2,
    "noise": 3,
    "foreground": 4,
    "separation": 5,
    "gibbs": 6,
    "likelihood": 7,
    "handoff": 8,
}


def stable_hash(text: str) -> int:
    """A stable 32-bit integer for a name (CRC-32; Python's ``hash`` is salted per process)."""
    return zlib.crc32(text.encode("utf-8")) & 0xFFFFFFFF


def stream(seed: int, name: str, realization: int = 0, *extra: int | str) -> np.random.Generator:
    """Return the generator of stream ``name`` for ``seed`` and ``realization``.

    Parameters
    ----------
    seed : int
        The user's seed (non-negative).
    name : str
        One of :data:`STREAMS`.
    realization : int
        Index of the realization (ensembles over seeds use distinct realizations).
    *extra : int or str
        Further keys, e.g. a channel name or a chain index; strings are hashed stably.
    """
    if name not in STREAMS:
        raise KeyError(f"unknown random stream {name!r}")
    key = [STREAMS[name], int(realization)]
    key += [stable_hash(e) if isinstance(e, str) else int(e) for e in extra]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=tuple(key))))
