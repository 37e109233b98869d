"""The paper's time-domain studies (section 3.3) on bpc-rt's own engine.

Every run here is a real run of ``control``'s pieces: the Plan, the
PrimarySignal, the controller of :func:`modes.control.build_controller`, the
:class:`bpc_rt.engine.Engine` and its callback, and the loopback card of
:func:`audio.factory.make_backend`, driven headless block by block
(``backend.advance``) with the engine's ring read by a
:class:`bpc_rt.engine.RingReader`.

The interior observation mesh is not wired to the card (it has no
microphones in a lab either): the card's outputs are recorded as the engine
writes them, and the mesh pressures are rendered off line from them with the
plant's own impulse responses (the same ``acoustics.impulse_responses``,
speed of sound and converter delay as the card's plant). At the interior
mic positions that rendering equals what the card's interior inputs record
(a test holds it to that).

Tones: per frequency, control off for a measure, then control on for
``converge_samples``; the attenuation is the ratio of the tone's amplitude
(a Hann lock-in) off and on over the last ``measure_samples``, at the mics,
each interior mic and over the mesh (the paper's mean of 20 log10 ratios).

Noise: one long run; the attenuation spectra from the converged filters in
the frequency domain, as the paper does (W(f) against the plant's transfer
functions), and also measured from the signals (Welch, off against on).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..acoustics import impulse_responses, sphere_eigenfrequencies
from ..audio.factory import make_backend
from ..errors import ConfigError
from ..geometry import build_geometry
from ..metrics import tone_amplitude, welch_attenuation
from ..signals import make_primary
from ..store import atomic_write_json
from .control import build_controller, load_model
from ..engine import Engine, RingReader
from ..plan import make_plan

__all__ = ["tone_point", "noise_run", "run_time_study", "write_time_outputs", "mesh_paths",
           "render_points", "tone_config", "noise_config", "first_eigenfrequency",
           "interior_minimum"]

_TINY = 1e-30


def tone_config(cfg, f_hz: float):
    """``cfg`` with a tone of ``f_hz`` as the primary signal."""
    return dataclasses.replace(cfg, signal=dataclasses.replace(cfg.signal, kind="tone",
                                                               frequency_hz=float(f_hz)))


def tone_setup(cfg):
    """The set-up of the tone sweep: ``simulate.time.tone_groups: full`` drops the groups."""
    if cfg.simulate.time.tone_groups == "full":
        return dataclasses.replace(cfg, geometry=dataclasses.replace(cfg.geometry, groups=None))
    return cfg


def noise_config(cfg):
    """``cfg`` with the noise study's signal, L, I and step (``simulate.time.noise_*``)."""
    t = cfg.simulate.time
    sig = dataclasses.replace(cfg.signal, kind="noise",
                              band_hz=tuple(t.noise_band_hz or cfg.signal.band_hz))
    c = cfg.control
    ctl = dataclasses.replace(c, filter_taps=t.noise_filter_taps or c.filter_taps,
                              path_taps=t.noise_path_taps or c.path_taps,
                              step=t.noise_step or c.step)
    geo = cfg.geometry
    if t.noise_groups == "full":
        geo = dataclasses.replace(geo, groups=None)
    return dataclasses.replace(cfg, signal=sig, control=ctl, geometry=geo)


def first_eigenfrequency(cfg) -> float:
    """The first Dirichlet eigenfrequency of the configured sphere, Hz."""
    a, c = cfg.geometry.sphere_radius, cfg.acoustics.speed_of_sound
    return float(sphere_eigenfrequencies(a, c, 2.0 * c / a)[0])


