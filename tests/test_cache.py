"""The disk cache of expensive set-ups: keyed by inputs, corruption detected, computed once."""
import logging
import subprocess
import sys

import numpy as np
import pytest

from nmsm import cache, ocp


def counter():
    calls = []

    def compute():
        calls.append(1)
        return {"value": np.arange(5.0) * len(calls)}
    return calls, compute


def test_off_without_a_folder(monkeypatch):
    monkeypatch.delenv("NMSM_CACHE_DIR", raising=False)
    assert cache.cache_dir() is None
    calls, compute = counter()
    cache.cached("thing", {"n": 1}, compute)
    cache.cached("thing", {"n": 1}, compute)
    assert len(calls) == 2


def test_second_call_loads_and_any_input_change_recomputes(tmp_path, monkeypatch):
    monkeypatch.setenv("NMSM_CACHE_DIR", str(tmp_path / "cache"))
    data = tmp_path / "input.txt"
    data.write_text("first")
    calls, compute = counter()
    first = cache.cached("thing", {"n": 1}, compute, files=[data])
    again = cache.cached("thing", {"n": 1}, compute, files=[data])
    assert len(calls) == 1
    np.testing.assert_array_equal(again["value"], first["value"])
    cache.cached("thing", {"n": 2}, compute, files=[data])          # other arguments
    assert len(calls) == 2
    data.write_text("second")                                         # other file contents
    cache.cached("thing", {"n": 1}, compute, files=[data])
    assert len(calls) == 3
    monkeypatch.setattr(cache, "code_version", lambda: "other code")   # other source code
    cache.cached("thing", {"n": 1}, compute, files=[data])
    assert len(calls) == 4
    folder = tmp_path / "folder"                                      # a folder as input
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "a.txt").write_text("a")
    cache.cached("thing", {"n": 1}, compute, files=[folder])
    cache.cached("thing", {"n": 1}, compute, files=[folder])
    assert len(calls) == 5
    (folder / "sub" / "a.txt").write_text("b")
    cache.cached("thing", {"n": 1}, compute, files=[folder])
    assert len(calls) == 6


@pytest.mark.parametrize("damage", ["truncate", "flip", "meta", "meta_missing"])
def test_a_corrupt_entry_is_named_and_recomputed(tmp_path, caplog, damage):
    calls, compute = counter()
    cache.cached("thing", {"n": 1}, compute, folder=tmp_path)
    entry = next(tmp_path.glob("thing-*.pkl"))
    meta = entry.with_suffix(".json")
    if damage == "truncate":
        entry.write_bytes(entry.read_bytes()[:20])
    elif damage == "flip":
        blob = bytearray(entry.read_bytes())
        blob[-5] ^= 0xFF
        entry.write_bytes(bytes(blob))
    elif damage == "meta":
        meta.write_text('{"sha256": ')
    else:
        meta.unlink()
    with caplog.at_level(logging.WARNING, logger="nmsm.cache"):
        value = cache.cached("thing", {"n": 1}, compute, folder=tmp_path)
    assert len(calls) == 2 and value["value"][1] == 2.0
    assert entry.name in caplog.text and "corrupt" in caplog.text
    cache.cached("thing", {"n": 1}, compute, folder=tmp_path)          # healthy again
    assert len(calls) == 2


def test_a_failing_computation_leaves_nothing(tmp_path):
    def fail():
        raise RuntimeError("no result")
    with pytest.raises(RuntimeError, match="no result"):
        cache.cached("thing", {}, fail, folder=tmp_path)
    assert not list(tmp_path.glob("thing-*.pkl")) and not list(tmp_path.glob("*.tmp"))


def test_concurrent_processes_compute_an_entry_once(tmp_path):
    log = tmp_path / "computed.txt"
    code = (
        "import sys, time\n"
        "from nmsm import cache\n"
        "def compute():\n"
        f"    open({str(log)!r}, 'a').write('x\\n')\n"
        "    time.sleep(2)\n"
        "    return 42\n"
        f"print(cache.cached('slow', {{}}, compute, folder={str(tmp_path / 'c')!r}))\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert outs == ["42", "42"]
    assert log.read_text() == "x\n"


def test_sample_muscle_actuation_from_the_cache_equals_a_fresh_one(tmp_path, monkeypatch):
    monkeypatch.setenv("NMSM_CACHE_DIR", str(tmp_path))
    fresh, commands = ocp.sample_muscle_actuation(3, n_samples=60, max_degree=2)
    assert len(list(tmp_path.glob("sample_muscle_actuation-*.pkl"))) == 1
    loaded, commands2 = ocp.sample_muscle_actuation(3, n_samples=60, max_degree=2)
    np.testing.assert_array_equal(loaded.synergy_weights, fresh.synergy_weights)
    np.testing.assert_array_equal(commands2.to_numpy(), commands.to_numpy())
    q = loaded.surrogate.center[None, :] + 0.1
    np.testing.assert_array_equal(loaded.surrogate.lengths(q), fresh.surrogate.lengths(q))
