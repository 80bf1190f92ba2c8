"""The leaderboard's statistics as rliable defines them (agents.leaderboard_stats: IQM,
stratified bootstrap, probability of improvement, performance profiles, learning curves)
against cases computed by hand, and what the page shows of them: rows under the seeds asked
not in bold with the range of their seeds, the aggregate over the tasks, the probability of
improvement, and the figures `micropump leaderboard --page` draws beside the page."""

import json
import os

import numpy as np
import pytest

from agents import leaderboard as lb
from agents import leaderboard_stats as st


def test_iqm_of_known_arrays():
    assert st.iqm([1.0, 2.0, 3.0, 4.0]) == pytest.approx(2.5)  # the middle two
    assert st.iqm([0, 1, 2, 3, 100, 4, 5, 6]) == pytest.approx(3.5)  # 2, 3, 4, 5
    assert st.iqm([0.1, 0.5, 0.9]) == pytest.approx(0.5)  # 3 values: nothing cut, the mean
    # over tasks: every run pooled (here 8 values: 2..5 kept)
    assert st.pooled_iqm([[0.0, 1.0], [2.0, 3.0, 4.0, 5.0, 6.0, 7.0]]) == pytest.approx(3.5)
    assert st.iqm(np.array([[1, 2, 3, 4], [0, 0, 8, 8]]), axis=1).tolist() == [2.5, 4.0]


def test_a_bootstrap_of_two_or_three_seeds_is_their_range():
    # what the page says of rows under 5 seeds: the percentile interval is the seeds' range
    assert st.bootstrap_interval([0.2, 0.9]) == pytest.approx((0.2, 0.9))
    assert st.bootstrap_interval([0.7, 0.1, 0.5]) == pytest.approx((0.1, 0.7))
    lo, hi = st.bootstrap_interval([0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75])
    assert 0.0 < lo < hi < 1.75  # with more seeds it is narrower than their range
    with pytest.raises(ValueError, match="ci=1.5"):
        st.bootstrap_interval([0.1, 0.2], ci=1.5)


def test_probability_of_improvement_of_known_samples_with_ties():
    from scipy.stats import mannwhitneyu

    x, y = [1.0, 2.0, 3.0], [0.0, 2.0]
    # pairs x > y: (1,0) (2,0) (3,0) (3,2); the tie (2,2) counts 1/2: 4.5 of 6
    assert st.probability_of_improvement([x], [y]) == pytest.approx(0.75)
    u = mannwhitneyu(x, y, alternative="greater").statistic  # rliable's definition
    assert st.probability_of_improvement([x], [y]) == pytest.approx(u / 6)
    assert st.probability_of_improvement([[0.3, 0.3]], [[0.3, 0.3]]) == 0.5  # all ties
    # averaged over the tasks: 1 on the first, 0.75 on the second
    assert st.probability_of_improvement([[5.0, 6.0], x], [[1.0], y]) == pytest.approx(0.875)
    assert st.probability_of_improvement([y], [x]) == pytest.approx(0.25)  # P(Y > X)
    # X above Y on every resample: the interval is the point
    assert st.improvement_interval([[5.0, 6.0]], [[1.0, 2.0]], 300) == (1.0, 1.0)
    lo, hi = st.improvement_interval([x], [y], 500, seed=3)
    assert lo <= 0.75 <= hi and (lo, hi) == st.improvement_interval([x], [y], 500, seed=3)
    with pytest.raises(ValueError, match="same tasks"):
        st.probability_of_improvement([x, x], [y])


def test_the_stratified_bootstrap_keeps_each_tasks_count_of_runs():
    task_a, task_b = [0.0, 0.1, 0.2], [10.0, 11.0, 12.0, 13.0, 14.0]
    drawn = st.stratified_resamples([task_a, task_b], 400, np.random.default_rng(1))
    assert [d.shape for d in drawn] == [(400, 3), (400, 5)]
    assert set(drawn[0].ravel()) <= set(task_a) and set(drawn[1].ravel()) <= set(task_b)
    # pooled, every resample holds 3 runs of task a: a bootstrap of the 8 pooled runs would not
    pooled = np.concatenate(drawn, axis=1)
    assert np.all((pooled < 5).sum(axis=1) == 3)
    # each task's runs equal: every stratified resample is the data, IQM of [0, 0, 1, 1] = 0.5
    assert st.stratified_bootstrap([[0.0, 0.0], [1.0, 1.0]], 300) == (0.5, 0.5)
    lo, hi = st.stratified_bootstrap([task_a, task_b], 500, seed=2)
    assert lo <= st.pooled_iqm([task_a, task_b]) <= hi
    with pytest.raises(ValueError, match="at least one run"):
        st.stratified_bootstrap([task_a, []])


