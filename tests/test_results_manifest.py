"""results/manifest.json, the index of the shipped results (results/make_manifest.py): every
path it names exists, every run folder and result file under results/ is in it (except
results/runs/, the leaderboard's trainings in progress, and results/leaderboard/, its tables),
the RL folders are named by the rule of results/README.md, and the file is what
make_manifest.py writes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


@pytest.fixture(scope="module")
def mm(results_script):
    return results_script("make_manifest")


@pytest.fixture(scope="module")
def manifest():
    return json.loads((RESULTS / "manifest.json").read_text())


def test_every_path_the_manifest_names_exists(manifest):
    assert manifest
    for e in manifest:
        assert (ROOT / e["path"]).exists(), e["path"]
        if e["evaluation"]:
            assert (ROOT / e["evaluation"]).is_file(), e["evaluation"]


def test_entries_have_the_fields_and_unique_names(manifest, mm):
    folder = {kind: sub for sub, (kind, _) in mm.KINDS.items()}
    for e in manifest:
        assert tuple(e) == mm.FIELDS, e["name"]
        assert e["path"].startswith(f"results/{folder[e['kind']]}/"), e["path"]
        # a command, or a note saying why there is none
        assert e["command"] or e["note"], e["name"]
        # no result stays in docs/ (figures are docs: a command may draw into docs/figures)
        command = (e["command"] or "").replace("docs/figures/", "").replace("docs/figures", "")
        assert "docs/" not in command, e["name"]
    assert len({e["name"] for e in manifest}) == len(manifest)
    moved = [e["old_path"] for e in manifest if e["old_path"] is not None]  # from docs/
    assert len(set(moved)) == len(moved)


def test_every_run_folder_and_result_file_is_in_the_manifest(manifest, mm):
    listed = {e["path"] for e in manifest} | {e["evaluation"] for e in manifest if e["evaluation"]}
    found = set()
    for sub in RESULTS.iterdir():
        if not sub.is_dir() or sub.name in mm.SKIP or sub.name == "__pycache__":
            continue
        assert sub.name in mm.KINDS, f"results/{sub.name}/: not a folder of the manifest"
        # an empty folder is a run that has written nothing yet (it indexes when it finishes)
        found |= {p.relative_to(ROOT).as_posix() for p in sub.iterdir()
                  if not (p.is_dir() and not any(p.iterdir()))}
    assert found - listed == set()


def test_rl_folders_are_named_by_their_recipe(manifest, mm):
    rl = [e for e in manifest if e["kind"] == "rl"]
    assert rl
    for e in rl:
        meta = json.loads((ROOT / e["path"] / "meta.json").read_text())
        assert e["name"] == mm.rl_name(meta)
        assert e["name"].startswith(e["recipe"]["id"] + "_" + e["variant"] + "_")


def test_manifest_is_what_make_manifest_writes(mm):
    assert (RESULTS / "manifest.json").read_text() == mm.dumps(mm.build())


def test_make_manifest_help_and_check():
    script = str(RESULTS / "make_manifest.py")
    r = subprocess.run([sys.executable, "-B", script, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--check" in r.stdout
    r = subprocess.run([sys.executable, "-B", script, "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_renamed_maps_the_old_docs_paths(mm):
    assert (mm.renamed("--drive docs/cmaes_peristaltic_wave_K3/best.json docs/rl_ppo_caseII_s0 "
                       "docs/cmaes_peristaltic_wave_K3_caseV docs/rl_scores.json")
            == "--drive results/cmaes/wave-K3_caseII_400ev/best.json results/rl/ppo_caseII_65k_s0 "
               "results/cmaes/wave-K3_caseV_400ev results/studies/rl_scores.json")


def test_test_fixtures_are_copies_of_the_shipped_results():
    # the tests of shipped models and drives load these copies (tests never read docs/);
    # each file is byte for byte its results/ original, so the tests test what is shipped
    fixtures = ROOT / "tests" / "fixtures"
    copies = [p for p in fixtures.rglob("*") if p.is_file() and p.name != "README.md"]
    assert copies
    for p in copies:
        original = RESULTS / p.relative_to(fixtures)
        assert original.is_file(), p
        assert p.read_bytes() == original.read_bytes(), p


def test_manifest_default_env_is_the_packages(mm):
    """The reproduce commands leave out ``--env`` for the env `micropump train` makes unless
    told, and name every other (a v0 run's command says v0), and a gear run of any version is
    the 'gear' variant."""
    from micropump_env.registration import BASE_ID, GEAR_ID

    assert mm.DEFAULT_ENV_ID == BASE_ID
    assert mm.variant_of(GEAR_ID, {}) == "gear"
    assert mm.variant_of("GearPump-v0", {}) == "gear"


RESULTS_LIMIT_BYTES = 25 * 10**6  # what results/ may hold in git (results/README.md)


def test_the_results_store_stays_small():
    """What git holds under results/ (results/README.md: acting archives, no resume state,
    no TensorBoard logs) stays under 25 MB: a run that ships its optimizers or its logs
    fails here. Outside a git checkout (an sdist) there is nothing to measure."""
    r = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "results"],
                       capture_output=True)
    if r.returncode != 0 or not r.stdout:
        pytest.skip("not a git checkout")
    files = [ROOT / p for p in r.stdout.decode().split("\0") if p]
    total = sum(p.stat().st_size for p in files if p.is_file())
    assert total < RESULTS_LIMIT_BYTES, f"results/ holds {total / 1e6:.1f} MB in git"
