"""The results store's acting archives (results/slim_models.py, agents.policy_files
.acting_archive): a slimmed SB3 run acts as its full save bit for bit, is scored and
evaluated as before, keeps its full save in checkpoints/ (a resume continues from it), and
without that save refuses to resume, saying why; the loader takes an actor's weights only
when they are all there."""

import hashlib
import io
import json
import shutil
import warnings
import zipfile

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import agents.leaderboard as lb  # noqa: E402
from agents.policy_files import acting_archive, load_run_policy, sb3_run_files  # noqa: E402


@pytest.fixture(scope="module")
def slim_models(results_script):
    return results_script("slim_models")


@pytest.fixture(scope="module")
def tiny_sac_run(tmp_path_factory, tiny_env_kwargs):
    """A real SAC folder of ``agents.rl.train``: 64 steps, 2 envs, a checkpoint every 16."""
    from agents.rl import train

    out = tmp_path_factory.mktemp("tiny_sac") / "sac"
    train("sac", "PeristalticPump-v1", 64, str(out), n_envs=2, eval_freq=16,
          env_kwargs=tiny_env_kwargs)
    return out


def _policy(folder):
    return lb.run_policy(str(folder), json.loads((folder / "meta.json").read_text()))


def _obs(n=32):
    return np.random.default_rng(1).normal(size=(n, 39)).astype(np.float32)


def _members(folder):
    with zipfile.ZipFile(folder / "model.zip") as z:
        return z.namelist(), z.read("policy.pth")


def test_a_slimmed_sac_run_acts_as_its_full_save_and_resumes_from_it(tiny_sac_run, tmp_path,
                                                                      slim_models):
    import torch

    from agents.rl import ResumeWarning, resume

    full = tmp_path / "full"
    shutil.copytree(tiny_sac_run, full)
    shutil.rmtree(full / "checkpoints")  # as a shipped 32k SAC run: its final save only
    run = tmp_path / "slim"
    shutil.copytree(full, run)
    before = (run / "model.zip").stat().st_size
    assert "->" in slim_models.slim(run)
    names, weights = _members(run)
    assert not any(n.endswith("optimizer.pth") for n in names)
    assert "pytorch_variables.pth" not in names
    state = torch.load(io.BytesIO(weights), weights_only=True)
    assert state and all(k.startswith("actor.") for k in state)  # no critics
    assert (run / "model.zip").stat().st_size < before / 5
    meta = json.loads((run / "meta.json").read_text())
    assert meta["saved"]["acting_only"]["full_sha256"] == \
        json.loads((full / "meta.json").read_text())["saved"]["files"]["model.zip"]
    # the same actions, bit for bit, as the full save (the leaderboard's loader)
    assert np.array_equal(_policy(run)(_obs()), _policy(full)(_obs()))
    assert slim_models.slim(run) == "already slimmed"
    # the full save kept as the run's checkpoint: a resume continues from it
    assert (run / "checkpoints" / "sac_64_steps.zip").read_bytes() == \
        (full / "model.zip").read_bytes()
    cont = tmp_path / "cont"
    shutil.copytree(run, cont)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        out = resume(str(cont), steps=80)
    assert out["steps_done"] == 80 and out["resumed_from"] == [64]
    assert any("acting weights only" in str(w.message) for w in seen)
    assert "acting_only" not in out["saved"]  # the new save is a full one
    # without the kept save, the acting archive does not resume, and says why
    bare = tmp_path / "bare"
    shutil.copytree(run, bare, ignore=shutil.ignore_patterns("checkpoints"))
    with pytest.raises(ValueError, match="no intact checkpoint.*acting weights only"), \
            pytest.warns(ResumeWarning, match="acting weights only"):
        resume(str(bare), steps=80)


def test_a_slimmed_ppo_run_keeps_the_trainings_own_checkpoint(tiny_ppo_run, tmp_path,
                                                              slim_models):
    run = tmp_path / "ppo"
    shutil.copytree(tiny_ppo_run, run)
    own = (run / "checkpoints" / "ppo_64_steps.zip").read_bytes()
    full = (run / "model.zip").read_bytes()
    expected = _policy(run)(_obs())
    slim_models.slim(run)
    assert (run / "checkpoints" / "ppo_64_steps.zip").read_bytes() == own  # untouched
    if own != full:
        assert (run / "checkpoints" / "ppo_final_64_steps.zip").read_bytes() == full
    names, _ = _members(run)
    assert "policy.optimizer.pth" not in names
    assert np.array_equal(_policy(run)(_obs()), expected)


def test_the_acting_archive_is_the_same_bytes_each_time(tiny_sac_run):
    data = (tiny_sac_run / "model.zip").read_bytes()
    a, left_out = acting_archive(data, "model.zip")
    assert acting_archive(data, "model.zip")[0] == a
    assert "actor.optimizer.pth" in left_out and "critic.optimizer.pth" in left_out
    with pytest.raises(ValueError, match="not a readable model archive"):
        acting_archive(b"not a zip", "x.zip")


