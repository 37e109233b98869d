"""``bpc-rt groups check`` and ``bpc-rt groups suggest``: the convergence margin of a
grouping of sub-controllers, and a search for a better one.

The margin is :mod:`bpc_rt.acoustics.margin`'s. The search partitions the mics
and the sources into N groups (each group pairs its mics with its sources, at
most S of each) for the largest worst-case margin over the band:

1. seeds: the index-order split; k-means (scipy's ``kmeans2``, several
   starts) on the directions of the mics and sources from the centre, when
   the paths file holds the positions; spectral clustering of the
   mic-source coupling graph (edge weights ``mean_f |G_mj(f)|``); the
   current grouping;
2. capacity repair: a group over S gives its least-coupled members to the
   most-coupled group with room, an empty group takes one;
3. local search from each seed: single moves (a mic or a source to another
   group) and swaps (two mics, or two sources, of two groups), first
   improvement of (worst margin, mean margin), until no move improves or the
   evaluation budget is spent.

The best of everything tried is returned; if its worst margin is not
positive, no stable split was found among those tried, and the result says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..acoustics.margin import MarginResult, frequency_response, grouping_margin
from ..errors import ConfigError, GroupingError

__all__ = ["Candidate", "SearchResult", "cmd_check", "cmd_suggest", "groups_yaml",
           "plot_margin", "step_scale", "suggest_groups"]


def _ranges(idx) -> str:
    """0-based indices as a 1-based range string: ``"1-4, 9"``."""
    v = sorted(int(i) + 1 for i in idx)
    out, a = [], 0
    for k in range(1, len(v) + 1):
        if k == len(v) or v[k] != v[k - 1] + 1:
            out.append(f"{v[a]}" if k - 1 == a else f"{v[a]}-{v[k - 1]}")
            a = k
    return ", ".join(out)


def groups_yaml(groups) -> str:
    """The ``geometry.groups`` YAML block of 0-based groups."""
    lines = ["geometry:", "  groups:"]
    for m, s in groups:
        lines.append(f'    - {{mics: "{_ranges(m)}", sources: "{_ranges(s)}"}}')
    return "\n".join(lines)


def _labels_to_groups(a: np.ndarray, b: np.ndarray, n: int) -> tuple:
    return tuple((tuple(int(i) for i in np.flatnonzero(a == k)),
                  tuple(int(i) for i in np.flatnonzero(b == k))) for k in range(n))


class _Scorer:
    """Worst and mean margin of a labelling, on a precomputed G(f)."""

    def __init__(self, g_hat, fs, freqs, normalized):
        self.G = frequency_response(g_hat, freqs, fs)             # (F, M, J)
        self.g_hat = g_hat
        self.normalized = normalized
        self.power = np.sum(g_hat ** 2, axis=-1)                  # (M, J)
        self.evals = 0

    def __call__(self, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
        self.evals += 1
        mask = a[:, None] == b[None, :]
        A = np.conj(np.swapaxes(self.G * mask, 1, 2)) @ self.G
        if self.normalized:
            d = np.zeros(len(b))
            for k in np.unique(b):
                p = self.power[np.ix_(a == k, b == k)].sum()
                d[b == k] = 1.0 / max(p, 1e-300)
            A = (d / d.max())[None, :, None] * A
        re = np.linalg.eigvals(A).real
        top = re.max(axis=1)
        m = np.where(top > 0, re.min(axis=1) / np.where(top > 0, top, 1.0), -1.0)
        return float(m.min()), float(m.mean())


def _valid(a, b, n, s) -> bool:
    ca = np.bincount(a, minlength=n)
    cb = np.bincount(b, minlength=n)
    return bool((ca >= 1).all() and (cb >= 1).all() and (ca <= s).all() and (cb <= s).all())


def _repair(a, b, n, s, W) -> tuple[np.ndarray, np.ndarray]:
    """Bring every group within 1..S mics and sources, moving least-coupled members."""
    a, b = a.copy(), b.copy()
    for _ in range(4 * (len(a) + len(b))):
        if _valid(a, b, n, s):
            break
        for lab, other, aff in ((a, b, W), (b, a, W.T)):
            cnt = np.bincount(lab, minlength=n)
            # coupling of each member to each group (through the other side's members)
            to = np.stack([aff[:, other == k].sum(axis=1) for k in range(n)], axis=1)
            for k in np.flatnonzero(cnt == 0):
                big = int(np.argmax(cnt))
                members = np.flatnonzero(lab == big)
                i = members[np.argmax(to[members, k] - to[members, big])]
                lab[i] = k
                cnt = np.bincount(lab, minlength=n)
            for k in np.flatnonzero(cnt > s):
                members = np.flatnonzero(lab == k)
                room = np.flatnonzero(cnt < s)
                if len(room) == 0:
                    break
                gain = to[np.ix_(members, room)] - to[members, k][:, None]
                i, r = np.unravel_index(np.argmax(gain), gain.shape)
                lab[members[i]] = room[r]
                cnt = np.bincount(lab, minlength=n)
    return a, b


def _kmeans(x: np.ndarray, n: int, seed: int) -> np.ndarray:
    from scipy.cluster.vq import kmeans2
    _, lab = kmeans2(x, n, minit="++", seed=seed)
    return lab.astype(np.int64)


def _spectral(W: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Spectral clustering of the bipartite mic-source coupling graph."""
    M, J = W.shape
    adj = np.zeros((M + J, M + J))
    adj[:M, M:] = W
    adj[M:, :M] = W.T
    deg = adj.sum(axis=1)
    dm = 1.0 / np.sqrt(np.maximum(deg, 1e-300))
    lap = np.eye(M + J) - dm[:, None] * adj * dm[None, :]
    _, vec = np.linalg.eigh(lap)
    emb = vec[:, :n]
    emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-300)
    lab = _kmeans(emb, n, seed)
    return lab[:M], lab[M:]


