"""A simulated acoustic plant as a JACK client, between a controller's ports.

    bpc-rt jack-plant --server NAME (--plant FILE.npz | --config FILE.yaml)
        [--client-name plant]
        [--connect-to REGEX] [--noise-rms X] [--latency-blocks N] [--seed S]
        [--ready-file PATH]

``FILE.npz`` holds ``h`` (n_out, n_in, N) float64 and ``fs`` (must equal the
server's rate), optionally ``noise_rms`` (scalar or (n_out,), used unless
``--noise-rms`` is given).  The client registers ``in_1..in_{n_in}``
(loudspeaker signals) and ``out_1..out_{n_out}`` (microphone signals) and, each
JACK period, computes ``out = h * in + noise`` (``audio.fir.PartitionedFir``), delayed by
``--latency-blocks`` more periods, with preallocated arrays (sensor noise: a
precomputed white table of ``2**15`` samples per channel, played in a loop).

Wiring.  A controller that uses ``sounddevice`` is a PortAudio client: PortAudio
opens ONE JACK client per process, named ``PortAudio`` (JACK renames a second
one ``PortAudio-01`` and so on), when PortAudio initializes, i.e. at
``import sounddevice``.  Opening a stream registers ports ``in_0..in_{C-1}`` and
``out_0..out_{C-1}`` (0-based; a second open stream in the same process
continues the numbering), and starting it connects them, in order, to the
ports of the client that was chosen as the PortAudio "device" (each JACK
client with audio ports is one device, e.g. ``system``; there is no option or
environment variable to turn this off in PortAudio 19.6).  This tool watches
port registrations and connections (JACK callbacks only set a flag; all
(dis)connecting is done by the main thread) and, for the first client whose
name matches ``--connect-to`` (default ``PortAudio(-[0-9]+)?``) and has ports:

* removes their connections to physical ports (``system:*``) and wrong
  connections to this plant's ports,
* connects controller output k -> plant ``in_{k+1}`` and plant ``out_{k+1}``
  -> controller input k (ports sorted by their number, channel order kept).

A controller that opened this plant as its device (``plant`` appears in the
PortAudio device list when the plant runs before the controller starts) gets
the same connections from PortAudio itself.

Loop delay (measured, jackd2 1.9.21 dummy backend, PortAudio 19.6.0, period 32
at 2048 Hz; tests/test_jack_plant.py asserts the first two rows).  A sample
written in the controller's duplex stream callback comes back in that
callback's input ``L + d`` samples later, ``d`` being the delay inside ``h``:

* ``sd.Stream(blocksize=32)`` (= period): ``L = 64 + 32 * latency_blocks``;
* ``sd.Stream(blocksize=0)`` (PortAudio's "unspecified"): ``L = 32 + 32 *
  latency_blocks``.

32 samples are JACK's: the graph controller -> plant -> controller is a cycle,
and JACK runs the edge that closes it one period late.  The other 32 with an
explicit blocksize are PortAudio's buffer adaptation (its reported output
latency grows by the same 32).  In the terms of the loopback backend
(output of callback k first heard at callback k + latency_blocks), the JACK
path with blocksize 32 is ``latency_blocks = 2``, with blocksize 0 it is 1.
The latency PortAudio reports for the ``plant`` device is meaningless (about
2**32 frames: the plant's ports declare no latency).

On exit (SIGTERM/SIGINT, or the server going away) it prints one JSON line
with its statistics (callbacks, xruns, callback times) to stdout.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import re
import signal
import sys
import threading
import time

import numpy as np

from ..kernels.jack_post import post as _post
from .fir import PartitionedFir

NOISE_TABLE_LEN = 1 << 15
_NUM_RE = re.compile(r"(\d+)$")


def load_plant(path):
    with np.load(path) as z:
        if "h" not in z or "fs" not in z:
            raise SystemExit(f"jack_plant: {path} must hold arrays 'h' and 'fs'")
        h = np.asarray(z["h"], dtype=np.float64)
        fs = float(z["fs"])
        noise_rms = np.asarray(z["noise_rms"], np.float64) if "noise_rms" in z else 0.0
    if h.ndim != 3 or min(h.shape) < 1:
        raise SystemExit(f"jack_plant: h in {path} must be (n_out, n_in, N), got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise SystemExit(f"jack_plant: h in {path} has NaN or inf")
    return h, fs, noise_rms


def plant_from_config(path):
    """h, fs and noise_rms of the loopback plant that a bpc-rt config describes, at the
    card's rate (``audio.fs`` of a multirate config)."""
    from ..config import load_config
    from ..errors import BpcError
    from ..geometry import build_geometry
    from ..plan import make_plan
    from ..signals import make_primary
    from .plant import build_plant
    try:
        cfg = load_config(path)
        geo = build_geometry(cfg.geometry)
        plan = make_plan(cfg, geo)
        primary = make_primary(cfg.signal, plan.fs)
        plan = plan.card_plan()
        plant = build_plant(cfg, geo, plan, primary)
    except BpcError as exc:
        raise SystemExit(f"jack_plant: {type(exc).__name__}: {exc}") from None
    return plant.h, plan.fs, plant.noise_rms


