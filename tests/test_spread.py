"""benchmark/run.py --storage (benchmark/spread.py): a suite spread over worker processes that stand in for machines
(each its own working directory, temporary directory and results folder, sharing only the storage's URL), against a
PostgreSQL server started here. A worker killed with SIGKILL, stopped by Ctrl-C or SIGTERM, a database that goes
away, and a worker with other flags. The tiny suite: a run in a few seconds, most of it importing torch."""

import json
import os
import re
import signal
import sys
import time

import pytest

from conftest import ROOT, Worker, require_module, through_an_outage

RUN = "benchmark/run.py"
DROPPED_BEAT = r"trial (\d+): the heartbeat of its worker \S+:{} stopped \(dead, paused, or cut off from the database\)"


@pytest.fixture(autouse=True)
def needs_optuna():
    require_module("optuna")


def machine(tmp_path, name: str, study: str, url: str, *flags: str, env: dict | None = None, prelude=None) -> Worker:
    """A worker of `--suite tiny` with a folder of its own: its working directory, TMPDIR and --results."""
    home = tmp_path / name
    (home / "tmp").mkdir(parents=True, exist_ok=True)
    args = ["--suite", "tiny", "--storage", url, "--study", study, "--results", str(home / "results"), *flags]
    return Worker(tmp_path, name, *args, script=RUN, cwd=str(home), tmp=str(home / "tmp"), env=env, prelude=prelude)


def trials_by_run(url: str, study: str) -> dict[str, list]:
    import optuna

    trials: dict[str, list] = {}
    for t in optuna.load_study(study_name=study, storage=url).get_trials(deepcopy=False):
        if "run" in t.params:
            trials.setdefault(t.params["run"], []).append(t)
    return trials


def runs_of(results: str) -> dict[str, list[int]]:
    with open(os.path.join(results, "tiny", "results.json")) as f:
        return {name: s["seeds"] for name, s in json.load(f).items()}


def run_dirs(home) -> list[str]:
    return [d for d in os.listdir(home / "tmp") if d.startswith("ppo_")]


def processes_under(folder: str) -> list[int]:
    """Live processes whose command line names `folder` (a run's --log-dir is in its worker's TMPDIR)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if folder.encode() in f.read():
                    found.append(int(pid))
        except OSError:
            pass
    return found


def the_run(home, timeout: float = 30) -> list[int]:
    """The pids of the run a worker started, once there: its "started" line comes just before the process."""
    deadline = time.time() + timeout
    while not processes_under(str(home / "tmp")) and time.time() < deadline:
        time.sleep(0.05)
    return processes_under(str(home / "tmp"))


def test_two_machines_one_killed_run_each_run_once_as_one_machine_would(tmp_path, postgres):
    """Worker a takes the URL with its password, b the URL without it and the password from $PGPASSWORD. a is killed
    with SIGKILL mid-run: its run dies with it, b fails its trial once the heartbeat is 2 s old and runs it again.
    The suite's four runs are each in results.json once (gathered from the storage on a third machine), their
    episodes byte for byte the files run_one wrote (benchmark/spread_bench.py's check compares whole suites with
    a one-machine run), and the password is nowhere in what they print or write, nor in the runs' environment."""
    study, flags = "kill", ["--seeds", "2", "--workers", "1", "--heartbeat", "1"]
    b = machine(tmp_path, "b", study, postgres["bare"], *flags, env={"PGPASSWORD": postgres["password"]})
    b.wait_for(r"cartpole__1 \(trial 0\) started")
    runs_b = the_run(tmp_path / "b")
    assert runs_b
    for pid in runs_b:  # the runs never see the database's password
        with open(f"/proc/{pid}/environ", "rb") as f:
            environment = f.read()
        assert b"PGPASSWORD" not in environment and postgres["password"].encode() not in environment
    a = machine(tmp_path, "a", study, postgres["url"], *flags)
    a.wait_for(r"\(trial \d+\) started")
    time.sleep(1.0)  # importing torch, or training: mid-run
    assert the_run(tmp_path / "a")
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    deadline = time.time() + 5
    while processes_under(str(tmp_path / "a" / "tmp")) and time.time() < deadline:
        time.sleep(0.1)
    assert not processes_under(str(tmp_path / "a" / "tmp"))  # its run died with it, not at its end
    out_b = b.finish(timeout=300)
    killed = int(re.search(DROPPED_BEAT.format(a.proc.pid), out_b).group(1))
    trials = trials_by_run(postgres["url"], study)
    assert sorted(trials) == ["cartpole__1", "cartpole__2", "pendulum__11", "pendulum__12"]
    for run, those in trials.items():
        states = [t.state.name for t in those]
        assert states.count("COMPLETE") == 1, (run, states)
        if killed in [t.number for t in those]:
            assert states == ["FAIL", "COMPLETE"] and those[1].user_attrs["retry_of"] == killed
    assert not run_dirs(tmp_path / "b")  # b's runs left no directory

    c = machine(
        tmp_path, "c", study, postgres["url"], "--seeds", "2", "--workers", "1", "--heartbeat", "1", "--aggregate-only"
    )
    out_c = c.finish()
    assert "4 of 4 runs of the suite finished in postgresql+psycopg://tuner:***@127.0.0.1" in out_c
    assert runs_of(tmp_path / "c" / "results") == {"cartpole": [1, 2], "pendulum": [11, 12]}
    for run in trials:  # b ran all four in the end, through run_one as a one-machine run does: its own copies
        gathered = (tmp_path / "c" / "results" / "tiny" / "episodes" / f"{run}.csv").read_bytes()
        assert gathered == (tmp_path / "b" / "results" / "tiny" / "episodes" / f"{run}.csv").read_bytes(), run
    md = (tmp_path / "c" / "results" / "tiny" / "results.md").read_text()
    assert "--storage postgresql+psycopg://tuner:***@127.0.0.1" in md
    for text in (a.text(), out_b, out_c, md, postgres["dump"]()):
        assert postgres["password"] not in text


