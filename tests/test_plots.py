"""The pictures of a control run: written beside the report, trips and eigenfrequencies
where they belong, series told apart without colour."""

import json

import numpy as np
import pytest
from conftest import CONFIGS

from bpc_rt.config import validate_data
from bpc_rt.errors import SafetyTrip
from bpc_rt.modes.control import run_control
from bpc_rt.plots import control_figure, draw_history, mark_eigenfrequencies

plt = pytest.importorskip("matplotlib.pyplot")   # matplotlib is in the test extra


def _cfg(name="loopback.yaml", **sections):
    import yaml
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return validate_data(data)


def _vlines(ax):
    """x of every vertical line (axvline) on ``ax``."""
    xs = []
    for ln in ax.get_lines():
        x = np.asarray(ln.get_xdata(), dtype=float)
        if len(x) == 2 and x[0] == x[1] and tuple(ln.get_ydata()) == (0, 1):
            xs.append(float(x[0]))
    return xs


def test_broadband_run_writes_its_png_with_the_eigenfrequencies(tmp_path):
    # an unseen geometry: 20 mics on 0.25 m, c = 343 m/s, two interior mics
    cfg = _cfg("loopback-broadband.yaml",
               geometry={"sphere_radius": 0.25, "n_mics": 20, "mic_layout": "fibonacci",
                         "groups": [{"mics": "1-20", "sources": "1-20"}]},
               acoustics={"speed_of_sound": 343.0},
               audio={"inputs": {"reference": 1, "error_mics": "2-21",
                                 "interior_mics": "22-23"},
                      "outputs": {"sources": "1-20", "primary": 21}},
               control={"duration_s": 6.0, "off_s": 1.0, "measure_s": 2.0})
    report = tmp_path / "bb.json"
    run_control(cfg, report=report, out=lambda s: None)
    png = tmp_path / "bb.png"
    img = plt.imread(png)
    assert img.shape[0] > 600 and img.shape[1] > 1000
    assert img[..., :3].std() > 0.05                       # not a blank canvas
    rep = json.loads(report.read_text())
    fig = control_figure(rep, radius=0.25, c=343.0)
    spec_ax = [a for a in fig.axes if a.get_title().startswith("attenuation against")][0]
    eig = _vlines(spec_ax)
    assert eig and eig[0] == pytest.approx(343.0 / (2 * 0.25), rel=1e-6)   # j0's first zero
    bars = [a for a in fig.axes if a.get_title().startswith("at the end")][0]
    assert len(bars.patches) == 20 + 2 + 1                 # mics, interior, the worst again
    for ax in fig.axes:                                    # units on every axis
        if ax.get_visible() and ax.axison:
            assert "(" in ax.get_ylabel() or ax.get_ylabel() == "error mic number"
    plt.close(fig)


def test_tripped_run_shows_its_trips(tmp_path):
    cfg = _cfg(control={"duration_s": 20.0},
               loopback={"faults": {"events": [{"kind": "step_spike", "at_s": 5.0,
                                                "factor": 100}]}})
    report = tmp_path / "trip.json"
    with pytest.raises(SafetyTrip):
        run_control(cfg, report=report, out=lambda s: None)
    assert (tmp_path / "trip.png").stat().st_size > 10_000
    rep = json.loads(report.read_text())
    fig = control_figure(rep)
    trips = [t["t_s"] for t in rep["trips"]]
    assert trips and _vlines(fig.axes[0]) == pytest.approx(trips)
    assert "TRIPPED" in fig._suptitle.get_text()
    plt.close(fig)


def test_series_differ_without_colour():
    t = np.arange(5.0)
    hist = {"t_s": t, "mics_db": t, "per_mic_db": np.ones((5, 3)) * t[:, None],
            "interior_db": np.c_[t, t, t]}
    fig, ax = plt.subplots()
    draw_history(ax, hist, interior_names=["a", "b", "c"])
    inter = [ln for ln in ax.get_lines() if ln.get_label().startswith("interior")]
    styles = {(ln.get_linestyle(), ln.get_marker()) for ln in inter}
    assert len(inter) == 3 and len(styles) == 3
    mark_eigenfrequencies(ax, [100.0, 150.0], [0, 1])
    assert _vlines(ax) == [100.0, 150.0]
    plt.close(fig)
