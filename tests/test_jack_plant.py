"""End to end: private jackd (dummy) + bpc-rt jack-plant + a sounddevice stream.

The controller side is a real PortAudio duplex stream (34 in / 31 out, 2048 Hz)
on the JACK host API, run in a child process so that PortAudio initializes
with ``JACK_DEFAULT_SERVER`` already set (it scans JACK once, at
``import sounddevice``).  The plant maps controller output ``o % 31`` to
controller input ``o`` with a per-channel delay and gain; staggered impulses
show the channel mapping, the gains and the loop delay.

Loop delay measured here (Debian jackd2 1.9.21, PortAudio 19.6.0, period 32):
a sample written in the stream callback comes back in the callback's input
``d + 64`` samples later with ``blocksize=32``, ``d + 32`` with
``blocksize=0`` (``d`` = delay of the plant response itself): one period for
the JACK cycle controller -> plant -> controller, and with an explicit
blocksize one more from PortAudio's buffer adaptation.

Run as a script (``--child``) it is that controller child.
"""

import ctypes.util
import importlib.util
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.realtime   # streams against the wall clock

ROOT = Path(__file__).resolve().parents[1]
PLANT = [sys.executable, "-m", "bpc_rt", "jack-plant"]   # the plant as a JACK client
FS, PERIOD, N_OUT, N_IN, N_TAPS = 2048, 32, 34, 31, 8
AMP = 0.5
SPACING = 64           # samples between the impulses of successive channels
FRAME = 2048           # one impulse per channel every FRAME samples
N_FRAMES = 2
REC_LEN = N_FRAMES * FRAME + 256


def plant_response():
    """out_o = g_o * in_(o mod 31), delayed by d_o samples."""
    d = np.array([(3 * o) % 7 for o in range(N_OUT)])
    g = np.array([(0.4 + 0.5 * o / (N_OUT - 1)) * (-1) ** o for o in range(N_OUT)])
    h = np.zeros((N_OUT, N_IN, N_TAPS))
    for o in range(N_OUT):
        h[o, o % N_IN, d[o]] = g[o]
    return h, d, g


def impulse_times(i):
    return [FRAME * r + SPACING * i for r in range(N_FRAMES)]


# ---------------------------------------------------------------- controller child
def child_main(out_path, device_name, blocksize):
    import threading

    import jack
    import sounddevice as sd

    devices = sd.query_devices()
    hostapis = sd.query_hostapis()
    jack_api = [k for k, a in enumerate(hostapis) if "JACK" in a["name"]]
    cands = [k for k, d in enumerate(devices)
             if d["name"] == device_name and d["hostapi"] in jack_api]
    if not cands:
        raise SystemExit(f"no JACK device {device_name!r} among "
                         f"{[(d['name'], hostapis[d['hostapi']]['name']) for d in devices]}")
    dev = cands[0]
    # PaError PaJack_GetClientName(const char **clientName): PortAudio's JACK client name
    name_p = ctypes.c_char_p()
    libname = getattr(sd, "_libname", None) or ctypes.util.find_library("portaudio")
    if ctypes.CDLL(libname).PaJack_GetClientName(ctypes.byref(name_p)) != 0:
        raise SystemExit("PaJack_GetClientName failed")
    pa_client = name_p.value.decode()

    play = np.zeros((REC_LEN, N_IN), np.float32)
    for i in range(N_IN):
        play[impulse_times(i), i] = AMP
    rec = np.zeros((REC_LEN, N_OUT), np.float32)
    st = {"start": -1, "pos": 0, "flags": 0, "flag_names": set(), "frames": set()}
    go, done = threading.Event(), threading.Event()

    def callback(indata, outdata, frames, time_info, status):
        if status:
            st["flags"] += 1
            st["flag_names"].add(str(status))
        st["frames"].add(frames)
        outdata[:] = 0.0
        if not go.is_set() or done.is_set():
            return
        pos = st["pos"]
        n = min(frames, REC_LEN - pos)
        outdata[:n] = play[pos:pos + n]
        rec[pos:pos + n] = indata[:n]
        st["pos"] = pos + n
        if st["pos"] >= REC_LEN:
            done.set()

    stream = sd.Stream(device=(dev, dev), samplerate=FS, blocksize=blocksize,
                       channels=(N_OUT, N_IN), dtype="float32", callback=callback)
    probe = jack.Client("wiring_probe", no_start_server=True)
    with stream:
        t0 = time.monotonic()
        while True:
            ok = True
            for k in range(N_IN):
                con = [p.name for p in probe.get_all_connections(f"{pa_client}:out_{k}")]
                ok &= con == [f"plant:in_{k + 1}"]
            for k in range(N_OUT):
                con = [p.name for p in probe.get_all_connections(f"{pa_client}:in_{k}")]
                ok &= con == [f"plant:out_{k + 1}"]
            if ok:
                break
            if time.monotonic() - t0 > 10:
                raise SystemExit(f"plant did not wire {pa_client} within 10 s")
            time.sleep(0.02)
        wired_after = time.monotonic() - t0
        flags_before_go = st["flags"]
        go.set()
        if not done.wait(REC_LEN / FS + 5):
            raise SystemExit(f"stream stalled: {st['pos']} of {REC_LEN} samples")
    probe.close()
    np.save(out_path, rec)
    info = {"pa_client": pa_client, "device": devices[dev]["name"],
            "latency": list(stream.latency), "wired_after_s": wired_after,
            "flags_before_go": flags_before_go, "flags": st["flags"],
            "flag_names": sorted(st["flag_names"]), "frames": sorted(st["frames"])}
    print(json.dumps(info), flush=True)


