"""The task pages (docs/envs/) are what the generator (docs/_scripts/gen_task_pages.py, outside
the package) writes from the registered environments, and the argument ranges they state are
the ones gym.make enforces: both read the same declarations (micropump_env.arguments)."""

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import micropump_env  # noqa: F401  (registers the ids)
from micropump_env.arguments import Range, config_ranges, field_range
from micropump_env.peristaltic import PeristalticPumpEnv
from micropump_env.pumps import GearConfig, PeristalticConfig

ROOT = Path(__file__).resolve().parents[1]  # the checkout (the generator and the sources)
REFERENCES = ROOT / "results" / "leaderboard" / "references.json"


def _load(name: str):
    """A module of docs/_scripts by its path (the folder is not a package)."""
    path = ROOT / "docs" / "_scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_docs_scripts_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


tp = _load("gen_task_pages")
hooks = _load("mkdocs_hooks")


def test_committed_pages_are_the_generators_output():
    """docs/envs/ is what the generator writes with the leaderboard's reference returns (what
    CI's --check runs)."""
    assert tp.stale_pages(ROOT / "docs" / "envs", REFERENCES) == []


def test_generator_is_outside_the_package():
    assert not (ROOT / "micropump_env" / "task_pages.py").exists()
    assert importlib.util.find_spec("micropump_env.task_pages") is None
    mkdocs = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    assert "docs/_scripts/mkdocs_hooks.py" in mkdocs
    assert "micropump_env/task_pages" not in mkdocs and "micropump_env.task_pages" not in mkdocs
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "docs/_scripts/gen_task_pages.py --check docs/envs" in ci
    # every page the generator writes is in the site's navigation
    for env_id in tp.task_ids():
        assert f"envs/{env_id}.md" in mkdocs, env_id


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
    assert tp.stale_pages(tmp_path) == [f"{tp.BASE_ID}.md", "Removed-v0.md"]
    assert tp.main(["--check", str(tmp_path)]) == 1


def test_pages_do_not_depend_on_the_placeholder_drive():
    """The pages are built with P = PLACEHOLDER_P; a calibrated build writes the same page."""
    ids = [tp.BASE_ID]
    assert tp.render_all(calibrate=True, ids=ids) == tp.render_all(calibrate=False, ids=ids)


def test_ranges_are_declared_once_with_the_configuration():
    """Every configuration field declares its range in its dataclass metadata, every other
    constructor argument in its env class's ARGUMENTS; the pages state exactly those."""
    for env_id, config in ((tp.BASE_ID, PeristalticConfig), (tp.GEAR_ID, GearConfig)):
        assert set(config_ranges(config)) == {f.name for f in dataclasses.fields(config)}
        facts = tp.build(env_id)
        try:
            ranges = tp.ranges_for(facts)
            page = tp.render_page(facts, facts)
        finally:
            facts.env.close()
        assert all(isinstance(r, Range) for r in ranges.values())
        defaults = tp.config_defaults(config)
        for name, rng in ranges.items():
            assert tp.cell(rng.describe(defaults)) in page, name
    # the check's message is built from the same declaration as the page's text
    rng = field_range(PeristalticConfig, "A")
    with pytest.raises(ValueError, match=r"A=1\.6: the target amplitude must be at most "
                                         r"W2/2 - a = 1\.5 um"):
        PeristalticConfig(A=1.6, P=1.0).resolved()
    assert "<= W2/2 - a = 1.5 at the defaults (um)" in rng.describe(
        tp.config_defaults(PeristalticConfig))


def test_a_field_without_a_range_is_refused():
    @dataclasses.dataclass
    class Bare(PeristalticConfig):
        extra: float = 1.0

    facts = tp.build(tp.BASE_ID)
    try:
        with pytest.raises(KeyError, match="no allowed range for extra"):
            tp.ranges_for(dataclasses.replace(facts, config_class=Bare))
    finally:
        facts.env.close()


# (env id, argument): numeric ranges probed just outside and inside
PROBED = [(tp.BASE_ID, k) for k in ("omega", "nu", "A", "n_particles", "trap_k",
                                    "contact_force", "kT", "peclet", "N", "force_bound",
                                    "power_cost", "start_jitter", "control_interval")]
PROBED += [(tp.GEAR_ID, k) for k in ("period", "spring", "N", "kT")]


def _make(env_id, **kwargs):
    if env_id != tp.GEAR_ID and "P" not in kwargs:
        kwargs["P"] = tp.PLACEHOLDER_P  # no calibration
    return gym.make(env_id, **kwargs)


def _range(env_id, name):
    cls = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
    config = tp.CONFIGS[cls]
    return cls.ARGUMENTS.get(name) or field_range(config, name), tp.config_defaults(config)


@pytest.mark.parametrize("env_id, name", PROBED)
def test_stated_ranges_are_enforced(env_id, name):
    rng, defaults = _range(env_id, name)
    probes = tp.boundary_probes(rng, defaults)
    assert any(ok for _, ok in probes) and any(not ok for _, ok in probes)
    for value, ok in probes:
        if name == "control_interval" and ok:
            continue  # inside the range it must also be a whole number of fluid steps
        if ok:
            _make(env_id, **{name: value}).close()
        else:
            with pytest.raises(ValueError, match=f"{name}="):
                _make(env_id, **{name: value})


