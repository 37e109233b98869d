"""The frequency-domain block FXLMS (``variant="fd-block"``) against the block variant.

The fd-block kernel computes the time-domain ``block`` variant's update by FFTs;
these tests hold it to that variant's slow reference (tests/reference.py) and to
the time-domain kernel to float rounding, check that it allocates nothing per
block, and that a closed loop on the loopback card ends where the block
variant's does.
"""

import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import fxlms_block_reference
from test_kernels import data, make, problems, rel, run

from bpc_rt.controller import FdBlockController, FxlmsController, fd_sizes, make_controller
from bpc_rt.errors import ConfigError

SETTINGS = dict(deadline=None, max_examples=25,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@settings(**SETTINGS)
@given(p=problems(max_blocks=4, max_block=12), normalized=st.booleans())
def test_fd_block_equals_the_block_reference(p, normalized):
    g, x, e = data(p)
    ctl = make(p, g, variant="fd-block", normalized=normalized)
    assert isinstance(ctl, FdBlockController)
    y = run(ctl, x, e, p["blocks"])
    yr, wr = fxlms_block_reference(g, x, e, p["L"], p["step"], p["leak"], p["blocks"],
                                   groups=p["groups"], normalized=normalized)
    assert rel(y, yr) < 1e-10
    assert rel(ctl.weights, wr) < 1e-10


@pytest.mark.parametrize("normalized", [False, True])
@pytest.mark.parametrize("shape", [(7, 5, 2, 37, 50, [64, 64, 17, 64, 3, 64] * 3),
                                   (9, 6, 1, 64, 17, [40] * 12)])
def test_fd_block_equals_the_time_domain_kernel(shape, normalized):
    """Longer runs and filters than the reference can afford: the two kernels agree."""
    M, J, K, n_path, L, blocks = shape
    rng = np.random.default_rng(M * 1000 + n_path)
    groups = [([0, 2, 5], [0, 4]), ([1, 3], [1, 2, 3])] if J == 5 else None
    g = rng.standard_normal((M, J, n_path)) * 0.3
    N = sum(blocks)
    x = rng.standard_normal((K, N))
    e = rng.standard_normal((M, N))
    kw = dict(n_taps=L, step=0.02, leakage=0.01, groups=groups, n_refs=K,
              normalized=normalized, max_block=max(blocks))
    td = make_controller(g, variant="block", **kw)
    fd = make_controller(g, variant="fd-block", **kw)
    y_td, y_fd = run(td, x, e, blocks), run(fd, x, e, blocks)
    assert rel(y_fd, y_td) < 1e-9
    assert rel(fd.weights, td.weights) < 1e-9
    assert np.abs(td.weights).max() > 1e-3          # something adapted


def test_fft_sizes_are_the_shortest_without_wrap():
    assert fd_sizes(256, 256, 256) == (512, 1024)   # 511 and 766 samples
    assert fd_sizes(1, 1, 1) == (4, 4)
    assert fd_sizes(200, 10, 32) == (64, 256)


def test_weights_round_trip_and_refusals():
    g = np.random.default_rng(0).standard_normal((3, 2, 5))
    ctl = make_controller(g, n_taps=4, step=0.1, leakage=0.0, variant="fd-block", max_block=8)
    w = np.arange(8.0).reshape(2, 1, 4)
    ctl.set_weights(w)
    np.testing.assert_array_equal(ctl.weights, w)
    with pytest.raises(ConfigError, match="expected shape"):
        ctl.set_weights(np.zeros((2, 1, 5)))
    # sources permuted by the groups, two references: the kernel's lanes map back
    g = np.random.default_rng(1).standard_normal((3, 5, 4))
    ctl = make_controller(g, n_taps=6, step=0.1, leakage=0.0, variant="fd-block", n_refs=2,
                          groups=[([2], [3, 0]), ([0, 1], [4, 1, 2])], max_block=8)
    w = np.arange(60.0).reshape(5, 2, 6)
    ctl.set_weights(w)
    np.testing.assert_array_equal(ctl.weights, w)
    assert ctl.weight_state[:, 0, :10].tolist() != w.reshape(10, 6).T.tolist()
    with pytest.raises(ConfigError, match="fd-block variant runs on one thread"):
        make_controller(g, n_taps=4, step=0.1, leakage=0.0, variant="fd-block", parallel=True)
    with pytest.raises(ConfigError, match="variant: expected"):
        make_controller(g, n_taps=4, step=0.1, leakage=0.0, variant="fd")
    with pytest.raises(ConfigError, match="make_controller"):
        FxlmsController(g, n_taps=4, step=0.1, leakage=0.0, variant="fd-block")


def test_config_refuses_fd_block_in_parallel(write_yaml):
    from bpc_rt.config import load_config
    from bpc_rt.errors import ConfigError as CE
    p = write_yaml("control:\n  variant: fd-block\n  parallel: true\n")
    with pytest.raises(CE, match="control.parallel: the fd-block variant runs on one thread"):
        load_config(p)


_ALLOC_SCRIPT = textwrap.dedent("""
    import json, os
    assert os.environ["NUMBA_NRT_STATS"] == "1"
    import numpy as np
    from bpc_rt.controller import make_controller
    from numba.core.runtime import rtsys
    rng = np.random.default_rng(0)
    out = []
    for dtype in ("float64", "float32"):
        for normalized in (False, True):
            ctl = make_controller(rng.standard_normal((5, 4, 9)), n_taps=11, step=1e-3,
                                  leakage=1e-2, groups=[([0, 1], [0, 3]), ([3, 4], [1, 2])],
                                  dtype=dtype, variant="fd-block", normalized=normalized,
                                  max_block=16)
            x = rng.standard_normal((1, 16)).astype(dtype)
            e = rng.standard_normal((5, 16)).astype(dtype)
            y = np.empty((4, 16), dtype)
            ctl.process(x, e, out=y)                 # compile / load
            s0 = rtsys.get_allocation_stats()
            ctl.process(x, e, out=y)
            s1 = rtsys.get_allocation_stats()
            for b in range(1000):
                ctl.process(x[:, :1 + b % 16], e[:, :1 + b % 16], out=y[:, :1 + b % 16])
            s2 = rtsys.get_allocation_stats()
            out.append(dict(case=[dtype, normalized], one=s1.alloc - s0.alloc,
                            many=s2.alloc - s1.alloc, mi_one=s1.mi_alloc - s0.mi_alloc,
                            mi_many=s2.mi_alloc - s1.mi_alloc))
    print(json.dumps(out))
""")


def test_per_block_path_allocates_nothing(run_counting_allocations):
    rows = run_counting_allocations(_ALLOC_SCRIPT)
    assert len(rows) == 4
    for r in rows:
        assert r["many"] <= r["one"] == 0, r
        assert r["mi_many"] <= r["mi_one"] == 0, r


def test_closed_loop_ends_where_the_block_variant_does():
    """An unseen set-up on the loopback card: 14 Fibonacci mics, r = 0.22 m, fs 3000,
    blocks of 48, two groups; fd-block and block within 0.5 dB (they are one algorithm)."""
    from bpc_rt.config import validate_data
    from bpc_rt.modes.control import run_control
    reps = {}
    for variant in ("block", "fd-block"):
        cfg = validate_data({
            "fs": 3000,
            "geometry": {"sphere_radius": 0.22, "n_mics": 14, "mic_layout": "fibonacci",
                         "source_radius": 0.5,
                         "primary": {"distance": 3.0, "azimuth_deg": 30.0,
                                     "elevation_deg": 10.0},
                         "groups": [{"mics": "1-7", "sources": "1-7"},
                                    {"mics": "8-14", "sources": "8-14"}]},
            "acoustics": {"ir_fft_size": 4096, "ir_taps": 128},
            "audio": {"backend": "loopback", "block": 48,
                      "inputs": {"reference": 1, "error_mics": "2-15"},
                      "outputs": {"sources": "1-14", "primary": 15}},
            "signal": {"kind": "tone", "frequency_hz": 260, "level": 0.5},
            # (at step 0.03 this set-up overshoots: 13 dB above control off at 3 s, a trip)
            "control": {"path_taps": 128, "filter_taps": 24, "step": 0.015,
                        "variant": variant, "duration_s": 8, "off_s": 1, "measure_s": 2},
        })
        reps[variant] = run_control(cfg, out=lambda s: None).report
    a, b = reps["block"], reps["fd-block"]
    assert b["outcome"] == "converged" and b["xruns"] == 0 and b["variant"] == "fd-block"
    assert a["trip_count"] == b["trip_count"] == 0
    assert a["mean_attenuation_mics_db"] >= 15.0
    assert abs(b["mean_attenuation_mics_db"] - a["mean_attenuation_mics_db"]) < 0.5


@settings(**dict(SETTINGS, max_examples=10))
@given(p=problems(max_blocks=4, max_block=12), normalized=st.booleans())
def test_float32_fd_block_tracks_float64(p, normalized):
    """The float32 controller computes in float32 (its state, spectra and transforms)."""
    g, x, e = data(p)
    a = make(p, g, variant="fd-block", normalized=normalized)
    b = make(p, g, variant="fd-block", normalized=normalized, dtype="float32")
    assert b.weights.dtype == np.float32 and b.weight_state.dtype == np.float32
    assert rel(run(b, x, e, p["blocks"]), run(a, x, e, p["blocks"])) < 1e-4
    assert rel(b.weights, a.weights) < 1e-4