def test_a_performance_profile_of_known_scores():
    scores = [[0.2, 0.6], [1.0, 1.4]]
    taus = [0.0, 0.2, 0.5, 1.0, 1.5]
    # the fraction of the 4 runs with score strictly above tau
    assert st.performance_profile(scores, taus).tolist() == [1.0, 0.75, 0.75, 0.25, 0.0]
    lo, hi = st.profile_band(scores, taus, 400)
    prof = st.performance_profile(scores, taus)
    assert np.all(lo <= prof) and np.all(prof <= hi) and lo[0] == hi[0] == 1.0
    # a task whose runs are equal contributes exactly its count: no band from it
    lo, hi = st.profile_band([[0.3, 0.3], [0.9, 0.9]], [0.5], 200)
    assert lo.tolist() == hi.tolist() == [0.5]


def test_learning_curves_are_compared_where_every_seed_has_a_record():
    a = ([0, 10], [0.0, 1.0])
    b = ([0, 5, 10], [0.0, 1.0, 2.0])
    c = st.curve_iqm([a, b], 200)
    assert c["steps"] == [0.0, 5.0, 10.0]  # a interpolated at 5: 0.5
    assert c["iqm"] == pytest.approx([0.0, 0.75, 1.5])  # IQM of two: their mean
    assert all(lo <= m <= hi for lo, m, hi in zip(c["lo"], c["iqm"], c["hi"], strict=True))
    late = ([5, 20], [1.0, 1.0])
    assert st.curve_iqm([a, late], 50)["steps"] == [5.0, 10.0]  # the range both cover
    assert st.curve_iqm([a, ([20, 30], [1.0, 1.0])], 50)["steps"] == []
    one = st.curve_iqm([a], 50)
    assert one["iqm"] == [0.0, 1.0] and all(np.isnan(one["lo"]))


# -- the table and the page -----------------------------------------------------------------
SMALL = lb.Protocol(episodes=2, horizon=2, bootstrap=200, budgets=(128, 256), min_seeds=3)
TASK_IDS = list(lb.TASKS)


def _mlp_run(folder, algo: str, task: str, seed: int, steps: int = 128,
             history: bool = True) -> str:
    """A plain-callable run (the project's MLP of random weights) with a learning curve in
    its meta.json (``history``, as APG records it)."""
    from agents.submissions import save_callable_run

    rng = np.random.default_rng([seed, TASK_IDS.index(task), ord(algo[-1])])  # one model each
    weights = {"0.weight": 0.05 * rng.standard_normal((6, 39)), "0.bias": np.zeros(6)}
    save_callable_run(str(folder), "agents.submissions:mlp_policy", task, seed, steps,
                      weights=weights, algo=algo)
    if history:
        meta_path = os.path.join(folder, "meta.json")
        with open(meta_path) as f:
            meta = json.load(f)
        meta["history"] = [{"env_steps": s, "mean_return": float(r)}
                           for s, r in zip((0, 64, 128), rng.uniform(0, 1, 3), strict=True)]
        with open(meta_path, "w") as f:
            json.dump(meta, f)
    return str(folder)


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    """A leaderboard of callable runs on both tasks: "mlp-a" and "mlp-b" with 3 seeds on
    each (the seeds asked), "mlp-c" with 2 on each, "mlp-d" on one task only; and the CLI's
    page and figures (``micropump leaderboard ... --page``), built twice."""
    from micropump_env.cli import main

    root = tmp_path_factory.mktemp("board")
    runs = []
    for algo, seeds, tasks in (("mlp-a", 3, TASK_IDS), ("mlp-b", 3, TASK_IDS),
                               ("mlp-c", 2, TASK_IDS), ("mlp-d", 3, TASK_IDS[:1])):
        for task in tasks:
            for s in range(seeds):
                runs.append(_mlp_run(root / f"{algo}_{TASK_IDS.index(task)}_s{s}", algo,
                                     task, s))
    page = root / "docs" / "board.md"
    page.parent.mkdir()
    page.write_text("# Board\n\n<!-- leaderboard:begin -->\n<!-- leaderboard:end -->\n")
    mp = pytest.MonkeyPatch()
    mp.setattr(lb, "Protocol", lambda: SMALL)  # the CLI's protocol: a small one
    try:
        assert main(["leaderboard", *runs, "--out", str(root / "out"), "--page",
                     str(page)]) == 0
        first = {n: (page.parent / "figures" / n).read_bytes() for n in os.listdir(
            page.parent / "figures")}
        assert main(["leaderboard", *runs, "--out", str(root / "out"), "--page",
                     str(page)]) == 0
    finally:
        mp.undo()
    table = json.loads((root / "out" / "leaderboard.json").read_text())
    return {"root": root, "page": page, "table": table, "first": first}


