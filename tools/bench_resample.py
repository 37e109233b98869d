#!/usr/bin/env python
"""Time the multirate chain (:mod:`bpc_rt.audio.multirate_card`) per card block: the
decimation of every input and the interpolation of every output around an engine that
does nothing, so the figure is the chain's alone.

Usage: ``python tools/bench_resample.py [--rounds 7] [--blocks 2000] [--inputs 34]
[--outputs 31]``

Prints, per set-up (card rate, ratio, card block), the filter's taps, the control
blocks a card block runs, and the median over rounds of the thread CPU time per card
block (ms) and its share of the card's period.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bpc_rt.audio.multirate_card import MultirateCard
from bpc_rt.multirate import design_chain

SETUPS = [(48000, 16, 256), (48000, 20, 256), (44100, 21, 256), (96000, 48, 256)]


class _Card:
    """The card side, its callback called block by block from here."""
    name, realtime, latency_s = "bench", False, 0.0

    def __init__(self, block, n_in, n_out):
        self.block, self.n_in, self.n_out = block, n_in, n_out

    def start(self, callback):
        self.callback = callback


def one(card_fs, r, block, n_in, n_out, blocks, rounds):
    fs = card_fs / r
    chain = design_chain(card_fs, fs, (20.0, 0.35 * fs), block=block)
    card = _Card(block, n_in, n_out)
    mc = MultirateCard(card, chain)
    calls = [0]

    def engine(indata, outdata, frames, time_info, status):
        calls[0] += 1
    mc.start(engine)
    x = np.random.default_rng(0).standard_normal((block, n_in)).astype(np.float32)
    out = np.zeros((block, n_out), np.float32)
    for _ in range(50):                                  # compiled, histories full
        card.callback(x, out, block, None, 0)
    times = []
    for _ in range(rounds):
        t0 = time.thread_time()
        for _ in range(blocks):
            card.callback(x, out, block, None, 0)
        times.append((time.thread_time() - t0) / blocks)
    ms = 1e3 * float(np.median(times))
    return len(chain.h), calls[0] / (50 + rounds * blocks), ms, ms / (1e3 * block / card_fs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--blocks", type=int, default=2000)
    ap.add_argument("--inputs", type=int, default=34)
    ap.add_argument("--outputs", type=int, default=31)
    a = ap.parse_args(argv)
    print(f"{a.inputs} inputs, {a.outputs} outputs; thread CPU per card block, median of "
          f"{a.rounds} rounds of {a.blocks}")
    for card_fs, r, block in SETUPS:
        taps, per, ms, share = one(card_fs, r, block, a.inputs, a.outputs, a.blocks, a.rounds)
        print(f"card {card_fs} Hz, R = {r:2d}, block {block}: {taps:4d} taps, {per:.2f} "
              f"control blocks a card block, {ms:.3f} ms, {share:.3f} of the period")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
