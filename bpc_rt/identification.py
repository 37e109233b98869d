"""Secondary-path identification: excitation, least squares, quality, wiring checks.

Arrays: excitation ``x`` (J, N), recordings ``y`` (M, N), paths ``g``
(M, J, I), channels first and time last, float64. Sample n of ``y`` is what
the mics recorded in the callback that played sample n of ``x``, so every
estimated path includes the card's I/O latency.
"""

from __future__ import annotations

from dataclasses import dataclass

import time

import numpy as np

from .acoustics import distances
from .kernels.lsq import DENSE_MAX, Gram, chunk_plan, n_chunks, segment_stats, solve

__all__ = ["Segment", "Excitation", "make_excitation", "solve_paths", "misalignment_db",
           "path_quality", "wiring_checks", "condition_over_frequency"]


@dataclass(frozen=True)
class Segment:
    """Samples [start, stop) of the run where ``sources`` play; repetition ``rep``."""
    start: int
    stop: int
    sources: tuple
    rep: int


@dataclass(frozen=True)
class Excitation:
    table: np.ndarray          # (J, N) float64, the whole run (silence first)
    segments: tuple            # of Segment
    silence: tuple             # (start, stop) of the background measurement
    description: str


def _exp_sweep(n: int, fs: float, f1: float, f2: float, peak: float) -> np.ndarray:
    t = np.arange(n) / fs
    T = n / fs
    k = np.log(f2 / f1)
    x = np.sin(2 * np.pi * f1 * T / k * (np.exp(t / T * k) - 1.0))
    fade = max(1, int(0.01 * n))
    w = np.ones(n)
    w[:fade] = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    w[-fade:] = w[:fade][::-1]
    return peak * x * w


def make_excitation(icfg, n_sources: int, fs: float, n_taps: int, block: int,
                    seed: int = 11) -> Excitation:
    """The excitation of a whole identification run (silence, then the repetitions).

    noise: every source plays its own white noise at once (uncorrelated,
    separated by least squares); sequential / sweep: one source at a time,
    each followed by ``n_taps`` samples of silence so that no tail spills into
    the next source's slot.
    """
    rng = np.random.default_rng(seed)
    J, I = n_sources, n_taps
    sil = int(round(icfg.silence_s * fs))
    total = int(round(icfg.duration_s * fs))
    reps = icfg.repetitions
    segs = []
    chunks = []
    pos = sil
    if icfg.excitation == "noise":
        n = total // reps
        for r in range(reps):
            chunks.append(icfg.level * rng.standard_normal((J, n)))
            segs.append(Segment(pos, pos + n, tuple(range(J)), r))
            pos += n
        desc = f"white noise on all {J} sources at once, rms {icfg.level:g}"
    else:
        n = total // (reps * J)
        if n < 2 * I:
            raise ValueError(f"identify.duration_s: {icfg.duration_s:g} s gives each source "
                             f"{n} samples per repetition, fewer than 2 x {I} taps")
        for r in range(reps):
            for j in range(J):
                c = np.zeros((J, n + I))
                if icfg.excitation == "sweep":
                    c[j, :n] = _exp_sweep(n, fs, *icfg.sweep_band_hz, icfg.level)
                else:
                    c[j, :n] = icfg.level * rng.standard_normal(n)
                chunks.append(c)
                segs.append(Segment(pos, pos + n + I, (j,), r))
                pos += n + I
        kind = ("exponential sweeps "
                f"{icfg.sweep_band_hz[0]:g}-{icfg.sweep_band_hz[1]:g} Hz, peak"
                if icfg.excitation == "sweep" else "white noise, rms")
        desc = f"{kind} {icfg.level:g}, one source at a time"
    tail = I + 4 * block  # let the last responses arrive
    table = np.concatenate([np.zeros((J, sil))] + chunks + [np.zeros((J, tail))], axis=1)
    return Excitation(table=table, segments=tuple(segs), silence=(0, sil),
                      description=f"{desc}, {reps} repetition(s), {icfg.duration_s:g} s, "
                                  f"{icfg.silence_s:g} s of silence first")