def _rewrite(folder, edit_state=None, edit_data=None, slim: bool = True, algo=None) -> None:
    """Rewrite a run folder's model.zip (its acting archive where ``slim``) with its
    policy.pth and its data edited, and record the new file's SHA-256 in meta.json (as a
    hostile submission would: the record is the submitter's own)."""
    import torch

    data = (folder / "model.zip").read_bytes()
    if slim:
        data, _ = acting_archive(data, "model.zip")
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    if edit_state is not None:
        state = torch.load(io.BytesIO(entries["policy.pth"]), weights_only=True)
        buf = io.BytesIO()
        torch.save(edit_state(state), buf)
        entries["policy.pth"] = buf.getvalue()
    if edit_data is not None:
        entries["data"] = json.dumps(edit_data(json.loads(entries["data"]))).encode()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for n, b in entries.items():
            z.writestr(n, b)
    (folder / "model.zip").write_bytes(out.getvalue())
    meta = json.loads((folder / "meta.json").read_text())
    meta["saved"]["files"]["model.zip"] = hashlib.sha256(out.getvalue()).hexdigest()
    if algo is not None:
        meta["algo"] = algo
    (folder / "meta.json").write_text(json.dumps(meta))


def test_an_actor_with_a_weight_missing_is_refused(tiny_sac_run, tmp_path):
    """The actor's weights are taken only all together (strict), and a state that mixes an
    actor's weights with other keys is a whole policy's, loaded strictly: refused."""
    import torch

    for name, edit in [("missing", lambda s: dict(list(s.items())[:-1])),
                       ("mixed", lambda s: {**s, "critic.qf0.0.bias": torch.zeros(3)})]:
        folder = tmp_path / name
        shutil.copytree(tiny_sac_run, folder)
        _rewrite(folder, edit)
        with pytest.raises(ValueError, match="not a SAC model of this environment"):
            _policy(folder)


def test_an_acting_archive_cannot_ask_for_large_critics(tiny_sac_run, tmp_path):
    """The critics of an acting archive are never loaded, so the file cannot bound their
    widths: they are built smallest whatever net_arch says (qf of 4 layers of 4,096 in 4
    critics would be 200 million weights), and the actor acts as before."""
    folder = tmp_path / "wide_critics"
    shutil.copytree(tiny_sac_run, folder)
    expected = _policy(folder)(_obs())

    def wide(data):
        kw = data["policy_kwargs"]
        arch = kw.get("net_arch") or [256, 256]
        kw["net_arch"] = {"pi": arch if isinstance(arch, list) else arch["pi"],
                          "qf": [4096] * 4}
        kw["n_critics"] = 4
        return data

    _rewrite(folder, edit_data=wide)
    meta = json.loads((folder / "meta.json").read_text())
    files = sb3_run_files(str(folder))
    import gymnasium as gym

    env = gym.make(meta["env_id"], **meta["env_kwargs"])
    policy, _ = load_run_policy(files, env.observation_space, env.action_space)
    env.close()
    assert sum(p.numel() for p in policy.critic.parameters()) < 10**4
    assert np.array_equal(_policy(folder)(_obs()), expected)


def test_a_whole_policy_renamed_as_an_actor_is_sized_as_a_whole(tiny_ppo_run, tmp_path):
    """PPO's policy has no actor: weights renamed ``actor.*`` are a whole policy's, so every
    net of its net_arch must fit what the file holds (refused before anything is built)."""
    folder = tmp_path / "ppo_renamed"
    shutil.copytree(tiny_ppo_run, folder)

    def wide(data):
        data["policy_kwargs"]["net_arch"] = {"pi": [8], "vf": [4096, 4096]}
        return data

    _rewrite(folder, lambda s: {f"actor.{k}": v for k, v in s.items()}, wide, slim=False)
    with pytest.raises(ValueError, match="needs 16.* weights, but policy.pth holds"):
        _policy(folder)


def test_an_expanded_tensor_is_not_counted_as_weights(tiny_ppo_run, tmp_path):
    """A tensor that views one number a million times (stride 0) stores one number: it is
    refused, not counted as a million weights toward a wide net_arch."""
    import torch

    folder = tmp_path / "expanded"
    shutil.copytree(tiny_ppo_run, folder)
    _rewrite(folder, lambda s: {**s, "pad": torch.zeros(1).expand(10**6)}, slim=False)
    with pytest.raises(ValueError, match="'pad' views more numbers than it stores"):
        _policy(folder)


