"""The JACK plant's last step: sensor noise from a looping table, then a delay line."""

from __future__ import annotations

from numba import njit

from ._jit import KERNEL

__all__ = ["post"]


@njit(**KERNEL)
def post(y, noise, ring, state):
    """Add looping table noise to ``y`` and delay it through ``ring`` (in place).

    ``state`` = [noise position, ring position]; ``ring`` (n_out, D), D >= 0.
    """
    n_out, nb = y.shape
    tab = noise.shape[1]
    pos = state[0]
    for n in range(nb):
        for o in range(n_out):
            y[o, n] += noise[o, pos]
        pos += 1
        if pos == tab:
            pos = 0
    state[0] = pos
    dl = ring.shape[1]
    if dl > 0:
        rp = state[1]
        for n in range(nb):
            for o in range(n_out):
                v = ring[o, rp]
                ring[o, rp] = y[o, n]
                y[o, n] = v
            rp += 1
            if rp == dl:
                rp = 0
        state[1] = rp
