"""Reproduction targets: what the boundary pressure should be, in an audio file.

A target file is a 32-bit float WAV or FLAC (read and written with
soundfile, libsndfile's binding) whose channels are

    0              the reference: the virtual source's drive (the FXLMS reference)
    1 .. M         the target pressure at each error mic, in the geometry's order
    M+1 .. M+Q     optionally, the target at each interior mic (for evaluation)

and a sidecar ``T.wav.json`` that says so (``format: bpc-rt-target/1``, the
rate, the counts, the mic positions, how it was made). The target holds the
card's own delays (``latency_samples``): it is what a primary source played by
the same card would give at the mics, so that reproducing it is the same task
as cancelling a noise (the paper: "cancelling a noise and reproducing it
constitute the same task").

Synthesis (:func:`synthesise`) is in the frequency domain over the whole,
periodic, table: exact fractional delays, and a band limit where asked.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import BpcError

__all__ = ["Target", "TargetError", "synthesise", "write_target", "read_target",
           "load_target_for", "prewhiten"]

FORMAT = "bpc-rt-target/1"


class TargetError(BpcError):
    """A target file does not exist, cannot be read, or does not fit the config."""


@dataclass(frozen=True)
class Target:
    """reference (N,), mics (M, N), interior (Q, N) or None, fs, meta."""
    reference: np.ndarray
    mics: np.ndarray
    interior: np.ndarray | None
    fs: float
    meta: dict

    @property
    def pressure(self) -> np.ndarray:
        """The target at the error mics, then the interior mics (M [+ Q], N)."""
        if self.interior is None:
            return self.mics
        return np.concatenate([self.mics, self.interior], axis=0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise TargetError("target: a direction of zero length")
    return v / n


def nwave(n: int, fs: float, *, duration_ms: float, peak: float, start: int) -> np.ndarray:
    """An N-wave of ``duration_ms`` from +peak to -peak, at sample ``start`` of ``n``."""
    x = np.zeros(n)
    d = max(2, int(round(duration_ms * 1e-3 * fs)))
    if start + d >= n:
        raise TargetError(f"--duration-ms: {duration_ms:g} ms does not fit the "
                          f"{n / fs:g} s table")
    x[start:start + d] = peak * (1.0 - 2.0 * np.arange(d) / (d - 1))
    return x


def band_limit(x: np.ndarray, fs: float, band) -> np.ndarray:
    """``x`` (periodic) limited to ``band`` Hz, with raised-cosine edges a sixth of an
    octave wide (no ringing from a brick wall)."""
    lo, hi = band
    X = np.fft.rfft(x)
    f = np.fft.rfftfreq(len(x), 1.0 / fs)
    w = np.ones_like(f)
    if lo > 0:
        a, b = lo / 2 ** (1 / 6), lo
        w[f <= a] = 0.0
        m = (f > a) & (f < b)
        w[m] = 0.5 - 0.5 * np.cos(np.pi * (f[m] - a) / (b - a))
    a, b = hi, hi * 2 ** (1 / 6)
    w[f >= b] = 0.0
    m = (f > a) & (f < b)
    w[m] = 0.5 + 0.5 * np.cos(np.pi * (f[m] - a) / (b - a))
    w[0] = 0.0
    return np.fft.irfft(X * w, n=len(x))


def _delayed(drive: np.ndarray, fs: float, delays_s: np.ndarray, gains: np.ndarray
             ) -> np.ndarray:
    """Each row: ``gains[i] * drive(t - delays_s[i])``, periodic, exact fractional delay."""
    n = len(drive)
    D = np.fft.rfft(drive)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    H = gains[:, None] * np.exp(-2j * np.pi * f[None, :] * delays_s[:, None])
    if n % 2 == 0:
        H[:, -1] = H[:, -1].real
    return np.fft.irfft(D[None, :] * H, n=n, axis=-1)


def synthesise(cfg, geo, *, kind: str, frequency=None, direction=None, position=None,
               level: float = 0.1, band=None, duration_ms: float = 100.0,
               seconds: float | None = None, latency_samples: float | None = None
               ) -> Target:
    """A target for the configured geometry.

    Parameters
    ----------
    kind : {"plane-wave", "point-source", "n-wave"}
        plane-wave: a tone (``frequency``) or band noise (``band``) arriving from
        ``direction`` (azimuth, elevation in degrees: where it comes from;
        default the primary's); point-source: the same signal from a monopole at
        ``position`` (m; default the primary's), exp(-jkr)/r as the plant;
        n-wave: an N-wave of ``duration_ms`` and peak ``level``, band-limited to
        ``band`` (default 20 Hz to fs/4), once per ``seconds``, as a plane wave.
        A plane wave is launched at the primary source's distance (its delay
        to the centre is the primary's), so that it is as causal for the
        controller as the primary field of noise cancellation.
    level : float
        Tone peak, noise rms, or N-wave peak, of the pressure at the centre.
    latency_samples : float, optional
        The card's loop delay the target includes (default: the loopback's,
        ``latency_blocks * block + converter_delay``).
    """
    from .geometry import spherical_to_cartesian
    from .signals import band_noise
    fs = float(cfg.fs)
    c = cfg.acoustics.speed_of_sound
    nyq = fs / 2
    if latency_samples is None:
        latency_samples = (cfg.loopback.latency_blocks * cfg.block
                           + cfg.loopback.converter_delay / cfg.ratio)
    lat = float(latency_samples) / fs
    pts = geo.mics if len(geo.interior) == 0 else np.concatenate([geo.mics, geo.interior])
    if kind == "n-wave":
        band = band or (20.0, nyq / 2)
        seconds = seconds or 1.0
    seconds = seconds or 8.0
    n = int(round(seconds * fs))
    n += n % 2
    if kind in ("plane-wave", "n-wave"):
        if direction is not None:
            src_dir = spherical_to_cartesian(1.0, direction[0], direction[1])
        else:
            src_dir = geo.primary[0]
        u = _unit(src_dir)                         # towards where the wave comes from
        # launched at the primary's distance, as a far source would be: the target is
        # then as causal for the controller as the primary field it cancels
        launch = max(float(np.linalg.norm(geo.primary[0])),
                     float(np.max(np.linalg.norm(pts, axis=1))))
        delays = lat + (launch - pts @ u) / c
        gains = np.ones(len(pts))
        what = (f"plane wave from azimuth/elevation "
                f"{np.degrees(np.arctan2(u[1], u[0])):.0f}/"
                f"{np.degrees(np.arcsin(np.clip(u[2], -1, 1))):.0f} deg")
    elif kind == "point-source":
        pos = np.asarray(position if position is not None else geo.primary[0], dtype=float)
        r = np.linalg.norm(pts - pos[None, :], axis=1)
        if (r < 1e-6).any():
            raise TargetError("--position: the point source sits on a microphone")
        r0 = float(np.linalg.norm(pos))
        if r0 <= geo.sphere_radius:
            raise TargetError(f"--position: the point source must be outside the mic sphere "
                              f"(r = {r0:.3g} m <= {geo.sphere_radius:g} m)")
        delays = lat + r / c
        gains = r0 / r                             # level at the centre's distance
        what = f"point source at {np.round(pos, 3).tolist()} m"
    else:
        raise TargetError(f"--kind: one of plane-wave, point-source, n-wave, got {kind!r}")
    if kind == "n-wave":
        drive = band_limit(nwave(n, fs, duration_ms=duration_ms, peak=level,
                                 start=int(0.1 * n)), fs, band)
        drive *= level / max(np.abs(drive).max(), 1e-30)
        sig = f"N-wave {duration_ms:g} ms, peak {level:g}, {band[0]:g}-{band[1]:g} Hz"
    elif frequency is not None:
        if not 0 < frequency < nyq:
            raise TargetError(f"--frequency: must be in (0, fs/2 = {nyq:g}) Hz, "
                              f"got {frequency}")
        k = max(1, int(round(frequency * n / fs)))  # a whole number of periods: seamless
        drive = level * np.sin(2 * np.pi * k * np.arange(n) / n)
        frequency = k * fs / n
        sig = f"tone {frequency:g} Hz, peak {level:g}"
    else:
        band = band or (20.0, nyq / 2)
        drive = band_noise(n, fs, band, level, 5)
        sig = f"noise {band[0]:g}-{band[1]:g} Hz, rms {level:g}"
    if band is not None and not (0 <= band[0] < band[1] <= nyq):
        raise TargetError(f"--band: must be 0 <= low < high <= fs/2 = {nyq:g} Hz, "
                          f"got {list(band)}")
    press = _delayed(drive, fs, delays, gains)
    M = geo.n_mics
    meta = {"format": FORMAT, "fs": fs, "kind": kind, "description": f"{what}; {sig}",
            "n_mics": M, "n_interior": len(geo.interior),
            "channels": ["reference"] + [f"mic {m + 1}" for m in range(M)]
            + [f"interior {nm}" for nm in geo.interior_names],
            "mic_positions_m": geo.mics.tolist(),
            "interior_names": list(geo.interior_names),
            "latency_samples": float(latency_samples), "frequency_hz": frequency,
            "band_hz": list(band) if band is not None else None}
    return Target(reference=drive, mics=press[:M],
                  interior=press[M:] if len(geo.interior) else None, fs=fs, meta=meta)


def sidecar(path) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".json")


def write_target(path, t: Target) -> list:
    """Write the target as 32-bit float WAV or FLAC (by suffix) plus its sidecar."""
    import soundfile as sf

    from .store import atomic_write_json
    p = Path(path)
    fmt = {".wav": "WAV", ".flac": "FLAC"}.get(p.suffix.lower())
    if fmt is None:
        raise TargetError(f"--out: {p} must end in .wav or .flac")
    data = np.concatenate([t.reference[None, :], t.pressure], axis=0).T
    peak = float(np.abs(data).max())
    if fmt == "FLAC" and data.shape[1] > 8:
        raise TargetError(f"--out: FLAC holds at most 8 channels; this target has "
                          f"{data.shape[1]} (1 reference + {t.pressure.shape[0]} mics): "
                          f"write .wav")
    if fmt == "FLAC" and peak > 1.0:
        raise TargetError(f"--out: FLAC holds samples within full scale; the target's peak "
                          f"is {peak:.3g} (lower --level, or write .wav)")
    subtype = "FLOAT" if fmt == "WAV" else "PCM_24"
    # libsndfile writes by name (it seeks into its header): a temporary name beside the
    # target, then a rename, so the file is whole or absent
    import os
    tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp{p.suffix}")
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        sf.write(str(tmp), data.astype(np.float32), int(round(t.fs)), subtype=subtype,
                 format=fmt)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    atomic_write_json(sidecar(p), t.meta)
    return [str(p), str(sidecar(p))]


def read_target(path) -> Target:
    """A target file and its sidecar; TargetError naming what is wrong."""
    import soundfile as sf
    p = Path(path)
    if not p.is_file():
        raise TargetError(f"{p}: no such target file (make one with bpc-rt target)")
    try:
        data, rate = sf.read(str(p), dtype="float64", always_2d=True)
    except Exception as exc:  # libsndfile's errors: one line
        raise TargetError(f"{p}: cannot read the target: {exc}") from None
    sc = sidecar(p)
    try:
        meta = json.loads(sc.read_text())
    except FileNotFoundError:
        raise TargetError(f"{p}: no sidecar {sc.name} saying what its channels are") from None
    except (OSError, ValueError) as exc:
        raise TargetError(f"{sc}: cannot read: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise TargetError(f"{sc}: not a bpc-rt target sidecar (format {FORMAT})")
    if not np.isfinite(data).all():
        raise TargetError(f"{p}: holds NaN or infinite samples")
    M = int(meta.get("n_mics", -1))
    Q = int(meta.get("n_interior", 0))
    if data.shape[1] not in (1 + M, 1 + M + Q):
        raise TargetError(f"{p}: {data.shape[1]} channels, its sidecar says 1 reference + "
                          f"{M} mics (+ {Q} interior)")
    if abs(float(meta.get("fs", rate)) - rate) > 1e-6:
        raise TargetError(f"{p}: sampled at {rate} Hz, its sidecar says {meta.get('fs')}")
    d = data.T
    interior = d[1 + M:] if d.shape[0] == 1 + M + Q and Q else None
    return Target(reference=d[0].copy(), mics=d[1:1 + M].copy(), interior=interior,
                  fs=float(rate), meta=meta)


def load_target_for(path, cfg, geo) -> Target:
    """Read a target and check it against the run's config and geometry.

    A target at the card's rate of a multirate config is resampled once to the
    control rate (a Fourier resampling: the target is a looped table, which it
    treats exactly).
    """
    t = read_target(path)
    p = Path(path)
    problems = []
    if cfg.ratio > 1 and abs(t.fs - cfg.card_fs) <= 1e-6:
        t = _to_control_rate(t, cfg, p)
    if abs(t.fs - cfg.fs) > 1e-6:
        problems.append(f"sampled at {t.fs:g} Hz, the config at {cfg.fs:g} Hz"
                        + (f" (card {cfg.card_fs:g} Hz)" if cfg.ratio > 1 else ""))
    if t.mics.shape[0] != geo.n_mics:
        problems.append(f"{t.mics.shape[0]} mic channels, the config has {geo.n_mics} "
                        f"error mics")
    if t.interior is not None and t.interior.shape[0] != len(geo.interior):
        problems.append(f"{t.interior.shape[0]} interior channels, the config has "
                        f"{len(geo.interior)} interior mics")
    mp = t.meta.get("mic_positions_m")
    if mp is not None and not problems:
        mp = np.asarray(mp, dtype=float)
        if mp.shape != geo.mics.shape or np.abs(mp - geo.mics).max() > 1e-3:
            problems.append("made for another microphone layout (mic_positions_m differ)")
    names = t.meta.get("interior_names")
    if t.interior is not None and names is not None and list(names) != list(
            geo.interior_names):
        problems.append(f"interior mics {names}, the config's {list(geo.interior_names)}")
    if t.reference.shape[0] < 4 * cfg.block:
        problems.append(f"only {t.reference.shape[0]} samples")
    if problems:
        raise TargetError(f"{p} does not fit this config: " + "; ".join(problems))
    return t


def _to_control_rate(t: Target, cfg, p: Path) -> Target:
    from scipy.signal import resample
    r, n = cfg.ratio, t.reference.shape[0]
    if n % r:
        raise TargetError(f"{p}: {n} samples at the card's {t.fs:g} Hz are not a whole number "
                          f"of control samples (R = {r}); make it at {cfg.fs:g} Hz")

    def down(x):
        return None if x is None else resample(x, n // r, axis=-1)
    return Target(reference=down(t.reference), mics=down(t.mics), interior=down(t.interior),
                  fs=float(cfg.fs), meta=dict(t.meta, resampled_from_hz=t.fs))


def _levinson(r: np.ndarray, order: int) -> np.ndarray:
    """Prediction-error filter ``a`` (``a[0] = 1``) of the autocorrelation ``r``."""
    a = np.zeros(order + 1)
    a[0] = 1.0
    err = r[0]
    for i in range(1, order + 1):
        k = -(r[i] + a[1:i] @ r[i - 1:0:-1]) / err
        a[1:i + 1] = a[1:i + 1] + k * a[i - 1::-1][:i]
        err *= 1.0 - k * k
    return a


def _spread_db(x: np.ndarray, floor_db: float) -> float:
    """How uneven the spectrum of ``x`` is: the 90th minus the 10th percentile, in dB,
    of the power of the bins within ``-floor_db`` of the strongest."""
    p = np.abs(np.fft.rfft(x)) ** 2
    keep = p >= p.max() * 10 ** (floor_db / 10)
    lv = 10 * np.log10(p[keep])
    return float(np.percentile(lv, 90) - np.percentile(lv, 10))


def prewhiten(x: np.ndarray, *, order: int, floor_db: float) -> tuple[np.ndarray, dict]:
    """Whiten a periodic reference with a linear-prediction (minimum-phase) filter.

    FXLMS adapts each frequency at a rate proportional to the reference's power
    there; a reference whose spectrum falls steeply (an N-wave: about 40 dB from
    50 to 500 Hz) leaves its weak band converging orders of magnitude slower.
    Filtering the reference by its prediction-error filter ``A(z)`` flattens it;
    the controller then learns ``W / A``, which is causal because ``A`` is
    minimum phase (its inverse is the stable all-pole predictor), so nothing
    is lost but a little filter length. The autocorrelation is taken from the
    power spectrum raised by a floor ``floor_db`` below its peak, which bounds
    how far a weak band is raised (and keeps the recursion well conditioned).
    The table is periodic, so the filtering is circular and exact.

    Parameters
    ----------
    x : (N,) ndarray
        One period of the reference.
    order : int
        Prediction order (0 returns ``x`` unchanged, as does a spectrum already
        flat within 1 dB, such as a tone's).
    floor_db : float
        Spectral floor, dB (< 0) relative to the strongest bin.

    Returns
    -------
    xw : (N,) ndarray
        The whitened reference, scaled to the rms of ``x``.
    info : dict
        ``order``, ``floor_db``, ``a`` (the filter), and the spectrum's
        spread (dB, see :func:`_spread_db`) before and after.
    """
    x = np.asarray(x, dtype=np.float64)
    rms = float(np.sqrt(np.mean(x * x)))
    if order <= 0 or not rms > 0:
        return x, {"order": 0}
    order = min(int(order), len(x) // 4)
    X = np.fft.rfft(x)
    p = np.abs(X) ** 2
    r = np.fft.irfft(p + p.max() * 10 ** (floor_db / 10), n=len(x))[:order + 1]
    before = _spread_db(x, floor_db)
    if before < 1.0:                      # a tone, or already white: nothing to gain
        return x, {"order": 0, "spread_db_before": round(before, 2)}
    a = _levinson(r, order)
    xw = np.fft.irfft(X * np.fft.rfft(a, n=len(x)), n=len(x))
    xw *= rms / float(np.sqrt(np.mean(xw * xw)))
    return xw, {"order": order, "floor_db": float(floor_db), "a": a.tolist(),
                "spread_db_before": round(before, 2),
                "spread_db_after": round(_spread_db(xw, floor_db), 2)}