def solve_paths(x, y, segments, n_taps: int, n_sources: int, reg: float = 1e-6,
                progress=None, info=None):
    """Least-squares FIR paths from excitation to recordings.

    Time and memory grow about linearly in the number of taps (see
    ``kernels.lsq``): per segment, chunked FFT correlations; per solve,
    conjugate gradients on the exact normal equations (or Cholesky when
    few unknowns).

    Parameters
    ----------
    x : (J, N) excitation, y : (M, N) recordings, segments : of ``Segment``
    progress : callable(done, total), optional; ``done`` and ``total`` in
        estimated seconds of work (the estimate is refined as it runs)
    info : list, optional; gets one dict per solve (method, iterations, residual)

    Returns
    -------
    g : (M, J, I), from all repetitions together
    reps : (R, M, J, I), one estimate per repetition (for repeatability)
    residual : (M,), mean squared error of the fit over the excited samples
    power : (M,), mean square of the recordings there
    """
    M = y.shape[0]
    I = n_taps
    n_rep = 1 + max(s.rep for s in segments)
    work = _Work(segments, I, M, progress)
    stats = {}
    for seg in segments:
        st = segment_stats(x, y, seg.start, seg.stop, seg.sources, I,
                           progress=lambda k, seg=seg: work.chunks(seg, k))
        key = (seg.rep, tuple(seg.sources))
        stats[key] = stats[key] + st if key in stats else st
    per_rep = np.zeros((n_rep, M, n_sources, I))
    first: dict = {}
    for (rep, src), st in stats.items():
        sol, si, _ = solve(st, reg, progress=work.solve_progress(len(src)))
        work.solved(len(src), si)
        per_rep[rep][:, list(src), :] = sol.transpose(2, 0, 1)
        first.setdefault(src, []).append(sol)
        if info is not None:
            info.append({"repetition": rep, "sources": len(src), **vars(si)})
    g = np.zeros((M, n_sources, I))
    res = np.zeros(M)
    power = np.zeros(M)
    count = 0
    for src in first:
        st = _sum([s for (_, k), s in stats.items() if k == src])
        x0 = np.mean(first[src], axis=0)
        if len(first[src]) > 1:
            sol, si, op = solve(st, reg, x0=x0, progress=work.solve_progress(len(src)))
            work.solved(len(src), si)
            if info is not None:
                info.append({"repetition": None, "sources": len(src), **vars(si)})
        else:
            sol, op = x0, Gram(st)
        g[:, list(src), :] = sol.transpose(2, 0, 1)
        # |y - X g|^2 = y'y - 2 g'P + g'R g, exactly, per mic
        res += st.yy - 2 * np.sum(sol * st.P, axis=(0, 1)) + np.sum(sol * op(sol), axis=(0, 1))
        power += st.yy
        count += st.n
    return g, per_rep, np.maximum(res, 0.0) / max(count, 1), power / max(count, 1)


def _sum(items):
    out = items[0]
    for s in items[1:]:
        out = out + s
    return out


class _Work:
    """The remaining work of ``solve_paths`` in estimated seconds, for its progress bar.

    A chunk of correlations costs in proportion to (J' + M) nfft log nfft +
    J'(J' + M) nfft; an iteration of conjugate gradients to J'(J' + 4) M
    nfft2; a Cholesky to (J'I)^3.  Seconds per unit are measured as it runs,
    separately for correlations and solves, and the iterations of the solves
    still to come are the median of those done (25 before the first).
    """

    def __init__(self, segments, I, M, progress):
        self.cb = progress
        nfft, _ = chunk_plan(I)
        self.I, self.M, self.nfft2 = I, M, 2 * I
        self.chunk_left = {s: n_chunks(s.start, s.stop, I) for s in segments}
        self.chunk_unit = {s: (len(s.sources) + M) * nfft * (np.log2(nfft)
                                                              + len(s.sources))
                           for s in segments}
        keys: dict = {}
        for s in segments:
            keys.setdefault(tuple(s.sources), set()).add(s.rep)
        self.todo = [len(k) for k, reps in keys.items() for _ in range(len(reps)
                                                                       + (len(reps) > 1))]
        self.iters: list = []
        self.t = {"c": 0.0, "s": 0.0}       # seconds spent
        self.u = {"c": 0.0, "s": 0.0}       # units done
        self.mark = time.perf_counter()
        self.t0 = self.mark
        self.cur = 0.0

    def _solve_units(self, Jp):
        if Jp * self.I <= DENSE_MAX:
            return (Jp * self.I) ** 3 / 3.0
        it = float(np.median(self.iters)) if self.iters else 25.0
        return it * Jp * (Jp + 4) * self.M * self.nfft2

    def _tick(self, phase, units):
        now = time.perf_counter()
        self.t[phase] += now - self.mark
        self.u[phase] += units
        self.mark = now
        if not self.cb:
            return
        rc = self.t["c"] / max(self.u["c"], 1e-30)
        rs = self.t["s"] / self.u["s"] if self.u["s"] > 0 else rc
        left = sum(n * self.chunk_unit[s] for s, n in self.chunk_left.items()) * rc
        left += (sum(self._solve_units(Jp) for Jp in self.todo) - self.cur) * rs
        el = now - self.t0
        self.cb(el, el + max(left, 0.0))

    def chunks(self, seg, k):
        n0 = self.chunk_left[seg]
        done = n_chunks(seg.start, seg.stop, self.I) - n0
        self.chunk_left[seg] = n0 - (k - done)
        self._tick("c", (k - done) * self.chunk_unit[seg])

    def solve_progress(self, Jp):
        units = self._solve_units(Jp)

        def cb(frac):
            new = frac * units
            step, self.cur = new - self.cur, new
            self._tick("s", step)
        return cb

    def solved(self, Jp, si):
        self.todo.remove(Jp)
        if si.method != "cholesky":
            self.iters.append(si.iterations)
        self.cur = 0.0
        self._tick("s", 0.0)


