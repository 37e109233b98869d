import pytest

from bpc_rt.cli import main
from bpc_rt.config import load_config, loads_config
from bpc_rt.config.model import parse_indices
from bpc_rt.errors import ConfigError

THREE_MISTAKES = """
fs: 2048
geometry:
  sphere_radus: 0.3          # unknown key
  source_radius: -0.6        # negative
  n_mics: thirty             # wrong type
"""


def test_three_mistakes_reported_at_once_with_paths(write_yaml, capsys):
    path = write_yaml(THREE_MISTAKES)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    errs = info.value.errors
    assert len(errs) == 3
    text = "\n".join(errs)
    assert "geometry.sphere_radus: unknown key (did you mean 'sphere_radius'?)" in text
    assert "geometry.source_radius: must be > 0.0, got -0.6" in text
    assert "geometry.n_mics: must be an integer, got 'thirty'" in text

    rc = main(["config", "validate", str(path)])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("ConfigError:")
    for field in ("geometry.sphere_radus", "geometry.source_radius", "geometry.n_mics"):
        assert field in err


def test_validate_prints_ok(capsys):
    from conftest import CONFIGS
    assert main(["config", "validate", str(CONFIGS / "paper-sim.yaml")]) == 0
    assert capsys.readouterr().out.strip() == "ok"


def test_unknown_top_level_key_and_literal_hint():
    with pytest.raises(ConfigError, match=r"geometri: unknown key \(did you mean 'geometry'\?\)"):
        loads_config("geometri: {}")
    with pytest.raises(ConfigError, match=r"geometry.mic_layout: must be one of .*"
                                          r"did you mean 'fibonacci'"):
        loads_config("geometry: {mic_layout: fibonaci, n_mics: 12}")


def test_cross_field_checks():
    with pytest.raises(ConfigError, match="source_radius: must be larger than"):
        loads_config("geometry: {sphere_radius: 0.5, source_radius: 0.4}")
    with pytest.raises(ConfigError, match="'paper' is the paper's 30-microphone layout"):
        loads_config("geometry: {n_mics: 12}")
    with pytest.raises(ConfigError, match=r"fmax: must be >= simulate.freq.fmin"):
        loads_config("simulate: {freq: {fmin: 500, fmax: 100}}")


def test_groups_overlap_and_missing_sources():
    with pytest.raises(ConfigError, match=r"groups\[1\].mics: channel 16 is already in group 0"):
        loads_config("""
geometry:
  groups:
    - {mics: "1-16", sources: "1-16"}
    - {mics: "16-30", sources: "17-30"}
""")
    with pytest.raises(ConfigError, match=r"geometry.groups: sources 17-30 are in no group"):
        loads_config("geometry: {groups: [{mics: '1-16', sources: '1-16'}]}")
    with pytest.raises(ConfigError, match=r"channel 31 does not exist \(there are 30\)"):
        loads_config("geometry: {groups: [{mics: '1-31', sources: '1-30'}]}")


def test_parse_indices():
    errors = []
    assert parse_indices("1-3, 7", "g", errors) == (0, 1, 2, 6)
    assert parse_indices([2, 4], "g", errors) == (1, 3)
    assert errors == []
    parse_indices("3-1", "g.mics", errors)
    parse_indices([0], "g.mics", errors)
    assert "cannot read channel range '3-1'" in errors[0]
    assert "count from 1" in errors[1]


def test_yaml_syntax_error_names_line(write_yaml):
    p = write_yaml("geometry:\n  sphere_radius: [0.3\n")
    with pytest.raises(ConfigError, match=r"line \d+, column \d+: not valid YAML"):
        load_config(p)


def test_missing_file():
    with pytest.raises(ConfigError, match="no such file: /nonexistent.yaml"):
        load_config("/nonexistent.yaml")


def test_config_is_frozen(paper_cfg):
    import dataclasses
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper_cfg.geometry.sphere_radius = 1.0
