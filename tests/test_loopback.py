"""The loopback card is a real backend: test it as one, with a plain callback."""

import numpy as np
import pytest

from bpc_rt.audio.loopback import LoopbackBackend
from bpc_rt.audio.plant import build_plant, model_paths
from bpc_rt.config import loads_config, validate_data
from bpc_rt.geometry import build_geometry
from bpc_rt.plan import make_plan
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


@pytest.mark.parametrize("block, lat, dtype, tol", [(16, 4, "float32", 1e-6),
                                                  (64, 1, "float32", 1e-6),
                                                  (36, 2, "float64", 1e-7)])
def test_card_inputs_are_the_plants_convolution_after_the_latency(block, lat, dtype, tol):
    """Whatever the block and latency, each input is the sum over the outputs of the
    drive delayed by the latency and convolved with the plant's path (scipy's lfilter),
    to the plant arithmetic's rounding."""
    from scipy.signal import lfilter
    cfg, geo, plan = _setup(4)
    plant = build_plant(cfg, geo, plan)
    rng = np.random.default_rng(3)
    n = block * 30
    drive = (0.3 * rng.standard_normal((n, plan.n_out))).astype(np.float32)
    got = _record(LoopbackBackend(plant, fs=plan.fs, block=block, latency_blocks=lat,
                                  dtype=dtype), plan.n_in, plan.n_out, n, drive)
    d = lat * block
    late = np.zeros_like(drive, dtype=np.float64)
    late[d:] = drive[:n - d]
    want = np.array([sum(lfilter(plant.h[i, o], 1.0, late[:, o]) for o in range(plan.n_out))
                     for i in range(plan.n_in)]).T
    assert np.abs(want).max() > 0.01
    assert np.abs(got - want).max() < tol * np.abs(want).max()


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
