"""The loopback card is a real backend: test it as one, with a plain callback."""

import numpy as np
import pytest

from bpc_rt.audio.loopback import LoopbackBackend
from bpc_rt.audio.plant import build_plant, model_paths
from bpc_rt.config import loads_config, validate_data
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.plan import make_plan
from bpc_rt.signals import band_noise, make_primary, render

CFG = """
geometry: {n_mics: 6, mic_layout: fibonacci, sphere_radius: 0.3, source_radius: 0.6}
acoustics: {ir_taps: 128}
loopback: {latency_blocks: LAT, snr_db: null}
audio: {block: 16}
control: {path_taps: 96}
"""


def _setup(lat=2, extra=""):
    import yaml
    data = yaml.safe_load(CFG.replace("LAT", str(lat)))
    data.update(yaml.safe_load(extra) or {})   # a section in extra replaces CFG's
    cfg = validate_data(data)
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    return cfg, geo, plan


def test_standard_layout():
    _, _, plan = _setup()
    assert plan.ref_in == 0
    assert plan.mic_in.tolist() == [1, 2, 3, 4, 5, 6]
    assert plan.int_in.tolist() == [7, 8]
    assert plan.src_out.tolist() == [0, 1, 2, 3, 4, 5] and plan.pri_out == 6
    assert (plan.n_in, plan.n_out) == (9, 7)
    assert plan.describe()["inputs"]["error_mics"] == [2, 3, 4, 5, 6, 7]


@pytest.mark.parametrize("lat", [1, 3])
def test_impulse_through_card_is_latency_plus_plant(lat):
    cfg, geo, plan = _setup(lat)
    plant = build_plant(cfg, geo, plan)
    card = LoopbackBackend(plant, fs=plan.fs, block=plan.block, latency_blocks=lat)
    B, n_blocks = plan.block, 16
    rec = np.zeros((n_blocks * B, plan.n_in))
    k = [0]

    def cb(indata, outdata, frames, time_info, status):
        assert indata.dtype == np.float32 and indata.shape == (B, plan.n_in)
        rec[k[0] * B:(k[0] + 1) * B] = indata
        outdata[:] = 0.0
        if k[0] == 0:
            outdata[0, 2] = 1.0        # an impulse on source 3
            outdata[0, plan.pri_out] = 0.5
        k[0] += 1

    card.start(cb)
    card.advance(n_blocks)
    assert k[0] == n_blocks
    d = lat * B
    got = rec[d:d + 96, plan.mic_in[4]]
    want = plant.h[plan.mic_in[4], 2, :96] + 0.5 * plant.h[plan.mic_in[4], plan.pri_out, :96]
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert np.abs(rec[:d]).max() == 0.0
    # the reference input is the primary command, looped back electrically
    assert rec[d + cfg.loopback.converter_delay, plan.ref_in] == pytest.approx(0.5)
    # and the from-plant model is the same response with the latency in it
    g = model_paths(cfg, geo, plan)
    np.testing.assert_allclose(g[4, 2, d:d + 40], plant.h[plan.mic_in[4], 2, :40], atol=1e-12)
    assert np.abs(g[:, :, :d]).max() == 0.0


def test_sensor_noise_at_snr_and_mismatch():
    cfg, geo, plan = _setup(1, "loopback: {latency_blocks: 1, snr_db: 20, "
                               "plant_speed_of_sound: 350.0}\n")
    prim = make_primary(cfg.signal, plan.fs)
    plant = build_plant(cfg, geo, plan, prim)
    assert plant.speed_of_sound == 350.0
    assert plant.noise_rms[plan.ref_in] == 0.0
    field = np.array([np.convolve(render(prim, 4096), plant.h[ch, plan.pri_out])[256:4096]
                      for ch in plan.mic_in])
    mean_rms = np.mean(np.sqrt(np.mean(field ** 2, axis=1)))
    assert plant.noise_rms[plan.mic_in[0]] == pytest.approx(mean_rms / 10.0, rel=0.02)
    # the model keeps the model's c: it differs from the plant
    g = model_paths(cfg, geo, plan)
    assert np.abs(g[0, 0, 16:16 + 64] - plant.h[plan.mic_in[0], 0, :64]).max() > 1e-3


def test_latency_zero_refused():
    cfg, geo, plan = _setup()
    with pytest.raises(ValueError, match="latency_blocks must be >= 1"):
        LoopbackBackend(build_plant(cfg, geo, plan), fs=plan.fs, block=16, latency_blocks=0)


