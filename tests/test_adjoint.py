"""Checkpointing at control intervals (micropump_env.adjoint): the gradient of the return from
interval snapshots and re-runs equals the one through the whole episode's graph, on the
projection scheme (case II), with thermal noise (the generators restored) and on the gear;
the return is the same, and the env is left where the episode ended."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import micropump_env  # noqa: E402, F401
from micropump_env.adjoint import episode_return_and_gradient  # noqa: E402
from solvers.backend import to_numpy  # noqa: E402


@pytest.mark.parametrize("env_id,kwargs,n", [
    ("PeristalticPump-v1", {"case": "II"}, 4),
    ("PeristalticPump-v1", {"case": "V", "peclet": 30.0}, 4),
    ("GearPump-v1", {}, 2)])
def test_checkpointed_gradient_equals_the_full_graph(env_id, kwargs, n):
    env = gym.make(env_id, backend="torch", **kwargs).unwrapped
    A = torch.tensor(np.random.default_rng(0).uniform(-0.8, 0.8,
                                                      (n, env.action_space.shape[0])))
    w = np.linspace(0.5, 1.5, n)
    res = {}
    for checkpoint in (False, True):
        env.reset(seed=2)
        J, g, rec = episode_return_and_gradient(env.control, lambda p, k: p[k][None], A, n,
                                                weights=w, checkpoint=checkpoint)
        assert rec["ok"]
        res[checkpoint] = (J, g, to_numpy(env.pump.sim.Y).copy())
    assert np.abs(res[True][1]).max() > 0
    assert res[True][0] == pytest.approx(res[False][0], rel=1e-12)
    assert np.abs(res[True][1] - res[False][1]).max() <= 1e-12 * np.abs(res[False][1]).max()
    assert np.array_equal(res[True][2], res[False][2])  # restored to the episode's end


def test_weights_are_checked():
    env = gym.make("PeristalticPump-v1", case="V", backend="torch").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="weights"):
        episode_return_and_gradient(env.control, lambda p, k: p[k][None],
                                    torch.zeros(2, 6), 2, weights=np.ones(3))


@pytest.mark.slow
def test_gradient_search_with_checkpoint_takes_the_same_steps(tmp_path):
    """`optimize gradient --checkpoint` evaluates the same values and gradients as without."""
    import json

    from micropump_env.cli import main

    logs = []
    for flag in ([], ["--checkpoint"]):
        out = tmp_path / ("ck" if flag else "plain")
        assert main(["optimize", "gradient", "--env-kwargs", '{"case": "V"}', "--K", "1",
                     "--budget", "2", "--out", str(out), "--json", *flag]) == 0
        logs.append(json.loads((out / "log.json").read_text()))
    for a, b in zip(*logs, strict=True):
        assert b["Q_over_a3omega"] == pytest.approx(a["Q_over_a3omega"], rel=1e-12)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-10)
