"""The multirate chain: its design, its kernels, and control and identification
through it on the loopback card at the card's rate."""

import json

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from bpc_rt.config import validate_data
from bpc_rt.errors import ConfigError
from bpc_rt.multirate import design_chain

# (card rate, ratio, card block): other rates and ratios than the shipped config's,
# blocks that R divides and blocks that it does not
SETUPS = [(48000, 20, 320), (48000, 20, 256), (44100, 21, 168), (44100, 21, 256),
          (96000, 48, 256)]


class _Card:
    """The card side of a MultirateCard driven block by block from the test (its
    callback called directly, as a backend's audio thread would)."""
    name, realtime, latency_s = "test", False, 0.0

    def __init__(self, block, n):
        self.block, self.n_in, self.n_out = block, n, n

    def start(self, callback):
        self.callback = callback

    def describe(self):
        return {}


def _through(chain, x, block):
    """``x`` (T, C) float32 at the card's rate through a MultirateCard whose engine is a
    wire: (the control-rate samples the engine saw, the card's output)."""
    from bpc_rt.audio.multirate_card import MultirateCard
    card = _Card(block, x.shape[1])
    mc = MultirateCard(card, chain)
    seen = []

    def wire(indata, outdata, frames, time_info, status):
        assert frames == mc.block
        seen.append(indata.copy())
        outdata[:] = indata
    mc.start(wire)
    out = np.zeros_like(x)
    for b in range(x.shape[0] // block):
        card.callback(x[b * block:(b + 1) * block], out[b * block:(b + 1) * block], block,
                      None, 0)
    assert mc.underruns == 0
    return np.concatenate(seen), out


def _decimate(chain, x, block):
    return _through(chain, x, block)[0]


def _interpolate_wire(chain, x, block):
    return _through(chain, x, block)[1]


@pytest.mark.parametrize("card_fs, r, block", SETUPS)
def test_a_tone_above_the_band_folds_in_60_db_down(card_fs, r, block):
    fs = card_fs / r
    chain = design_chain(card_fs, fs, (20.0, 0.35 * fs), block=block)
    assert chain.atten_db >= 60.0 and chain.ripple_db < 0.1
    n = block * int(np.ceil(2.0 * card_fs / block))
    t = np.arange(n) / card_fs
    f_in = 700.0 * fs / 2400.0          # in the band at every rate
    x = np.stack([np.sin(2 * np.pi * (fs - f_in) * t),         # folds onto f_in
                  np.sin(2 * np.pi * f_in * t)], axis=1).astype(np.float32)
    y = _decimate(chain, x, block).astype(np.float64)[200:]     # past the filter's start
    k = np.arange(len(y)) / fs
    ref = np.exp(-2j * np.pi * f_in * k)
    alias, direct = (abs(np.dot(y[:, c], ref)) for c in (0, 1))
    assert direct > 0.4 * len(y)                                 # the in-band tone passes
    assert 20 * np.log10(alias / direct) <= -60.0


@pytest.mark.parametrize("card_fs, r, block", SETUPS)
def test_reported_delay_is_the_measured_one(card_fs, r, block):
    fs = card_fs / r
    band = (20.0, 0.35 * fs)
    chain = design_chain(card_fs, fs, band, block=block)
    # an impulse through decimator and interpolator, the controller a wire; its
    # group delay over the band from the phase's slope, at each phase of the groups
    n = block * 32
    for n0 in (block * 8, block * 8 + r // 2, block * 8 + r - 1):
        x = np.zeros((n, 1), np.float32)
        x[n0] = 1.0
        out = _interpolate_wire(chain, x, block)[:, 0].astype(np.float64)
        f = np.fft.rfftfreq(n, 1 / card_fs)
        phase = np.unwrap(np.angle(np.fft.rfft(out) * np.exp(2j * np.pi * f * n0 / card_fs)))
        sel = (f >= band[0]) & (f <= band[1])
        slope = np.polyfit(2 * np.pi * f[sel], phase[sel], 1)[0]
        assert abs(-slope - chain.delay_s) <= 1.0 / fs, (n0, -slope, chain.delay_s)
    if card_fs == 48000 and r == 20:
        assert chain.delay_s <= 3e-3


def test_refusals_name_the_rates():
    with pytest.raises(ConfigError, match=r"48000 Hz over the control rate 2500 Hz is 19\.2"
                                          r".*nearest valid control rates: "):
        design_chain(48000, 2500, (20, 900), block=256)
    with pytest.raises(ConfigError, match=r"block 16 is shorter than R = 20"):
        design_chain(48000, 2400, (20, 900), block=16)
    assert design_chain(48000, 2400, (20, 900), block=256).hold == 4          # 2 ms at most
    assert design_chain(48000, 2400, (20, 900), block=256, control_block=12).hold == 12
    assert design_chain(48000, 3000, (20, 900), block=256).hold == 0
    with pytest.raises(ConfigError, match=r"band's top 1100 Hz is above the decimator's "
                                          r"passband 960 Hz .*R = 20\); nearest valid "
                                          r"control rates: 2823.53, 3000"):
        design_chain(48000, 2400, (20, 1100), block=320)


def _multirate_cfg(**sections):
    data = yaml.safe_load((CONFIGS / "loopback-multirate.yaml").read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return data


def test_config_refuses_a_band_the_chain_cannot_hold():
    data = _multirate_cfg(signal={"kind": "noise", "band_hz": [20, 1400]})
    with pytest.raises(ConfigError, match="above the decimator's passband 1200 Hz"):
        validate_data(data)
    assert validate_data(_multirate_cfg()).ratio == 16


def _small(card_fs, r, block, **extra):
    """8 mics and 8 sources on a small sphere, the card at card_fs, control at card_fs / r."""
    sections = {
        "geometry": {"n_mics": 8, "mic_layout": "fibonacci", "sphere_radius": 0.2,
                     "source_radius": 0.4, "groups": None, "interior_mics": []},
        "audio": {"fs": card_fs, "block": block, "inputs": {"reference": 1,
                  "error_mics": "2-9"}, "outputs": {"sources": "1-8", "primary": 9}},
        "acoustics": {"ir_taps": 128, "ir_fft_size": 4096},
        "control": {"path_taps": 96, "filter_taps": 10, "duration_s": 10, "off_s": 1.0,
                    "measure_s": 3.0},
        "identify": {"duration_s": 4.0, "repetitions": 2, "silence_s": 0.5},
    }
    for k, v in extra.items():
        sections.setdefault(k, {}).update(v)
    data = _multirate_cfg(**sections)
    data["fs"] = card_fs / r
    data["geometry"].pop("interior_mics", None)
    return validate_data(data)


@pytest.mark.parametrize("card_fs, r, block", [(44100, 21, 168), (96000, 48, 256)])
def test_identify_then_control_a_tone_through_the_chain(tmp_path, card_fs, r, block):
    from bpc_rt.modes.control import run_control
    from bpc_rt.modes.identify import run_identify
    cfg = _small(card_fs, r, block)
    paths = tmp_path / "paths.npz"
    run_identify(cfg, out=str(paths), report=str(tmp_path / "id.json"), log=lambda s: None)
    qual = json.loads((tmp_path / "id.json").read_text())
    assert qual["fs"] == card_fs / r and not qual["weak"], qual["weak"]
    assert qual["backend"]["multirate"]["ratio"] == r
    # against the true plant seen through the same chain (the from-plant model)
    assert max(np.ravel(qual["quality"]["misalignment_vs_plant_db"])) <= -30.0
    lines = []
    res = run_control(cfg, paths=str(paths), report=str(tmp_path / "c.json"),
                      out=lines.append)
    assert any(ln.startswith(f"multirate: card {card_fs} Hz, control {card_fs / r:g} Hz")
               for ln in lines)
    assert any(ln.startswith("causality margin") for ln in lines)
    seconds = [ln for ln in lines if ln.startswith("t=")]
    assert seconds and all(ln.endswith(f"at {card_fs / r:g} of {card_fs} Hz") for ln in seconds)
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["rates"]["card_fs"] == card_fs and c["rates"]["ratio"] == r
    assert c["backend"]["multirate"]["atten_db"] >= 60.0
    assert c["tone"]["mean_attenuation_mics_db"] >= 30.0, c["tone"]
    assert c["causality"]["margin_s"] == pytest.approx(
        c["causality"]["primary_s"] - c["causality"]["chain_s"]
        - c["causality"]["card_latency_s"] - c["causality"]["secondary_s"])
    assert res is not None


def test_a_target_at_the_card_rate_is_resampled_once(tmp_path):
    from bpc_rt.geometry import build_geometry
    from bpc_rt.target import load_target_for, synthesise, write_target
    mr = validate_data(_multirate_cfg())
    one = _multirate_cfg()
    one["fs"] = 48000
    del one["audio"]["fs"]
    one["control"]["path_taps"] = 512
    one = validate_data(one)                  # the same set-up at the card's rate
    geo = build_geometry(mr.geometry)
    kw = dict(kind="plane-wave", frequency=250.0, direction=None, position=None, level=0.1,
              band=None, duration_ms=100.0, seconds=0.512, latency_samples=0.0)
    write_target(tmp_path / "card.wav", synthesise(one, geo, **kw))
    write_target(tmp_path / "ctl.wav", synthesise(mr, geo, **kw))
    t = load_target_for(tmp_path / "card.wav", mr, geo)
    direct = load_target_for(tmp_path / "ctl.wav", mr, geo)
    assert t.fs == 3000 and t.meta["resampled_from_hz"] == 48000
    assert t.mics.shape == direct.mics.shape
    err = np.abs(t.mics - direct.mics).max() / np.abs(direct.mics).max()
    assert err < 1e-3, err


def test_the_card_plays_the_primary_at_its_rate():
    """A tone played by the card at 48 kHz is the exact sinusoid there (not an
    interpolated one), and the engine's extra input column is that command through
    the decimator: the tone times the filter's response at its frequency."""
    import scipy.signal as ss

    from bpc_rt.audio.multirate_card import MultirateCard
    from bpc_rt.signals import make_primary
    card_fs, r, block, f0, level = 48000, 20, 256, 300.0, 0.5
    chain = design_chain(card_fs, card_fs / r, (f0, f0), block=block)
    sig = validate_data(_multirate_cfg(signal={"frequency_hz": f0, "level": level})).signal
    card = _Card(block, 3)
    mc = MultirateCard(card, chain, primary=make_primary(sig, card_fs), pri_out=2)
    assert mc.plays_primary
    seen = []

    def engine(indata, outdata, frames, time_info, status):
        assert indata.shape[1] == 4                        # the card's 3 and the command
        seen.append(indata[:, 3].copy())
        outdata[:] = 0.0
    mc.start(engine)
    n_blocks = 200
    out = np.zeros((n_blocks * block, 3), np.float32)
    for b in range(n_blocks):
        card.callback(np.zeros((block, 3), np.float32), out[b * block:(b + 1) * block],
                      block, None, 0)
    t = np.arange(n_blocks * block)
    exact = level * np.sin(2 * np.pi * f0 / card_fs * t)
    assert np.abs(out[:, 2] - exact).max() < 1e-6
    assert np.abs(out[:, :2]).max() == 0.0
    x = np.concatenate(seen).astype(np.float64)[400:]
    k = np.arange(400, 400 + len(x))
    tk = k * r + r - 1                                      # each control sample's instant
    _, resp = ss.freqz(chain.h, worN=[f0], fs=card_fs)
    ref = level * abs(resp[0]) * np.sin(2 * np.pi * f0 / card_fs * tk + np.angle(resp[0]))
    assert np.abs(x - ref).max() < 1e-4 * level