def misalignment_db(g_est: np.ndarray, g_ref: np.ndarray) -> np.ndarray:
    """Normalised misalignment per path: 10 log10(|g - g_ref|^2 / |g_ref|^2)."""
    num = np.sum((g_est - g_ref) ** 2, axis=-1)
    den = np.maximum(np.sum(g_ref ** 2, axis=-1), 1e-300)
    return 10.0 * np.log10(np.maximum(num, 1e-300) / den)


def path_quality(g, per_rep, x_rms, background_power, residual, power):
    """Per-path energy, main-peak delay, SNR and repeatability; per-mic residual.

    x_rms : (J,) excitation rms per source; background_power, residual, power : (M,).
    ``residual_db`` is the part of each mic's recording that the model does not
    explain (residual over recorded power); ``residual_bg_db`` the residual over
    the background (0 dB: the model explains all but the noise).
    """
    energy = np.sum(g ** 2, axis=-1)
    delay = np.argmax(np.abs(g), axis=-1)
    bg = np.maximum(background_power, 1e-30)[:, None]
    snr = 10.0 * np.log10(np.maximum(energy * (x_rms[None, :] ** 2), 1e-30) / bg)
    if per_rep.shape[0] >= 2:
        rep = np.max([misalignment_db(per_rep[r], per_rep[0])
                      for r in range(1, per_rep.shape[0])], axis=0)
    else:
        rep = np.full(energy.shape, np.nan)
    res = np.maximum(residual, 1e-30)
    return {"energy_db": 10.0 * np.log10(np.maximum(energy, 1e-30)), "delay": delay,
            "snr_db": snr, "repeat_db": rep,
            "residual_db": 10.0 * np.log10(res / np.maximum(power, 1e-30)),
            "residual_bg_db": 10.0 * np.log10(res / bg[:, 0])}


def condition_over_frequency(g: np.ndarray, fs: float, nfft: int = 512):
    """Condition number of G_hat(f) (M x J) at each bin: (frequency_hz, cond)."""
    G = np.fft.rfft(g, nfft, axis=-1)            # (M, J, F)
    s = np.linalg.svd(np.moveaxis(G, -1, 0), compute_uv=False)
    cond = s[:, 0] / np.maximum(s[:, -1], 1e-300)
    return np.fft.rfftfreq(nfft, 1.0 / fs), cond


def _assignment(score: np.ndarray):
    """Greedy best match of rows to columns by descending score."""
    n = score.shape[0]
    order = np.dstack(np.unravel_index(np.argsort(-score, axis=None), score.shape))[0]
    match = -np.ones(n, int)
    used = set()
    for r, c in order:
        if match[r] < 0 and c not in used:
            match[r] = c
            used.add(c)
    return match


