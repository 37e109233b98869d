"""Will this grouping converge? The convergence margin of a decentralised FXLMS.

A set of block-diagonal sub-controllers is one FXLMS whose path model is the
identified paths masked to the groups, ``G_bd`` (Epain & Friot, section 4.1,
citing Leboucher). In the slow-adaptation limit the control filters' response
at a frequency ``f`` moves as ``dW/dt = -D G_bd(f)^H (d + G(f) W)``, where ``G``
is the true (here: the full identified) path matrix and ``D`` the step of each
source's group (normalised: ``alpha / P_g``). The loop converges at ``f`` if
and only if every eigenvalue of ``D G_bd(f)^H G(f)`` has a positive real part,
whatever the step (a smaller step only slows it down). The **margin** at ``f``
is the smallest real part divided by the largest: positive and the grouping
converges there, negative and no step can make it converge. Leakage adds
``beta'`` to every real part; it is left out, so the margin errs on the safe side.

The block-diagonal dominance ratio of a group (Feingold & Varga's sense) is
``sigma_min(G_gg) / sum_{h != g} (||G_gh|| + ||G_hg||) / 2`` at each frequency
(``||.||`` the spectral norm): above 1 for every group is sufficient for
convergence, not necessary; the margin is the exact test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GroupingError

__all__ = ["MarginResult", "band_of_signal", "describe", "dominance", "frequency_response",
           "full_band", "grouping_margin", "group_steps", "growth_rate", "identify_summary",
           "margin_spectrum", "require_convergent"]


def frequency_response(g_hat: np.ndarray, freqs, fs: float) -> np.ndarray:
    """G(f) of FIR paths at arbitrary frequencies (a direct DFT).

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
    freqs : (F,) array of Hz
    fs : float

    Returns
    -------
    G : (F, M, J) complex ndarray
    """
    freqs = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
    n = np.arange(g_hat.shape[-1])
    e = np.exp(-2j * np.pi * np.outer(n, freqs) / fs)            # (I, F)
    # one (M J, I) x (I, F) product: the broadcast matmul's first call took 0.2-0.5 s
    # starting BLAS threads at every start of `control`; the same numbers
    g = np.asarray(g_hat, dtype=np.float64)
    return np.moveaxis(np.tensordot(g, e, axes=(2, 0)), -1, 0)


def _mask(groups, M: int, J: int) -> np.ndarray:
    mask = np.zeros((M, J), bool)
    for m, s in groups:
        mask[np.ix_(list(m), list(s))] = True
    return mask


def group_steps(g_hat: np.ndarray, groups) -> np.ndarray:
    """The normalised step of each source's group, ``1 / sum_{(m,j) in g} ||g_hat[m,j]||^2``.

    Returns
    -------
    steps : (J,) ndarray, relative (only their ratios matter to the margin)
    """
    d = np.zeros(g_hat.shape[1])
    for m, s in groups:
        p = float(np.sum(g_hat[np.ix_(list(m), list(s))] ** 2))
        d[list(s)] = 1.0 / max(p, 1e-300)
    return d / d.max()


def margin_spectrum(G: np.ndarray, groups, steps=None) -> tuple[np.ndarray, np.ndarray]:
    """The margin at each frequency, and the eigenvalues it comes from.

    Parameters
    ----------
    G : (F, M, J) complex ndarray
        The full path matrix at each frequency.
    groups : sequence of ((mics,), (sources,)), 0-based
    steps : (J,) ndarray or None
        Step of each source (``D``); None: the same for all.

    Returns
    -------
    margin : (F,) ndarray, min Re(lambda) / max Re(lambda) of D G_bd^H G
    eig : (F, J) complex ndarray
    """
    mask = _mask(groups, G.shape[1], G.shape[2])
    A = np.conj(np.swapaxes(G * mask, 1, 2)) @ G                  # (F, J, J)
    if steps is not None:
        A = np.asarray(steps)[None, :, None] * A
    eig = np.linalg.eigvals(A)
    re = eig.real
    top = re.max(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = np.where(top > 0, re.min(axis=1) / np.where(top > 0, top, 1.0), -1.0)
    return margin, eig


def dominance(G: np.ndarray, groups) -> np.ndarray:
    """Block-diagonal dominance ratio of each group at each frequency.

    Returns
    -------
    ratio : (F, N) ndarray; inf where a group has no neighbour
    """
    F = G.shape[0]
    N = len(groups)
    idx = [(list(m), list(s)) for m, s in groups]
    smin = np.zeros((F, N))
    off = np.zeros((F, N, N))
    for a, (ma, sa) in enumerate(idx):
        smin[:, a] = np.linalg.svd(G[:, ma][:, :, sa], compute_uv=False).min(axis=1)
        for b, (_, sb) in enumerate(idx):
            if a != b:
                off[:, a, b] = np.linalg.svd(G[:, ma][:, :, sb], compute_uv=False).max(axis=1)
    coupling = 0.5 * (off.sum(axis=2) + off.sum(axis=1))
    with np.errstate(divide="ignore"):
        return np.where(coupling > 0, smin / np.where(coupling > 0, coupling, 1.0), np.inf)


def band_of_signal(primary, fs: float, *, n_freqs: int = 256, floor_db: float = 30.0):
    """The frequencies the primary signal puts power in (Hz).

    A tone: its frequency. A table (noise, WAV): the Welch bins within
    ``floor_db`` of the spectrum's peak, at most ``n_freqs`` of them (evenly
    thinned), DC left out.

    Returns
    -------
    freqs : (F,) ndarray, Hz
    label : str
    """
    if primary.is_tone:
        return np.array([primary.frequency_hz]), f"{primary.frequency_hz:g} Hz"
    from ..metrics import welch_psd     # numpy only: scipy.signal takes ~1 s to import
    x = primary.table
    nper = int(min(len(x), 1024))
    f, p = welch_psd(x, fs, nper)
    keep = (p >= p.max() * 10.0 ** (-floor_db / 10.0)) & (f > 0)
    f = f[keep]
    if len(f) == 0:
        return np.array([fs / 4]), "no significant band"
    if len(f) > n_freqs:
        f = f[np.linspace(0, len(f) - 1, n_freqs).round().astype(int)]
    return f, f"{f.min():.0f}-{f.max():.0f} Hz"


@dataclass(frozen=True)
class MarginResult:
    """The margin of a grouping over a band.

    Attributes
    ----------
    frequency_hz : (F,) ndarray
    margin : (F,) ndarray
    dominance : (F, N) ndarray
    groups : tuple of ((mics,), (sources,)), 0-based
    """
    frequency_hz: np.ndarray
    margin: np.ndarray
    dominance: np.ndarray
    groups: tuple

    @property
    def worst(self) -> float:
        return float(self.margin.min())

    @property
    def worst_hz(self) -> float:
        return float(self.frequency_hz[np.argmin(self.margin)])

    @property
    def stable(self) -> bool:
        return self.worst > 0.0

    @property
    def negative_hz(self) -> np.ndarray:
        return self.frequency_hz[self.margin <= 0.0]

    def to_dict(self) -> dict:
        """The JSON face (channels from 1)."""
        neg = self.negative_hz
        return {
            "groups": [[[int(v) + 1 for v in m], [int(v) + 1 for v in s]]
                       for m, s in self.groups],
            "worst_margin": self.worst, "worst_hz": self.worst_hz, "stable": self.stable,
            "negative_hz": neg, "negative_bands_hz": _bands(neg, self.frequency_hz),
            "dominance_worst": self.dominance.min(axis=0),
            "dominance_median": np.median(self.dominance, axis=0),
            "frequency_hz": self.frequency_hz, "margin": self.margin,
        }


def _bands(neg: np.ndarray, freqs: np.ndarray) -> list:
    """Runs of consecutive grid frequencies, as [low, high] pairs."""
    if len(neg) == 0:
        return []
    pos = np.searchsorted(freqs, neg)
    out, start = [], 0
    for k in range(1, len(pos) + 1):
        if k == len(pos) or pos[k] != pos[k - 1] + 1:
            out.append([float(neg[start]), float(neg[k - 1])])
            start = k
    return out


def grouping_margin(g_hat: np.ndarray, groups, fs: float, freqs, *,
                    normalized: bool = True) -> MarginResult:
    """The margin and the dominance of ``groups`` at ``freqs``.

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
        The identified paths (the model is these masked to the groups).
    groups : sequence of ((mics,), (sources,)), 0-based
    fs : float
    freqs : (F,) array of Hz, sorted
    normalized : bool, keyword-only
        Weigh each group by its normalised step (``control.normalized``).
    """
    freqs = np.sort(np.atleast_1d(np.asarray(freqs, dtype=np.float64)))
    groups = tuple((tuple(int(v) for v in m), tuple(int(v) for v in s)) for m, s in groups)
    G = frequency_response(g_hat, freqs, fs)
    steps = group_steps(g_hat, groups) if normalized else None
    margin, _ = margin_spectrum(G, groups, steps)
    return MarginResult(frequency_hz=freqs, margin=margin, dominance=dominance(G, groups),
                        groups=groups)


def full_band(fs: float, n_taps: int, fmax: float | None = None) -> np.ndarray:
    """A frequency grid from 0 to ``fmax`` (default fs/2) as fine as the paths resolve."""
    n = int(2 ** np.ceil(np.log2(max(2 * n_taps, 64))))
    f = np.arange(n // 2 + 1) * fs / n
    return f[f <= (fs / 2 if fmax is None else fmax) + 1e-9]


def describe(res: MarginResult) -> str:
    """One line: worst margin, where, and the negative bands."""
    bands = _bands(res.negative_hz, res.frequency_hz)
    txt = (f"margin worst {res.worst:+.3g} at {res.worst_hz:.1f} Hz; dominance worst "
           + ", ".join(f"{v:.3g}" for v in res.dominance.min(axis=0)))
    if bands:
        shown = ", ".join(f"{a:.0f}-{b:.0f}" if b > a else f"{a:.0f}" for a, b in bands[:6])
        txt += f"; negative at {shown} Hz" + (" ..." if len(bands) > 6 else "")
    return txt


@dataclass
class Verdict:
    """One rule for a grouping, said in the same words by ``identify``, ``groups check``
    and ``control``: the margin over the band, and, where it is negative, how fast the
    worst mode grows at this step, leakage and signal power against the run's adapting
    time. ``kind``: ``stable``; ``leaky`` (negative, but the leakage outweighs the
    growth) and ``slow`` (it grows slower than the run adapts): control runs it;
    ``diverges``: control refuses it (unless --force)."""
    result: MarginResult
    kind: str
    efold_s: float
    adapt_s: float
    text: str

    @property
    def refused(self) -> bool:
        return self.kind == "diverges"


def grouping_verdict(g_hat: np.ndarray, groups, fs: float, freqs, label: str, *, control,
                     primary, duration: float) -> Verdict:
    """The :class:`Verdict` of ``groups`` over ``freqs`` for a run of ``duration`` s
    (``inf``: until stopped) with ``control``'s step, leakage and filter length."""
    c = control
    freqs = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
    res = grouping_margin(g_hat, groups, fs, freqs, normalized=c.normalized)
    adapt = max(duration - c.off_s - c.fade_s, 0.0)
    head = (f"{len(groups)} group(s) on {label}: margin {res.worst:+.3g} at "
            f"{res.worst_hz:.1f} Hz")
    if res.stable:
        return Verdict(res, "stable", np.inf, adapt, f"{head}: stable")
    frac = 1.0 if primary.is_tone else (len(freqs) * _bin(freqs, fs)) / (fs / 2)
    rate = growth_rate(g_hat, groups, fs, freqs, ref_power=primary.power,
                       tone=primary.is_tone, band_fraction=min(frac, 1.0), step=c.step,
                       leakage=c.leakage, n_taps=c.filter_taps, normalized=c.normalized)
    worst = float(rate.max())
    efold = np.inf if worst <= 0 else 1.0 / worst
    head += (" (an eigenvalue of G_bd^H G with a negative real part: no step fixes it)")
    if not np.isfinite(efold):
        return Verdict(res, "leaky", efold, adapt,
                       f"{head}, but the leakage ({c.leakage:g}) outweighs that mode's growth "
                       f"at this step and signal power, by the linear estimate: control "
                       f"runs it")
    head += f", a mode grows e-fold every {efold:.3g} s"
    run = "an endless run's" if not np.isfinite(adapt) else f"the run's {adapt:g} s of"
    if efold > adapt:
        return Verdict(res, "slow", efold, adapt,
                       f"{head}, slower than {run} adaptation: control runs it (a longer "
                       f"run diverges)")
    return Verdict(res, "diverges", efold, adapt,
                   f"{head}, within {run} adaptation: it diverges, and control refuses it; "
                   f"try `bpc-rt groups suggest --groups {len(groups)}`, or --force")