def test_ctrl_c_or_sigterm_puts_the_run_back(tmp_path, postgres):
    """Mid-run, a worker kills its run, puts it back without using up its retry and says so, and exits 130 for
    Ctrl-C, 143 for SIGTERM; its run directory is gone. The next worker runs both again: each run finished once."""
    study, stopped = "stop", {}
    for name, sig, code in (("int", signal.SIGINT, 130), ("term", signal.SIGTERM, 143)):
        w = machine(tmp_path, name, study, postgres["url"], "--seeds", "1", "--workers", "1")
        run, trial = w.wait_for(r"(\w+) \(trial (\d+)\) started").groups()
        time.sleep(1.0)  # importing torch, or training: mid-run
        w.proc.send_signal(sig)
        assert w.proc.wait(60) == code, w.text()
        assert f"trial {trial}: its worker was stopped; marked failed and queued to run again" in w.text()
        assert f"stopped by {signal.Signals(sig).name}; its runs went back to the suite" in w.text()
        assert not run_dirs(tmp_path / name) and not processes_under(str(tmp_path / name / "tmp"))
        stopped[run] = int(trial)
    assert sorted(stopped) == ["cartpole__1", "pendulum__11"]
    last = machine(tmp_path, "last", study, postgres["url"], "--seeds", "1")
    assert "2 of 2 runs of the suite finished" in last.finish()
    for run, those in trials_by_run(postgres["url"], study).items():
        assert [t.state.name for t in those] == ["FAIL", "COMPLETE"]
        assert those[1].user_attrs["rerun_of"] == stopped[run] == those[0].number