def wiring_checks(g, geo, *, dead_db: float = -30.0):
    """Dead, flipped and swapped channels, from the identified paths and the geometry.

    Returns a list of findings, each a dict with ``kind``, ``channels`` (numbered
    from 1, in the config's mic and source numbering), ``message`` and ``fix``.
    """
    M, J, _ = g.shape
    energy = np.sum(g ** 2, axis=-1)
    e_db = 10 * np.log10(np.maximum(energy, 1e-30))
    med = np.median(e_db)
    findings = []
    mic_e = 10 * np.log10(np.maximum(energy.sum(1), 1e-30))
    src_e = 10 * np.log10(np.maximum(energy.sum(0), 1e-30))
    dead_m = [m for m in range(M) if mic_e[m] < np.median(mic_e) + dead_db]
    dead_s = [j for j in range(J) if src_e[j] < np.median(src_e) + dead_db]
    for m in dead_m:
        findings.append({"kind": "dead mic", "channels": [m + 1],
                         "message": f"error mic {m + 1} hears no source "
                                    f"({mic_e[m] - np.median(mic_e):.0f} dB under the median)",
                         "fix": f"check the cable, phantom power and preamp gain of mic "
                                f"{m + 1}"})
    for j in dead_s:
        findings.append({"kind": "dead source", "channels": [j + 1],
                         "message": f"source {j + 1} reaches no mic "
                                    f"({src_e[j] - np.median(src_e):.0f} dB under the median)",
                         "fix": f"check the cable, amplifier and fuse of source {j + 1}"})
    live_m = [m for m in range(M) if m not in dead_m]
    live_s = [j for j in range(J) if j not in dead_s]
    # expected: energy ~ 1/r^2 and the main peak positive (point monopoles)
    r = distances(geo.mics, geo.sources)
    exp_db = -20 * np.log10(r)
    if live_m and live_s:
        A = e_db[np.ix_(live_m, live_s)]
        E = exp_db[np.ix_(live_m, live_s)]
        Ac = A - A.mean(1, keepdims=True)
        Ec = E - E.mean(1, keepdims=True)
        score = (Ac @ Ec.T) / np.maximum(np.linalg.norm(Ac, axis=1)[:, None]
                                         * np.linalg.norm(Ec, axis=1)[None, :], 1e-30)
        match = _assignment(score)
        _swaps(findings, match, live_m, "error mics", "audio.inputs.error_mics")
        A2 = A - A.mean(0, keepdims=True)
        E2 = E - E.mean(0, keepdims=True)
        score_s = (A2.T @ E2) / np.maximum(np.linalg.norm(A2, axis=0)[:, None]
                                           * np.linalg.norm(E2, axis=0)[None, :], 1e-30)
        match_s = _assignment(score_s)
        _swaps(findings, match_s, live_s, "sources", "audio.outputs.sources")
        # polarity of the main peak, paths near the diagonal (the strongest ones)
        peak = np.take_along_axis(g, np.argmax(np.abs(g), axis=-1)[..., None], -1)[..., 0]
        sign = np.sign(peak)
        strong = e_db > med
        for kind, axis, live in (("mic", 1, live_m), ("source", 0, live_s)):
            for i in live:
                row = sign[i] if axis == 1 else sign[:, i]
                ok = strong[i] if axis == 1 else strong[:, i]
                if ok.sum() >= 2 and np.mean(row[ok]) < -0.5:
                    name = "error mic" if kind == "mic" else "source"
                    findings.append({
                        "kind": f"flipped {kind}", "channels": [i + 1],
                        "message": f"{name} {i + 1} has reversed polarity (its paths peak "
                                   f"negative)",
                        "fix": f"swap the + and - wires of {name} {i + 1}, or invert it in "
                               f"the amplifier / preamp"})
    return findings


def _swaps(findings, match, live, what, field):
    seen = set()
    for a, b in enumerate(match):
        if b != a and b >= 0 and match[b] == a and (b, a) not in seen:
            seen.add((a, b))
            ca, cb = live[a] + 1, live[b] + 1
            findings.append({
                "kind": f"swapped {what}", "channels": [ca, cb],
                "message": f"{what} {ca} and {cb} look swapped: the paths of {ca} fit the "
                           f"position of {cb} and the reverse",
                "fix": f"swap the cables of {what} {ca} and {cb}, or their entries in "
                       f"{field}"})
        elif b != a and b >= 0 and match[b] != a:
            ca = live[a] + 1
            key = ("odd", a)
            if key not in seen:
                seen.add(key)
                findings.append({
                    "kind": f"misplaced {what[:-1]}", "channels": [ca],
                    "message": f"the paths of {what[:-1]} {ca} fit the position of "
                               f"{live[b] + 1}",
                    "fix": f"check the wiring of {what[:-1]} {ca} and {field}"})
