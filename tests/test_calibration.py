"""The calibration cache survives damage, unwritable locations and concurrent writers."""

import glob
import json
import math
import os
import subprocess
import sys
import textwrap
import time
import warnings

import pytest

import micropump_env.pumps.calibration as calibration
from micropump_env.pumps import PeristalticConfig, PeristalticPump
from micropump_env.pumps.calibration import (
    CalibrationCacheWarning,
    cache_file,
    calibration_key,
    load_or_calibrate_P,
    store_calibration,
)

CFG = PeristalticConfig(case="II").resolved()
FAKE_P = 123.0


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache folder, with this process's in-memory fallback emptied."""
    monkeypatch.setenv("MICROPUMP_CACHE", str(tmp_path))
    monkeypatch.setattr(calibration, "_unsaved", {})
    monkeypatch.setattr(calibration, "_warned_unwritable", set())
    return tmp_path


@pytest.fixture
def fake_calibration(monkeypatch):
    """Replace the (slow) calibration by one that returns P = FAKE_P at once; the list counts
    the calls."""
    calls = []

    def fake(cfg, make_pump, **kw):
        calls.append(cfg)
        return {"P": FAKE_P, "amplitude": 1.5, "history": [[FAKE_P, 1.5]]}

    monkeypatch.setattr(calibration, "calibrate_P", fake)
    return calls


def _cache_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, CalibrationCacheWarning)]


GOOD = json.dumps({"some-other-config": {"P": 7.0}}).encode()


@pytest.mark.parametrize("damaged, why", [
    (b"this is not json {", "not valid JSON"),
    (GOOD[:-7], "not valid JSON"),  # truncated
    (b"", "not valid JSON"),  # emptied
    (b"\xff\xfe\x00garbage", "not valid JSON"),  # not UTF-8
    (b"[1, 2, 3]", "a JSON list"),
    (b'"calibration"', "a JSON str"),
])
def test_damaged_cache_file_moved_aside_warned_and_rebuilt(cache, fake_calibration, damaged,
                                                           why):
    path = cache_file()
    with open(path, "wb") as f:
        f.write(damaged)
    with pytest.warns(CalibrationCacheWarning) as record:
        P = load_or_calibrate_P(CFG, PeristalticPump)
    assert P == FAKE_P and len(fake_calibration) == 1
    (aside,) = glob.glob(path + ".damaged-*")
    assert os.path.dirname(aside) == str(cache)
    with open(aside, "rb") as f:
        assert f.read() == damaged  # the old bytes, kept
    (msg,) = _cache_warnings(record)
    assert path in msg and aside in msg and "damaged" in msg and why in msg
    with open(path) as f:
        rebuilt = json.load(f)
    assert list(rebuilt) == [calibration_key(CFG)] and rebuilt[calibration_key(CFG)]["P"] == FAKE_P
    # the rebuilt cache serves the next pump without calibrating or warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_or_calibrate_P(CFG, PeristalticPump) == FAKE_P
    assert len(fake_calibration) == 1


@pytest.mark.parametrize("entry, why", [
    (5.0, "not an object"),
    (None, "not an object"),
    ({"amplitude": 1.5}, 'no "P"'),
    ({"P": float("nan")}, "not a finite number > 0"),
    ({"P": float("inf")}, "not a finite number > 0"),
    ({"P": -3.0}, "not a finite number > 0"),
    ({"P": 0}, "not a finite number > 0"),
    ({"P": "376.6"}, "not a finite number > 0"),
    ({"P": True}, "not a finite number > 0"),
    ({"P": 10 ** 400}, "not a finite number > 0"),
])
def test_damaged_entry_recalibrated_and_overwritten_other_entries_kept(cache, fake_calibration,
                                                                       entry, why):
    path, key = cache_file(), calibration_key(CFG)
    with open(path, "w") as f:
        json.dump({key: entry, "some-other-config": {"P": 7.0}, "odd-other": [1]}, f)
    with pytest.warns(CalibrationCacheWarning) as record:
        P = load_or_calibrate_P(CFG, PeristalticPump)
    assert P == FAKE_P and len(fake_calibration) == 1
    (msg,) = _cache_warnings(record)
    assert path in msg and "damaged entry" in msg and why in msg
    with open(path) as f:
        data = json.load(f)
    assert data[key]["P"] == FAKE_P
    assert data["some-other-config"] == {"P": 7.0} and data["odd-other"] == [1]
    assert not glob.glob(path + ".damaged-*")  # the file itself was fine


def test_unwritable_cache_below_a_file_warns_once_and_keeps_real_calibration(cache, monkeypatch):
    """MICROPUMP_CACHE below a regular file: the (real) calibration is kept in memory, one
    warning names the path and the OS error, and a second pump does not recalibrate."""
    blocker = cache / "blocker"
    blocker.write_text("a regular file")
    monkeypatch.setenv("MICROPUMP_CACHE", str(blocker / "sub"))
    real, calls = calibration.calibrate_P, []

    def counted(*a, **kw):
        calls.append(a)
        return real(*a, **kw)

    monkeypatch.setattr(calibration, "calibrate_P", counted)
    cfg = PeristalticConfig(case="II", N=3)  # a cheap configuration (about 2 s to calibrate)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        p1 = PeristalticPump(cfg)
        p2 = PeristalticPump(cfg)
    assert len(calls) == 1 and p1.P == p2.P and math.isfinite(p1.P) and p1.P > 0
    (msg,) = _cache_warnings(record)
    assert str(blocker / "sub" / "calibration.json") in msg
    assert "NotADirectoryError" in msg and "in memory" in msg


def test_write_failure_keeps_value_in_memory_and_warns_once(cache, fake_calibration,
                                                            monkeypatch):
    def refuse(path, obj, **kw):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(calibration, "write_json_atomic", refuse)
    other = PeristalticConfig(case="II", W3=5.0).resolved()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        assert load_or_calibrate_P(CFG, PeristalticPump) == FAKE_P
        assert load_or_calibrate_P(CFG, PeristalticPump) == FAKE_P
        assert load_or_calibrate_P(other, PeristalticPump) == FAKE_P
    assert len(fake_calibration) == 2  # once per configuration
    (msg,) = _cache_warnings(record)
    assert cache_file() in msg and "PermissionError" in msg and "Permission denied" in msg
    assert not os.path.exists(cache_file())


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs POSIX permissions that bind (not root)")
def test_read_only_cache_folder_keeps_value_in_memory(cache, fake_calibration):
    path = cache_file()
    with open(path, "w") as f:
        json.dump({"some-other-config": {"P": 7.0}}, f)
    os.chmod(cache, 0o555)
    try:
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            assert load_or_calibrate_P(CFG, PeristalticPump) == FAKE_P
            assert load_or_calibrate_P(CFG, PeristalticPump) == FAKE_P
    finally:
        os.chmod(cache, 0o755)
    assert len(fake_calibration) == 1
    (msg,) = _cache_warnings(record)
    assert path in msg and "PermissionError" in msg
    with open(path) as f:
        assert json.load(f) == {"some-other-config": {"P": 7.0}}


def test_entry_stored_meanwhile_by_another_writer_wins_and_others_kept(cache, monkeypatch):
    """Calibrating runs outside the lock; storing re-reads the file inside it: an entry that
    another process stored meanwhile (for this key, or another) is kept."""
    key = calibration_key(CFG)

    def racing(cfg, make_pump, **kw):
        # another process finishes first, storing this configuration and another one
        calibration.write_json_atomic(cache_file(), {key: {"P": 50.0}, "other": {"P": 9.0}})
        return {"P": FAKE_P, "amplitude": 1.5, "history": []}

    monkeypatch.setattr(calibration, "calibrate_P", racing)
    assert load_or_calibrate_P(CFG, PeristalticPump) == 50.0
    with open(cache_file()) as f:
        assert json.load(f) == {key: {"P": 50.0}, "other": {"P": 9.0}}


@pytest.mark.parametrize("value, match", [
    ({"P": float("nan")}, "not a finite number"),
    ({"P": -1.0}, "not a finite number"),
    ([1.0], "not an object"),
])
def test_store_calibration_rejects_unusable_values(cache, value, match):
    with pytest.raises(ValueError, match=match):
        store_calibration("k", value)
    assert not os.path.exists(cache_file())


HAMMER = textwrap.dedent("""
    import os, sys, time
    from micropump_env.pumps.calibration import store_calibration
    tag, n, go = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    open(go + "." + tag, "w").close()  # ready
    while not os.path.exists(go):
        time.sleep(0.001)
    for i in range(n):
        store_calibration(f"{tag}-{i}", {"P": 1.0 + i, "amplitude": 1.5, "history": []})
""")


def test_two_processes_storing_into_one_cache_lose_no_entry(cache):
    """Two processes each store many distinct keys into one cache at the same moment; without
    the lock around the read-modify-write, one overwrites the other's entries."""
    n, go = 150, str(cache / "go")
    env = {**os.environ, "MICROPUMP_CACHE": str(cache)}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = [subprocess.Popen([sys.executable, "-c", HAMMER, tag, str(n), go], env=env, cwd=root)
             for tag in ("a", "b")]
    try:
        deadline = time.monotonic() + 120
        while not all(os.path.exists(f"{go}.{t}") for t in "ab"):
            assert time.monotonic() < deadline, "the writer processes did not start"
            assert all(p.poll() is None for p in procs), "a writer process died"
            time.sleep(0.01)
        open(go, "w").close()
        assert [p.wait(timeout=120) for p in procs] == [0, 0]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    with open(cache_file()) as f:
        data = json.load(f)
    missing = [f"{t}-{i}" for t in "ab" for i in range(n) if f"{t}-{i}" not in data]
    assert not missing, f"{len(missing)} entries lost: {missing[:10]}"
    assert data["a-7"]["P"] == data["b-7"]["P"] == 8.0