# ---------------------------------------------------------------------- the test
def _missing():
    """Why this test cannot run here, or None."""
    if shutil.which("jackd") is None or shutil.which("jack_wait") is None:
        return "jackd/jack_wait not installed (Debian package jackd2)"
    if ctypes.util.find_library("portaudio") is None:
        return "libportaudio not installed (Debian package libportaudio2)"
    try:
        import jack  # noqa: F401  (needs libjack; opens no client)
    except (ImportError, OSError) as exc:
        return f"JACK-Client: {exc}"
    if importlib.util.find_spec("sounddevice") is None:  # not imported here: see child_main
        return "sounddevice not installed"
    return None


@pytest.fixture(autouse=True)
def _jack_installed():
    # no skipping into green: CI installs these (tools/install-system-deps.sh)
    why = _missing()
    if why is not None:
        pytest.fail(f"the JACK path cannot be tested: {why}")


def _stop(proc, timeout=10):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def test_jack_server_start_stop_and_errors():
    from bpc_rt.audio.jackd import JackServer, server_running, unique_server_name
    from bpc_rt.errors import DeviceError

    name = unique_server_name("bpct")
    with JackServer(name, n_capture=3, n_playback=2) as srv:
        assert srv.running and server_running(name)
        ports = subprocess.run(["jack_lsp"], env=srv.env(), capture_output=True, text=True,
                               timeout=10).stdout.split()
        assert sorted(ports) == ["system:capture_1", "system:capture_2", "system:capture_3",
                                 "system:playback_1", "system:playback_2"]
        with pytest.raises(DeviceError, match="already running"):
            JackServer(name).start()
    assert not srv.running and not server_running(name)
    with pytest.raises(DeviceError, match="not found"):
        JackServer(unique_server_name(), jackd="no-such-jackd").start()
    with pytest.raises(DeviceError, match="exited with status"):
        JackServer(unique_server_name(), extra_args=["--no-such-option"]).start()
    with pytest.raises(ValueError):
        JackServer("bad name")