def mesh_paths(cfg, geo, plan, points: np.ndarray) -> np.ndarray:
    """Responses from every card output to ``points``, as the loopback plant builds them.

    Returns
    -------
    h : (P, n_out, T) ndarray, float64
        Sources on ``plan.src_out``, the primary on ``plan.pri_out``; the
        plant's speed of sound, converter delay and ``acoustics.ir_taps``.
    """
    ac, lb = cfg.acoustics, cfg.loopback
    c = lb.plant_speed_of_sound or ac.speed_of_sound
    kw = {"fs": plan.fs, "c": c, "n_taps": ac.ir_taps, "fft_size": ac.ir_fft_size,
          "delay_samples": lb.converter_delay}
    h = np.zeros((len(points), plan.n_out, ac.ir_taps))
    if len(points) == 0:
        return h
    h[:, plan.src_out] = impulse_responses(points, geo.sources, **kw)
    if plan.pri_out >= 0:
        h[:, plan.pri_out] = impulse_responses(points, geo.primary, **kw).sum(axis=1)
    return h


def render_points(h: np.ndarray, outputs: np.ndarray, start: int, n: int) -> np.ndarray:
    """Pressures at points from the card's recorded outputs.

    Parameters
    ----------
    h : (P, O, T) ndarray
    outputs : (O, N) ndarray
        The card's outputs, sample 0 first.
    start, n : int
        The samples ``start .. start + n`` of the pressures (the outputs'
        own timing; the card's block latency is left out).

    Returns
    -------
    p : (P, n) ndarray, float64
    """
    from scipy.signal import oaconvolve
    T = h.shape[-1]
    lo = start - (T - 1)
    seg = np.zeros((outputs.shape[0], n + T - 1))
    a = max(lo, 0)
    seg[:, a - lo:] = outputs[:, a:start + n]
    p = np.zeros((h.shape[0], n))
    for o in range(outputs.shape[0]):
        if not np.any(h[:, o]) or not np.any(seg[o]):
            continue
        p += oaconvolve(h[:, o], seg[o][None, :], mode="valid", axes=-1)
    return p


@functools.lru_cache(maxsize=4)
def _setup(cfg):
    """What does not change from one tone to the next (cached per process, per set-up):
    geometry, plan, the mesh's responses and the secondary-path model."""
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    pts = np.concatenate([geo.observation, geo.interior])
    g_hat, label = load_model(cfg, geo, plan, None)
    return geo, plan, mesh_paths(cfg, geo, plan, pts), g_hat, label


def _run(cfg, setup_cfg, n_off: int, n_on: int, *, fade_samples: int):
    """One headless run of ``cfg``: ``n_off`` samples off, then ``n_on`` adapting.

    ``setup_cfg`` is the set-up whose cached pieces the run shares (``cfg``
    differs from it only by the signal). Returns (plan, geo, h_points,
    rec (C, N), outputs (O, N), controller, engine, n_off rounded to blocks).
    """
    geo, plan, h_pts, g_hat, _ = _setup(setup_cfg)
    primary = make_primary(cfg.signal, plan.fs)
    # weighted error mics (a remedy): model rows and errors scaled by sqrt(weight), as in
    # control
    w = geo.mic_weights if geo.mic_weights is not None else np.ones(plan.n_mics)
    gain = np.sqrt(w[:plan.n_mics])
    g_ctl = g_hat if np.all(gain == 1.0) else g_hat * gain[:, None, None]
    ctl = build_controller(cfg, g_ctl, plan, primary.power)
    B = plan.block
    k_off = int(np.ceil(n_off / B))
    k_on = int(np.ceil(n_on / B))
    n_blocks = k_off + k_on
    engine = Engine(plan, ctl, primary, output_limit=cfg.control.output_limit,
                    ring_seconds=(n_blocks + 2) * B / plan.fs, error_gain=gain)
    ctl.warm_up()
    engine.warm_up()
    be = make_backend(cfg, geo, plan, primary)
    out_rec = np.zeros((n_blocks + 1, B, plan.n_out), np.float32)
    counter = [0]

    def callback(indata, outdata, frames, time_info, status):
        engine.callback(indata, outdata, frames, time_info, status)
        k = counter[0]
        if k < out_rec.shape[0]:
            out_rec[k] = outdata
        counter[0] = k + 1

    ring = RingReader(engine.rec, engine.blocks_done)
    be.start(callback)
    try:
        be.advance(k_off, engine.blocks_done)
        engine.start_control(fade_samples / plan.fs)
        be.advance(k_on, engine.blocks_done)
    finally:
        be.stop()
    _, rec = ring.read()
    if ring.lost:
        raise RuntimeError(f"the ring lost {ring.lost} blocks")  # sized to hold the run
    outs = out_rec[:n_blocks].transpose(2, 0, 1).reshape(plan.n_out, -1).astype(np.float64)
    return plan, geo, h_pts, rec, outs, ctl, engine, k_off * B


