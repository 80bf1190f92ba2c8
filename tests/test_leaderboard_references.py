"""The leaderboard's search reference rows (agents.leaderboard.SEARCH_REFERENCES): the gradient
drive search's wave and the open-loop optimum's free actions, played on the held-out episodes of
each task, cached in their own files, with the interaction of their searches."""

import json

import gymnasium as gym
import numpy as np
import pytest

from agents import leaderboard as lb
from agents.waveforms import ActionSequence

TINY = lb.Protocol(episodes=2, horizon=2, bootstrap=200, budgets=(128,), min_seeds=2)
CASE_II = "PeristalticPumpRandomized-v0"


def test_search_references_are_played_cached_and_counted(tmp_path):
    out = tmp_path / "board"
    table = lb.build([], str(out), TINY)
    cache = out / "evaluations"
    for task in lb.TASKS:
        refs = table["tasks"][task]["references"]
        assert list(refs) == [*lb.REFERENCES, *lb.SEARCH_REFERENCES]
        for name in lb.SEARCH_REFERENCES:
            stored = json.loads((cache / f"reference_{task}_{name}.json").read_text())
            assert stored["key"]["reference"] == name and len(stored["returns"]) == 2
            assert refs[name]["label"] == lb.REFERENCE_LABELS[name]
            assert refs[name]["mean_return"] == pytest.approx(np.mean(stored["returns"]))
        assert refs["random"]["normalized"] == pytest.approx(0.0)  # normalization unchanged
        assert refs["cmaes"]["normalized"] == pytest.approx(1.0)
        assert "interaction" not in refs["paper"]  # no search found it
    # what the searches' records say: 40 gradient evaluations of 2 periods (32 intervals),
    # one backward pass each; the case-II optimum's 25 episodes of 64 intervals after them
    refs = table["tasks"][CASE_II]["references"]
    assert refs["gradient"]["interaction"]["env_steps"] == 40 * 32
    assert refs["gradient"]["interaction"]["backward_passes"] == 40
    assert refs["open_loop"]["interaction"]["env_steps"] == 25 * 64 + 40 * 32
    assert refs["open_loop"]["interaction"]["initial"]["drive"] == "wave-K3_caseII_lbfgs"
    case_v = table["tasks"]["PeristalticPumpRandomizedCaseV-v0"]["references"]
    assert case_v["open_loop"]["interaction"]["env_steps"] == 25 * 64 + 400 * 32  # from CMA-ES
    md = (out / "leaderboard.md").read_text()
    assert "| gradient drive search (open loop) |" in md and "1,280 steps, 40 backward" in md
    assert "2,880 steps, 65 backward" in md
    stamp = {p: p.stat().st_mtime_ns for p in cache.iterdir()}
    lb.build([], str(out), TINY)  # again: every reference from its stored evaluation
    assert {p: p.stat().st_mtime_ns for p in cache.iterdir()} == stamp
    assert (out / "leaderboard.md").read_text() == md


def test_open_loop_optimum_replays_its_actions_whatever_the_observation(tmp_path):
    """The reference's returns are those of the actions stepped one by one in a plain env on
    the same held-out episode; an episode longer than the actions is refused."""
    cache = tmp_path / "evaluations"
    cache.mkdir()
    returns = lb.reference_returns(CASE_II, TINY, str(cache))["open_loop"]["returns"]
    actions = ActionSequence.from_file(lb.search_file(CASE_II, "open_loop"), 6).actions
    env = gym.make(CASE_II, max_episode_steps=TINY.horizon)
    env.reset(seed=TINY.seed0 + 1)
    ret = sum(env.step(actions[k])[1] for k in range(TINY.horizon))
    env.close()
    assert returns[1] == pytest.approx(ret, rel=1e-12, abs=1e-12)
    long = lb.Protocol(episodes=1, horizon=65)
    with pytest.raises(ValueError, match="horizon=65 control intervals"):
        lb.play(CASE_II, lambda v: lb.reference_policy("open_loop", v, CASE_II, long), long)


def test_action_sequence_refuses_bad_actions(tmp_path):
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        ActionSequence([[0.0, 1.5]])
    with pytest.raises(ValueError, match="T x n"):
        ActionSequence([0.0, 1.0])
    bad = tmp_path / "actions.json"
    bad.write_text(json.dumps({"actions": [[0.0, 0.5]]}))
    with pytest.raises(ValueError, match="2 actions per interval, the env takes 6"):
        ActionSequence.from_file(str(bad), 6)
    seq = ActionSequence.from_file(str(bad), 2)
    assert seq() == pytest.approx([0.0, 0.5])
    with pytest.raises(ValueError, match="interval 2 asked of 1"):
        seq()
    seq.reset()
    assert seq() == pytest.approx([0.0, 0.5])
