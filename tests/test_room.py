"""loopback.room: image sources around the array (pyroomacoustics), and the margin."""

import dataclasses

import numpy as np
import pytest

from bpc_rt.acoustics import impulse_responses
from bpc_rt.acoustics.margin import grouping_margin
from bpc_rt.audio.plant import build_plant, model_paths
from bpc_rt.config import validate_data
from bpc_rt.config.model import RoomConfig
from bpc_rt.errors import ConfigError
from bpc_rt.geometry import build_geometry
from bpc_rt.plan import make_plan


def _cfg(room):
    return validate_data({
        "fs": 2048,
        "geometry": {"sphere_radius": 0.25, "n_mics": 10, "mic_layout": "fibonacci",
                     "source_radius": 0.5, "primary": {"distance": 3.0},
                     "groups": [{"mics": "1-5", "sources": "1-5"},
                                {"mics": "6-10", "sources": "6-10"}]},
        "loopback": {"room": room},
        "control": {"path_taps": 200},
    })


def test_order_zero_is_the_free_field_plant():
    cfg = _cfg({"absorption": 0.3, "max_order": 0})
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    free = dataclasses.replace(cfg, loopback=dataclasses.replace(cfg.loopback, room=None))
    assert np.array_equal(model_paths(cfg, geo, plan), model_paths(free, geo, plan))
    h = build_plant(cfg, geo, plan).h
    ref = impulse_responses(geo.mics, geo.sources, fs=2048.0, c=340.0, n_taps=256,
                            fft_size=8192, delay_samples=16)
    assert np.allclose(h[plan.mic_in][:, plan.src_out], ref)


def test_harder_walls_add_reflections_and_lower_the_margin():
    margins, tails = [], []
    for a in (1.0, 0.5, 0.15):
        cfg = _cfg({"absorption": a, "max_order": 3})
        geo = build_geometry(cfg.geometry)
        plan = make_plan(cfg, geo)
        g = model_paths(cfg, geo, plan)
        margins.append(grouping_margin(g, plan.groups, plan.fs,
                                       np.arange(150.0, 451.0, 25.0)).worst)
        tails.append(float(np.sum(g[..., 100:] ** 2) / np.sum(g ** 2)))
    assert tails[0] < tails[1] < tails[2]             # more energy late in the paths
    assert margins[0] > margins[1] > margins[2], margins


def test_room_must_hold_the_array():
    cfg = _cfg({"dimensions": [3.0, 3.0, 3.0], "array_position": [1.5, 1.5, 1.5]})
    geo = build_geometry(cfg.geometry)
    with pytest.raises(ConfigError, match="outside the"):
        build_plant(cfg, geo, make_plan(cfg, geo))
    assert RoomConfig().max_order >= 1