def _status(engine) -> dict:
    from ..kernels.engine_io import C_CLIPPED, C_NAN, C_TRIP
    return {"nan_trip": bool(engine.counters[C_TRIP]), "nan_blocks": int(engine.counters[C_NAN]),
            "clipped_samples": int(engine.counters[C_CLIPPED])}


def tone_point(cfg, f_hz: float) -> dict:
    """The time-domain tone study at one frequency (a picklable task).

    Returns
    -------
    dict with ``frequency_hz``, ``attenuation_mics_db`` (mean over the mics),
    ``attenuation_each_mic_db`` (M,), ``attenuation_interior_mics_db`` (Q,),
    ``attenuation_interior_db`` (mean over the mesh) and the run's status.
    """
    t = cfg.simulate.time
    cfg = tone_setup(cfg)
    run_cfg = tone_config(cfg, f_hz)
    n_meas = t.measure_samples
    taps = cfg.acoustics.ir_taps
    lb = cfg.loopback
    settle = taps + lb.latency_blocks * cfg.block + lb.converter_delay // cfg.ratio
    n_off = settle + n_meas
    plan, geo, h_pts, rec, outs, _, engine, k_off = _run(
        run_cfg, cfg, n_off, t.converge_samples + n_meas,
        fade_samples=max(1, t.converge_samples // 8))
    fs = plan.fs
    M = plan.n_mics
    N = rec.shape[1]
    off = rec[:, k_off - n_meas:k_off]
    on = rec[:, N - n_meas:]
    a_off, a_on = tone_amplitude(off, f_hz, fs), tone_amplitude(on, f_hz, fs)
    att = 20 * np.log10(np.maximum(a_off, _TINY) / np.maximum(a_on, _TINY))
    lat = cfg.loopback.latency_blocks * plan.block  # the card's inputs lag its outputs
    p_off = render_points(h_pts, outs, k_off - n_meas - lat, n_meas)
    p_on = render_points(h_pts, outs, N - n_meas - lat, n_meas)
    m_off, m_on = tone_amplitude(p_off, f_hz, fs), tone_amplitude(p_on, f_hz, fs)
    att_pts = 20 * np.log10(np.maximum(m_off, _TINY) / np.maximum(m_on, _TINY))
    n_obs = len(geo.observation)
    return {"frequency_hz": float(f_hz),
            "attenuation_mics_db": float(np.mean(att[1:1 + M])),
            "attenuation_each_mic_db": att[1:1 + M],
            "attenuation_interior_mics_db": att[1 + M:],
            "attenuation_interior_mics_rendered_db": att_pts[n_obs:],
            "attenuation_interior_db": float(np.mean(att_pts[:n_obs])),
            **_status(engine)}


def _dft(h: np.ndarray, f: np.ndarray, fs: float) -> np.ndarray:
    """Transfer functions of FIRs h (..., T) at frequencies f (F,): (..., F) complex."""
    e = np.exp(-2j * np.pi * np.outer(np.arange(h.shape[-1]), f) / fs)
    return h @ e


def noise_run(cfg, *, nperseg: int = 256) -> dict:
    """The time-domain broadband study: converge, then spectra two ways."""
    t = cfg.simulate.time
    run_cfg = noise_config(cfg)
    n_meas = t.noise_measure_samples
    taps = cfg.acoustics.ir_taps
    lb = cfg.loopback
    settle = taps + lb.latency_blocks * cfg.block + lb.converter_delay // cfg.ratio
    plan, geo, h_pts, rec, outs, ctl, engine, k_off = _run(
        run_cfg, run_cfg, settle + n_meas, t.noise_converge_samples + n_meas,
        fade_samples=max(1, t.noise_converge_samples // 16))
    fs, M, N = plan.fs, plan.n_mics, rec.shape[1]
    n_obs = len(geo.observation)
    off, on = rec[:, k_off - n_meas:k_off], rec[:, N - n_meas:]
    f_w, a_sig = welch_attenuation(off, on, fs, nperseg=nperseg)
    lat = cfg.loopback.latency_blocks * plan.block
    p_off = render_points(h_pts, outs, k_off - n_meas - lat, n_meas)
    p_on = render_points(h_pts, outs, N - n_meas - lat, n_meas)
    _, a_pts = welch_attenuation(p_off, p_on, fs, nperseg=nperseg)
    # from the converged filters: p_on(f) = P(f) + sum_j H_j(f) W_j(f), p_off(f) = P(f)
    band = run_cfg.signal.band_hz
    f = f_w[(f_w >= band[0]) & (f_w <= band[1]) & (f_w > 0)]
    w = ctl.weights[:, 0, :]                                    # (J, L)
    Wf = _dft(w, f, fs)                                         # (J, F)
    h_mic = np.zeros((M, plan.n_out, taps))
    from ..audio.plant import build_plant
    plant = build_plant(run_cfg, geo, plan, None)
    h_mic[:] = plant.h[plan.mic_in]

    def fd_att(h):
        H = _dft(h, f, fs)                                      # (P, O, F)
        p0 = H[:, plan.pri_out] if plan.pri_out >= 0 else np.zeros(H[:, 0].shape)
        p1 = p0 + np.einsum("pjf,jf->pf", H[:, plan.src_out], Wf)
        return 20 * np.log10(np.maximum(np.abs(p0), _TINY) / np.maximum(np.abs(p1), _TINY))

    fd_mics, fd_pts = fd_att(h_mic), fd_att(h_pts)
    return {"frequency_hz": f_w,
            "from_signals": {"attenuation_mics_db": a_sig[1:1 + M].mean(axis=0),
                             "attenuation_interior_mics_db": a_sig[1 + M:],
                             "attenuation_interior_db": a_pts[:n_obs].mean(axis=0)},
            "filters_frequency_hz": f,
            "from_filters": {"attenuation_mics_db": fd_mics.mean(axis=0),
                             "attenuation_interior_mics_db": fd_pts[n_obs:],
                             "attenuation_interior_db": fd_pts[:n_obs].mean(axis=0)},
            "band_hz": list(band),
            "filter_taps": run_cfg.control.filter_taps,
            "path_taps": run_cfg.control.path_taps,
            "step": run_cfg.control.step,
            **_status(engine)}


def _workers(n_tasks: int, workers: int | None) -> int:
    n = workers or os.cpu_count() or 1
    return max(1, min(int(n), n_tasks))


def _map(fn, cfg, items, *, workers=None, dask=None, progress=None):
    """``[fn(cfg, item) for item in items]``, in parallel, with progress; order kept."""
    n = len(items)
    results = [None] * n
    done = 0
    if dask:
        try:
            from dask.distributed import Client, LocalCluster, as_completed
        except ImportError:
            raise ConfigError(["--dask: needs dask.distributed (pip install 'bpc-rt[dask]')"]
                              ) from None
        cluster = None
        if dask == "local":
            cluster = LocalCluster(n_workers=_workers(n, workers), threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(dask, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError([f"--dask: cannot reach the scheduler at {dask}: {exc}"]
                                  ) from None
        try:
            futs = client.map(fn, [cfg] * n, list(items), pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            for fut in as_completed(futs):
                results[index[fut.key]] = fut.result()
                done += 1
                if progress:
                    progress.update(done)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        return results
    nw = _workers(n, workers)
    if nw == 1:
        for i, it in enumerate(items):
            results[i] = fn(cfg, it)
            if progress:
                progress.update(i + 1)
        return results
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    # fork where there is one: the workers inherit the compiled kernels and the
    # parent starts no thread before a sweep; elsewhere spawn
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(nw, mp_context=mp.get_context(method)) as ex:
        futs = {ex.submit(fn, cfg, it): i for i, it in enumerate(items)}
        for fut in as_completed(futs):
            results[futs[fut]] = fut.result()
            done += 1
            if progress:
                progress.update(done)
    return results


def _check(cfg, fmin, fmax, fstep):
    from .simulate_freq import frequency_grid
    errs = []
    if not fmin > 0:
        errs.append(f"--fmin: must be > 0, got {fmin}")
    if not fstep > 0:
        errs.append(f"--fstep: must be > 0, got {fstep}")
    if fmax < fmin:
        errs.append(f"--fmax: must be >= fmin ({fmin}), got {fmax}")
    if fmax >= cfg.fs / 2:
        errs.append(f"--fmax: must be below fs / 2 ({cfg.fs / 2:g} Hz), got {fmax}")
    if cfg.audio.backend != "loopback":
        errs.append("audio.backend: simulate time runs on the loopback card, got "
                    f"{cfg.audio.backend!r}")
    if errs:
        raise ConfigError(errs)
    return frequency_grid(fmin, fmax, fstep)


def run_time_study(cfg, signal: str, *, fmin=None, fmax=None, fstep=None, workers=None,
                   dask=None, progress: bool = False) -> dict:
    """The tone sweep or the noise run of ``cfg``; returns what ``time.json`` holds."""
    from ..progress import Progress
    t = cfg.simulate.time
    t0 = time.perf_counter()
    geo, plan, *_ = _setup(tone_setup(cfg) if signal == "tone" else noise_config(cfg))
    res = {"bpc_rt_version": __version__, "signal": signal, "fs": plan.fs,
           "sphere_radius_m": geo.sphere_radius,
           "speed_of_sound_m_s": cfg.acoustics.speed_of_sound,
           "dirichlet_eigenfrequencies_hz": sphere_eigenfrequencies(
               geo.sphere_radius, cfg.acoustics.speed_of_sound, plan.fs / 2),
           "interior_mic_names": list(plan.interior_names),
           "observation_points": len(geo.observation),
           "groups": [[[v + 1 for v in m], [v + 1 for v in s]] for m, s in plan.groups],
           "geometry_source": cfg.geometry.positions_file or cfg.geometry.mic_layout,
           "mic_positions_m": geo.mics, "source_positions_m": geo.sources,
           "interior_mic_positions_m": geo.interior, "primary_positions_m": geo.primary,
           "plant_taps": cfg.acoustics.ir_taps, "block": plan.block,
           "leakage": cfg.control.leakage, "normalized": cfg.control.normalized}
    if signal == "tone":
        freqs = _check(cfg, t.fmin if fmin is None else float(fmin),
                       t.fmax if fmax is None else float(fmax),
                       t.fstep if fstep is None else float(fstep))
        bar = Progress("simulate time", len(freqs), " tones", enabled=progress)
        rows = _map(tone_point, cfg, list(freqs), workers=workers, dask=dask, progress=bar)
        bar.close()
        res.update({"frequency_hz": freqs,
                    "attenuation_mics_db": [r["attenuation_mics_db"] for r in rows],
                    "attenuation_interior_db": [r["attenuation_interior_db"] for r in rows],
                    "attenuation_interior_mics_db": {
                        nm: [r["attenuation_interior_mics_db"][i] for r in rows]
                        for i, nm in enumerate(plan.interior_names)},
                    "nan_trips": int(sum(r["nan_trip"] for r in rows)),
                    "clipped_samples": int(sum(r["clipped_samples"] for r in rows)),
                    "filter_taps": cfg.control.filter_taps, "path_taps": cfg.control.path_taps,
                    "step": cfg.control.step, "converge_samples": t.converge_samples,
                    "measure_samples": t.measure_samples})
    elif signal == "noise":
        _check(cfg, 1.0, 1.0, 1.0)
        bar = Progress("simulate time", 1, " runs", enabled=progress)
        rows = _map(_noise_task, cfg, [0], workers=1, dask=dask, progress=bar)
        bar.close()
        res.update(rows[0])
        res["converge_samples"] = t.noise_converge_samples
        res["measure_samples"] = t.noise_measure_samples
    else:
        raise ConfigError([f"--signal: tone or noise, got {signal!r}"])
    res["seconds"] = time.perf_counter() - t0
    return res


def _noise_task(cfg, _):
    return noise_run(cfg)


def interior_minimum(res: dict, key: str = "attenuation_interior_db") -> tuple[float, float]:
    """(frequency, attenuation) of the lowest interior attenuation of a tone sweep."""
    a = np.asarray(res[key] if key in res else res["attenuation_interior_mics_db"][key], float)
    i = int(np.argmin(a))
    return float(np.asarray(res["frequency_hz"])[i]), float(a[i])


def time_summary(res: dict) -> str:
    """What a user reads after a run: the set-up, then a few figures."""
    eig = np.asarray(res["dirichlet_eigenfrequencies_hz"], float)
    head = (f"time-domain BPC ({res['signal']}): fs {res['fs']:g} Hz, a = "
            f"{res['sphere_radius_m']:g} m, L = {res['filter_taps']}, I = {res['path_taps']}, "
            f"leakage {res['leakage']:g}, {res['seconds']:.1f} s; first Dirichlet "
            f"eigenfrequency {eig[0]:.1f} Hz" if eig.size else "")
    lines = [head]
    names = list(res["interior_mic_names"])
    if res["signal"] == "tone":
        f = np.asarray(res["frequency_hz"], float)
        lines.append(f"{'f (Hz)':>8} {'mics (dB)':>10} {'inside (dB)':>12} "
                     + " ".join(f"{nm[:12]:>12}" for nm in names))
        for i in _summary_rows(f, eig):
            lines.append(f"{f[i]:8.1f} {res['attenuation_mics_db'][i]:10.1f} "
                         f"{res['attenuation_interior_db'][i]:12.1f} "
                         + " ".join(f"{res['attenuation_interior_mics_db'][nm][i]:12.1f}"
                                    for nm in names))
        fm, am = interior_minimum(res)
        lines.append(f"interior minimum {am:.1f} dB at {fm:g} Hz")
    else:
        fil = res["from_filters"]
        f = np.asarray(res["filters_frequency_hz"], float)
        i = int(np.argmin(fil["attenuation_interior_db"]))
        lines.append(f"from the filters: mics {np.median(fil['attenuation_mics_db']):.1f} dB "
                     f"(median over the band), inside minimum "
                     f"{fil['attenuation_interior_db'][i]:.1f} dB at {f[i]:.0f} Hz")
        for nm, v in zip(names, fil["attenuation_interior_mics_db"], strict=False):
            j = int(np.argmin(v))
            lines.append(f"  interior mic {nm}: minimum {v[j]:.1f} dB at {f[j]:.0f} Hz")
    return "\n".join(lines)


def _summary_rows(f: np.ndarray, eig: np.ndarray) -> list:
    """Indices of about eight rows over a sweep, and the one nearest each eigenfrequency."""
    if f.size == 0:
        return []
    picks = set(np.linspace(0, f.size - 1, min(8, f.size)).round().astype(int).tolist())
    for fe in eig:
        if f[0] <= fe <= f[-1]:
            picks.add(int(np.argmin(np.abs(f - fe))))
    return sorted(picks)


def write_time_outputs(res: dict, out_dir) -> dict:
    """Write DIR/time.json and DIR/time.png; return the paths written."""
    from .time_plot import plot_time
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "time.json"}
    atomic_write_json(paths["json"], res)
    if plot_time(res, out / "time.png"):
        paths["png"] = out / "time.png"
    return paths