def test_rows_under_the_seeds_asked_are_marked_and_not_bold(board):
    table, text = board["table"], board["page"].read_text()
    full = [r for r in text.splitlines() if r.startswith("| mlp-a ")]
    assert len(full) == 3  # a row on each task and the aggregate: in bold, 3 seeds
    assert all("**" in r and (" | 3 | " in r or " | 3, 3 | " in r) for r in full)
    short = [r for r in text.splitlines() if r.startswith("| mlp-c ")]
    assert len(short) == 3  # a row on each task and the aggregate
    assert all("**" not in r and "2 (of 3)" in r and "range of the seeds [" in r
               for r in short)
    (c,) = [e for e in table["tasks"][TASK_IDS[0]]["entries"] if e["algo"] == "mlp-c"]
    assert not c["enough_seeds"] and c["score_range"] == [min(c["normalized"]),
                                                          max(c["normalized"])]


def test_the_aggregate_covers_the_recipes_with_runs_on_every_task(board):
    table = board["table"]
    aggs = {a["recipe"].split(" ")[0]: a for a in table["aggregate"]}
    assert set(aggs) == {"mlp-a", "mlp-b", "mlp-c"}  # mlp-d has runs on one task only
    a = aggs["mlp-a"]
    assert a["tasks"] == TASK_IDS and a["n_seeds"] == [3, 3] and a["enough_seeds"]
    per_task = [[e["normalized"] for e in table["tasks"][t]["entries"]
                 if e["algo"] == "mlp-a"][0] for t in TASK_IDS]
    assert a["normalized"] == per_task
    assert a["iqm"] == pytest.approx(st.pooled_iqm(per_task))
    assert a["iqm_ci95"] == pytest.approx(list(st.stratified_bootstrap(
        per_task, SMALL.bootstrap, SMALL.ci, SMALL.bootstrap_seed)))
    assert not aggs["mlp-c"]["enough_seeds"]
    # the top of the two with the seeds asked against the other (mlp-c has too few)
    (row,) = table["improvement"]
    top, other = sorted((aggs["mlp-a"], aggs["mlp-b"]), key=lambda g: -g["iqm"])
    assert (row["x"], row["y"], row["budget"]) == (top["recipe"], other["recipe"], 128)
    assert row["probability"] == pytest.approx(st.probability_of_improvement(
        top["normalized"], other["normalized"]))
    assert row["ci95"][0] <= row["probability"] <= row["ci95"][1]
    text = board["page"].read_text()
    assert "### Aggregate over the tasks" in text and "### Probability of improvement" in text
    assert "At most 256 steps: fewer than two agents with 3 seeds" in text


def test_the_figures_are_written_beside_the_page_byte_for_byte_again(board):
    from agents.leaderboard_figures import CURVE_SOURCES, FIGURES

    folder = board["page"].parent / "figures"
    assert sorted(os.listdir(folder)) == sorted(FIGURES)
    for name in FIGURES:
        data = (folder / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000
        assert data == board["first"][name]  # the second build drew the same bytes
        assert b"matplotlib" not in data.lower()  # no Software metadata
    # every entry's learning curve is its runs' recorded history
    (e,) = [e for e in board["table"]["tasks"][TASK_IDS[1]]["entries"] if e["algo"] == "mlp-b"]
    assert [c["env_steps"] for c in e["curves"]] == [[0, 64, 128]] * 3
    assert all(c["source"] == CURVE_SOURCES["callable"] for c in e["curves"])


def test_a_run_without_a_readable_record_has_no_curve(tmp_path):
    from agents.leaderboard_figures import learning_curve

    assert learning_curve(str(tmp_path), {}, "apg")["source"] is None
    folder = tmp_path / "sb3"
    (folder / "eval").mkdir(parents=True)
    np.savez(folder / "eval" / "evaluations.npz", timesteps=np.array([64, 128]),
             results=np.array([[1.0, 3.0], [2.0, 2.0]]))
    curve = learning_curve(str(folder), {}, "sb3")
    assert curve["env_steps"] == [64, 128] and curve["returns"] == [2.0, 2.0]
    # an object array would need unpickling: refused, not drawn
    np.savez(folder / "eval" / "evaluations.npz", timesteps=np.array([64], dtype=object),
             results=np.array([[1.0]]))
    assert learning_curve(str(folder), {}, "sb3")["source"] is None
    (tmp_path / "rl").mkdir()
    (tmp_path / "rl" / "progress.jsonl").write_text(
        '{"env_steps": 1024, "episode_return_mean": 0.5}\n{"env_steps": 2048, "episo')
    assert learning_curve(str(tmp_path / "rl"), {}, "rllib")["returns"] == [0.5]
