"""Pictures of a run: what a person tuning a rig looks at first.

``plot_control_report(report, path)`` draws a control report (the dict that
``bpc-rt control --report`` writes) as one PNG: the attenuation over time
(headline and per mic, trips marked), the output peak and step, per-mic and
per-interior-mic bars at the end, a mic-by-time map, and, for noise, the
spectra with control off and on with the Dirichlet eigenfrequencies marked.

The panels are also drawn by functions of their own (``draw_history``,
``draw_output``, ``draw_bars``, ``draw_history_map``, ``draw_attenuation_spectrum``,
``draw_psd``, ``mark_eigenfrequencies``, ``mark_trips``), each on an axes the
caller owns, so other modes (``simulate time``, ``reproduce``) can compose
their own figures from the same pieces. Every panel reads in grey scale:
series differ by line style and marker, not only by colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_control_report", "control_figure", "draw_history", "draw_output", "draw_bars",
           "draw_history_map", "draw_attenuation_spectrum", "draw_psd",
           "mark_eigenfrequencies", "mark_trips", "eigenfrequencies_for", "figure_title",
           "INTERIOR_STYLES", "write_control_plot"]

# one style per interior mic, distinguishable without colour
INTERIOR_STYLES = [dict(ls="--", marker="o"), dict(ls="-.", marker="^"),
                   dict(ls=":", marker="s"), dict(ls=(0, (5, 1, 1, 1)), marker="D"),
                   dict(ls=(0, (1, 1)), marker="v"), dict(ls=(0, (3, 2)), marker="P")]
_INT_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive"]


def _arr(v, ndim=1) -> np.ndarray:
    """A JSON list (None for NaN) as a float array of ``ndim`` dimensions."""
    if v is None:
        return np.zeros((0,) * ndim)
    a = np.array([[np.nan if x is None else x for x in row] for row in v] if ndim == 2
                 else [np.nan if x is None else x for x in v], dtype=float)
    return a.reshape((0,) * ndim) if a.size == 0 else a


def _istyle(k: int) -> dict:
    s = dict(INTERIOR_STYLES[k % len(INTERIOR_STYLES)])
    s["color"] = _INT_COLOURS[k % len(_INT_COLOURS)]
    return s


def eigenfrequencies_for(*, radius: float, c: float, f_max: float):
    """(frequencies (K,) Hz, orders (K,)) of the Dirichlet sphere of ``radius`` m."""
    from .acoustics import sphere_eigenfrequencies
    f, n = sphere_eigenfrequencies(radius, c, f_max, with_order=True)
    return np.asarray(f, dtype=float), np.asarray(n, dtype=int)


def mark_trips(ax, trips, *, label: bool = True) -> None:
    """Vertical dash-dot lines at each trip's ``t_s``, numbered T1, T2, ..."""
    for k, t in enumerate(trips or []):
        ts = t.get("t_s")
        if ts is None:
            continue
        ax.axvline(ts, color="tab:red", ls="-.", lw=1.6, zorder=5,
                   label="trip" if (label and k == 0) else None)
        if label:
            code = f" (code {t['code']})" if t.get("code") is not None else ""
            ax.annotate(f"T{k + 1}{code}", xy=(ts, 1.0),
                        xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", fontsize=8, color="tab:red",
                        fontweight="bold")


def mark_eigenfrequencies(ax, freqs, orders=None, *, annotate: bool = True) -> None:
    """Dotted vertical lines at the Dirichlet eigenfrequencies (order 0 heavier).

    Parameters
    ----------
    freqs : (K,) array_like
        Hz.
    orders : (K,) array_like of int, optional
        The spherical Bessel order of each; order 0 is the only one a mic at
        the centre sees, so it is drawn heavier.
    """
    freqs = np.asarray(freqs, dtype=float)
    orders = np.zeros(len(freqs), int) if orders is None else np.asarray(orders)
    for k, (f, n) in enumerate(zip(freqs, orders, strict=True)):
        ax.axvline(f, color="0.25", ls=":", lw=1.8 if n == 0 else 0.9, zorder=1,
                   label="Dirichlet eigenfrequency" if k == 0 else None)
        if annotate:
            ax.annotate(f"{f:.0f} Hz (n={n})", xy=(f, 0.02), xycoords=("data", "axes fraction"),
                        rotation=90, fontsize=7, color="0.25", xytext=(2, 0),
                        textcoords="offset points", va="bottom")


