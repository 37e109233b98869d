"""Bad inputs get one clear line, before any heavy work: the YAML layer and the schema."""

import time

import pytest

from bpc_rt.config import loads_config
from bpc_rt.config._yaml import MAX_NODES
from bpc_rt.errors import ConfigError


@pytest.mark.parametrize("text, field", [
    ("fs: .nan", "fs"),
    ("acoustics: {speed_of_sound: .nan}", "acoustics.speed_of_sound"),
    ("loopback: {snr_db: .nan}", "loopback.snr_db"),
    ("geometry: {primary: {azimuth_deg: .nan}}", "geometry.primary.azimuth_deg"),
    ("control: {step: .inf}", "control.step"),
    ("control: {leakage: .nan}", "control.leakage"),
    ("control: {fade_s: -.inf}", "control.fade_s"),
    ("geometry: {primary: {position: [5, .inf, 0]}}", "geometry.primary.position[1]"),
    ("fs: 1" + "0" * 400, "fs"),
])
def test_every_non_finite_number_is_refused_with_its_field(text, field):
    with pytest.raises(ConfigError) as info:
        loads_config(text)
    assert info.value.errors == [f"{field}: must be a finite number, got "
                                 f"{info.value.errors[0].split('got ', 1)[1]}"]
    assert len(info.value.errors[0]) < 200


def test_yaml_12_numbers():
    assert loads_config("fs: 4.096e3").fs == 4096.0
    assert loads_config("fs: 4096e0").fs == 4096.0
    with pytest.raises(ConfigError, match=r"^fs: must be <= 384000.0, got 1000000.0$"):
        loads_config("fs: 1.0e6")
    assert loads_config("control: {leakage: 1e-4}").control.leakage == 1e-4


def test_duplicate_key_named_with_its_lines():
    with pytest.raises(ConfigError, match=r"line 3: key 'fs' given twice .*first on line 1"):
        loads_config("fs: 2048\ngeometry: {}\nfs: 1000\n")
    with pytest.raises(ConfigError, match=r"line 3: key 'n_mics' given twice"):
        loads_config("geometry:\n  n_mics: 30\n  n_mics: 12\n")


def test_alias_bomb_and_recursion_refused_fast():
    lines = ['a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=f"more than {MAX_NODES} YAML nodes"):
        loads_config("\n".join(lines))
    assert time.perf_counter() - t0 < 2.0
    with pytest.raises(ConfigError, match="refers to itself"):
        loads_config("geometry: &g {groups: [*g]}")


def test_huge_file_and_huge_channel_ranges_refused(tmp_path):
    from bpc_rt.config import load_config
    big = tmp_path / "big.yaml"
    big.write_text("geometry:\n  interior_mics: [" + ", ".join(["{name: x}"] * 150_000) + "]\n")
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="too large for a configuration file"):
        load_config(big)
    assert time.perf_counter() - t0 < 1.0
    with pytest.raises(ConfigError, match=r"audio.inputs.error_mics: channel 1000030 is beyond"):
        loads_config('audio: {inputs: {error_mics: "1000001-1000030"}}')


def test_twelve_mics_with_thirty_channel_groups_is_one_line():
    with pytest.raises(ConfigError) as info:
        loads_config("""
geometry:
  n_mics: 12
  mic_layout: fibonacci
  groups:
    - {mics: "1-10", sources: "1-10"}
    - {mics: "11-20", sources: "11-20"}
    - {mics: "21-30", sources: "21-30"}
""")
    assert info.value.errors == ["geometry.groups.mics and .sources: channel 13-30 does not "
                                 "exist (there are 12), in groups [1, 2]"]


def test_mics_in_no_group():
    with pytest.raises(ConfigError, match=r"geometry.groups: mics 17-30 are in no group"):
        loads_config("geometry: {groups: [{mics: '1-16', sources: '1-30'}]}")


def test_loop_delay_beyond_path_taps():
    # default: 1 block of 32 + 16 converter samples + (0.3 + 0.6) m / 340 m/s * 2048 Hz
    with pytest.raises(ConfigError, match=r"control.path_taps: 40 taps cannot hold .* use at "
                                          r"least 56"):
        loads_config("control: {path_taps: 40}")
    loads_config("control: {path_taps: 56}")
    with pytest.raises(ConfigError, match=r"control.path_taps: 200 taps cannot hold"):
        loads_config("audio: {block: 64}\nloopback: {latency_blocks: 3}")
    # a real card: its loop delay is measured by identify, not known here
    loads_config("audio: {backend: device}\ncontrol: {path_taps: 40}")


SMALL = """
fs: 2048
geometry: {n_mics: 6, mic_layout: fibonacci}
control: {duration_s: 4, off_s: 1, fade_s: 0.2, measure_s: 1}
identify: {duration_s: 2, silence_s: 0.5, repetitions: 2, min_snr_db: 200}
"""


def test_weak_paths_are_marked_and_refused_by_control(tmp_path, write_yaml, capsys):
    """Gates failed without --strict: the file is written, marked weak, and control needs
    --accept-weak-paths; the report, written after the paths, names the file."""
    import json

    from bpc_rt.cli import main
    from bpc_rt.store import read_paths
    cfg = write_yaml(SMALL)
    out, rep = tmp_path / "p.npz", tmp_path / "r.json"
    assert main(["identify", "--config", str(cfg), "--out", str(out),
                 "--report", str(rep)]) == 0
    assert "WEAK:" in capsys.readouterr().out
    meta = read_paths(out)[1]
    assert "below their gates" in meta["weak"]
    assert rep.stat().st_mtime_ns >= out.stat().st_mtime_ns
    assert json.loads(rep.read_text())["paths_file"] == str(out)
    assert main(["control", "--config", str(cfg), "--paths", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--accept-weak-paths" in err
    assert main(["control", "--config", str(cfg), "--paths", str(out),
                 "--accept-weak-paths"]) == 0


def test_resource_estimate_names_the_fields(monkeypatch):
    from bpc_rt import preflight
    # the closed-form responses cost memory by their taps, not by the FFT size
    small = preflight.estimate(loads_config(""), "control").nbytes
    assert preflight.estimate(loads_config("acoustics: {ir_fft_size: 4194304}"),
                              "control").nbytes < 2 * small
    cfg = loads_config("acoustics: {ir_taps: 1048576, ir_fft_size: 1048576}")
    est = preflight.estimate(cfg, "control")
    assert est.largest().fields[-1] == "acoustics.ir_taps"
    assert est.nbytes > 40 * 2 ** 30
    monkeypatch.setattr(preflight, "available_bytes", lambda: (8 * 2.0 ** 30, "test"))
    with pytest.raises(preflight.ResourceError, match=r"control would need about .* GiB .*"
                                                      r"acoustics.ir_taps"):
        preflight.check_resources(cfg, "control")
    preflight.check_resources(loads_config(""), "identify")   # the default fits in 8 GiB
