"""Signals and cluster addresses (issue 20): an unreachable Ray address refused within a
stated timeout before any folder is made; SIGTERM stops a command as Ctrl-C does (exit 143);
repeated Ctrl-C under the process pool exits once, without worker tracebacks; with --json,
stdout holds the JSON only. docs/reliability.md records the same cases."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from micropump_env.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = [sys.executable, "-m", "micropump_env.cli"]


def one_line_err(capsys) -> str:
    """The command's stderr: one line, no traceback."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def cli_env(tmp_path) -> dict:
    """The environment of a CLI subprocess: the session's calibration, matplotlib and numba
    caches (conftest), HOME in tmp_path, no bytecode files."""
    env = dict(os.environ)
    assert "MICROPUMP_CACHE" in env and "NUMBA_CACHE_DIR" in env  # conftest set them
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    env.update({"HOME": str(home), "PYTHONDONTWRITEBYTECODE": "1",
                "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    return env


def wait_for(paths, proc, timeout: float = 120.0) -> None:
    """Poll until every path exists (failing if ``proc`` ends or the time runs out)."""
    t0 = time.monotonic()
    while not all(os.path.exists(p) for p in paths):
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the command ended ({proc.returncode}) before {paths}: {err[-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            proc.communicate()
            pytest.fail(f"no {paths} after {timeout} s")
        time.sleep(0.1)


def cmaes_argv(out, *more) -> list[str]:
    # 2 generations of 4: the first checkpoint after about 10 s, the second 5 s later
    return ["optimize", "cmaes", "--budget", "8", "--popsize", "4", *more, "--out", str(out)]


def interrupted_line(out) -> str:
    return (f"micropump: interrupted; partial results in {out} (continue with --resume and "
            "the same arguments)")


# -- 1. an unreachable Ray cluster address ------------------------------------------------------
def test_unreachable_ray_address_refused_before_the_folder(tmp_path):
    pytest.importorskip("ray")
    from agents.rllib import ADDRESS_TIMEOUT_SECONDS

    out = tmp_path / "rl"
    t0 = time.monotonic()
    r = subprocess.run(CLI + ["train", "ppo", "--library", "rllib", "--address", "127.0.0.1:1",
                              "--steps", "64", "--out", str(out)], capture_output=True,
                       text=True, cwd=ROOT, env=cli_env(tmp_path), timeout=45)
    elapsed = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("micropump: error: --address 127.0.0.1:1: no Ray cluster answered "
                          f"at 127.0.0.1:1 within {ADDRESS_TIMEOUT_SECONDS:g} s"), err
    assert elapsed < 10 + ADDRESS_TIMEOUT_SECONDS
    assert not out.exists()
    assert r.stdout == ""


def test_unreachable_ray_address_on_resume(tmp_path, capsys):
    from agents.rllib import resume_rllib
    from solvers.io import run_folder

    d = tmp_path / "rl"
    meta = {"algo": "ppo", "backend": "rllib", "env_id": "PeristalticPump-v1", "steps": 64,
            "steps_done": 0, "address": None}
    with run_folder(str(d), "rllib", ["meta.json"]):  # a run folder the training marked
        (d / "meta.json").write_text(json.dumps(meta))
    before = sorted(os.listdir(d))
    assert main(["train", "ppo", "--resume", str(d), "--steps", "128",
                 "--address", "127.0.0.1:1"]) == 2
    assert "--address 127.0.0.1:1: no Ray cluster answered" in one_line_err(capsys)
    with pytest.raises(ValueError, match="no Ray cluster answered at 127.0.0.1:1 within 5 s"):
        resume_rllib(str(d), address="127.0.0.1:1", progress=False)
    assert sorted(os.listdir(d)) == before  # not even locked
    assert json.loads((d / "meta.json").read_text()) == meta


def test_check_address(tmp_path):
    import socket

    from agents.rllib import check_address

    for local in (None, "", "local", "auto"):
        check_address(local)  # not checked: a local instance, or Ray finds the cluster
    with socket.socket() as s:  # a port that answers
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        check_address(f"127.0.0.1:{port}")
        check_address(f"ray://127.0.0.1:{port}")
    for bad in ("127.0.0.1", "host:port", ":6379", "127.0.0.1:0", "127.0.0.1:70000"):
        with pytest.raises(ValueError, match="expected HOST:PORT"):
            check_address(bad)
    with pytest.raises(ValueError, match=r"no Ray cluster answered at 127\.0\.0\.1:1 within"):
        check_address("ray://127.0.0.1:1")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux's listen backlog")
def test_check_address_that_does_not_answer_times_out():
    import socket

    from agents.rllib import check_address

    with socket.socket() as s:  # a port whose accept queue is full: SYNs dropped, no answer
        s.bind(("127.0.0.1", 0))
        s.listen(0)
        port = s.getsockname()[1]
        fill = [socket.socket() for _ in range(3)]
        try:
            for c in fill:
                c.setblocking(False)
                try:
                    c.connect(("127.0.0.1", port))
                except BlockingIOError:
                    pass
            time.sleep(0.2)
            t0 = time.monotonic()
            with pytest.raises(ValueError, match=r"within 0\.5 s \(TimeoutError"):
                check_address(f"127.0.0.1:{port}", timeout=0.5)
            assert 0.4 < time.monotonic() - t0 < 3
        finally:
            for c in fill:
                c.close()


# -- 2. SIGTERM is Ctrl-C, exit 143 ------------------------------------------------------------
def test_sigterm_in_process_exits_143_and_restores_the_handler(capsys, monkeypatch):
    from micropump_env import studies

    def terminated(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        pytest.fail("SIGTERM did not stop the command")

    class EscapedError(Exception):
        pass

    def escaped(signum, frame):  # SIGTERM not handled by main: fail, do not end the session
        raise EscapedError

    monkeypatch.setattr(studies, "run_table1", terminated)
    before = signal.signal(signal.SIGTERM, escaped)
    try:
        try:
            status = main(["validate", "table1"])
        except EscapedError:
            pytest.fail("SIGTERM was not handled by main")
        assert status == 143
        assert one_line_err(capsys) == "micropump: interrupted; no results written"
        assert signal.getsignal(signal.SIGTERM) is escaped  # main's handler gone again
    finally:
        signal.signal(signal.SIGTERM, before)


def test_repeated_ctrl_c_lets_the_clean_up_finish(capsys, monkeypatch):
    from micropump_env import studies

    cleaned = []

    def interrupted(*a, **k):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        finally:  # a command's clean-up, hit by a second and third Ctrl-C
            for _ in range(2):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
            cleaned.append(True)

    monkeypatch.setattr(studies, "run_table1", interrupted)
    before = signal.getsignal(signal.SIGINT)
    assert main(["validate", "table1"]) == 130
    assert cleaned == [True]
    assert one_line_err(capsys) == "micropump: interrupted; no results written"
    assert signal.getsignal(signal.SIGINT) is before


def test_ray_init_keeps_the_sigterm_handler(monkeypatch):
    ray = pytest.importorskip("ray")
    from agents import rllib

    def ray_init(**kw):  # what ray.init does (ray/_private/worker.py: "sigterm_handler")
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))

    def mine(signum, frame):
        pass

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", ray_init)
    before = signal.signal(signal.SIGTERM, mine)
    try:
        rllib._init_ray(None)
        assert signal.getsignal(signal.SIGTERM) is mine
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # no Python handler: Ray's stays
        rllib._init_ray(None)
        assert callable(signal.getsignal(signal.SIGTERM))
    finally:
        signal.signal(signal.SIGTERM, before)


@pytest.mark.slow
def test_sigterm_saves_the_checkpoint_and_exits_143(tmp_path):
    from agents.cmaes import load_checkpoint

    out = tmp_path / "cm"
    env = cli_env(tmp_path)
    p = subprocess.Popen(CLI + cmaes_argv(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT, env=env)
    wait_for([out / "checkpoint.pkl", out / "log.json"], p)
    time.sleep(0.5)  # into the second generation
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert "Traceback" not in err
    assert err.strip() == interrupted_line(out)
    state = load_checkpoint(str(out / "checkpoint.pkl"))
    assert len(state["log"]) == 4
    r = subprocess.run(CLI + cmaes_argv(out, "--resume", "--json"), capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["evaluations"] == 8


# -- 3. three Ctrl-C under the process pool ----------------------------------------------------
def test_pool_workers_ignore_ctrl_c_and_take_sigterm():
    from agents.evaluators import PoolEvaluator

    ev = PoolEvaluator(2)
    try:
        assert ev.map(signal.getsignal, [signal.SIGINT, signal.SIGTERM]) == [signal.SIG_IGN,
                                                                            signal.SIG_DFL]
    finally:
        ev.close()


def test_pool_interrupt_kills_the_workers_through_repeated_interrupts(monkeypatch):
    from agents.evaluators import PoolEvaluator

    ev = PoolEvaluator(2)
    assert ev.map(abs, [-1, -2]) == [1, 2]
    procs = list(ev.pool._processes.values())
    real_map, real_shutdown, calls = ev.pool.map, ev.pool.shutdown, []

    def interrupted_map(fn, xs):
        real_map(time.sleep, [30, 30])  # both workers busy
        raise KeyboardInterrupt

    def shutdown(*a, **k):  # a second and third Ctrl-C during the clean-up
        calls.append(k)
        if len(calls) <= 2:
            raise KeyboardInterrupt
        return real_shutdown(*a, **k)

    monkeypatch.setattr(ev.pool, "map", interrupted_map)
    monkeypatch.setattr(ev.pool, "shutdown", shutdown)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        ev.map(abs, [1])
    assert time.monotonic() - t0 < 10  # the sleeping workers killed, not waited for
    assert len(calls) == 3 and calls[-1] == {"wait": True, "cancel_futures": True}
    assert not any(p.is_alive() for p in procs)
    ev.close()  # nothing left to do
    assert len(calls) == 3

def test_three_ctrl_c_under_the_pool(tmp_path):
    from agents.cmaes import load_checkpoint

    out = tmp_path / "cm"
    p = subprocess.Popen(CLI + cmaes_argv(out, "--evaluator", "pool", "--workers", "2"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env=cli_env(tmp_path), start_new_session=True)
    pgid = os.getpgid(p.pid)
    try:
        wait_for([out / "checkpoint.pkl", out / "log.json"], p)
        time.sleep(0.5)  # the workers are in the second generation
        t0 = time.monotonic()
        for _ in range(3):  # a terminal's Ctrl-C: to the process group
            try:
                os.killpg(pgid, signal.SIGINT)
            except ProcessLookupError:  # all gone already
                break
            time.sleep(0.3)
        _, err = p.communicate(timeout=60)
        elapsed = time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(pgid, signal.SIGKILL)
            p.communicate()
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    assert err.strip() == interrupted_line(out), err
    assert elapsed < 10
    assert len(load_checkpoint(str(out / "checkpoint.pkl"))["log"]) == 4
    time.sleep(2 * 0.5)
    with pytest.raises(ProcessLookupError):  # no worker left in the group
        os.killpg(pgid, 0)


# -- 4. --json: stdout is the JSON only ------------------------------------------------------------
def test_train_json_stdout_is_json(tmp_path, capsys, tiny_env_kwargs):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "ppo"
    assert main(["train", "ppo", "--steps", "64", "--n-envs", "1", "--vec-env", "dummy",
                 "--env-kwargs", json.dumps(tiny_env_kwargs), "--json", "--out",
                 str(out)]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["model"] == f"{out}/model.zip" and res["steps_done"] >= 64
    assert "Eval num_timesteps=64" in cap.err  # the evaluation callback's lines: on stderr
    assert main(["evaluate", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
