#!/usr/bin/env python
"""Benchmark the loopback plant (``bpc_rt.audio.mimo_fir.MimoFir``) per card block.

Usage: ``python tools/bench_plant.py [--blocks N] [--partitions 4,8,16] [--json FILE]
[--split 24,32,36]``

For each config (configs/loopback.yaml, loopback-broadband.yaml at 2048 Hz,
loopback-48k.yaml at 48 kHz) the true plant of the loopback card is built and
filtered block by block on random input, in one process, side by side in five
interleaved rounds: ``new`` (the partitioned, block-size independent filter
in float32, the card's default, at its default partition and at each of
``--partitions``), ``new f64`` (the same in float64) and ``old``
(``bpc_rt.audio.block_fir.BlockFir``, the single-partition overlap-save over
the card's block with numpy's FFT that it replaced in the loopback card;
still the JACK plant's). Figures: median, mean and p99 time per block (the
mean counts the FFT levels that run only every ``b`` samples: it is the
throughput), the ratio new/old, the share of the block period, and, with ``--control``, the
ratio to the controller's median callback time on the same config (a short
``run_control`` on the unpaced loopback card, full coupling as configured);
last, the loopback card's own per-block cost beyond its plant (CPU time of
the card with a trivial callback minus its plant's ``process`` alone).

Measured on the development machine (2 cores, ``python tools/bench_plant.py
--blocks 2000``, five interleaved rounds; this session, whose host ran at
60-100 % of its quiet speed): loopback-broadband.yaml (33 x 31 x 256, B = 32,
2048 Hz): float32 median 0.123 ms, mean 0.155; float64 0.164 / 0.213 (float32
0.73x of it by mean); the old block method 0.232 / 0.258. loopback-48k.yaml
(33 x 31 x 1024, B = 256, 48 kHz): float32 1.82 / 1.94 ms, float64 2.47 /
2.63, old 0.94 / 1.04 (the exact zero-latency levels cost more per sample
than one overlap-save partition over the card's block). In the loopback
card a worker thread plays the plant (``loopback.plant_thread``): on request
it runs the levels' boundaries inside a block (``levels_now``) while the
card's thread runs the direct head (``head``; the two are ``run_now``, 34 us
of 120 at 2048 Hz run alone), and then the rest (``run_ahead``: the levels'
work at the block's last boundary, and the late top level's events inside the
block) beside the engine's callback. Where a block's
work goes at 2048 Hz (an earlier session, float64, hot caches): the direct
head about 30 us, the FFT levels' transforms 27 us, their spectral products
77 us, of which the two largest levels' stream their transfer functions
from L3 (the L2 is 2 MB): with zero latency every level costs about one
transfer-function row per sample and path whatever its block, so this part
does not shrink with another partition; float32 halves those bytes.

``--split 24,32,36`` instead times, at each of those blocks, the parts of a block
alone (the head, each level's boundaries inside the block) against the cost model of
``MimoFir.split_pays`` (``work_units``), and prints the measured level/head cost
ratio beside ``LEVEL_TO_HEAD_COST`` and both choices. Measured here (two runs,
``--configs /tmp/s13/ub2.yaml,loopback-48k.yaml --split 24,32,36,40,48,64``): the head
0.029-0.046 ns a unit, a level's boundary 0.65-1.53, ratio 24-35; the model and the
timed parts chose the same at all 12 blocks in both.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIGS = ("loopback.yaml", "loopback-broadband.yaml", "loopback-48k.yaml")


def load_cfg(name: str, **control):
    from bpc_rt.config import validate_data
    path = Path(name) if Path(name).is_file() else ROOT / "configs" / name
    data = yaml.safe_load(path.read_text())
    data["control"].update(control)
    return validate_data(data)


def true_plant(cfg):
    from bpc_rt.audio.plant import build_plant
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.plan import make_plan
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    return build_plant(cfg, geo, plan, None).h, plan


def time_blocks(fir, n_in, n_out, block, n_blocks) -> np.ndarray:
    rng = np.random.default_rng(0)
    xs = 0.1 * rng.standard_normal((16, n_in, block))
    out = np.zeros((n_out, block))
    for k in range(8):
        fir.process(xs[k % 16], out)
    t = np.empty(n_blocks)
    clock = time.perf_counter
    for k in range(n_blocks):
        t0 = clock()
        fir.process(xs[k % 16], out)
        t[k] = clock() - t0
    return t


def card_overhead_ms(cfg, n_blocks: int) -> tuple:
    """(card, plant alone) CPU ms per block: the loopback card with a callback that
    only writes its outputs, against its plant's ``process`` on the same blocks."""
    from bpc_rt.audio.loopback import LoopbackBackend
    from bpc_rt.audio.plant import build_plant
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.plan import make_plan
    from bpc_rt.signals import make_primary
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    plant = build_plant(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    card = LoopbackBackend(plant, fs=plan.fs, block=plan.block)

    def cb(indata, outdata, frames, time_info, status):
        outdata[:] = 0.01

    card.start(cb)
    card.advance(20)
    fir = card._fir
    x, y = np.zeros((fir.n_in, plan.block)), np.zeros((fir.n_out, plan.block))
    tc, tp = [], []
    for _ in range(7):                  # interleaved rounds; thread CPU time
        t0 = time.thread_time()
        card.advance(n_blocks // 7)
        tc.append((time.thread_time() - t0) / (n_blocks // 7))
        t0 = time.thread_time()
        for _ in range(n_blocks // 7):
            fir.process(x, y)
        tp.append((time.thread_time() - t0) / (n_blocks // 7))
    card.stop()
    return 1e3 * float(np.median(tc)), 1e3 * float(np.median(tp))


def split_parts(h, block: int, n_blocks: int) -> dict:
    """Each part of a block of the float32 plant timed alone (``--split``): the head, and
    every level's boundaries inside the block, against ``MimoFir.work_units`` (their
    count over the blocks' pattern, and the units of each), the cost model of
    ``MimoFir.split_pays`` (which moves the smallest level's in-block part to the head's
    thread where the other levels' in-block work is at least the head's)."""
    from bpc_rt.audio import mimo_fir as mf
    fir = mf.MimoFir(h, block, dtype=np.float32)
    a = fir.args
    state, lb, ld = a[0], a[6], a[7]      # the levels' blocks and delays (d = s / b)
    rng = np.random.default_rng(0)
    xs = [np.ascontiguousarray(0.1 * rng.standard_normal((fir.n_in, block)), np.float32)
          for _ in range(16)]
    out = np.zeros((fir.n_out, block), np.float32)
    for k in range(50):
        fir.process(xs[k % 16], out)
    head_u, levels = fir.work_units(block)        # (events a block, units each)
    clock = time.perf_counter_ns
    head_ns, lev_ns = 0, np.zeros(len(lb))
    scratch = a[2].copy()                      # the timed parts' output ring
    for k in range(-20, n_blocks):             # each part timed (after 20), then the block
        mf.run_ahead(*a)
        n0 = mf.ingest(xs[k % 16], state, a[1])     # (run_now ingests it again, the same)
        t0 = clock()
        mf.head(n0, block, a[1], a[3], a[4], a[5])
        head_ns += (clock() - t0) * (k >= 0)
        for lv in range(len(lb) - 1, -1, -1):  # one level's events the block needs
            if levels[lv][0]:
                t0 = clock()
                mf._boundaries(n0, n0 + block, False, lv, lv + 1, a[1], scratch, *a[6:])
                lev_ns[lv] += (clock() - t0) * (k >= 0)
        mf.run_now(xs[k % 16], out, *a)
        scratch[:] = 0.0
    head_us = head_ns / n_blocks / 1e3
    per_lv = [{"b": int(lb[lv]), "late": bool(ld[lv] > 1),
               "boundaries_per_block": levels[lv][0],
               "us_per_block": float(lev_ns[lv] / n_blocks / 1e3),
               "ns_per_unit": float(lev_ns[lv] / n_blocks / (levels[lv][0] * levels[lv][1]))
               if levels[lv][0] else None} for lv in range(len(lb))]
    ratios = [r["ns_per_unit"] / (head_ns / n_blocks / head_u) for r in per_lv[1:]
              if r["ns_per_unit"]]
    rest_us = sum(r["us_per_block"] for r in per_lv[1:])
    return {"head_us_per_block": head_us, "head_ns_per_unit": head_ns / n_blocks / head_u,
            "levels": per_lv, "measured_level_to_head": float(np.median(ratios))
            if ratios else None, "model_says_split": fir.split_pays(block),
            "measured_says_split": bool(len(lb) > 1 and rest_us >= head_us)}


def callback_ms(name: str) -> float:
    """The controller's median callback time per block on this config (short run)."""
    from bpc_rt.modes.control import run_control
    cfg = load_cfg(name, duration_s=6.0, off_s=1.0, fade_s=0.5, measure_s=1.0)
    rep = run_control(cfg, out=lambda s: None).report
    return float(rep["callback_ms"]["median"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--blocks", type=int, default=2000)
    ap.add_argument("--partitions", default="", help="extra partitions to time, e.g. 4,8,16")
    ap.add_argument("--configs", default=",".join(CONFIGS),
                    help="comma-separated: names in configs/, or paths to YAML files")
    ap.add_argument("--control", action="store_true",
                    help="also time the controller's callback on each config")
    ap.add_argument("--split", default="",
                    help="blocks at which to time the head and each level apart, e.g. 32,36")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if a.split:
        from bpc_rt.audio.mimo_fir import MimoFir
        res = {}
        for name in a.configs.split(","):
            h, _ = true_plant(load_cfg(name))
            for blk in [int(v) for v in a.split.split(",")]:
                r = split_parts(h, blk, a.blocks)
                res[f"{name}@{blk}"] = r
                lv = "; ".join(f"b{x['b']}{' late' if x['late'] else ''} "
                               f"{x['boundaries_per_block']:.2f}/block "
                               f"{x['us_per_block']:.1f} us"
                               + (f" ({x['ns_per_unit']:.2f} ns/unit)" if x["ns_per_unit"]
                                  else "") for x in r["levels"])
                meas = r["measured_level_to_head"]
                print(f"{name} block {blk}: head {r['head_us_per_block']:.1f} us "
                      f"({r['head_ns_per_unit']:.4f} ns/unit); {lv}; level/head cost "
                      f"{'-' if meas is None else f'{meas:.1f}'} (model "
                      f"{MimoFir.LEVEL_TO_HEAD_COST:g}); split: model "
                      f"{r['model_says_split']}, measured {r['measured_says_split']}",
                      flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1))
        return 0
    from bpc_rt.audio.block_fir import BlockFir
    from bpc_rt.audio.mimo_fir import MimoFir
    res = {}
    for name in a.configs.split(","):
        cfg = load_cfg(name)
        h, plan = true_plant(cfg)
        B, fs = plan.block, plan.fs
        period_ms = 1e3 * B / fs
        n_out, n_in = h.shape[:2]
        row = {"shape": list(h.shape), "block": B, "fs": fs}
        cands = [("new", MimoFir(h, B, dtype=np.float32)),      # the card's default
                 ("new f64", MimoFir(h, B))]
        for p in [int(s) for s in a.partitions.split(",") if s]:
            cands.append((f"new P={p}", MimoFir(h, B, partition=p, dtype=np.float32)))
        cands.append(("old", BlockFir(h, B)))
        print(f"{name}: plant {n_out} x {n_in} x {h.shape[2]}, block {B}, fs {fs:g} "
              f"(period {period_ms:.3f} ms), {cands[0][1].n_pairs} non-zero paths, "
              f"default partition {cands[0][1].partition}", flush=True)
        times = {label: [] for label, _ in cands}
        for _ in range(5):                # interleaved rounds: the host's speed drifts
            for label, fir in cands:
                times[label].append(time_blocks(fir, n_in, n_out, B, max(a.blocks // 5, 1)))
        for label, _ in cands:
            t = np.concatenate(times[label]) * 1e3
            row[label] = {"median_ms": float(np.median(t)), "mean_ms": float(np.mean(t)),
                          "p99_ms": float(np.percentile(t, 99))}
        old = row["old"]["median_ms"]
        if a.control:
            row["callback_ms"] = callback_ms(name)
        for label, _ in cands:
            r = row[label]
            extra = ""
            if "callback_ms" in row:
                extra = f", {r['median_ms'] / row['callback_ms']:.2f} of the callback"
            print(f"  {label:10s} median {r['median_ms']:.4f} ms, mean {r['mean_ms']:.4f} ms, "
                  f"p99 {r['p99_ms']:.4f} ms, {100 * r['mean_ms'] / period_ms:.2f} % of the "
                  f"period, x{r['median_ms'] / old:.2f} of old (mean x"
                  f"{r['mean_ms'] / row['old']['mean_ms']:.2f}){extra}", flush=True)
        if "callback_ms" in row:
            print(f"  controller callback median {row['callback_ms']:.4f} ms", flush=True)
        card, alone = card_overhead_ms(cfg, min(a.blocks, 700))
        row["card_ms"], row["card_plant_ms"] = card, alone
        print(f"  loopback card with a trivial callback {card:.4f} ms/block (CPU), its plant "
              f"alone {alone:.4f}: per-block Python and copies {card - alone:+.4f} ms",
              flush=True)
        res[name] = row
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