def _port_number(port):
    m = _NUM_RE.search(port.shortname)
    return int(m.group(1)) if m else -1


class Plant:
    def __init__(self, jack, h, fs, server, client_name, connect_to, noise_rms,
                 latency_blocks, seed):
        self.jack = jack
        try:
            self.client = jack.Client(client_name, servername=server, no_start_server=True)
        except jack.JackOpenError as exc:
            raise SystemExit(f"jack_plant: cannot open a client on JACK server {server!r}: "
                             f"{exc}") from exc
        self.name = self.client.name
        if abs(self.client.samplerate - fs) > 1e-6:
            self.client.close()
            raise SystemExit(f"jack_plant: plant fs={fs:g} Hz but server {server!r} runs at "
                             f"{self.client.samplerate} Hz")
        self.block = self.client.blocksize
        self.n_out, self.n_in, _ = h.shape
        self.connect_to = re.compile(connect_to)
        self.fir = PartitionedFir(h, self.block)
        self.n_paths = int(np.count_nonzero(np.any(h != 0.0, axis=2)))
        self.xin = np.zeros((self.n_in, self.block))
        self.y = np.zeros((self.n_out, self.block))
        rng = np.random.default_rng(seed)
        self.noise = np.zeros((self.n_out, NOISE_TABLE_LEN))
        if np.any(noise_rms > 0):
            self.noise[:] = noise_rms[:, None] * rng.standard_normal(self.noise.shape)
        self.ring = np.zeros((self.n_out, latency_blocks * self.block))
        self.state = np.zeros(2, np.int64)
        self.times = np.zeros(4096)
        self.n_calls = 0
        self.n_bad_blocks = 0
        self.n_xruns = 0
        self.xruns_at_wired = 0   # xruns until the wiring last changed (graph changes)
        self.wake = threading.Event()
        self.stop = threading.Event()
        self.server_gone = False
        self.controller = None
        self.wired = False
        self.ready_file = None
        self.ready_info = {}

        self.inports = [self.client.inports.register(f"in_{k + 1}") for k in range(self.n_in)]
        self.outports = [self.client.outports.register(f"out_{k + 1}")
                         for k in range(self.n_out)]
        # compile / load the numba kernels now, not in the first JACK cycle
        self.fir.process(self.xin, self.y)
        _post(self.y, self.noise, self.ring, self.state)
        self.fir.reset()
        self.ring[:] = 0.0
        self.state[:] = 0

        self.client.set_process_callback(self._process)
        self.client.set_xrun_callback(self._on_xrun)
        self.client.set_shutdown_callback(self._on_shutdown)
        self.client.set_port_registration_callback(self._on_graph_change, only_available=False)
        self.client.set_port_connect_callback(self._on_connect, only_available=False)

    # --- JACK threads: no JACK calls, no waiting ---------------------------------
    def _process(self, frames):
        t0 = time.perf_counter()
        if frames != self.block:
            self.n_bad_blocks += 1
            for p in self.outports:
                p.get_array()[:] = 0.0
            return
        xin, y = self.xin, self.y
        for k, p in enumerate(self.inports):
            xin[k] = p.get_array()
        self.fir.process(xin, y)
        _post(y, self.noise, self.ring, self.state)
        for k, p in enumerate(self.outports):
            p.get_array()[:] = y[k]
        self.times[self.n_calls & 4095] = time.perf_counter() - t0
        self.n_calls += 1

    def _on_xrun(self, delay_usecs):
        self.n_xruns += 1

    def _on_shutdown(self, status, reason):
        self.server_gone = True
        self.stop.set()
        self.wake.set()

    def _on_graph_change(self, *args):
        self.wake.set()

    def _on_connect(self, a, b, connect):
        self.wake.set()

    # --- main thread -------------------------------------------------------------
    def _controller_ports(self):
        """(client name, outputs, inputs) of the controller, or None."""
        clients = {}
        for port in self.client.get_ports(is_audio=True):
            cname = port.name.split(":", 1)[0]
            if cname == self.name or not self.connect_to.fullmatch(cname):
                continue
            outs, ins = clients.setdefault(cname, ([], []))
            (outs if port.is_output else ins).append(port)
        if not clients:
            return None
        cname = self.controller if self.controller in clients else sorted(clients)[0]
        outs, ins = clients[cname]
        return cname, sorted(outs, key=_port_number), sorted(ins, key=_port_number)

    def _safe(self, fn, *args):
        try:
            fn(*args)
            return True
        except self.jack.JackError:
            return False  # a port went away meanwhile: the next pass sees it

    def reconcile(self):
        found = self._controller_ports()
        if found is None:
            if self.controller is not None:
                log(f"controller {self.controller} left")
                self.controller, self.wired = None, False
                self._update_ready()
            return
        cname, c_outs, c_ins = found
        if cname != self.controller:
            log(f"controller {cname}: {len(c_outs)} outputs, {len(c_ins)} inputs")
            self.controller, self.wired = cname, False
        own = {p.name for p in self.inports} | {p.name for p in self.outports}
        n_fwd = min(len(c_outs), self.n_in)
        n_back = min(len(c_ins), self.n_out)
        # Read every connection first, then change: in jackd2 a read of the graph that
        # follows a change waits for the next period (the change is applied there).
        plan = []  # (source, destination) and whether to connect it
        for k, cport in enumerate(c_outs):
            want = self.inports[k].name if k < n_fwd else None
            have = self.client.get_all_connections(cport)
            plan += [((cport.name, p.name), False) for p in have
                     if p.name != want and (p.name in own or p.is_physical)]
            if want is not None and want not in {p.name for p in have}:
                plan.append(((cport.name, want), True))
        for k, cport in enumerate(c_ins):
            want = self.outports[k].name if k < n_back else None
            have = self.client.get_all_connections(cport)
            plan += [((p.name, cport.name), False) for p in have
                     if p.name != want and (p.name in own or p.is_physical)]
            if want is not None and want not in {p.name for p in have}:
                plan.append(((want, cport.name), True))
        changes = 0
        for (src, dst), connect in sorted(plan, key=lambda item: item[1]):
            fn = self.client.connect if connect else self.client.disconnect
            changes += self._safe(fn, src, dst)
        if changes or not self.wired:
            log(f"wired {cname}: {n_fwd} outputs -> plant in_1..in_{n_fwd}, plant "
                f"out_1..out_{n_back} -> {n_back} inputs ({changes} changes)")
            self.wired = True
            self.xruns_at_wired = self.n_xruns
            self._update_ready()

    def _update_ready(self):
        if self.ready_file:
            self.ready_info.update(controller=self.controller, wired=self.wired)
            write_ready(self.ready_file, self.ready_info)

    def run(self, ready_file=None, poll=0.25):
        """Activate, write ``ready_file``, keep the wiring right until stopped."""
        self.client.activate()
        self.client.get_ports()  # lets the callbacks see ports that existed before
        self.ready_file = ready_file
        self.ready_info = {
            "client": self.name, "pid": os.getpid(), "fs": self.client.samplerate,
            "blocksize": self.block, "n_in": self.n_in, "n_out": self.n_out,
            "inputs": [p.name for p in self.inports],
            "outputs": [p.name for p in self.outports]}
        self._update_ready()
        log(f"running as {self.name!r}: {self.n_in} inputs, {self.n_out} outputs, "
            f"{self.fir.n_taps} taps, {self.n_paths} nonzero paths, "
            f"period {self.block} at {self.client.samplerate} Hz")
        gc.freeze()
        warned_period = False
        while not self.stop.is_set():
            if self.wake.wait(poll):
                # a burst of graph changes (PortAudio connects its ports one by one):
                # let it settle for up to 0.5 s, then act once
                settle = time.monotonic() + 0.5
                while self.wake.is_set() and time.monotonic() < settle:
                    self.wake.clear()
                    self.wake.wait(0.03)
            self.wake.clear()
            if self.stop.is_set():
                break
            if self.n_bad_blocks and not warned_period:
                log(f"the JACK period changed from {self.block}: the plant outputs silence")
                warned_period = True
            try:
                self.reconcile()
            except self.jack.JackError as exc:
                log(f"rewiring failed: {exc}")
        if not self.server_gone:
            self.client.deactivate()
        self.client.close()
        if ready_file:
            try:
                os.unlink(ready_file)
            except OSError:
                pass

    def stats(self):
        n = min(self.n_calls, self.times.size)
        t = self.times[:n] * 1e3
        return {"callbacks": self.n_calls, "xruns": self.n_xruns,
                "xruns_since_wired": self.n_xruns - self.xruns_at_wired,
                "bad_blocks": self.n_bad_blocks, "server_gone": self.server_gone,
                "callback_ms_median": float(np.median(t)) if n else None,
                "callback_ms_max": float(t.max()) if n else None,
                "controller": self.controller}


