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


def test_files_follow_the_umask(tmp_path):
    import os
    old = os.umask(0o027)
    try:
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
        os.umask(0o002)
        atomic_write_json(tmp_path / "b.json", {"x": 1})
        assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o664
    finally:
        os.umask(old)


def test_a_killed_writers_temporary_is_removed_at_the_next_write(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    target = tmp_path / "paths.npz"
    code = ("import sys, time; from bpc_rt.store import atomic_writer\n"
            "with atomic_writer(sys.argv[1]) as f:\n"
            "    f.write(b'half'); f.flush(); print('ready', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "ready"
    stale = [q.name for q in tmp_path.iterdir()]
    assert len(stale) == 1 and stale[0].startswith(f".paths.npz.{proc.pid}.")
    live_other = tmp_path / f".paths.npz.{os.getppid()}.abcd.tmp"   # a live process's
    live_other.write_bytes(b"")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    save_paths(target, np.ones((1, 1, 4)), fs=1.0, block=1, meta={})
    assert sorted(q.name for q in tmp_path.iterdir()) == sorted(["paths.npz", live_other.name])


@pytest.mark.parametrize("g, msg", [
    (np.zeros((4, 3, 20)), "all zero"),
    (np.full((4, 3, 20), 1e30), r"largest tap is 1e\+30"),
    (np.arange(240).reshape(4, 3, 20), "dtype int64"),
    (np.full((4, 3, 20), "x"), "dtype <U1"),
])
def test_a_model_of_no_use_is_refused(tmp_path, g, msg):
    p = tmp_path / "paths.npz"
    np.savez(p, g_hat=g, fs=2048.0, block=32, format="bpc-rt-paths/1", meta="{}")
    with pytest.raises(PathModelError, match=msg) as info:
        load_paths(p, plan=_Plan(), trust=True)
    assert "\n" not in str(info.value) and "allow_pickle" not in str(info.value)


def test_never_the_pickle_hint(tmp_path):
    p = tmp_path / "paths.npz"
    p.write_text("0.1 0.2\n0.3 0.4\n")
    with pytest.raises(PathModelError, match="not a bpc-rt secondary-path file") as info:
        load_paths(p, plan=_Plan())
    np.savez(p, g_hat=np.ones((4, 3, 20)), meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(PathModelError, match="Python objects") as info:
        load_paths(p, plan=_Plan())
    assert "allow_pickle" not in str(info.value)


def test_missing_metadata_needs_trust(tmp_path):
    g = np.zeros((4, 3, 20))
    g[:, :, 3] = 0.5
    p = tmp_path / "paths.npz"
    np.savez(p, g_hat=g)
    with pytest.raises(PathModelError, match=r"lacks the metadata .*fs, block, format.*"
                                             r"--trust-paths"):
        load_paths(p, plan=_Plan())
    np.testing.assert_array_equal(load_paths(p, plan=_Plan(), trust=True), g)


def test_sigterm_removes_the_temporary(tmp_path):
    import signal
    import subprocess
    import sys
    code = ("import sys, time; from bpc_rt.cli import terminate_cleanly\n"
            "from bpc_rt.store import atomic_writer\nterminate_cleanly()\n"
            "with atomic_writer(sys.argv[1]) as f:\n"
            "    f.write(b'half'); f.flush(); print('ready', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "r.json")],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    assert len(list(tmp_path.iterdir())) == 1
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []
