"""RLlib folders from someone else (agents.rllib): `micropump evaluate` and the leaderboard load
a policy by its weights only, so a payload planted in any pickle of the checkpoint does not
run; the module state is read by a reader of plain arrays, checked against the SHA-256 that
meta.json records, and only from a regular file of plausible size; `--resume` unpickles only
a marked run folder whose checkpoint is the recorded one. Committed checkpoints copied into
tmp_path, no training (no Ray start)."""

import collections
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray.rllib")

from agents import rllib  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "rl" / "rllib-ppo_caseII_98k_s0"
LEADERBOARD_RUN = ROOT / "results" / "runs" / "lb32k_caseV_rllib_ppo_s0"  # marked, a task
STATE = Path(*rllib.MODULE_PATH) / rllib.MODULE_STATE


class Payload:
    """Unpickled, it makes the folder ``path``: the proof that a file's code ran."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return os.mkdir, (self.path,)


class Shared:
    """An array pickled as numpy does (``_frombuffer``) from a buffer shared with others."""

    def __init__(self, buf) -> None:
        self.buf = buf

    def __reduce__(self):
        from numpy._core.numeric import _frombuffer

        return _frombuffer, (self.buf, np.dtype("f8"), (len(self.buf) // 8,), "C")


def _copy(src: Path, tmp_path: Path, name: str = "run") -> Path:
    """A copy of the run ``src``. The shipped ``FIXTURE`` is made a run of the current id
    (trained on PeristalticPump-v0, the same environment as -v1: these tests are of hostile
    files, not of the deprecated id, which evaluating would warn about); a leaderboard run
    keeps its v0 id (the leaderboard reads it under v1 and makes no deprecated id)."""
    dst = tmp_path / name
    shutil.copytree(src, dst)
    if src == FIXTURE:
        meta = json.loads((dst / "meta.json").read_text())
        assert meta["env_id"] == "PeristalticPump-v0"
        (dst / "meta.json").write_text(json.dumps({**meta, "env_id": "PeristalticPump-v1"}))
    return dst


def _plant(folder: Path, marker: Path, module_state: bool = False) -> list[Path]:
    """The payload in every pickle of the checkpoint (with ``module_state`` in the module's
    weights too), and meta.json's record made to match: a forger's folder."""
    ck = folder / "checkpoint"
    planted = [p for p in ck.rglob("*.pkl") if module_state or p.name != rllib.MODULE_STATE]
    for p in planted:
        p.write_bytes(pickle.dumps(Payload(marker)))
    meta = json.loads((folder / "meta.json").read_text())
    meta[rllib.RECORD_KEY] = rllib.checkpoint_files(str(ck))
    (folder / "meta.json").write_text(json.dumps(meta))
    return planted


def _obs(n: int = 16) -> np.ndarray:
    return np.random.default_rng(0).normal(0.0, 1.0, (n, 39)).astype(np.float32)


def test_weights_only_policy_acts_as_rllibs_own_loader(tmp_path):
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    run = _copy(FIXTURE, tmp_path)
    policy = rllib.load_policy(str(run))
    # RLlib's loader (it unpickles: the project's own committed checkpoint)
    ref = RLModule.from_checkpoint(str(run / "checkpoint" / Path(*rllib.MODULE_PATH)))
    diff = 0.0
    for o in _obs():
        with torch.no_grad():
            mean = ref.forward_inference({Columns.OBS: torch.as_tensor(o[None])})[
                Columns.ACTION_DIST_INPUTS].numpy()[0]
        diff = max(diff, float(np.abs(policy(o) - np.clip(mean[:6], -1, 1)).max()))
    assert diff == 0.0


def test_payload_in_the_checkpoint_pickles_does_not_run_on_evaluate(tmp_path, capsys):
    from micropump_env.cli import main

    run, marker = _copy(FIXTURE, tmp_path), tmp_path / "PAYLOAD_RAN"
    assert len(_plant(run, marker)) > 10
    assert main(["evaluate", str(run), "--episodes", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["backend"] == "rllib" and np.isfinite(res["mean_return"])
    assert not marker.exists()


def test_payload_in_the_module_state_is_refused(tmp_path, capsys):
    from micropump_env.cli import main

    run, marker = _copy(FIXTURE, tmp_path), tmp_path / "PAYLOAD_RAN"
    good = (run / "checkpoint" / STATE).read_bytes()
    (run / "checkpoint" / STATE).write_bytes(pickle.dumps(Payload(marker)))
    # meta.json's record unchanged: the hash refuses the file unread
    with pytest.raises(ValueError, match="SHA-256 differs"):
        rllib.load_policy(str(run))
    _plant(run, marker, module_state=True)  # a forged record: the reader refuses the payload
    with pytest.raises(ValueError, match=r"posix\.mkdir: not a name of a state"):
        rllib.load_policy(str(run))
    assert main(["evaluate", str(run), "--episodes", "1"]) == 2
    assert "not a module state of plain numeric arrays" in capsys.readouterr().err
    # the payload inside a real state (beside its arrays)
    state = rllib.read_module_state(good)
    state["pi.net.mlp.0.bias"] = Payload(marker)
    with pytest.raises(ValueError, match="not a name of a state"):
        rllib.read_module_state(pickle.dumps(collections.OrderedDict(state)))
    assert not marker.exists()


def test_leaderboard_scores_a_copied_rllib_folder_without_running_its_pickles(tmp_path):
    from agents import leaderboard as lb

    run, marker = _copy(LEADERBOARD_RUN, tmp_path), tmp_path / "PAYLOAD_RAN"
    _plant(run, marker)
    protocol = lb.Protocol(episodes=1, horizon=2, bootstrap=10, budgets=(32768,), min_seeds=1)
    res = lb.evaluate_run(str(run), protocol, str(tmp_path / "cache"))
    assert "skipped" not in res, res
    assert len(res["returns"]) == 1 and np.isfinite(res["returns"][0])
    assert not marker.exists()


def test_module_state_reader_takes_numpys_pickles_only():
    arrays = collections.OrderedDict([
        ("w", np.arange(12, dtype=np.float32).reshape(3, 4)), ("f", np.ones((2, 3), order="F")),
        ("i", np.arange(5, dtype=np.int64)), ("b", np.array([True, False])),
        ("be", np.arange(3, dtype=">f8")), ("s", np.array(2.5, dtype=np.float32))])
    for protocol in (4, 5):  # numpy's _reconstruct + state, and _frombuffer
        got = rllib.read_module_state(pickle.dumps(arrays, protocol=protocol))
        assert list(got) == list(arrays)
        for k, v in arrays.items():
            assert got[k].shape == v.shape and np.array_equal(got[k], v) and got[k].flags.writeable
    refused = {
        "object array": {"o": np.array([1, "x"], dtype=object)},
        "string array": {"u": np.array(["ab"])},
        "structured": {"r": np.zeros(2, dtype=[("a", "f4"), ("b", "i4")])},
        "a list, not an array": {"l": [1.0, 2.0]},
        "not a dict": [np.zeros(2)],
    }
    for obj in refused.values():
        with pytest.raises(ValueError, match="module state"):
            rllib.read_module_state(pickle.dumps(obj, protocol=5))
    # one buffer of 80 kB named by 2000 arrays (a pickle memoizes it: 2000 x 80 kB from a file
    # of 120 kB): refused once the arrays outgrow twice the file
    buf = bytearray(80_000)
    many = pickle.dumps({f"k{i}": Shared(buf) for i in range(2000)}, protocol=5)
    assert len(many) < 200_000
    with pytest.raises(ValueError, match="larger in all than"):
        rllib.read_module_state(many)
    with pytest.raises(ValueError, match="module state"):
        rllib.read_module_state(b"not a pickle")


def test_module_state_that_is_not_a_plain_file_is_refused(tmp_path):
    run = _copy(FIXTURE, tmp_path)
    state = run / "checkpoint" / STATE
    state.unlink()
    state.symlink_to("/dev/zero")  # endless: read, it would never end
    with pytest.raises(ValueError, match="symbolic link"):
        rllib.load_policy(str(run))
    state.unlink()
    os.mkfifo(state)  # opened for reading, it would wait for a writer
    with pytest.raises(ValueError, match="not a regular file"):
        rllib.load_policy(str(run))
    state.unlink()
    with open(state, "wb") as f:  # sparse: 1 GB that takes no disk
        f.truncate(rllib.MAX_FILE_BYTES + 1)
    with pytest.raises(ValueError, match="over the limit"):
        rllib.load_policy(str(run))
    (run / "meta.json").unlink()
    (run / "meta.json").symlink_to("/dev/zero")
    assert not rllib.is_rllib_folder(str(run))


def test_a_folder_without_the_record_is_refused(tmp_path):
    run = _copy(FIXTURE, tmp_path)
    meta = json.loads((run / "meta.json").read_text())
    del meta[rllib.RECORD_KEY]
    (run / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no record of its checkpoint's files"):
        rllib.load_policy(str(run))


def test_resume_unpickles_only_a_marked_folder_with_the_recorded_checkpoint(tmp_path):
    run = _copy(LEADERBOARD_RUN, tmp_path)
    meta = rllib.read_meta(str(run))
    assert rllib.verify_checkpoint(str(run), meta) == str(run / "checkpoint")
    # a stop between the swap of a save and the next meta.json: the pending record holds
    pending = {**meta, rllib.PENDING_KEY: meta[rllib.RECORD_KEY],
               rllib.RECORD_KEY: {"rllib_checkpoint.json": "0" * 64}}
    assert rllib.verify_checkpoint(str(run), pending) == str(run / "checkpoint")
    assert pending[rllib.RECORD_KEY] == meta[rllib.RECORD_KEY] and rllib.PENDING_KEY not in pending

    marker = tmp_path / "PAYLOAD_RAN"
    (run / "checkpoint" / "algorithm_state.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(ValueError, match="not the checkpoint meta.json records "
                                         r"\(algorithm_state\.pkl"):
        rllib.resume_rllib(str(run), steps=65536, progress=False)
    shutil.rmtree(run)
    run = _copy(LEADERBOARD_RUN, tmp_path)
    (run / ".micropump-run.json").unlink()  # no marker: not a run folder of a training
    with pytest.raises(ValueError, match="not the run folder of an RLlib training"):
        rllib.resume_rllib(str(run), steps=65536, progress=False)
    (run / ".micropump-run.json").write_text(json.dumps(
        {"format": "micropump-run-v1", "kind": "cmaes", "manifest": []}))
    with pytest.raises(ValueError, match="of a cmaes run"):
        rllib.resume_rllib(str(run), steps=65536, progress=False)
    shutil.rmtree(run)
    run = _copy(LEADERBOARD_RUN, tmp_path)
    real = tmp_path / "elsewhere"
    (run / "checkpoint").rename(real)
    (run / "checkpoint").symlink_to(real)
    with pytest.raises(ValueError, match="symbolic link"):
        rllib.resume_rllib(str(run), steps=65536, progress=False)
    assert not marker.exists()
