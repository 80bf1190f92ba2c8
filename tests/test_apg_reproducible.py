"""`micropump train apg` reruns bit for bit: two runs of the same options give the same
training returns, gradient norms, evaluations and weights, exactly, whatever thread counts
the caller had set (a run pins torch's and BLAS's, records them, and restores the caller's)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from threadpoolctl import threadpool_info, threadpool_limits  # noqa: E402

from agents.apg import BLAS_THREADS, TORCH_THREADS, make_policy, train_apg  # noqa: E402

# the tiny case V of tests/test_apg.py (P given: no calibration)
TINY = {"case": "V", "steps_per_period": 32, "P": 4.0e5}
CALLER_THREADS = 2  # what the second run's caller sets (the machine has 2 cores)


def _train(out):
    return train_apg(str(out), env_kwargs=TINY, num_envs=2, horizon=2, steps=16,
                     episode_steps=4, n_eval=1, lr=0.01, hidden=(16, 16), seed=3,
                     progress=False)


def _rows(out) -> list[dict]:
    rows = [json.loads(r) for r in (out / "progress.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_two_runs_are_bit_identical(tmp_path):
    a = _train(tmp_path / "a")
    before = torch.get_num_threads()
    torch.set_num_threads(CALLER_THREADS)
    try:
        with threadpool_limits(limits=CALLER_THREADS):
            b = _train(tmp_path / "b")
            # the caller's settings are back after the run
            assert torch.get_num_threads() == CALLER_THREADS
            assert {p["num_threads"] for p in threadpool_info()
                    if p["user_api"] == "blas"} <= {CALLER_THREADS}
    finally:
        torch.set_num_threads(before)
    for s in (a, b):
        assert s["reproducibility"]["threads"] == {"torch": TORCH_THREADS, "blas": BLAS_THREADS}
        assert s["reproducibility"]["P"] == TINY["P"] and s["reproducibility"]["numpy"]
    ra, rb = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert len(ra) == 2 and ra == rb  # training returns, gradient norms, losses: exactly
    assert [h["returns"] for h in a["history"]] == [h["returns"] for h in b["history"]]
    assert a["final_eval"]["returns"] == b["final_eval"]["returns"]
    assert a["run_id"] != b["run_id"]  # two runs, not one read twice
    pa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    pb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert pa["policy"].keys() == pb["policy"].keys()
    for k, v in pa["policy"].items():
        assert torch.equal(v, pb["policy"][k]), k
    assert pa["rngs"] == pb["rngs"]
    # and the training moved the weights: the policies compared are trained ones
    cfg = pa["policy_config"]
    start = make_policy(cfg["obs_dim"], cfg["act_dim"], cfg["hidden"], cfg["normalize"],
                        seed=3).state_dict()
    assert not torch.equal(start["head.weight"], pa["policy"]["head.weight"])
    assert np.isfinite([r["train_return"] for r in ra]).all()
