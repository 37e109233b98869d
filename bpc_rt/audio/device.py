"""The device backend: a sounddevice (PortAudio) duplex stream.

This is the only module that imports sounddevice, so everything else works
where PortAudio is missing. PortAudio's errors are translated into
DeviceError at one choke point (:func:`_check`).
"""

from __future__ import annotations

import contextlib
import time

from ..errors import DeviceError

__all__ = ["DeviceBackend", "list_devices", "find_device"]


def _sd():
    try:
        import sounddevice as sd
    except OSError as exc:  # the PortAudio library is missing
        raise DeviceError(f"PortAudio is not available ({exc}); install libportaudio2, "
                          f"or use audio.backend: loopback") from None
    return sd


@contextlib.contextmanager
def _check(what: str):
    """Translate PortAudio's errors into DeviceError naming ``what`` failed."""
    sd = _sd()
    try:
        yield sd
    except sd.PortAudioError as exc:
        raise DeviceError(f"{what}: {exc}") from None


def list_devices() -> list[dict]:
    """Every PortAudio device with its host API and channel counts."""
    with _check("listing devices") as sd:
        apis = sd.query_hostapis()
        out = []
        for i, d in enumerate(sd.query_devices()):
            out.append({"index": i, "name": d["name"],
                        "host_api": apis[d["hostapi"]]["name"],
                        "inputs": d["max_input_channels"], "outputs": d["max_output_channels"],
                        "default_samplerate": d["default_samplerate"]})
    return out


def find_device(device, host_api, n_in: int, n_out: int) -> int:
    """The index of the device named (substring, case-insensitive) or numbered ``device``.

    ``None`` takes the first device of ``host_api`` (or the default device)
    with enough channels. Raises DeviceError naming what is available.
    """
    devs = list_devices()
    if host_api is not None:
        cands = [d for d in devs if host_api.lower() in d["host_api"].lower()]
        if not cands:
            apis = sorted({d["host_api"] for d in devs})
            raise DeviceError(f"audio.host_api: no host API matches {host_api!r} "
                              f"(available: {', '.join(apis) or 'none'})")
    else:
        cands = devs
    if isinstance(device, int):
        match = [d for d in cands if d["index"] == device]
    elif device is not None:
        match = [d for d in cands if device.lower() in d["name"].lower()]
    else:
        match = [d for d in cands if d["inputs"] >= n_in and d["outputs"] >= n_out]
    if not match:
        listing = "; ".join(f"{d['index']}: {d['name']} ({d['host_api']}, "
                            f"{d['inputs']} in / {d['outputs']} out)" for d in cands)
        raise DeviceError(f"audio.device: no device matches {device!r} with {n_in} inputs "
                          f"and {n_out} outputs (devices: {listing or 'none'})")
    d = match[0]
    if d["inputs"] < n_in or d["outputs"] < n_out:
        raise DeviceError(f"audio.device: {d['name']!r} has {d['inputs']} inputs and "
                          f"{d['outputs']} outputs; the channel maps need {n_in} and {n_out}")
    return d["index"]


class DeviceBackend:
    """A PortAudio duplex stream of ``block`` frames, float32, driving the engine."""

    name = "device"

    def __init__(self, *, fs: float, block: int, n_in: int, n_out: int, device=None,
                 host_api=None, latency="low"):
        self.fs, self.block, self.n_in, self.n_out = float(fs), int(block), n_in, n_out
        self.device_index = find_device(device, host_api, n_in, n_out)
        self.latency = latency
        self._stream = None

    def _check_rate(self, sd) -> None:
        """The card's rate, or DeviceError in one line naming the one the device runs."""
        try:
            sd.check_input_settings(device=self.device_index, channels=self.n_in,
                                    dtype="float32", samplerate=self.fs)
            sd.check_output_settings(device=self.device_index, channels=self.n_out,
                                     dtype="float32", samplerate=self.fs)
        except sd.PortAudioError as exc:
            if "sample rate" not in str(exc).lower():
                raise
            have = sd.query_devices(self.device_index)["default_samplerate"]
            raise DeviceError(f"the card's rate: device {self.device_index} does not offer "
                              f"{self.fs:g} Hz (it runs at {have:g} Hz); set the card's rate "
                              f"(audio.fs, or fs at one rate) to {have:g} and the control "
                              f"rate fs to {have:g} / R") from None

    def start(self, callback) -> None:
        with _check(f"opening device {self.device_index} at {self.fs:g} Hz") as sd:
            self._check_rate(sd)
            self._stream = sd.Stream(samplerate=self.fs, blocksize=self.block,
                                     device=(self.device_index, self.device_index),
                                     channels=(self.n_in, self.n_out), dtype="float32",
                                     latency=self.latency, callback=callback,
                                     prime_output_buffers_using_stream_callback=False)
            self._stream.start()

    realtime = True

    def advance(self, n_blocks: int, blocks_done, timeout_s: float | None = None) -> None:
        """Wait until ``n_blocks`` more blocks have run, or ``timeout_s`` has passed."""
        target = blocks_done() + int(n_blocks)
        period = self.block / self.fs
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while blocks_done() < target:
            if self._stream is None or not self._stream.active:
                raise DeviceError("the audio stream stopped (device lost, or the "
                                  "callback aborted)")
            if deadline is not None and time.monotonic() >= deadline:
                return
            time.sleep(min(period, 0.02))

    def stop(self) -> None:
        if self._stream is not None:
            with _check("closing the stream"):
                self._stream.stop()
                self._stream.close()
            self._stream = None

    @property
    def latency_s(self) -> float:
        """Round trip as PortAudio reports it (input + output), or two blocks before the
        stream is open."""
        if self._stream is not None:
            return float(sum(self._stream.latency))
        return 2.0 * self.block / self.fs

    def describe(self) -> dict:
        info = {"backend": "device", "device_index": self.device_index}
        if self._stream is not None:
            info["latency_s"] = list(self._stream.latency)
        with contextlib.suppress(DeviceError):
            d = list_devices()[self.device_index]
            info.update(device=d["name"], host_api=d["host_api"])
        return info