def draw_history(ax, hist: dict, *, interior_names=(), trips=(), headline_label=None,
                 ylabel="attenuation (dB)") -> None:
    """The per-second attenuation: every mic thin grey, the headline bold, interior styled.

    ``hist`` is a report's ``history``: ``t_s`` (T,), ``mics_db`` (T,),
    ``per_mic_db`` (T, M), ``interior_db`` (T, Q).
    """
    t = _arr(hist.get("t_s"))
    per = _arr(hist.get("per_mic_db"), 2)
    if per.size and per.shape[0] == len(t):
        for m in range(per.shape[1]):
            ax.plot(t, per[:, m], color="0.7", lw=0.6, zorder=2,
                    label="each error mic" if m == 0 else None)
        lo, hi = np.nanmin(per, axis=1), np.nanmax(per, axis=1)
        ax.fill_between(t, lo, hi, color="0.85", zorder=1, label="error-mic range")
    ax.plot(t, _arr(hist.get("mics_db")), color="k", lw=2.2, zorder=4,
            label=headline_label or "error mics (broadband, summed)")
    inter = _arr(hist.get("interior_db"), 2)
    if inter.size and inter.shape[0] == len(t):
        every = max(1, len(t) // 12)
        for q in range(inter.shape[1]):
            name = interior_names[q] if q < len(interior_names) else f"interior {q + 1}"
            ax.plot(t, inter[:, q], lw=1.4, markevery=every, ms=5, zorder=3,
                    label=f"interior: {name}", **_istyle(q))
    ax.axhline(0.0, color="k", lw=0.7)
    mark_trips(ax, trips)
    ax.set_xlim(left=0.0)
    ax.set_xlabel("stream time since start (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, ncol=2)


def draw_output(ax, hist: dict, *, trips=(), limit=None) -> None:
    """Output peak (left, log) and step in force (right) over time."""
    t = _arr(hist.get("t_s"))
    peak = _arr(hist.get("output_peak"))
    ax.semilogy(t, np.maximum(peak, 1e-6), color="k", lw=1.4, label="output peak")
    if limit is not None:
        ax.axhline(limit, color="0.3", ls="--", lw=0.9, label=f"output limit {limit:g}")
    ax.set_ylabel("output peak\n(full scale)")
    ax.set_xlabel("stream time since start (s)")
    ax.grid(True, alpha=0.3)
    step = _arr(hist.get("step"))
    lines = ax.get_legend_handles_labels()
    if step.size == len(t) and step.size:
        a2 = ax.twinx()
        a2.step(t, step, where="post", color="tab:green", ls="--", lw=1.2, label="step in force")
        a2.set_ylabel("step (normalised)")
        h2 = a2.get_legend_handles_labels()
        lines = (lines[0] + h2[0], lines[1] + h2[1])
    mark_trips(ax, trips, label=False)
    ax.legend(*lines, loc="lower right", fontsize=8, ncol=3)


def draw_bars(ax, mics_db, interior_db=(), interior_names=(), *, tone=None,
              headline=None, ylabel="attenuation at the end (dB)",
              higher_is_better: bool = True) -> None:
    """Bars per error mic (1..M) then hatched bars per interior mic; worst mic named.

    Parameters
    ----------
    mics_db : (M,) array_like
    interior_db : (Q,) array_like
    tone : dict, optional
        A report's ``tone``: its per-mic lock-in values are drawn as markers.
    """
    a = _arr(mics_db)
    q = _arr(interior_db)
    m_x = np.arange(1, len(a) + 1)
    ax.bar(m_x, a, color="0.55", edgecolor="k", lw=0.4, label="error mic (broadband)")
    q_x = len(a) + 1.5 + np.arange(len(q))
    for k, v in enumerate(q):
        ax.bar(q_x[k], v, color="white", edgecolor="k", hatch="//", lw=0.8,
               label="interior mic" if k == 0 else None)
    if tone:
        ta = _arr(tone.get("attenuation_mics_db"))
        ti = _arr(tone.get("attenuation_interior_db"))
        ax.plot(np.r_[m_x[:len(ta)], q_x[:len(ti)]], np.r_[ta, ti], "kD", ms=4, mfc="white",
                ls="none", label=f"at {tone.get('frequency_hz', 0):g} Hz (lock-in)")
    if headline is not None:
        ax.axhline(headline, color="k", ls="--", lw=1.0, label=f"headline {headline:.1f} dB")
    if a.size and np.isfinite(a).any():
        w = int(np.nanargmin(a) if higher_is_better else np.nanargmax(a))
        ax.bar(m_x[w], a[w], color="k", edgecolor="k", lw=0.4,
               label=f"worst: mic {w + 1}, {a[w]:.1f} dB")
    ticks = list(m_x[::max(1, len(a) // 15)]) + list(q_x)
    names = [str(x) for x in m_x[::max(1, len(a) // 15)]] + \
        [interior_names[k] if k < len(interior_names) else f"int {k + 1}" for k in range(len(q))]
    ax.set_xticks(ticks)
    ax.set_xticklabels(names, rotation=0, fontsize=8)
    for lab in ax.get_xticklabels()[len(ticks) - len(q):]:
        lab.set_rotation(30)
    ax.axhline(0.0, color="k", lw=0.7)
    ax.set_xlabel("error mic number | interior mic")
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)


def draw_history_map(fig, ax, hist: dict, *, trips=(), label="attenuation (dB)") -> None:
    """Per-mic attenuation as a mic-by-time image (one row per mic, grey-scale friendly)."""
    t = _arr(hist.get("t_s"))
    per = _arr(hist.get("per_mic_db"), 2)
    if not per.size or per.shape[0] != len(t):
        ax.set_axis_off()
        return
    dt = float(hist.get("every_s") or (t[1] - t[0] if len(t) > 1 else 1.0))
    ext = (t[0] - dt / 2, t[-1] + dt / 2, per.shape[1] + 0.5, 0.5)
    im = ax.imshow(per.T, aspect="auto", extent=ext, cmap="cividis", interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label)
    mark_trips(ax, trips, label=False)
    ax.set_xlabel("stream time since start (s)")
    ax.set_ylabel("error mic number")


def draw_attenuation_spectrum(ax, spec: dict, *, interior_names=(), eig=None,
                              ylabel="attenuation (dB)",
                              title="attenuation against frequency (Welch, off / on)") -> None:
    """Attenuation against frequency: error-mic mean and each interior mic."""
    f = _arr(spec.get("frequency_hz"))
    ax.plot(f, _arr(spec.get("attenuation_mics_db")), color="k", lw=2.0,
            label="error mics (mean)")
    inter = _arr(spec.get("attenuation_interior_db"), 2)
    every = max(1, len(f) // 16)
    for q in range(inter.shape[0]):
        name = interior_names[q] if q < len(interior_names) else f"interior {q + 1}"
        ax.plot(f, inter[q], lw=1.3, markevery=every, ms=4, label=f"interior: {name}",
                **_istyle(q))
    if eig is not None:
        mark_eigenfrequencies(ax, *eig)
    ax.axhline(0.0, color="k", lw=0.7)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)


def draw_psd(ax, spec: dict, *, interior_names=(), eig=None, off="off", on="on",
             title="spectra with control off (solid) and on (dashed)") -> None:
    """Power spectral density with control off (solid) and on (dashed)."""
    f = _arr(spec.get("frequency_hz"))

    def db(p):
        return 10 * np.log10(np.maximum(_arr(p), 1e-30))

    ax.plot(f, db(spec.get("psd_off_mics")), color="k", ls="-", lw=1.6,
            label=f"error mics, {off}")
    ax.plot(f, db(spec.get("psd_on_mics")), color="k", ls="--", lw=1.6,
            label=f"error mics, {on}")
    off_i = _arr(spec.get("psd_off_interior"), 2)
    on_i = _arr(spec.get("psd_on_interior"), 2)
    every = max(1, len(f) // 16)
    for q in range(off_i.shape[0]):
        name = interior_names[q] if q < len(interior_names) else f"interior {q + 1}"
        st = _istyle(q)
        ax.plot(f, 10 * np.log10(np.maximum(off_i[q], 1e-30)), color=st["color"], ls="-",
                marker=st["marker"], mfc="none", markevery=every, ms=4, lw=0.9,
                label=f"{name}, {off}")
        ax.plot(f, 10 * np.log10(np.maximum(on_i[q], 1e-30)), color=st["color"], ls="--",
                marker=st["marker"], markevery=every, ms=4, lw=0.9, label=f"{name}, {on}")
    if eig is not None:
        mark_eigenfrequencies(ax, *eig, annotate=False)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel(f"PSD (dB re {spec.get('psd_unit', 'FS^2/Hz').split(' (')[0]})")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=7, ncol=2)


def figure_title(report: dict, *, what: str = "bpc-rt control",
                 headline: str = "headline", headline_sign: float = 1.0) -> str:
    """Two lines: what was run, and how it ended (``headline``: the name of the
    error-mic figure, ``headline_sign``: -1 to show attenuation as an error)."""
    ch = report.get("channels") or {}
    n_m = len(report.get("attenuation_mics_db") or [])
    n_s = len((ch.get("outputs") or {}).get("sources") or []) or "?"
    groups = report.get("groups") or []
    bk = report.get("backend") or {}
    be = bk.get("backend", "?")
    if be == "loopback" and bk.get("paced") is False and report.get("wall_s"):
        be += (f" (unpaced: {report.get('stream_s', 0):.0f} s of stream in "
               f"{report['wall_s']:.0f} s)")
    l1 = (f"{what}: {report.get('signal', '?')}; {n_m} mics x {n_s} sources in "
          f"{len(groups)} group(s), fs {report.get('fs', 0):g} Hz, block "
          f"{report.get('block', '?')}, L={report.get('filter_taps', '?')}, step "
          f"{report.get('step', '?')}, {be}")
    head = report.get("mean_attenuation_mics_db")
    oc = report.get("outcome", "?")
    why = report.get("outcome_reason")
    l2 = (f"outcome: {oc.upper()}" + (f" ({why})" if why else "")
          + (f"; {headline} {headline_sign * head:.1f} dB at the error mics"
             if head is not None else "")
          + f"; {report.get('duration_s', 0):.0f} s, xruns {report.get('xruns', 0)}, "
          f"{len(report.get('trips') or [])} trip(s); {report.get('date', '')}")
    if len(l2) > 150:
        l2 = l2[:147] + "..."
    return l1 + "\n" + l2


def _grid(plt, spec, radius, c):
    """A report figure's grid (history, output, bars and map, spectra when there are) and
    the eigenfrequencies to mark on its spectra (None without a geometry)."""
    rows = [3.2, 1.3, 3.0] + ([3.2] if spec else [])
    fig = plt.figure(figsize=(14, sum(rows) + 1.2), dpi=90)
    gs = fig.add_gridspec(len(rows), 2, height_ratios=rows)
    eig = None
    f = _arr((spec or {}).get("frequency_hz"))
    if spec and radius and c and f.size:
        eig = eigenfrequencies_for(radius=radius, c=c, f_max=float(f.max()))
    return fig, gs, eig


def control_figure(report: dict, *, radius: float | None = None, c: float | None = None,
                   output_limit: float | None = None, what: str = "bpc-rt control"):
    """The matplotlib figure of a control report (see ``plot_control_report``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .store import to_jsonable
    report = to_jsonable(report)     # arrays as lists, NaN as None: one shape to read
    if report.get("mode") == "reproduce":
        return _reproduction_figure(report, radius=radius, c=c, output_limit=output_limit)
    hist = report.get("history") or {}
    trips = report.get("trips") or []
    names = report.get("interior_mic_names") or []
    spec = report.get("spectrum")
    fig, gs, eig = _grid(plt, spec, radius, c)
    ax_t = fig.add_subplot(gs[0, :])
    draw_history(ax_t, hist, interior_names=names, trips=trips)
    ax_t.set_title("attenuation over time, control off / on per second (broadband power)")
    fx = report.get("first_xrun") or {}
    if fx.get("t_s") is not None:
        ax_t.axvline(fx["t_s"], color="0.2", ls=(0, (1, 2)), lw=1.4,
                     label=f"first xrun ({report.get('xruns', '?')} in all)")
        ax_t.legend(loc="lower right", fontsize=8, ncol=2)
    ax_o = fig.add_subplot(gs[1, :], sharex=ax_t)
    draw_output(ax_o, hist, trips=trips, limit=output_limit)
    ax_b = fig.add_subplot(gs[2, 0])
    draw_bars(ax_b, report.get("attenuation_mics_db"), report.get("attenuation_interior_db"),
              names, tone=report.get("tone"), headline=report.get("mean_attenuation_mics_db"))
    ax_b.set_title(f"at the end (last {report.get('on_window_s', 0):.3g} s against control off)")
    ax_m = fig.add_subplot(gs[2, 1])
    draw_history_map(fig, ax_m, hist, trips=trips)
    ax_m.set_title("per-mic attenuation over time (which mic is the weak one)")
    if spec:
        ax_s = fig.add_subplot(gs[3, 0])
        draw_attenuation_spectrum(ax_s, spec, interior_names=names, eig=eig)
        ax_p = fig.add_subplot(gs[3, 1], sharex=ax_s)
        draw_psd(ax_p, spec, interior_names=names, eig=eig)
    fig.suptitle(figure_title(report, what=what), fontsize=10)
    fig.tight_layout()
    return fig


def _negated(d: dict, keys) -> dict:
    """``d`` with the listed entries sign-flipped (attenuation -> reproduction error)."""
    out = dict(d)
    for k in keys:
        if out.get(k) is not None:
            out[k] = (-np.asarray(_arr(out[k], np.ndim(out[k]) or 1))).tolist()
    return out


def _reproduction_figure(report: dict, *, radius=None, c=None, output_limit=None):
    """A reproduce report's figure: E = 10 log10(|p - p_target|^2 / |p_target|^2), lower is
    better, over time, per mic, over frequency; the target's and the error's spectra."""
    import matplotlib.pyplot as plt
    hist = _negated(report.get("history") or {}, ("mics_db", "per_mic_db", "interior_db"))
    trips = report.get("trips") or []
    names = report.get("interior_mic_names") or []
    spec = report.get("spectrum")
    fig, gs, eig = _grid(plt, spec, radius, c)
    lab = "reproduction error E (dB)"
    ax_t = fig.add_subplot(gs[0, :])
    draw_history(ax_t, hist, interior_names=names, trips=trips, ylabel=lab,
                 headline_label="error mics (broadband, summed)")
    ax_t.legend(loc="upper right", fontsize=8, ncol=2)
    ax_t.set_title("reproduction error over time, |p - target|^2 / |target|^2 per second "
                   "(lower is better)")
    ax_o = fig.add_subplot(gs[1, :], sharex=ax_t)
    draw_output(ax_o, hist, trips=trips, limit=output_limit)
    inner = report.get("reproduction_error_interior_db") or {}
    ax_b = fig.add_subplot(gs[2, 0])
    draw_bars(ax_b, report.get("reproduction_error_mics_db") or [],
              [inner[n] for n in names if n in inner], names,
              headline=report.get("mean_reproduction_error_mics_db"), ylabel=lab,
              higher_is_better=False)
    ax_b.set_title(f"at the end (last {report.get('on_window_s', 0):.3g} s)")
    ax_m = fig.add_subplot(gs[2, 1])
    draw_history_map(fig, ax_m, hist, trips=trips, label=lab)
    ax_m.set_title("per-mic reproduction error over time")
    if spec:
        sp = _negated(spec, ("attenuation_mics_db", "attenuation_interior_db"))
        bd = report.get("reproduction_error_mics_band_db")
        ax_s = fig.add_subplot(gs[3, 0])
        draw_attenuation_spectrum(ax_s, sp, interior_names=names, eig=eig, ylabel=lab,
                                  title="reproduction error against frequency" + (
                                      "" if not bd else " ({:.1f} dB over {:g}-{:g} Hz)".format(
                                          bd["db"], *bd["band_hz"])))
        if bd:
            ax_s.axvspan(*bd["band_hz"], color="0.9", zorder=0)
        ax_p = fig.add_subplot(gs[3, 1], sharex=ax_s)
        draw_psd(ax_p, spec, interior_names=names, eig=eig, off="target", on="error",
                 title="target (solid) and what is left of it, p - target (dashed)")
    fig.suptitle(figure_title(report, what="bpc-rt reproduce", headline="reproduction error",
                              headline_sign=-1.0), fontsize=10)
    fig.tight_layout()
    return fig


def plot_control_report(report: dict, path, *, radius: float | None = None,
                        c: float | None = None, output_limit: float | None = None,
                        what: str = "bpc-rt control") -> bool:
    """Draw a control report as one PNG at ``path`` (atomically); False without matplotlib.

    Parameters
    ----------
    report : dict
        What ``run_control`` writes (or its JSON read back).
    path : str or Path
        The PNG.
    radius, c : float, optional
        Sphere radius (m) and speed of sound (m/s) of the configured
        geometry: its Dirichlet eigenfrequencies are marked on the spectra.
    output_limit : float, optional
        Drawn on the output-peak panel.
    what : str
        What ran, for the title.
    """
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    from .store import save_figure
    fig = control_figure(report, radius=radius, c=c, output_limit=output_limit, what=what)
    save_figure(fig, Path(path))
    plt.close(fig)
    return True


# the background drawer: at the lowest priority, it waits for the run to exit (its parent
# changes) before it imports anything heavy, so the run's stop keeps its one second
# the detached drawer waits for the run to exit (a stop takes under a second), at most 3 s:
# a parent that lives on (a run inside a longer process) does not delay the picture a minute
_AFTER_EXIT = """import os, sys, time
os.nice(19)
parent, t0 = os.getppid(), time.monotonic()
while os.getppid() == parent and time.monotonic() - t0 < 3:
    time.sleep(0.05)
from bpc_rt.plots import _main
sys.exit(_main(sys.argv[1:]))
"""


def plot_context(report: dict) -> dict:
    """The keyword arguments of :func:`plot_control_report` that the report itself holds
    (its geometry's radius, speed of sound, output limit)."""
    return dict(radius=report.get("sphere_radius_m"), c=report.get("speed_of_sound_m_s"),
                output_limit=report.get("output_limit"))


def write_control_plot(report: dict, report_path, *, log=print, when_stopped: str = "draw",
                       strict: bool = False):
    """Draw ``report`` beside ``report_path`` (``R.json`` -> ``R.png``); never raise
    (``strict``: an OSError writing the file propagates, for the caller to name).

    ``when_stopped`` says what to do for a run a signal stopped, which must exit
    within a second: ``draw`` (no hurry), ``background`` (a detached process draws
    it from the report file on disk once the run has exited) or ``later`` (leave
    it to ``bpc-rt plot R.json``: the systemd unit's ``ExecStopPost=``, since the
    unit's stop kills a detached process). Returns the PNG path, or None.
    """
    png = Path(report_path).with_suffix(".png")
    kw = plot_context(report)
    try:
        if when_stopped == "later":
            log(f"plot {png}: left to `bpc-rt plot {report_path}` (a signal stopped the run; "
                f"the service's ExecStopPost draws it)")
            return None
        if when_stopped == "background":
            import subprocess
            import sys
            import time
            cmd = [sys.executable, "-c", _AFTER_EXIT, str(report_path), str(png)]
            t0 = time.perf_counter()
            p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL, start_new_session=True)
            log(f"plot {png}: drawn in the background (pid {p.pid}, started in "
                f"{1e3 * (time.perf_counter() - t0):.0f} ms)")
            return png
        if not plot_control_report(report, png, **kw):
            log("no plot: matplotlib is not installed (pip install 'bpc-rt[plot]')")
            return None
    except OSError as exc:
        if strict:
            raise
        log(f"WARNING: plot {png} not written: {exc}")
        return None
    except Exception as exc:  # a picture must never cost a run its checkpoint
        log(f"WARNING: plot {png} not written: {type(exc).__name__}: {exc}")
        return None
    log(f"wrote {png}")
    return png


def draw_report(report_path, png=None, *, if_stale: bool = False, log=print) -> int:
    """``bpc-rt plot``: draw a control or reproduce report JSON as its PNG.

    With ``if_stale``, nothing is drawn (or said) when the PNG is newer than the
    report, and a missing report is not an error (the unit's ExecStopPost after an
    identification).
    Returns the exit code.
    """
    import json

    from .errors import BpcError
    rp = Path(report_path)
    png = Path(png) if png else rp.with_suffix(".png")
    if if_stale and (not rp.exists() or (png.exists()
                                         and png.stat().st_mtime >= rp.stat().st_mtime)):
        return 0        # nothing to draw: quiet (the unit's ExecStopPost after every stop)
    try:
        rep = json.loads(rp.read_text())
    except (OSError, ValueError) as exc:
        raise BpcError(f"plot: cannot read the report {rp}: {exc}") from None
    if not isinstance(rep, dict) or "history" not in rep:
        raise BpcError(f"plot: {rp} is not a control or reproduce report")
    if not plot_control_report(rep, png, **plot_context(rep)):
        raise BpcError("plot: matplotlib is not installed (pip install 'bpc-rt[plot]')")
    log(f"wrote {png}")
    return 0


def _main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m bpc_rt.plots",
                                 description="draw a control report JSON as a PNG")
    ap.add_argument("report")
    ap.add_argument("png")
    a = ap.parse_args(argv)
    return draw_report(a.report, a.png, log=lambda s: None)


if __name__ == "__main__":
    raise SystemExit(_main())