def _local_search(a, b, n, s, score, budget, rng):
    best = score(a, b)
    improved = True
    while improved and score.evals < budget:
        improved = False
        moves = [("m", i, k) for i in range(len(a)) for k in range(n)]
        moves += [("s", j, k) for j in range(len(b)) for k in range(n)]
        moves += [("mm", i, i2) for i in range(len(a)) for i2 in range(i + 1, len(a))]
        moves += [("ss", j, j2) for j in range(len(b)) for j2 in range(j + 1, len(b))]
        for t in rng.permutation(len(moves)):
            kind, u, v = moves[t]
            na, nb = a.copy(), b.copy()
            if kind == "m":
                if a[u] == v:
                    continue
                na[u] = v
            elif kind == "s":
                if b[u] == v:
                    continue
                nb[u] = v
            elif kind == "mm":
                if a[u] == a[v]:
                    continue
                na[u], na[v] = a[v], a[u]
            else:
                if b[u] == b[v]:
                    continue
                nb[u], nb[v] = b[v], b[u]
            if not _valid(na, nb, n, s):
                continue
            sc = score(na, nb)
            if sc > best:
                a, b, best = na, nb, sc
                improved = True
                break
            if score.evals >= budget:
                break
    return a, b, best


@dataclass(frozen=True)
class Candidate:
    """A grouping tried, and its margin over the band (``result``: the fine grid)."""
    name: str
    groups: tuple
    result: MarginResult


@dataclass(frozen=True)
class SearchResult:
    best: Candidate
    candidates: list
    references: list
    evaluations: int
    seconds: float
    stable: bool