def test_steps_per_period_and_control_interval():
    """steps_per_period is any integer >= 1, and with the default control interval (T/16) a
    multiple of 16, as its range's text says."""
    rng, _ = _range(tp.BASE_ID, "steps_per_period")
    assert "multiple of 16" in rng.describe({})
    _make(tp.BASE_ID, steps_per_period=32).close()
    with pytest.raises(ValueError, match="control_interval="):
        _make(tp.BASE_ID, steps_per_period=24)
    with pytest.raises(ValueError, match="steps_per_period=0"):
        _make(tp.BASE_ID, steps_per_period=0)
    env = _make(tp.BASE_ID, steps_per_period=24, control_interval=4.0 / 24)
    assert env.unwrapped.n_sub == 1
    env.close()


def test_choices_and_multiples():
    for d in (-1, 1):
        _make(tp.BASE_ID, direction=d).close()
    for bad in (0, True, "1"):
        with pytest.raises(ValueError, match="direction="):
            _make(tp.BASE_ID, direction=bad)
    with pytest.raises(ValueError, match="warm_start="):
        _make(tp.BASE_ID, warm_start=1)
    with pytest.raises(ValueError, match="render_mode='human'"):  # gym.make would wrap it
        PeristalticPumpEnv(render_mode="human", P=tp.PLACEHOLDER_P)
    env = _make(tp.BASE_ID)
    dt = env.unwrapped.pump.dt
    env.close()
    _make(tp.BASE_ID, control_interval=3 * dt).close()
    with pytest.raises(ValueError):
        _make(tp.BASE_ID, control_interval=1.5 * dt)
    with pytest.raises(ValueError, match="randomize="):
        _make(tp.GEAR_ID, randomize={"positions": 0.5})


def test_reference_returns(tmp_path):
    refs = {"PeristalticPumpCaseV-v0": {"paper wave": {"mean": 2.947, "ci95": [2.9, 3.0],
                                                       "episodes": 16}},
            "PeristalticPump-v0": {"zero": {"mean": 0.0, "ci95": [0.0, 0.0], "episodes": 4}}}
    path = tmp_path / "refs.json"
    path.write_text(json.dumps(refs))
    data = tp.load_references(path, tp.task_ids())
    pages = tp.render_all(data, ids=["PeristalticPumpCaseV-v0", tp.BASE_ID])
    page = pages["PeristalticPumpCaseV-v0.md"]
    assert "| paper wave | 2.947 | [2.9, 3] | 16 |" in page
    assert "Not measured yet" not in page
    # the v1 page takes the entry of the deprecated v0 id that makes the same environment
    assert "measured under the id `PeristalticPump-v0`" in pages[f"{tp.BASE_ID}.md"]
    assert "Not measured yet" in tp.render_all(ids=[tp.GEAR_ID])[f"{tp.GEAR_ID}.md"]
    for bad in ({"Nope-v0": {}}, {tp.BASE_ID: {"p": {"mean": 1.0, "ci95": [2, 1],
                                                     "episodes": 3}}},
                {tp.BASE_ID: {"p": {"mean": 1.0, "ci95": [0, 2], "episodes": 0}}}, [1]):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError):
            tp.load_references(path, tp.task_ids())
    assert tp.main(["--out", str(tmp_path / "x"), "--references", str(path)]) == 2


def test_pages_carry_the_version_history_and_deprecations():
    pages = tp.render_all(ids=[tp.BASE_ID, "PeristalticPump-v0", "PeristalticPumpCaseIV-v0",
                               "PeristalticPumpCaseV-v0"])
    v1 = pages[f"{tp.BASE_ID}.md"]
    assert "PeristalticPump-v0 (2026-12-17, b9ee7d1): **changed in place**" in v1
    assert "PeristalticPump-v1 (2026-12-22)" in v1
    v0 = pages["PeristalticPump-v0.md"]
    assert "**Deprecated: use [PeristalticPump-v1](PeristalticPump-v1.md).**" in v0
    assert "the same environment" in v0
    iv = pages["PeristalticPumpCaseIV-v0.md"]
    assert "use [PeristalticPumpCaseV-v0]" in iv and "time stretched 6-fold" in iv
    assert "`PeristalticPumpCaseIV-v0` (deprecated, not a rung)" in pages[
        "PeristalticPumpCaseV-v0.md"]


def test_api_pages_list_public_modules():
    mods = dict(hooks.public_modules(ROOT, "solvers"))
    assert "solvers.sem.navier_stokes" in mods and "solvers" in mods
    assert not any(m.split(".")[-1].startswith("_") for m in mods)
    page = hooks.api_page(ROOT, "micropump_env")
    assert "::: micropump_env.registration" in page and "::: micropump_env.env" in page
    assert "| module | summary |" in page