def log(msg):
    print(f"jack_plant: {msg}", file=sys.stderr, flush=True)


def stats_from_log(text: str) -> dict | None:
    """The stats the plant prints as it ends (its last line that is a JSON object), from
    its output, or None (it did not end, or not cleanly)."""
    for line in text.splitlines()[::-1]:
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                pass
    return None


def write_ready(path, info):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(info, fh)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="bpc-rt jack-plant",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", required=True, help="JACK server name")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--plant", help="npz with h (n_out, n_in, N) and fs")
    src.add_argument("--config", help="a bpc-rt YAML config: play its simulated plant (the "
                                      "loopback card's, sensor noise included)")
    ap.add_argument("--client-name", default="plant")
    ap.add_argument("--connect-to", default=r"PortAudio(-[0-9]+)?",
                    help="regex (full match) for the controller's JACK client name")
    ap.add_argument("--noise-rms", type=float, default=None,
                    help="sensor noise RMS on every output (default: the npz's noise_rms, "
                         "else 0)")
    ap.add_argument("--latency-blocks", type=int, default=0,
                    help="extra delay of the plant output, in JACK periods")
    ap.add_argument("--seed", type=int, default=0, help="noise seed")
    ap.add_argument("--ready-file",
                    help="JSON file written once the ports are registered (client and port "
                         "names), rewritten with 'controller' and 'wired' when the wiring "
                         "changes, removed on exit")
    args = ap.parse_args(argv)
    if args.latency_blocks < 0 or (args.noise_rms is not None and args.noise_rms < 0):
        ap.error("--latency-blocks and --noise-rms must be >= 0")

    if args.config:
        h, fs, noise_rms = plant_from_config(args.config)
    else:
        h, fs, noise_rms = load_plant(args.plant)
    if args.noise_rms is not None:
        noise_rms = args.noise_rms
    try:
        noise_rms = np.broadcast_to(np.asarray(noise_rms, np.float64), (h.shape[0],))
    except ValueError:
        raise SystemExit(f"jack_plant: noise_rms must be a scalar or have {h.shape[0]} "
                         "values") from None
    if np.any(noise_rms < 0) or not np.all(np.isfinite(noise_rms)):
        raise SystemExit("jack_plant: noise_rms must be finite and >= 0")
    import jack

    from ..engine import audio_thread_first

    plant = Plant(jack, h, fs, args.server, args.client_name, args.connect_to,
                  noise_rms, args.latency_blocks, args.seed)

    def on_signal(signum, frame):
        plant.stop.set()
        plant.wake.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # the process callback needs the GIL: the main thread hands it over at once
    # and, where allowed, is never descheduled while holding it (SCHED_FIFO 1)
    with audio_thread_first(realtime=True):
        plant.run(args.ready_file)
    print(json.dumps(plant.stats()), flush=True)
    if plant.server_gone:
        log("the JACK server shut down")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