def run_verdict(cfg, g_hat: np.ndarray, plan, primary, *, duration: float) -> Verdict:
    """:func:`grouping_verdict` of a config's run (its grouping, signal band, control)."""
    freqs, label = band_of_signal(primary, plan.fs)
    return grouping_verdict(g_hat, plan.groups, plan.fs, freqs, label, control=cfg.control,
                            primary=primary, duration=duration)


def require_convergent(cfg, g_hat: np.ndarray, plan, primary, *, duration: float,
                       force: bool = False, out=None) -> Verdict:
    """Refuse, before the stream starts, a grouping that diverges on this signal
    (:func:`grouping_verdict`): :class:`GroupingError` unless ``force``; a negative
    margin that control runs anyway is said through ``out``."""
    out = out or (lambda s: None)
    v = run_verdict(cfg, g_hat, plan, primary, duration=duration)
    if v.kind == "stable":
        return v
    if v.refused and not force:
        raise GroupingError(v.text)
    out(("WARNING (--force): " if v.refused else "warning: ") + v.text)
    return v


def _bin(freqs: np.ndarray, fs: float) -> float:
    return float(np.median(np.diff(freqs))) if len(freqs) > 1 else fs / 2


def growth_rate(g_hat: np.ndarray, groups, fs: float, freqs, *, ref_power: float,
                tone: bool, band_fraction: float = 1.0, step: float, leakage: float,
                n_taps: int, normalized: bool = True) -> np.ndarray:
    """The fastest growth (or slowest decay) of the weights at each frequency, 1/s.

    The mean FXLMS update per sample is ``W <- W - mu_g (c(f) G_bd^H G + beta') W``
    on the filters' response at ``f``, with ``c`` the filtered-reference power
    the ``L`` taps see there: ``P_x L / 2`` for a tone, the power density
    ``P_x / band_fraction`` for white noise filling ``band_fraction`` of 0-fs/2.
    Normalised, ``mu_g = alpha / (L P_x sum_{(m,j) in g} ||g_hat[m,j]||^2)``.

    Returns
    -------
    rate : (F,) ndarray; > 0 where a mode grows, e-fold time ``1 / rate`` s
    """
    freqs = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
    groups = tuple((tuple(m), tuple(s)) for m, s in groups)
    G = frequency_response(g_hat, freqs, fs)
    mask = _mask(groups, G.shape[1], G.shape[2])
    A = np.conj(np.swapaxes(G * mask, 1, 2)) @ G
    c = ref_power * n_taps / 2.0 if tone else ref_power / max(band_fraction, 1e-9)
    mu = np.full(g_hat.shape[1], float(step))
    if normalized:
        for m, s in groups:
            p = n_taps * ref_power * float(np.sum(g_hat[np.ix_(list(m), list(s))] ** 2))
            mu[list(s)] = step / max(p, 1e-300)
    eye = np.eye(A.shape[1])[None]
    eig = np.linalg.eigvals(mu[None, :, None] * (c * A + leakage * eye))
    return -eig.real.min(axis=1) * fs


def identify_summary(cfg, g_hat: np.ndarray, plan) -> tuple[dict, MarginResult, str]:
    """The configured grouping's verdict for ``bpc-rt identify``'s report and plot (the
    rule control applies, for a run of ``control.duration_s``).

    Returns
    -------
    report : dict, the band in use and the whole 0-fs/2
    fine : MarginResult on 0-fs/2 (for the plot)
    line : str, one line for the log
    """
    from ..signals import make_primary
    primary = make_primary(cfg.signal, plan.fs)
    dur = cfg.control.duration_s or np.inf
    v = run_verdict(cfg, g_hat, plan, primary, duration=dur)
    fine = grouping_margin(g_hat, plan.groups, plan.fs, full_band(plan.fs, g_hat.shape[-1]),
                           normalized=cfg.control.normalized)
    rep = {"band": band_of_signal(primary, plan.fs)[1], **v.result.to_dict(),
           "verdict": v.kind, "verdict_text": v.text, "full_band": fine.to_dict()}
    line = f"grouping: {v.text}; {describe(v.result)}"
    return rep, fine, line