def test_database_lost_mid_suite_loses_no_run(tmp_path, postgres):
    """The server stops mid-run for longer than the run has left, then starts again within the heartbeat's grace
    period: the worker says so in a line, its run goes on and is stored once the server is back, and the suite ends
    with each run finished once. A server gone for longer than the worker waits (OUTAGE_LIMIT_S, made 3 s here)
    stops the next worker in a line, exit 1, its finished run kept in its own results."""
    study = "lost"
    w = machine(tmp_path, "w", study, postgres["url"], "--seeds", "1", "--workers", "1", "--heartbeat", "30")
    w.wait_for(r"cartpole__1 \(trial 0\) finished")
    w.wait_for(r"pendulum__11 \(trial 1\) started")
    out = through_an_outage(w, postgres)
    assert out.count("database unreachable") == 1 and "Traceback" not in out, out
    assert not re.search(r"\(trial \d+\) failed|marked failed|given up on", out), out
    trials = trials_by_run(postgres["url"], study)
    assert {run: [t.state.name for t in ts] for run, ts in trials.items()} == {
        "cartpole__1": ["COMPLETE"],
        "pendulum__11": ["COMPLETE"],
    }

    benchmark = os.path.join(ROOT, "benchmark")
    limit = f"import sys; sys.path.insert(0, {benchmark!r}); import spread; spread.OUTAGE_LIMIT_S = 3"
    gone = machine(tmp_path, "gone", "gone", postgres["url"], "--seeds", "1", "--only", "pendulum", prelude=limit)
    gone.wait_for(r"pendulum__11 \(trial 0\) started")
    postgres["stop"]()
    try:
        assert gone.proc.wait(120) == 1, gone.text()
    finally:
        postgres["start"]()
    last = gone.text().strip().splitlines()[-1]
    stopped = r"run\.py: error: the database was unreachable for 3 s, the last error: .+; this worker stopped.*"
    assert re.fullmatch(stopped, last), last
    assert (tmp_path / "gone" / "results" / "tiny" / "episodes" / "pendulum__11.csv").exists()


def test_a_machine_with_other_flags_or_scripts_is_refused(tmp_path, postgres):
    """A suite started with --seeds 1 --only pendulum (the same command joins it: the other tests' workers do):
    --seeds 2, --only cartpole or another --heartbeat is refused in one line (exit 2) before any run starts; so is
    a checkout whose scripts differ."""
    study = "flags"
    first = machine(tmp_path, "first", study, postgres["url"], "--seeds", "1", "--only", "pendulum")
    assert "1 of 1 runs of the suite finished" in first.finish()
    refused = []
    for name, flags, why in [
        (
            "seeds",
            ["--seeds", "2", "--only", "pendulum"],
            r"other runs \(none of 1 that this command has, such as pendulum__12",
        ),
        (
            "only",
            ["--seeds", "1", "--only", "cartpole"],
            r"other runs \(1 that this command has not, such as pendulum__11; none",
        ),
        ("beat", ["--seeds", "1", "--only", "pendulum", "--heartbeat", "30"], r"--heartbeat 60 \(this command: 30\)"),
    ]:
        refused.append((machine(tmp_path, name, study, postgres["url"], *flags), why))  # the three at once
    for other, why in refused:
        assert other.proc.wait(60) == 2
        (line,) = other.text().strip().splitlines()
        assert re.fullmatch(rf"run\.py: error: study 'flags' in \S+ was started with {why}.*", line), line
    sys.path.insert(0, os.path.join(ROOT, "benchmark"))
    import spread

    mine = spread.configuration("tiny", study, {"pendulum__11": "python ppo_continuous.py ..."}, 60)
    theirs = {**mine, "scripts": {**mine["scripts"], "ppo_continuous.py": "0" * 64}}
    assert spread.difference(theirs, mine) == "with other scripts (ppo_continuous.py differ from this checkout's)"
    assert spread.difference(mine, mine) is None


def test_a_failing_run_fails_its_trial_and_the_suite_ends_without_it(tmp_path, postgres):
    """A run whose script fails (here an unknown flag): its trial fails with the script's error and is not retried,
    the other runs finish, and the worker ends with exit 1 and a line that names the run without a result."""
    benchmark = os.path.join(ROOT, "benchmark")
    broken = f"""import sys; sys.path.insert(0, {benchmark!r}); import suites
tiny = suites.tiny_suite
def bogus(e):
    return e if e.name == "cartpole" else suites.dataclasses.replace(e, flags=[*e.flags, "--bogus"])
suites.tiny_suite = lambda seeds: [bogus(e) for e in tiny(seeds)]"""
    w = machine(tmp_path, "w", "broken", postgres["url"], "--seeds", "1", prelude=broken)
    assert w.proc.wait(120) == 1, w.text()
    out = w.text()
    assert re.search(r"pendulum__11 \(trial 1\) failed: \w.*; its trial keeps the output\n", out), out
    assert out.strip().splitlines()[-1] == "run.py: 1 runs of the suite have no result: pendulum__11"
    trials = trials_by_run(postgres["url"], "broken")
    assert [t.state.name for t in trials["cartpole__1"]] == ["COMPLETE"]
    (failed,) = trials["pendulum__11"]
    assert failed.state.name == "FAIL" and "--bogus" in failed.user_attrs["error"]