def test_a_sac_acting_archive_is_not_scored_as_tqc(tiny_sac_run, tmp_path):
    """The policy class's module that SB3 writes as text in data tells a SAC model from a
    TQC one even where the weights alone would load (an actor of the same shapes)."""
    pytest.importorskip("sb3_contrib")
    folder = tmp_path / "as_tqc"
    shutil.copytree(tiny_sac_run, folder)
    _rewrite(folder, algo="tqc")
    with pytest.raises(ValueError, match="its policy is of 'stable_baselines3.sac.policies'"):
        _policy(folder)


def test_a_slim_cut_before_its_record_is_finished_by_a_rerun(tiny_sac_run, tmp_path,
                                                             slim_models):
    """A slim cut between replacing model.zip and writing meta.json (the archive is the
    acting archive of the kept full save): a rerun writes the record; a folder in use by a
    training (its lock held) is skipped."""
    from solvers.io import exclusive_folder, write_atomic

    run = tmp_path / "cut"
    shutil.copytree(tiny_sac_run, run)
    shutil.rmtree(run / "checkpoints")
    meta = json.loads((run / "meta.json").read_text())
    full = (run / "model.zip").read_bytes()
    expected = _policy(run)(_obs())
    slim_models._keep_full_save(run, meta, full)
    write_atomic(str(run / "model.zip"), acting_archive(full, "model.zip")[0])
    with pytest.raises(ValueError):
        _policy(run)  # the record is not yet the archive's
    assert slim_models.slim(run).startswith("finished")
    assert json.loads((run / "meta.json").read_text())["saved"]["acting_only"]
    assert np.array_equal(_policy(run)(_obs()), expected)
    other = tmp_path / "held"
    shutil.copytree(tiny_sac_run, other)
    with exclusive_folder(str(other)):
        # (another thread of this process: the lock is per folder and thread)
        import threading

        said = []
        t = threading.Thread(target=lambda: said.append(slim_models.slim(other)))
        t.start()
        t.join()
    assert said == ["skipped (in use: a training holds its lock)"]
    assert (other / "model.zip").read_bytes() == (tiny_sac_run / "model.zip").read_bytes()


def test_a_td3_actor_smaller_than_its_critics_is_scored_from_its_acting_archive(
        tmp_path, tiny_env_kwargs, slim_models):
    """An actor-critic policy whose actor is far smaller than its critics (net_arch {"pi":
    [8], "qf": [400, 300]}): its acting archive holds fewer weights than a critic needs, and
    is loaded all the same (the size check counts the actor's own layers)."""
    import gymnasium as gym
    from stable_baselines3 import TD3
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.submissions import save_sb3_run

    venv = DummyVecEnv([lambda: gym.make("PeristalticPump-v1", **tiny_env_kwargs)])
    td3 = TD3("MlpPolicy", venv, learning_starts=8, batch_size=8, buffer_size=64, seed=0,
              policy_kwargs={"net_arch": {"pi": [8], "qf": [400, 300]}}, device="cpu")
    td3.learn(16)
    run = tmp_path / "td3_s0"
    save_sb3_run(td3, str(run), "PeristalticPump-v1", env_kwargs=tiny_env_kwargs)
    venv.close()
    expected = _policy(run)(_obs())
    assert "->" in slim_models.slim(run)
    assert np.array_equal(_policy(run)(_obs()), expected)


def test_a_run_without_records_does_not_resume_from_an_acting_archive(tiny_sac_run, tmp_path):
    """A run from before save records (run_id null, as two shipped SAC runs are) whose
    model.zip is an acting archive without the ``acting_only`` record (a slim cut short):
    resume refuses it saying why, instead of SB3's load failing on the missing optimizer."""
    from agents.rl import ResumeWarning, resume

    run = tmp_path / "legacy"
    shutil.copytree(tiny_sac_run, run, ignore=shutil.ignore_patterns("checkpoints"))
    _rewrite(run)
    meta = json.loads((run / "meta.json").read_text())
    meta["run_id"] = meta["saved"]["run_id"] = None
    (run / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no intact checkpoint.*holds no optimizer state"), \
            pytest.warns(ResumeWarning, match="holds no optimizer state"):
        resume(str(run), steps=80)


def test_slim_makes_only_the_packages_environments(tiny_sac_run, tmp_path, monkeypatch,
                                                   slim_models):
    """meta.json's env_id is data: an id of the form "module:Env" (which gym.make would import)
    is refused before anything of it is imported, and the folder is left as it was."""
    marker = tmp_path / "imported"
    (tmp_path / "probe_env_module.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    run = tmp_path / "hostile"
    shutil.copytree(tiny_sac_run, run)
    meta = json.loads((run / "meta.json").read_text())
    (run / "meta.json").write_text(json.dumps({**meta, "env_id": "probe_env_module:Env-v0"}))
    before = (run / "model.zip").read_bytes()
    with pytest.raises(ValueError, match="not an environment of micropump_env"):
        slim_models.slim(run)
    assert not marker.exists()
    assert (run / "model.zip").read_bytes() == before
