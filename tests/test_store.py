import json

import numpy as np
import pytest

from bpc_rt.errors import PathModelError
from bpc_rt.store import atomic_write_json, atomic_writer, load_paths, read_paths, save_paths


class _Plan:
    fs, block, n_mics, n_sources, path_taps = 2048.0, 32, 4, 3, 20


def test_paths_roundtrip(tmp_path):
    g = np.random.default_rng(0).standard_normal((4, 3, 20)) * np.exp(-np.arange(20) / 2.0)
    p = tmp_path / "paths.npz"
    save_paths(p, g, fs=2048.0, block=32, meta={"excitation": "noise"})
    np.testing.assert_array_equal(load_paths(p, plan=_Plan(), trust=True), g)
    assert read_paths(p)[1]["excitation"] == "noise"


@pytest.mark.parametrize("change,msg", [
    ({"fs": 4096.0}, r"fs 4096 Hz, the config 2048 Hz"),
    ({"shape": (5, 3, 20)}, r"5 mics, the config 4"),
    ({"shape": (4, 2, 20)}, r"2 sources, the config 3"),
    ({"shape": (4, 3, 21)}, r"21 taps, control.path_taps 20"),
    ({"block": 64}, r"block 64, the config 32"),
])
def test_paths_mismatch_is_one_clear_line(tmp_path, change, msg):
    g = np.zeros(change.get("shape", (4, 3, 20)))
    p = tmp_path / "paths.npz"
    save_paths(p, g, fs=change.get("fs", 2048.0), block=change.get("block", 32), meta={})
    with pytest.raises(PathModelError, match=msg) as info:
        load_paths(p, plan=_Plan())
    assert "\n" not in str(info.value)
    assert str(info.value).startswith(f"{p} does not fit this config")


def test_paths_not_a_file(tmp_path):
    with pytest.raises(PathModelError, match="no such secondary-path file"):
        load_paths(tmp_path / "nope.npz", plan=_Plan())
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(PathModelError, match="cannot read secondary-path file"):
        load_paths(bad, plan=_Plan())


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    p = tmp_path / "r.json"
    atomic_write_json(p, {"a": np.arange(3), "b": float("nan")})
    assert json.loads(p.read_text()) == {"a": [0, 1, 2], "b": None}
    with pytest.raises(RuntimeError), atomic_writer(p) as f:
        f.write(b"half")
        raise RuntimeError("crash")
    assert json.loads(p.read_text())["a"] == [0, 1, 2]
    assert [q.name for q in tmp_path.iterdir()] == ["r.json"]