def test_band_noise_periodic_and_band_limited():
    x = band_noise(4096, 2048.0, (100.0, 500.0), 0.25, seed=3)
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(0.25)
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(4096, 1 / 2048)
    assert spec[(f < 99) | (f > 501)].sum() < 1e-20 * spec.sum()


def test_tone_render_phase():
    cfg = loads_config("signal: {kind: tone, frequency_hz: 256, level: 0.3}")
    p = make_primary(cfg.signal, 2048.0)
    x = render(p, 16)
    np.testing.assert_allclose(x, 0.3 * np.sin(2 * np.pi * 256 / 2048 * np.arange(16)))


def _record(card, n_in, n_out, n_samples, drive, at_block=None):
    """Run ``card`` for ``n_samples`` with outputs ``drive`` (n_samples, n_out); its inputs.
    ``at_block(k)``, if given, is called in the callback of each block ``k``."""
    B = card.block
    rec = np.zeros((n_samples, n_in), np.float32)
    k = [0]

    def cb(indata, outdata, frames, time_info, status):
        if (k[0] + 1) * B > n_samples:      # a paced card runs on until stopped
            outdata[:] = 0.0
            return
        if at_block is not None:
            at_block(k[0])
        rec[k[0] * B:(k[0] + 1) * B] = indata
        outdata[:] = drive[k[0] * B:(k[0] + 1) * B]
        k[0] += 1

    card.start(cb)
    card.advance(n_samples // B)
    card.stop()
    return rec


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_card_inputs_bit_for_bit_the_same_for_any_block_size(dtype):
    """Same output samples, same latency in samples: the same input bits, block 16 or 64,
    whichever the plant's arithmetic."""
    cfg, geo, plan = _setup(4)
    plant = build_plant(cfg, geo, plan)
    rng = np.random.default_rng(3)
    n = 64 * 24
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    a = _record(LoopbackBackend(plant, fs=plan.fs, block=16, latency_blocks=4, dtype=dtype),
                plan.n_in, plan.n_out, n, drive)
    b = _record(LoopbackBackend(plant, fs=plan.fs, block=64, latency_blocks=1, dtype=dtype),
                plan.n_in, plan.n_out, n, drive)
    assert np.abs(a).max() > 0.01
    assert np.array_equal(a, b)


@pytest.mark.parametrize("block, lat, paced, split", [
    (16, 1, False, None), (64, 2, False, None), (48, 1, False, False), (48, 1, False, True),
    (20, 1, False, True), (16, 1, True, True)])
def test_plant_thread_gives_the_same_bits(block, lat, paced, split):
    """The plant split between the card's thread and the worker, beside the callback: the
    card's inputs are bit-for-bit the serial card's, unpaced (the worker spinning) and
    paced (the worker asleep between blocks, woken by each request), blocks of a power of
    two and not (48: boundaries of several levels inside each block, the worker's share),
    with the smallest level's in-block part in the card's thread (``split``: a ring of
    its own) or not; the thread ends with the card."""
    import threading
    cfg, geo, plan = _setup(lat)
    plant = build_plant(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    rng = np.random.default_rng(7)
    n = 64 * (6 if paced else 30)         # paced: 24 blocks of 7.8 ms, longer than a spin
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    serial = LoopbackBackend(plant, fs=plan.fs, block=block, latency_blocks=lat)
    threaded = LoopbackBackend(plant, fs=plan.fs, block=block, latency_blocks=lat,
                               plant_thread=True, paced=paced, plant_split=split)
    assert not serial.plant_thread and threaded.plant_thread
    if split is not None:
        assert threaded.plant_split == split and threaded.describe()["plant_split"] == split
    a = _record(serial, plan.n_in, plan.n_out, n, drive)
    b = _record(threaded, plan.n_in, plan.n_out, n, drive)
    assert np.abs(a).max() > 0.01
    assert np.array_equal(a, b)
    assert not any(t.name == "bpc-loopback-plant" for t in threading.enumerate())


_WARM_CHECK = """
import numpy as np
from bpc_rt.audio import loopback as lb
from bpc_rt.audio.plant import PlantModel
fns = (lb._serve, lb._post, lb._finish, lb._ctrl_get, lb._ctrl_set)
h = np.random.default_rng(0).standard_normal((3, 2, 40))
plant = PlantModel(h=h, noise_rms=np.zeros(3), speed_of_sound=340.0)
for dtype, thread in (("float32", True), ("float64", False)):
    card = lb.LoopbackBackend(plant, fs=2000.0, block=16, dtype=dtype, plant_thread=thread)
    card.prepare(lambda *a: None)
    print(dtype, [len(f.signatures) for f in fns])
    card.start(lambda i, o, f, t, s: o.fill(0.1))   # a run loads nothing more
    card.advance(40)
    card.stop()
    print(dtype, [len(f.signatures) for f in fns])
"""


def test_prepare_loads_the_plant_workers_functions():
    """``prepare`` loads the plant worker's jitted functions before the stream (in a fresh
    process: each is a dispatcher loaded at its first call, which would otherwise be the
    worker's first block, inside the stream), with the types a run then calls them with;
    a card without a worker loads none."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", _WARM_CHECK], capture_output=True, text=True,
                         timeout=300, check=True).stdout.split("\n")
    assert out[0] == "float32 [1, 1, 1, 1, 1]"
    assert out[1] == "float32 [1, 1, 1, 1, 1]"          # the run used what prepare loaded
    assert out[2] == "float64 [1, 1, 1, 1, 1]"          # no float64 worker: nothing more
    assert out[3] == "float64 [1, 1, 1, 1, 1]"


@pytest.mark.parametrize("block, split", [(16, False), (48, False), (48, True)])
def test_plant_worker_late_loses_the_block_with_the_same_bits(monkeypatch, block, split):
    """A worker that has not taken a block when the card's thread has run its own part
    (descheduled, or asleep) loses it to the card's thread, which runs the block's whole
    plant itself, its run-ahead part too: the card's inputs are still bit-for-bit the
    serial card's. Here the worker plays the first blocks, then stops for good (its
    stop flag, set in block 6's callback: it ends after the block it is on), as a worker
    descheduled from then on, and the card's thread plays the rest. (A worker put to
    sleep between blocks instead, ``IDLE_S`` 0, won the race for every block in 2 of 8
    runs at blocks of 48 with the split: its run-ahead outlasted the card's return to
    Python, so a request never found it asleep.)"""
    from bpc_rt.audio import loopback
    monkeypatch.setattr(loopback._PlantWorker, "SPINS", 1)
    monkeypatch.setattr(loopback._PlantWorker, "nudge", lambda self: None)   # gone
    cfg, geo, plan = _setup(1)
    plant = build_plant(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    rng = np.random.default_rng(8)
    n = 64 * 30
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    serial = LoopbackBackend(plant, fs=plan.fs, block=block)
    threaded = LoopbackBackend(plant, fs=plan.fs, block=block, plant_thread=True,
                               plant_split=split)

    def stop_worker(k):
        if k == 6:
            loopback._ctrl_set(threaded._worker.ctrl, loopback.R_STOP, 1)

    a = _record(serial, plan.n_in, plan.n_out, n, drive)
    b = _record(threaded, plan.n_in, plan.n_out, n, drive, stop_worker)
    assert np.abs(a).max() > 0.01
    assert np.array_equal(a, b)
    assert 0 < threaded.plant_takeovers <= n // block
    assert threaded.plant_takeovers >= n // block - 7     # the worker played 0-6 at most
    assert threaded.describe()["plant_takeovers"] == threaded.plant_takeovers


def test_split_pays_where_other_levels_work_inside_the_block():
    """The smallest level moves to the head's thread only where the other levels have
    boundaries inside a block worth at least the head: never at blocks that divide the
    second level's (only the smallest has boundaries inside them), nor with no levels; at
    36 or 48 for a long plant, yes."""
    from bpc_rt.audio.mimo_fir import MimoFir
    h = np.random.default_rng(0).standard_normal((12, 10, 256))
    pays = {b: MimoFir(h, b).split_pays(b) for b in (16, 32, 36, 48)}
    assert pays == {16: False, 32: False, 36: True, 48: True}
    # 64 (one boundary of the level of 32 inside a block) is the model's to weigh: the
    # head's four blocks of 16 against it, about even on this small plant
    assert not MimoFir(h[:, :, :16], 48).split_pays(48)      # no levels: nothing to move
    assert MimoFir(h, 48).levels[0][0] == 16


@pytest.mark.parametrize("idle_s, most, least", [(None, 2, 0), (0.0005, None, 15)])
def test_unpaced_worker_stays_awake_through_a_slow_callback(monkeypatch, idle_s, most,
                                                            least):
    """An unpaced card's worker spins (``IDLE_S``, 20 ms) through callbacks of 3 ms (longer
    than the 1.5 ms it spun before, after which every block found it asleep and woke it):
    it goes to sleep at most once or twice in 20 blocks, even where the card's thread takes
    blocks over (this plant's head is short); with a bound shorter than the callback,
    nearly every block finds it asleep (so the count can fail)."""
    import time as _time
    from bpc_rt.audio import loopback
    if idle_s is not None:
        monkeypatch.setattr(loopback._PlantWorker, "IDLE_S", idle_s)
    cfg, geo, plan = _setup(1)
    plant = build_plant(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    card = LoopbackBackend(plant, fs=plan.fs, block=16, plant_thread=True)

    def cb(indata, outdata, frames, t, status):
        _time.sleep(0.003)
        outdata.fill(0.0)

    card.prepare(cb)
    card.start(cb)
    card.advance(20)
    sleeps = card._worker.sleeps
    card.stop()
    assert sleeps >= least and (most is None or sleeps <= most)


def test_plant_thread_config_and_faults():
    """auto follows the CPUs the process may use and is off for a light callback and a
    paced card; a card with faults stays serial."""
    import os

    from bpc_rt.audio.factory import make_backend
    cfg, geo, plan = _setup(1, "loopback: {plant_thread: 'on', snr_db: null}")
    card = make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    assert card.plant_thread and card.describe()["plant_thread"] is True
    cfg, geo, plan = _setup(1, "loopback: {plant_thread: 'off', snr_db: null}")
    assert not make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs)).plant_thread
    cfg, geo, plan = _setup(1)
    assert cfg.loopback.plant_thread == "auto"
    auto = make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs)).plant_thread
    assert auto == (len(os.sched_getaffinity(0)) >= 2)
    light = make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs), light_callback=True)
    assert not light.plant_thread                  # identification's callback: serial
    cfg, geo, plan = _setup(1, "loopback: {paced: true, snr_db: null}")
    assert not make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs)).plant_thread
    cfg, geo, plan = _setup(1, "loopback: {plant_thread: 'on', snr_db: null}")
    assert make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs),
                        light_callback=True).plant_thread       # 'on' is on
    cfg, geo, plan = _setup(1, """
loopback:
  plant_thread: 'on'
  faults: {events: [{kind: dead_mic, at_s: 0.1, channel: 1}]}
""")
    assert not make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs)).plant_thread


def test_float32_plant_within_the_cards_own_rounding():
    """The float32 plant (the default) against the float64 one: they differ, by a few
    units of the float32 samples' rounding (below 1e-6 of the signal), not more."""
    cfg, geo, plan = _setup(1)
    assert cfg.loopback.plant_dtype == "float32"
    plant = build_plant(cfg, geo, plan)
    rng = np.random.default_rng(5)
    n = plan.block * 64
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    a = _record(LoopbackBackend(plant, fs=plan.fs, block=plan.block, dtype="float32"),
                plan.n_in, plan.n_out, n, drive).astype(np.float64)
    b = _record(LoopbackBackend(plant, fs=plan.fs, block=plan.block, dtype="float64"),
                plan.n_in, plan.n_out, n, drive).astype(np.float64)
    err = np.abs(a - b).max() / np.abs(b).max()
    assert 0 < err < 1e-6, err


def test_jitted_card_block_equals_the_python_path():
    """The one-call card block (no faults) against the Python path (used with faults)."""
    cfg, geo, plan = _setup(2, "loopback: {latency_blocks: 2, snr_db: 30}")
    plant = build_plant(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    assert np.max(plant.noise_rms) > 0

    class NoFaults:                       # the hooks of a fault plan that does nothing
        any = True

        def stall_s(self, k):
            return 0.0

        def before_plant(self, k, x):
            pass

        def after_plant(self, k, indata):
            pass

    rng = np.random.default_rng(4)
    n = plan.block * 40
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    fast = LoopbackBackend(plant, fs=plan.fs, block=plan.block, latency_blocks=2)
    slow = LoopbackBackend(plant, fs=plan.fs, block=plan.block, latency_blocks=2,
                           faults=NoFaults())
    assert fast.faults is None and slow.faults is not None
    a = _record(fast, plan.n_in, plan.n_out, n, drive)
    b = _record(slow, plan.n_in, plan.n_out, n, drive)
    assert np.array_equal(a, b)


def test_paced_card_whose_callback_raises_stops_and_says_so():
    """A callback that raises stops the paced card's thread; advance() raises it, not hangs."""
    cfg, geo, plan = _setup(1)
    card = LoopbackBackend(build_plant(cfg, geo, plan), fs=plan.fs, block=plan.block,
                           paced=True)
    calls = [0]

    def cb(indata, outdata, frames, time_info, status):
        calls[0] += 1
        outdata[:] = 0.0
        if calls[0] == 3:
            raise ValueError("boom")

    card.start(cb)
    with pytest.raises(RuntimeError, match="boom"):
        card.advance(50, timeout_s=10.0)
    card.stop()
    assert calls[0] == 3
