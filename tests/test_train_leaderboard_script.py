"""results/train_leaderboard.sh, run on a fake ``micropump`` (MICROPUMP_TREE): a 98k
continuation that cannot resume stops the script and is never trained from step 0 under
the continuation's name; its folder and its log are kept (probe of c9ec9b5: the script
deleted the copy, trained 98,304 steps from scratch and truncated the log that said why)."""

import json
import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FAKE_CLI = '''import sys
with open(sys.argv[0] + ".calls", "a") as f:
    f.write(" ".join(sys.argv[1:]) + "\\n")
if "--resume" in sys.argv:
    print("micropump: error: no intact checkpoint to resume from", file=sys.stderr)
    sys.exit(2)
'''


def test_probe_a_continuation_that_cannot_resume_is_never_restarted(tmp_path):
    shutil.copytree(ROOT / "results", tmp_path / "results", ignore=shutil.ignore_patterns(
        "runs", "rl", "cmaes", "leaderboard", "studies", "apg", "gradient", "open_loop",
        "benchmarks"))
    runs = tmp_path / "results" / "runs"
    fake = tmp_path / "tree" / "micropump_env" / "cli"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "__main__.py").write_text(FAKE_CLI)
    src = runs / "lb32k_caseV_sac_s0"  # a finished 32k run
    src.mkdir(parents=True)
    (src / "meta.json").write_text(json.dumps({"steps": 32768, "steps_done": 32768}))
    cont = runs / "lb98k_caseV_sac_s0"  # its continuation, cut before its first save
    shutil.copytree(src, cont)
    (cont / "meta.json").write_text(json.dumps({"steps": 98304, "steps_done": 32768}))
    (runs / "lb98k_caseV_sac_s0.log").write_text("an earlier attempt: why it ended\n")
    env = {**os.environ, "MICROPUMP_TREE": str(tmp_path / "tree"), "BUDGET": "98304",
           "CASES": "V", "RECIPES": "sac"}
    r = subprocess.run(["bash", str(tmp_path / "results" / "train_leaderboard.sh"), "0"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "cannot resume" in r.stderr and "not started again from step 0" in r.stderr
    assert json.loads((cont / "meta.json").read_text())["steps_done"] == 32768  # kept
    log = (runs / "lb98k_caseV_sac_s0.log").read_text()
    assert log.startswith("an earlier attempt: why it ended\n") and "no intact" in log
    calls = (fake / "__main__.py.calls").read_text().splitlines()
    assert len(calls) == 1 and "--resume" in calls[0]  # no training from scratch
