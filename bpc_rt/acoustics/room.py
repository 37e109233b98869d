"""A shoebox room around the array: impulse responses by the image-source method.

The image sources come from pyroomacoustics (``pip install 'bpc-rt[room]'``):
a well-kept implementation of Allen & Berkley's method, with fractional delays.
bpc-rt keeps its own conventions: positions are centred on the microphone
sphere and the array's centre sits at ``loopback.room.array_position`` in the
room. The direct path is bpc-rt's own free-field response (the paper's
method, :func:`~bpc_rt.acoustics.impulse_responses`); pyroomacoustics gives the
reflections, as its response with images up to ``max_order`` less its
response with none (same ``1 / r`` amplitude, its fractional-delay offset
removed). ``max_order: 0`` is therefore exactly the free-field plant.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ["room_impulse_responses", "room_absorption"]


def room_absorption(room) -> tuple[float, int]:
    """(energy absorption, image order) of a validated ``RoomConfig``.

    With ``rt60`` set, Sabine's formula inverted (pyroomacoustics'
    ``inverse_sabine``) gives the absorption; ``max_order`` always wins.
    """
    if room.rt60 is not None:
        import pyroomacoustics as pra
        try:
            absorption, _ = pra.inverse_sabine(room.rt60, list(room.dimensions))
        except ValueError as exc:
            raise ConfigError([f"loopback.room.rt60: {exc}"]) from None
        return float(absorption), int(room.max_order)
    return float(room.absorption), int(room.max_order)


def room_impulse_responses(points: np.ndarray, sources: np.ndarray, room, *, fs: float,
                           c: float, n_taps: int, delay_samples: int = 0) -> np.ndarray:
    """Impulse responses from every source to every point in the room.

    Parameters
    ----------
    points : (R, 3) ndarray, m, centred on the mic sphere
    sources : (S, 3) ndarray, m, same frame
    room : RoomConfig
    fs, c : float
    n_taps : int
    delay_samples : int, keyword-only

    Returns
    -------
    h : (R, S, n_taps) ndarray, float64
    """
    try:
        import pyroomacoustics as pra
    except ImportError:
        raise ConfigError(["loopback.room needs pyroomacoustics: pip install "
                           "'bpc-rt[room]'"]) from None
    dims = np.asarray(room.dimensions, dtype=np.float64)
    centre = np.asarray(room.array_position, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64) + centre
    src = np.asarray(sources, dtype=np.float64) + centre
    for name, arr in (("a receiver", pts), ("a source (secondary or primary)", src)):
        if (arr <= 0).any() or (arr >= dims).any():
            raise ConfigError([f"loopback.room: {name} of the array lies outside the "
                               f"{dims.tolist()} m room (array_position "
                               f"{centre.tolist()})"])
    absorption, order = room_absorption(room)
    pra.constants.set("c", float(c))
    off = pra.constants.get("frac_delay_length") // 2

    def image_sources(max_order):
        r = pra.ShoeBox(dims, fs=int(round(fs)), materials=pra.Material(absorption),
                        max_order=max_order, air_absorption=False)
        for s in src:
            r.add_source(s)
        r.add_microphone_array(pra.MicrophoneArray(pts.T, int(round(fs))))
        r.compute_rir()
        h = np.zeros((len(pts), len(src), n_taps))
        for i in range(len(pts)):
            for j in range(len(src)):
                x = np.asarray(r.rir[i][j], dtype=np.float64)[off:]
                n = min(len(x), n_taps - delay_samples)
                if n > 0:
                    h[i, j, delay_samples:delay_samples + n] = x[:n]
        return h

    from .freefield import impulse_responses
    direct = impulse_responses(points, sources, fs=fs, c=c, n_taps=n_taps,
                               fft_size=max(8192, 2 * n_taps), delay_samples=delay_samples)
    if order == 0:
        return direct
    return direct + image_sources(order) - image_sources(0)
