"""Measured positions from a CSV or YAML file: used, shown, and refused in one line."""

import numpy as np
import pytest

from bpc_rt.cli import main
from bpc_rt.config import loads_config
from bpc_rt.errors import ConfigError
from bpc_rt.geometry import build_geometry, fibonacci_sphere, homothetic
from bpc_rt.plan import make_plan

A = 0.27  # a radius in no config


def _csv(path, mics, sources=None, interior=None, scale=1.0):
    rows = ["role,x,y,z"]
    for role, pts in (("mic", mics), ("source", sources), ("interior", interior)):
        for p in ([] if pts is None else pts):
            rows.append(f"{role}," + ",".join(f"{v * scale:.6f}" for v in p))
    path.write_text("\n".join(rows) + "\n")
    return path


def _cfg(path, units="m", extra="", n_mics=12):
    return loads_config(f"""
geometry: {{sphere_radius: {A}, n_mics: {n_mics}, mic_layout: fibonacci, source_radius: 0.55,
           positions_file: {path}, positions_units: {units}, observation_points: 20}}
{extra}""")


def _mics(n=12):
    rng = np.random.default_rng(3)
    return fibonacci_sphere(n, A) + rng.normal(0, 0.004, (n, 3))  # a measured array


def test_csv_positions_in_cm_replace_the_formula(tmp_path):
    mics = _mics()
    src = homothetic(mics, 0.6) + 0.01
    inner = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.02]])
    f = _csv(tmp_path / "pos.csv", mics, src, inner, scale=100.0)
    geo = build_geometry(_cfg(f, "cm").geometry)
    np.testing.assert_allclose(geo.mics, mics, atol=1e-8)
    np.testing.assert_allclose(geo.sources, src, atol=1e-8)
    np.testing.assert_allclose(geo.interior, inner, atol=1e-8)


def test_yaml_mics_only_sources_follow_homothetically(tmp_path):
    mics = _mics(9)
    f = tmp_path / "pos.yaml"
    f.write_text("mics:\n" + "".join(f"  - [{p[0]*1e3:.3f}, {p[1]*1e3:.3f}, {p[2]*1e3:.3f}]\n"
                                     for p in mics))
    geo = build_geometry(_cfg(f, "mm").geometry)
    assert geo.n_mics == 9 and geo.n_sources == 9
    np.testing.assert_allclose(np.linalg.norm(geo.sources, axis=1), 0.55)


def test_mic_outside_the_sphere_is_refused_naming_the_row(tmp_path):
    mics = _mics()
    mics[4] *= 1.4
    f = _csv(tmp_path / "pos.csv", mics)
    with pytest.raises(ConfigError, match=r"pos.csv row 6: mic 5 is 0.38\d* m from the centre, "
                                          r"outside the sphere of radius 0.27 m"):
        build_geometry(_cfg(f).geometry)


def test_two_identical_positions_are_refused(tmp_path):
    mics = _mics()
    src = homothetic(mics, 0.6)
    src[7] = src[2]
    f = _csv(tmp_path / "pos.csv", mics, src)
    with pytest.raises(ConfigError, match=r"row 21: the same position as row 16"):
        build_geometry(_cfg(f).geometry)


def test_interior_mic_outside_is_refused(tmp_path):
    f = _csv(tmp_path / "pos.csv", _mics(), interior=[[0, 0, 0], [0.3, 0, 0]])
    with pytest.raises(ConfigError, match=r"row 15: interior mic 2 is 0.3 m"):
        build_geometry(_cfg(f).geometry)


def test_count_against_the_channel_map_is_one_line(tmp_path, write_yaml, capsys):
    # the config is consistent (10 mics, 10 channels); the file holds 12
    f = _csv(tmp_path / "pos.csv", _mics(12))
    cfg = _cfg(f, n_mics=10, extra="audio: {inputs: {reference: 1, error_mics: \"2-11\"}, "
                        "outputs: {sources: \"1-10\", primary: 11}}")
    with pytest.raises(ConfigError, match=r"12 error mics, but the channel map lists 10"):
        make_plan(cfg, build_geometry(cfg.geometry))
    # and through the CLI: one line, exit 1
    p = write_yaml(f"""
fs: 1800
geometry: {{sphere_radius: {A}, n_mics: 10, mic_layout: fibonacci, positions_file: {f},
           source_radius: 0.55}}
audio: {{inputs: {{reference: 1, error_mics: "2-11"}}, outputs: {{sources: "1-10", primary: 11}}}}
""")
    assert main(["simulate", "time", "--config", str(p), "--signal", "tone",
                 "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ConfigError: ") and "pos.csv" in err[0]