def suggest_groups(g_hat: np.ndarray, fs: float, freqs, n_groups: int, *,
                   max_size: int | None = None, current=None, mic_positions=None,
                   source_positions=None, normalized: bool = True, n_search_freqs: int = 48,
                   budget: int = 4000, seed: int = 0, progress=None) -> SearchResult:
    """Search N-group partitions for the largest worst-case margin over ``freqs``.

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
    fs : float
    freqs : (F,) array of Hz, the band
    n_groups : int
    max_size : int or None, keyword-only
        At most this many mics and this many sources per group.
    current : groups or None
        The grouping in use, tried as a seed and reported.
    mic_positions, source_positions : (M, 3), (J, 3) ndarray or None
        For the k-means seeds.
    n_search_freqs : int
        The search scores on at most this many frequencies of the band; the
        results are then checked on all of them.
    budget : int
        Margin evaluations of the local searches, in all.
    """
    M, J, _ = g_hat.shape
    n = int(n_groups)
    s = int(max_size) if max_size else max(M, J)
    if n < 1 or n * s < max(M, J) or n > min(M, J):
        raise ConfigError([f"groups suggest: cannot split {M} mics and {J} sources into "
                           f"{n} groups of at most {s}"])
    t0 = time.perf_counter()
    freqs = np.sort(np.atleast_1d(np.asarray(freqs, dtype=np.float64)))
    fsearch = freqs if len(freqs) <= n_search_freqs else freqs[
        np.linspace(0, len(freqs) - 1, n_search_freqs).round().astype(int)]
    score = _Scorer(g_hat, fs, fsearch, normalized)
    W = np.abs(score.G).mean(axis=0)
    seeds = []
    seeds.append(("index-order split", np.array_split(np.arange(M), n),
                  np.array_split(np.arange(J), n)))
    if current is not None and len(current) == n:
        seeds.append(("current grouping", [list(m) for m, _ in current],
                      [list(x) for _, x in current]))
    as_labels = []
    for name, mg, sg in seeds:
        a = np.zeros(M, np.int64)
        b = np.zeros(J, np.int64)
        for k, (mm, ss) in enumerate(zip(mg, sg, strict=True)):
            a[list(mm)] = k
            b[list(ss)] = k
        as_labels.append((name, a, b))
    if mic_positions is not None and source_positions is not None:
        u = np.concatenate([mic_positions, source_positions])
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        for k in range(4):
            lab = _kmeans(u, n, seed + k)
            as_labels.append((f"k-means on directions (start {k + 1})", lab[:M], lab[M:]))
    for k in range(2):
        a, b = _spectral(W, n, seed + k)
        as_labels.append((f"spectral clustering of |G| (start {k + 1})", a, b))
    rng = np.random.default_rng(seed)
    tried = []
    per_seed = max(50, budget // max(len(as_labels), 1))
    for i, (name, a, b) in enumerate(as_labels):
        a, b = _repair(a, b, n, s, W)
        if not _valid(a, b, n, s):
            continue
        start = score.evals
        a, b, _ = _local_search(a, b, n, s, score, start + per_seed, rng)
        tried.append((name + " + local search", _labels_to_groups(a, b, n)))
        if progress:
            progress(i + 1, len(as_labels))
    cands = []
    seen = set()
    for name, gr in tried:
        if gr in seen:
            continue
        seen.add(gr)
        cands.append(Candidate(name, gr, grouping_margin(g_hat, gr, fs, freqs,
                                                         normalized=normalized)))
    if not cands:
        raise GroupingError(f"groups suggest: no valid split of {M} mics and {J} sources into "
                            f"{n} groups of at most {s}")
    cands.sort(key=lambda c: (c.result.worst, float(c.result.margin.mean())), reverse=True)
    refs = []
    if current is not None:
        refs.append(Candidate("current grouping", tuple(current),
                              grouping_margin(g_hat, current, fs, freqs, normalized=normalized)))
    idx = tuple((tuple(int(v) for v in m), tuple(int(v) for v in x)) for m, x in zip(
        np.array_split(np.arange(M), n), np.array_split(np.arange(J), n), strict=True))
    refs.append(Candidate(f"index-order split into {n}", idx,
                          grouping_margin(g_hat, idx, fs, freqs, normalized=normalized)))
    one = ((tuple(range(M)), tuple(range(J))),)
    refs.append(Candidate("one full group" + ("" if max(M, J) <= s else
                                              f" (exceeds --max-size {s})"), one,
                          grouping_margin(g_hat, one, fs, freqs, normalized=normalized)))
    best = cands[0]
    return SearchResult(best=best, candidates=cands, references=refs, evaluations=score.evals,
                        seconds=time.perf_counter() - t0, stable=best.result.stable)


def step_scale(g_hat, old, new) -> float:
    """The factor on ``control.step`` that keeps the per-sample step of ``old`` with ``new``.

    Normalised, the kernel's step is ``step / P_g`` with ``P_g`` the power summed
    over a group's (mic, source) pairs; the convergence speed follows that
    quotient (docs/grouping.md measures it), so regrouping changes it by the
    ratio of the smallest group powers (``control.nominal_power``'s rule).
    """
    def low(groups):
        return min(float(np.sum(g_hat[np.ix_(list(m), list(s))] ** 2)) for m, s in groups)
    return low(new) / low(old)


def plot_margin(results: dict, band, path, *, title: str) -> bool:
    """Margin against frequency, one line per grouping, the band in use shaded.

    Parameters
    ----------
    results : dict name -> MarginResult (on a full grid)
    band : (lo, hi) Hz or None
    """
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    from ..store import save_figure
    fig, ax = plt.subplots(figsize=(9, 4.6), dpi=100)
    for name, r in results.items():
        ax.plot(r.frequency_hz, r.margin, label=f"{name} (worst {r.worst:+.3f} at "
                                                 f"{r.worst_hz:.0f} Hz)")
    if band is not None:
        ax.axvspan(band[0], band[1], color="tab:green", alpha=0.12, label="band in use")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("margin: min Re(eig) / max Re(eig) of D G_bd^H G")
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True


def _setup(args):
    """G_hat, fs, groups, band frequencies, band label, normalised? from the CLI args."""
    from ..acoustics.margin import band_of_signal, full_band
    from ..store import read_paths
    g, meta = read_paths(args.paths)
    fs = meta.get("fs") or 2048.0
    M, J, I = g.shape
    from ..config import load_config
    from ..geometry import groups_from_config
    from ..signals import make_primary
    # the config's grouping, signal band and normalisation: --config, or the embedded
    # default as for every other command where the paths are of its size; else the
    # grouping the paths file names, over 0-fs/2
    cfg = load_config(args.config or Path(__file__).resolve().parents[1] / "configs"
                      / "loopback.yaml")
    groups, normalized = None, True
    freqs, label = full_band(fs, I), f"0-{fs / 2:g} Hz (no --config)"
    if args.config or (cfg.geometry.n_mics, cfg.fs) == (M, fs):
        groups = groups_from_config(cfg.geometry.groups, M, J)
        normalized = cfg.control.normalized
        freqs, label = band_of_signal(make_primary(cfg.signal, fs), fs)
    elif meta.get("groups"):
        groups = tuple((tuple(v - 1 for v in m), tuple(v - 1 for v in s))
                       for m, s in meta["groups"])
    if groups is None:
        groups = ((tuple(range(M)), tuple(range(J))),)
    bad = [v for m, s in groups for v in m if v >= M] + [v for m, s in groups for v in s
                                                            if v >= J]
    if bad:
        raise ConfigError([f"geometry.groups: channel {bad[0] + 1} beyond the paths file's "
                           f"{M} mics x {J} sources"])
    args._cfg, args._primary = cfg, make_primary(cfg.signal, fs)
    if getattr(args, "band", None):
        lo, hi = args.band
        grid = full_band(fs, I)
        freqs = grid[(grid >= lo) & (grid <= hi)]
        if len(freqs) == 0:
            raise ConfigError([f"--band: no frequency of the grid in {lo:g}-{hi:g} Hz"])
        label = f"{lo:g}-{hi:g} Hz"
    return g, fs, groups, np.atleast_1d(freqs), label, normalized, meta


def _shade(freqs, fs, n_taps):
    if len(freqs) > 1:
        return float(freqs.min()), float(freqs.max())
    w = fs / max(2 * n_taps, 64)
    return float(freqs[0] - w), float(freqs[0] + w)


def cmd_check(args) -> int:
    """``bpc-rt groups check``: the margin table, JSON and plot."""
    import json
    from pathlib import Path

    import dataclasses

    from ..acoustics.margin import describe, full_band, grouping_verdict
    from ..store import to_jsonable
    g, fs, groups, freqs, label, normalized, _ = _setup(args)
    # control's rule, with the config's step, leakage, filter length and run length (the
    # embedded default's when no --config applies)
    cfg = args._cfg
    verdict = grouping_verdict(g, groups, fs, freqs, label,
                               control=dataclasses.replace(cfg.control, normalized=normalized),
                               primary=args._primary,
                               duration=cfg.control.duration_s or np.inf)
    res = verdict.result
    fine = grouping_margin(g, groups, fs, full_band(fs, g.shape[-1]), normalized=normalized)
    png = Path(args.plot) if args.plot else Path(args.paths).with_suffix(".margin.png")
    wrote = plot_margin({f"{len(groups)} group(s)": fine}, _shade(freqs, fs, g.shape[-1]), png,
                        title=f"convergence margin, {g.shape[0]} mics x {g.shape[1]} sources, "
                              f"{len(groups)} group(s); band in use {label}")
    if args.json:
        d = res.to_dict()
        d["band"] = label
        d["full_band"] = {"frequency_hz": fine.frequency_hz, "margin": fine.margin}
        d["verdict"], d["verdict_text"] = verdict.kind, verdict.text
        print(json.dumps(to_jsonable(d), indent=1))
        return 1 if verdict.refused else 0
    print(f"groups check: {args.paths}, {g.shape[0]} mics x {g.shape[1]} sources, "
          f"{len(groups)} group(s), band {label} ({len(freqs)} frequencies)")
    print(f"{'group':>5}  {'mics':<24} {'sources':<24} {'dominance worst':>15} "
          f"{'median':>7}")
    dmin = res.dominance.min(axis=0)
    dmed = np.median(res.dominance, axis=0)
    for k, (m, s) in enumerate(groups):
        print(f"{k + 1:>5}  {_ranges(m):<24.24} {_ranges(s):<24.24} {dmin[k]:>15.3f} "
              f"{dmed[k]:>7.3f}")
    print(f"band {label}: {describe(res)}")
    print(f"0-{fs / 2:g} Hz: {describe(fine)}")
    print(f"grouping: {verdict.text}")
    if wrote:
        print(f"wrote {png}")
    return 1 if verdict.refused else 0


def cmd_suggest(args) -> int:
    """``bpc-rt groups suggest``: search, print the candidates and the YAML block."""
    from ..progress import Progress
    g, fs, groups, freqs, label, normalized, meta = _setup(args)
    mp = np.asarray(meta["mic_positions_m"]) if "mic_positions_m" in meta else None
    sp = np.asarray(meta["source_positions_m"]) if "source_positions_m" in meta else None
    bar = Progress("groups suggest: searching", 1.0)
    res = suggest_groups(g, fs, freqs, args.groups, max_size=args.max_size, current=groups,
                         mic_positions=mp, source_positions=sp, normalized=normalized,
                         progress=lambda a, b: bar.update(a / b))
    bar.close()
    print(f"groups suggest: {g.shape[0]} mics x {g.shape[1]} sources into {args.groups} "
          f"group(s) of at most {args.max_size or 'any size'}, band {label}; "
          f"{res.evaluations} margins evaluated in {res.seconds:.1f} s")
    print("worst margin over the band, and where:")
    for c in res.references:
        print(f"  {c.result.worst:+.4f} at {c.result.worst_hz:7.1f} Hz  {c.name}")
    for c in res.candidates:
        print(f"  {c.result.worst:+.4f} at {c.result.worst_hz:7.1f} Hz  {c.name}")
    b = res.best
    if not res.stable:
        print(f"no stable {args.groups}-group split among the {len(res.candidates)} found "
              f"(best {b.result.worst:+.4f} at {b.result.worst_hz:.1f} Hz); try fewer groups "
              f"or a larger --max-size")
        return 1
    print(f"best: {b.name}, worst margin {b.result.worst:+.3g} at {b.result.worst_hz:.1f} Hz")
    print(f"to keep the current grouping's convergence speed, scale control.step by "
          f"{step_scale(g, groups, b.groups):.3g} (the normalised step divides by the "
          f"power summed over a group; see docs/grouping.md)")
    print(groups_yaml(b.groups))
    return 0