@pytest.mark.parametrize("device, blocksize, loop_delay", [
    ("system", 32, 64),   # the controller's own device; the plant rewires it
    ("plant", 0, 32),     # the plant opened as the device; PortAudio wires it
])
def test_duplex_stream_through_jack_plant(tmp_path, device, blocksize, loop_delay):
    from bpc_rt.audio.jackd import JackServer, unique_server_name

    h, d, g = plant_response()
    plant_npz = tmp_path / "plant.npz"
    np.savez(plant_npz, h=h, fs=FS)
    ready = tmp_path / "ready.json"
    rec_path = tmp_path / "rec.npy"
    t_start = time.monotonic()
    with JackServer(unique_server_name("bpct"), fs=FS, period=PERIOD,
                    n_capture=N_OUT, n_playback=N_IN) as srv:
        plant_out = open(tmp_path / "plant.out", "w+")
        plant_err = open(tmp_path / "plant.err", "w+")
        plant = subprocess.Popen(
            [*PLANT, "--server", srv.name, "--plant", str(plant_npz),
             "--ready-file", str(ready)], env=srv.env(), stdout=plant_out, stderr=plant_err,
            stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 20
            while not ready.exists():
                assert plant.poll() is None, f"plant died: {(tmp_path / 'plant.err').read_text()}"
                assert time.monotonic() < deadline, "plant not ready within 20 s"
                time.sleep(0.05)
            info = json.loads(ready.read_text())
            assert info["client"] == "plant" and info["blocksize"] == PERIOD
            assert info["inputs"][0] == "plant:in_1" and len(info["outputs"]) == N_OUT

            child = subprocess.run(
                [sys.executable, __file__, "--child", str(rec_path), device, str(blocksize)],
                env=srv.env(), capture_output=True, text=True, timeout=40)
            assert child.returncode == 0, f"child failed:\n{child.stderr}\n{child.stdout}"
            cinfo = json.loads(child.stdout.strip().splitlines()[-1])
        finally:
            rc = _stop(plant)
            plant_out.seek(0)
            plant_lines = plant_out.read().strip().splitlines()
            plant_err.seek(0)
            plant_log = plant_err.read()
            plant_out.close()
            plant_err.close()
    elapsed = time.monotonic() - t_start

    assert rc == 0, f"plant exit status {rc}:\n{plant_log}"
    stats = json.loads(plant_lines[-1])
    assert not ready.exists()
    assert cinfo["pa_client"].startswith("PortAudio")
    assert cinfo["frames"] == [PERIOD]

    rec = np.load(rec_path).astype(np.float64)
    measured = set()
    for o in range(N_OUT):
        i = o % N_IN
        y = rec[:, o]
        big = np.flatnonzero(np.abs(y) > 1e-3 * AMP)
        assert big.size == N_FRAMES, (f"input {o}: {big.size} impulses at {big.tolist()}, "
                                      f"expected {N_FRAMES}")
        delays = big - np.array(impulse_times(i)) - d[o]
        assert np.all(delays == delays[0]), f"input {o}: loop delays {delays.tolist()}"
        measured.add(int(delays[0]))
        np.testing.assert_allclose(y[big], AMP * g[o], rtol=1e-5,
                                   err_msg=f"gain of input {o}")
        rest = np.delete(y, big)
        assert np.abs(rest).max() < 1e-5 * AMP, f"input {o}: stray signal"
    assert measured == {loop_delay}, f"loop delays {sorted(measured)}, expected {loop_delay}"

    # rewiring the graph at start-up may cost JACK a few xruns; once wired, the
    # steady state is what counts (this VM has multi-ms stalls: at most 2)
    steady = cinfo["flags"] - cinfo["flags_before_go"]
    assert steady <= 2, f"stream status flags {cinfo['flag_names']} x{steady} after wiring"
    assert cinfo["flags"] <= 6, f"stream status flags {cinfo['flag_names']} x{cinfo['flags']}"
    assert stats["xruns_since_wired"] <= 2 and stats["xruns"] <= 6, stats
    assert stats["bad_blocks"] == 0, stats
    assert stats["callbacks"] > REC_LEN / PERIOD
    print(f"\n{device} blocksize={blocksize}: loop delay {loop_delay} + d samples, "
          f"wired in {cinfo['wired_after_s']:.3f} s, stream flags {cinfo['flags']}, "
          f"plant xruns {stats['xruns']}, plant callback median "
          f"{stats['callback_ms_median']:.3f} ms max {stats['callback_ms_max']:.3f} ms, "
          f"PortAudio latency {cinfo['latency']}, test {elapsed:.1f} s")


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--child":
    child_main(sys.argv[2], sys.argv[3], int(sys.argv[4]))
