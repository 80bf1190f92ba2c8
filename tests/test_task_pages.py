"""The task pages (docs/envs/) are what the generator writes from the registered environments,
and the argument ranges they state are the ones gym.make enforces."""

import json
from pathlib import Path

import gymnasium as gym
import pytest

import micropump_env  # noqa: F401  (registers the ids)
from micropump_env import task_pages as tp

ROOT = Path(__file__).resolve().parents[1]  # the package sources (the API pages list them)

def test_pages_are_deterministic_and_checked(tmp_path):
    """What CI's ``--check docs/envs`` relies on: a generation equals the next, and a changed
    page is named."""
    assert tp.main(["--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.glob("*.md"))
    assert names == sorted([f"{i}.md" for i in tp.task_ids()] + ["index.md"])
    assert tp.main(["--check", str(tmp_path)]) == 0
    page = tmp_path / f"{tp.BASE_ID}.md"
    page.write_text(page.read_text(encoding="utf-8") + "edited\n", encoding="utf-8")
    (tmp_path / "Removed-v0.md").write_text("old\n", encoding="utf-8")
    assert tp.stale_pages(tmp_path) == ["PeristalticPump-v0.md", "Removed-v0.md"]
    assert tp.main(["--check", str(tmp_path)]) == 1


def test_pages_do_not_depend_on_the_placeholder_drive():
    """The pages are built with P = PLACEHOLDER_P; a calibrated build writes the same page."""
    ids = [tp.BASE_ID]
    assert tp.render_all(calibrate=True, ids=ids) == tp.render_all(calibrate=False, ids=ids)


# (env id, argument): numeric ranges of ARGUMENT_RANGES probed just outside and inside
PROBED = [(tp.BASE_ID, k) for k in ("omega", "nu", "A", "n_particles", "trap_k",
                                    "contact_force", "kT", "peclet", "N", "steps_per_period",
                                    "force_bound", "power_cost", "start_jitter")]
PROBED += [("GearPump-v0", k) for k in ("period", "spring", "N", "steps_per_period", "kT")]


def _make(env_id, **kwargs):
    if env_id != "GearPump-v0" and "P" not in kwargs:
        kwargs["P"] = tp.PLACEHOLDER_P  # no calibration
    return gym.make(env_id, **kwargs)


@pytest.mark.parametrize("env_id, name", PROBED)
def test_stated_ranges_are_enforced(env_id, name):
    cls = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
    rng = tp.ARGUMENT_RANGES[cls][name]
    probes = tp.boundary_probes(rng, tp.config_defaults(tp.CONFIGS[cls]))
    assert any(ok for _, ok in probes) and any(not ok for _, ok in probes)
    for value, ok in probes:
        if ok:
            _make(env_id, **{name: value}).close()
        else:
            with pytest.raises(ValueError, match=f"{name}=|control_interval="):
                _make(env_id, **{name: value})


def test_choices_and_multiples():
    for d in (-1, 1):
        _make(tp.BASE_ID, direction=d).close()
    with pytest.raises(ValueError):
        _make(tp.BASE_ID, direction=0)
    env = _make(tp.BASE_ID)
    dt = env.unwrapped.pump.dt
    env.close()
    _make(tp.BASE_ID, control_interval=3 * dt).close()
    with pytest.raises(ValueError):
        _make(tp.BASE_ID, control_interval=1.5 * dt)
    with pytest.raises(ValueError):
        _make("GearPump-v0", randomize={"positions": 0.5})


def test_every_argument_has_a_range():
    for env_id in ("PeristalticPump-v0", "GearPump-v0"):
        facts = tp.build(env_id)
        try:
            ranges = tp.ranges_for(facts)
        finally:
            facts.env.close()
        assert all(isinstance(r, tp.Range) for r in ranges.values())


def test_reference_returns(tmp_path):
    refs = {"PeristalticPumpCaseV-v0": {"paper wave": {"mean": 2.947, "ci95": [2.9, 3.0],
                                                       "episodes": 16}}}
    path = tmp_path / "refs.json"
    path.write_text(json.dumps(refs))
    data = tp.load_references(path, tp.task_ids())
    pages = tp.render_all(data, ids=["PeristalticPumpCaseV-v0"])
    page = pages["PeristalticPumpCaseV-v0.md"]
    assert "| paper wave | 2.947 | [2.9, 3] | 16 |" in page
    assert "Not measured yet" not in page
    assert "Not measured yet" in tp.render_all(ids=[tp.BASE_ID])[f"{tp.BASE_ID}.md"]
    for bad in ({"Nope-v0": {}}, {tp.BASE_ID: {"p": {"mean": 1.0, "ci95": [2, 1],
                                                     "episodes": 3}}},
                {tp.BASE_ID: {"p": {"mean": 1.0, "ci95": [0, 2], "episodes": 0}}}, [1]):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError):
            tp.load_references(path, tp.task_ids())
    assert tp.main(["--out", str(tmp_path / "x"), "--references", str(path)]) == 2


def test_api_pages_list_public_modules():
    mods = dict(tp.public_modules(ROOT, "solvers"))
    assert "solvers.sem.navier_stokes" in mods and "solvers" in mods
    assert not any(m.split(".")[-1].startswith("_") for m in mods)
    page = tp.api_page(ROOT, "micropump_env")
    assert "::: micropump_env.task_pages" in page and "::: micropump_env.env" in page
