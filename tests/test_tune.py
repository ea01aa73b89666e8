"""benchmark/tune.py with real storages and real processes: a journal file shared by two workers, a PostgreSQL
server started here, a worker killed or paused mid-trial, an error mid-trial, a hung run, a pruned trial's
processes, a study left without its configuration, bad input. Tiny CartPole budgets."""

import glob
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

import ppo_discrete
from conftest import ROOT, Worker, require_module, through_an_outage

try:
    import optuna
except ImportError:  # failed per test below (in CI), not at collection, which would stop the whole session
    optuna = None


@pytest.fixture(autouse=True)
def needs_optuna():
    if optuna is None:
        require_module("optuna")


BENCHMARK = os.path.join(ROOT, "benchmark")
TUNE = os.path.join(BENCHMARK, "tune.py")
# 2 seeds x 2,048 CartPole steps a trial, a run in about 3 s (most of it importing torch)
TINY = [
    "--script",
    "ppo_discrete.py",
    "--env",
    "CartPole-v1",
    "--total-timesteps",
    "2048",
    "--seeds",
    "2",
    "--space",
    "learning-rate=loguniform:1e-4:3e-3",
    "num-minibatches=choice:1,2,4,32",
    "--fixed",
    "--num-envs 2 --num-steps 64 --update-epochs 2",
]


DROPPED = (
    "trial {} was failed by another worker while this one's heartbeat had stopped (paused, stalled or cut off "
    "from the database); its result is dropped"
)


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_dead(pids: list[int], timeout: float = 10) -> None:
    deadline = time.time() + timeout
    while any(alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in pids), [p for p in pids if alive(p)]


def run_dirs(tmp_path) -> list[str]:
    return glob.glob(str(tmp_path / "ppo_tune_*"))


def journal_study(journal: str, name: str):
    return optuna.load_study(
        study_name=name, storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(journal))
    )


def load_tune():
    """The tuner's rooms (benchmark/tuning/, behind benchmark/tune.py) under one name, for what needs no process:
    the report, the search space, one worker's steps."""
    if BENCHMARK not in sys.path:
        sys.path.insert(0, BENCHMARK)
    from tuning import objective, report, space, studies, trial, worker

    rooms = (space, objective, trial, studies, worker, report)
    return SimpleNamespace(**{k: v for room in rooms for k, v in vars(room).items() if not k.startswith("_")})


def by_state(study) -> dict[str, list]:
    out = {s: [] for s in ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")}
    for t in study.get_trials(deepcopy=False):
        out[t.state.name].append(t)
    return out


def check_finished(study, workers: list[Worker], trials: int, killed: Worker | None = None) -> None:
    """The study has its trials (at most one over per extra worker); each trial was run by one worker only; a
    killed worker's trial is failed and run again once, by a retry, and counted once."""
    states = by_state(study)
    finished = states["COMPLETE"] + states["PRUNED"]
    assert trials <= len(finished) <= trials + len(workers) - 1
    assert not states["RUNNING"] and not states["WAITING"]
    started = [n for w in workers for n in w.started_trials()]
    assert len(started) == len(set(started)), started  # no trial number started by two workers
    pids = {w.proc.pid for w in workers}
    assert {t.user_attrs["worker"]["pid"] for t in finished} <= pids - ({killed.proc.pid} if killed else set())
    for t in finished:
        assert len(t.user_attrs["runs"]) == 2 and len(t.user_attrs["commands"]) == 2
    if killed is None:
        assert not states["FAIL"]
        return
    (dead,) = states["FAIL"]
    assert dead.user_attrs["worker"]["pid"] == killed.proc.pid
    (retried,) = [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get("retry_of") == dead.number]
    assert retried.state.name == "COMPLETE" and retried.params == dead.params


def test_two_workers_share_a_journal(tmp_path):
    """Also --enqueue: the defaults and a flag set (its learning rate above the range, moved to the top) run as the
    first trials, the sampler's after them, and the same command run again enqueues nothing. And the report's
    intermediate values (with 3 or 4 complete trials, too few for importances)."""
    journal = str(tmp_path / "j.journal")
    args = [
        *TINY,
        "--study",
        "j",
        "--storage",
        journal,
        "--trials",
        "3",
        "--workers",
        "1",
        "--enqueue",
        "",
        "--learning-rate 1 --num-minibatches 2",
    ]
    a, b = Worker(tmp_path, "a", *args), Worker(tmp_path, "b", *args)
    a.finish(), b.finish()
    study = journal_study(journal, "j")
    check_finished(study, [a, b], 3)
    assert a.started_trials() and b.started_trials()  # both took part
    assert not run_dirs(tmp_path)
    assert "--learning-rate 1 is outside the searched 0.0001 to 0.003: it runs with 0.003" in a.text() + b.text()
    trials = study.get_trials()
    rate = ppo_discrete.Args().learning_rate
    first = [{"learning-rate": rate, "num-minibatches": "32"}, {"learning-rate": 0.003, "num-minibatches": "2"}]
    assert [t.params for t in trials[:2]] == first  # ppo_discrete.py's defaults, then the flag set
    assert trials[0].user_attrs["flags"] == f"--learning-rate {rate} --num-minibatches 32"
    assert trials[2:] and all(t.params not in first for t in trials[2:])  # sampled
    again = subprocess.run([sys.executable, TUNE, *args], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert again.returncode == 0 and "this worker is done" in again.stdout, again.stderr
    assert len(journal_study(journal, "j").get_trials()) == len(trials)  # resumed: nothing enqueued twice
    # A flag set new to the resumed study is enqueued then, once, and stored with the others.
    more = [*args, "--learning-rate 0.001"]
    for expected in ("1 flag set(s) new to this study, enqueued: '--learning-rate 0.001'", None):
        again = subprocess.run([sys.executable, TUNE, *more], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert again.returncode == 0 and "this worker is done" in again.stdout, again.stderr
        assert (expected in again.stdout) if expected else ("new to this study" not in again.stdout), again.stdout
    resumed = journal_study(journal, "j")
    (added,) = resumed.get_trials()[len(trials) :]
    assert added.state.name == "WAITING" and added.user_attrs["enqueued"] == "--learning-rate 0.001"
    assert added.system_attrs["fixed_params"] == {"learning-rate": 0.001, "num-minibatches": "32"}
    assert resumed.user_attrs["config"]["enqueue"] == [*args[args.index("--enqueue") + 1 :], "--learning-rate 0.001"]
    report = subprocess.run(
        [sys.executable, TUNE, "--study", "j", "--storage", journal, "--report", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert report.returncode == 0, report.stderr
    md = (tmp_path / "j.md").read_text()
    for t in trials:
        assert f"| {t.number} | complete |" in md
        # its row of the intermediate values: what the pruner saw at each checkpoint
        assert (
            f"| {t.number} | complete | "
            + " | ".join(f"{v:.4g}" for _, v in sorted(t.intermediate_values.items()))
            + " |"
            in md
        )
    assert "| trial | state | 204 | 409 | 614 |" in md  # checkpoints at 10%, 20%, ... of 2,048
    assert re.search(r"Too few complete trials to rank the parameters \([34]; at least 10\)", md)
    assert "python ppo_discrete.py --env CartPole-v1 --seed 1 --total-timesteps 2048" in md
    assert "3 complete, 0 pruned, 0 failed" in md or "4 complete, 0 pruned, 0 failed" in md
    assert (tmp_path / "j.png").stat().st_size > 1000


def test_killed_worker_journal(tmp_path):
    """SIGKILL one worker mid-trial: its runs die with it, the other worker fails that trial, runs it again and
    finishes the study; the killed worker's directories are removed."""
    journal = str(tmp_path / "k.journal")
    args = [*TINY, "--total-timesteps", "4096", "--study", "k", "--storage", journal, "--trials", "2"]
    a = Worker(tmp_path, "a", *args)
    a.wait_for(r"seed 1 started \(pid \d+\)")
    b = Worker(tmp_path, "b", *args)
    time.sleep(2.0)  # a's first run is importing torch or training: mid-trial
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    wait_dead(a.run_pids())  # its runs got SIGKILL when it died (PR_SET_PDEATHSIG)
    out = b.finish()
    assert "died; marked failed and queued to run again" in out
    check_finished(journal_study(journal, "k"), [a, b], 2, killed=a)
    assert not run_dirs(tmp_path)


def test_pruned_trial_leaves_nothing(tmp_path):
    """A pruner that prunes every trial after warmup (threshold above any return): the pruned trial's processes
    are gone, and its directories removed, before the next trial starts. 3 seeds on 2 slots: the runs go through
    the checkpoints in lockstep (one paused while the third catches up), so all three stop near the checkpoint."""
    journal = str(tmp_path / "p.journal")
    w = Worker(
        tmp_path,
        "p",
        "--script",
        "ppo_discrete.py",
        "--env",
        "CartPole-v1",
        "--total-timesteps",
        "40000",
        "--seeds",
        "3",
        "--workers",
        "2",
        "--trials",
        "2",
        "--study",
        "p",
        "--storage",
        journal,
        "--space",
        "learning-rate=loguniform:1e-4:3e-3",
        "--fixed",
        "--num-envs 2 --num-steps 64 --update-epochs 2",
        "--pruner",
        "threshold:1e9",
    )
    # Printed once they are. Three runs to 12,000 steps on two slots: over a minute on a slow machine whose other
    # core runs other tests (seen on 2 cores: 92 to 104 s for the whole test alone, and the 60 s default missed).
    w.wait_for(r"trial 0 pruned at step [\d,]+: .*; its runs are stopped", timeout=240)
    first = [int(p) for p in re.findall(r"trial 0: CartPole-v1 seed \d started \(pid (\d+)\)", w.text())]
    assert len(first) == 3 and not any(alive(p) for p in first)
    assert len(run_dirs(tmp_path)) <= 3  # trial 1's own, at most
    w.finish()
    wait_dead(w.run_pids(), timeout=1)
    assert not run_dirs(tmp_path)
    for t in journal_study(journal, "p").get_trials():
        assert t.state.name == "PRUNED"
        assert max(t.intermediate_values) == 12000  # checkpoint 3 of 10: the first after the 25% warmup
        runs = t.user_attrs["runs"]
        assert len(runs) == 3 and {r["ended"] for r in runs} == {"stopped"}
        # Without the lockstep the first two would run to their 40,000 and end before the third starts; stopped,
        # a run has overshot the checkpoint by what it did between two polls of a busy worker (18,000 steps and
        # more seen in CI at these sizes: the bound only says it was stopped before its end).
        assert all(12000 <= r["env_steps"] < 40000 for r in runs)


# %% PostgreSQL


def check_no_password(postgres: dict, *texts: str) -> None:
    """Not in the texts given (what the workers printed, the report), nor anywhere in the database (every row of
    every table: study and trial attributes, the saved command lines, parameters, ...)."""
    dump = postgres["dump"]()
    assert "trial_user_attributes" in dump and "--learning-rate" in dump  # it holds the study
    for text in [*texts, dump]:
        assert postgres["password"] not in text


def test_two_workers_share_postgresql(tmp_path, postgres):
    """One worker takes the URL, password included, from TUNE_STORAGE; the other the URL without it from --storage
    and the password from PGPASSWORD. The password appears nowhere in what they print or write."""
    args = [*TINY, "--study", "pg", "--trials", "3", "--workers", "1"]
    a = Worker(tmp_path, "a", *args, env={"TUNE_STORAGE": postgres["url"]})
    b = Worker(tmp_path, "b", *args, "--storage", postgres["bare"], env={"PGPASSWORD": postgres["password"]})
    a.finish(), b.finish()
    study = optuna.load_study(study_name="pg", storage=postgres["url"])
    check_finished(study, [a, b], 3)
    env = {**os.environ, "TUNE_STORAGE": postgres["url"]}
    report = subprocess.run(
        [sys.executable, TUNE, "--study", "pg", "--report", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
    )
    assert report.returncode == 0, report.stderr
    md = (tmp_path / "pg.md").read_text()
    for t in study.get_trials():
        assert f"| {t.number} | complete |" in md
    assert "postgresql+psycopg://tuner:***@127.0.0.1" in md
    check_no_password(postgres, a.text(), b.text(), report.stdout, report.stderr, md)


def test_killed_worker_postgresql(tmp_path, postgres):
    """SIGKILL a worker mid-trial: its heartbeat stops, the other worker fails the trial after the grace period
    (2 x --heartbeat 1 s) and runs it again."""
    args = [*TINY, "--total-timesteps", "4096", "--study", "pgkill", "--trials", "2", "--heartbeat", "2"]
    env = {"TUNE_STORAGE": postgres["url"]}
    a = Worker(tmp_path, "a", *args, env=env)
    a.wait_for(r"seed 1 started \(pid \d+\)")
    b = Worker(tmp_path, "b", *args, env=env)
    time.sleep(2.0)
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    wait_dead(a.run_pids())
    out = b.finish()
    assert f"{a.proc.pid} stopped (dead, paused, or cut off from the database); marked failed and queued" in out
    study = optuna.load_study(study_name="pgkill", storage=postgres["url"])
    check_finished(study, [a, b], 2, killed=a)
    check_no_password(postgres, a.text(), out)


def environ(pid: int) -> str:
    with open(f"/proc/{pid}/environ", "rb") as f:
        return f.read().decode(errors="replace")


def test_paused_worker_postgresql(tmp_path, postgres):
    """SIGSTOP a worker and its run mid-trial for longer than 2 x --heartbeat while another one runs: the other fails
    its trial, saying its heartbeat stopped, and queues it again; the paused worker, continued, drops that trial in
    one line, having killed its run, and goes on with the study. Neither worker's runs get the database URL or
    password in their environment (one worker has them in TUNE_STORAGE, the other in PGPASSWORD)."""
    args = [*TINY, "--total-timesteps", "4096", "--study", "pgpause", "--trials", "2", "--heartbeat", "2"]
    a = Worker(tmp_path, "a", *args, env={"TUNE_STORAGE": postgres["bare"], "PGPASSWORD": postgres["password"]})
    match = a.wait_for(r"trial (\d+): CartPole-v1 seed 1 started \(pid (\d+)\)")
    paused, envs = int(match.group(1)), [environ(int(match.group(2)))]  # a run lives 2 s or more: torch's import
    a.proc.send_signal(signal.SIGSTOP)
    os.kill(int(match.group(2)), signal.SIGSTOP)  # its run too, as on a suspended laptop: it is alive when dropped
    try:
        b = Worker(tmp_path, "b", *args, env={"TUNE_STORAGE": postgres["url"]})
        b.wait_for(
            rf"trial {paused}: the heartbeat of its worker \S+:{a.proc.pid} stopped \(dead, paused, or cut off "
            r"from the database\); marked failed and queued to run again"
        )
        retry = b.wait_for(rf"trial (\d+) started \(retry of trial {paused}\)").group(1)
        envs.append(environ(int(b.wait_for(rf"trial {retry}: CartPole-v1 seed 1 started \(pid (\d+)\)").group(1))))
    finally:
        a.proc.send_signal(signal.SIGCONT)  # not its run: only a kill ends that one, and the drop must kill it
    a.wait_for(re.escape(DROPPED.format(paused)))
    assert not alive(int(match.group(2)))  # killed as it was dropped, not only once the worker ends
    out_a, out_b = a.finish(), b.finish()
    assert "Traceback" not in out_a and "died" not in out_b
    assert f"trial {paused}: CartPole-v1 seed 2 started" not in out_a  # dropped before its next run could start
    wait_dead(a.run_pids(), timeout=1)
    assert not run_dirs(tmp_path)
    study = optuna.load_study(study_name="pgpause", storage=postgres["url"])
    states = by_state(study)
    assert [t.number for t in states["FAIL"]] == [paused] and not states["RUNNING"] and not states["WAITING"]
    (retried,) = [t for t in study.get_trials() if t.user_attrs.get("retry_of") == paused]
    assert retried.state.name == "COMPLETE" and retried.user_attrs["worker"]["pid"] == b.proc.pid
    assert 2 <= len(states["COMPLETE"]) <= 3
    for env in envs:
        assert "PATH=" in env and postgres["password"] not in env and "TUNE_STORAGE" not in env
        assert "PGPASSWORD" not in env
    check_no_password(postgres, out_a, out_b)


def test_lost_database_postgresql(tmp_path, postgres):
    """The server stops mid-trial (its clients disconnected) and starts again 5 s later, within the heartbeat's
    grace period: the worker says so in a line and its runs go on; back, it says so and finishes the study, no
    trial failed or run twice."""
    args = [*TINY, "--seeds", "1", "--study", "pglost", "--trials", "2", "--heartbeat", "30"]
    w = Worker(tmp_path, "w", *args, env={"TUNE_STORAGE": postgres["url"]})
    w.wait_for(r"trial 0: CartPole-v1 seed 1 started \(pid (\d+)\)")
    out = through_an_outage(w, postgres)
    assert out.count("database unreachable") == 1 and "Traceback" not in out, out
    assert not re.search(r"trial \d+ failed|marked failed", out), out
    states = by_state(optuna.load_study(study_name="pglost", storage=postgres["url"]))
    assert not states["FAIL"] and not states["RUNNING"] and not states["WAITING"]
    assert [len(t.user_attrs["runs"]) for t in states["COMPLETE"]] == [1, 1]
    assert len(w.started_trials()) == 2
    wait_dead(w.run_pids(), timeout=1)
    assert not run_dirs(tmp_path)
    check_no_password(postgres, out)


# %% Faults on one machine

# Trial.report raises: an error mid-trial, its runs going, as a bug or a lost storage would raise one.
FAULT = """import optuna.trial
def report(self, value, step):
    raise RuntimeError("injected fault")
optuna.trial.Trial.report = report"""


def test_error_mid_trial_leaves_nothing(tmp_path):
    """Any exception in the worker: its runs killed, their directories removed, its trial failed and queued again,
    and the error in one line (exit 1, no traceback)."""
    journal = str(tmp_path / "e.journal")
    w = Worker(
        tmp_path, "e", *TINY, "--study", "e", "--storage", journal, "--trials", "2", "--workers", "2", prelude=FAULT
    )
    assert w.proc.wait(90) == 1, w.text()
    lines = w.text().strip().splitlines()
    error = r"tune.py: error: RuntimeError: injected fault \(at <string>:\d+\); this worker stopped"
    assert re.fullmatch(error, lines[-1]), lines[-1]
    assert "Traceback" not in w.text()
    assert "trial 0: its worker stopped on an error (RuntimeError); marked failed and queued to run again" in lines
    assert len(w.run_pids()) == 2
    wait_dead(w.run_pids(), timeout=1)
    assert not run_dirs(tmp_path)
    states = by_state(journal_study(journal, "e"))
    (failed,), (queued,) = states["FAIL"], states["WAITING"]
    assert failed.number == 0 and queued.user_attrs["retry_of"] == 0
    assert not states["RUNNING"] and not states["COMPLETE"]


# SIGTERM to the worker itself as it starts a run's process: after the run's directory exists, before its pid.
SIGTERM_AT_START = """import os, signal, subprocess
class Popen(subprocess.Popen):
    def __init__(self, args, *more, **options):
        if "--log-dir" in args and not getattr(Popen, "fired", False):
            Popen.fired = True
            os.kill(os.getpid(), signal.SIGTERM)
        super().__init__(args, *more, **options)
subprocess.Popen = Popen"""


def test_signal_while_a_run_starts_leaves_nothing(tmp_path):
    """SIGTERM (Ctrl-C alike) at the worst moment, as a run is being started: the worker stops at its next step,
    not halfway, so the run is known, killed and its directory removed, and the trial queued again (exit 130)."""
    journal = str(tmp_path / "s.journal")
    w = Worker(
        tmp_path,
        "s",
        *TINY,
        "--seeds",
        "1",
        "--study",
        "s",
        "--storage",
        journal,
        "--trials",
        "1",
        prelude=SIGTERM_AT_START,
    )
    assert w.proc.wait(60) == 130, w.text()
    assert w.text().strip().splitlines()[-1] == "interrupted"
    assert "trial 0: its worker was stopped; marked failed and queued to run again" in w.text()
    (pid,) = w.run_pids()
    wait_dead([pid], timeout=1)
    assert not run_dirs(tmp_path)
    states = by_state(journal_study(journal, "s"))
    assert [t.number for t in states["FAIL"]] == [0] and states["WAITING"][0].user_attrs == {"rerun_of": 0, "reruns": 1}
    # A deliberate stop uses up no retry: stopped again, the rerun is queued again, not "not retried again".
    args = [*TINY, "--seeds", "1", "--study", "s", "--storage", journal, "--trials", "1"]
    again = Worker(tmp_path, "again", *args)
    again.wait_for(r"trial 1 started \(rerun of trial 0\)")
    again.wait_for(r"trial 1: CartPole-v1 seed 1 started")
    again.proc.send_signal(signal.SIGTERM)
    assert again.proc.wait(60) == 130, again.text()
    assert "trial 1: its worker was stopped; marked failed and queued to run again" in again.text()
    last = Worker(tmp_path, "last", *args)
    assert "trial 2 started (rerun of trial 1)" in last.finish()
    states = by_state(journal_study(journal, "s"))
    assert [t.number for t in states["FAIL"]] == [0, 1] and [t.number for t in states["COMPLETE"]] == [2]
    assert "retry_of" not in states["COMPLETE"][0].user_attrs  # its retry, should its worker die, is still there
    assert not run_dirs(tmp_path)


def test_retry_and_rerun_rules(tmp_path, capsys):
    """retry() on its own: a worker's death uses up a trial's one retry; a deliberate stop does not, up to
    MAX_RERUNS stops in a row (SIGTERM may be a scheduler's, again and again), after which a stop counts too; a
    retry stopped deliberately stays a retry. The start line and the report name both origins."""
    tune = load_tune()
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(tmp_path / "r.journal")))
    study = optuna.create_study(study_name="r", storage=storage)

    def end(counts: bool) -> dict | None:
        """Run the next trial (the queued one, if any), fail it as a stop or a death; what is queued after it."""
        trial = study.ask()
        trial.suggest_float("x", 0.0, 1.0)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        tune.retry(study, study.get_trials()[-1], "why", counts=counts)
        waiting = [t for t in study.get_trials() if t.state.name == "WAITING"]
        return waiting[0].user_attrs if waiting else None

    assert end(counts=False) == {"rerun_of": 0, "reruns": 1}
    assert end(counts=False) == {"rerun_of": 1, "reruns": 2}
    assert end(counts=False) == {"rerun_of": 2, "reruns": 3}
    assert tune.MAX_RERUNS == 3 and end(counts=False) == {"reruns": 3, "retry_of": 3}  # the fourth stop counts
    assert end(counts=False) is None  # a retry stopped once more than MAX_RERUNS: failed for good
    assert "trial 4 (a retry of trial 3): why; marked failed, not retried again" in capsys.readouterr().out
    assert end(counts=True) == {"retry_of": 5}
    assert end(counts=False) == {"retry_of": 5, "rerun_of": 6, "reruns": 1}
    assert tune.origin(study.get_trials()[-1].user_attrs) == " (rerun of trial 6, retry of trial 5)"
    assert end(counts=True) is None  # a rerun of a retry that dies: the retry is used up


def state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


def test_ctrl_z_pauses_the_runs_too(tmp_path):
    """Ctrl-Z (SIGTSTP) stops the worker and its runs, which have sessions of their own; `fg` (SIGCONT) continues
    both, and the time stopped does not count towards --run-timeout: stopped for longer, the trial completes."""
    journal = str(tmp_path / "z.journal")
    # --run-timeout 25: a run takes 3 s alone, over 10 s on a loaded machine
    w = Worker(
        tmp_path,
        "z",
        *TINY,
        "--seeds",
        "1",
        "--study",
        "z",
        "--storage",
        journal,
        "--trials",
        "1",
        "--run-timeout",
        "25",
    )
    run = int(w.wait_for(r"trial 0: CartPole-v1 seed 1 started \(pid (\d+)\)").group(1))
    w.proc.send_signal(signal.SIGTSTP)
    w.wait_for(r"suspended with its 1 running runs; `fg` \(or SIGCONT\) continues")
    deadline = time.time() + 5
    while state(w.proc.pid) != "T" and time.time() < deadline:
        time.sleep(0.05)
    assert state(w.proc.pid) == "T" and state(run) == "T"
    time.sleep(26)  # past --run-timeout
    assert state(w.proc.pid) == "T" and state(run) == "T"
    w.proc.send_signal(signal.SIGCONT)
    out = w.finish()
    assert "continued" in out.splitlines() and "hung" not in out, out
    assert [t.state.name for t in journal_study(journal, "z").get_trials()] == ["COMPLETE"]
    assert not run_dirs(tmp_path)


# subprocess.Popen fails for the first run, as it would with too many open files.
POPEN_FAILS = """import errno, os, subprocess
class Popen(subprocess.Popen):
    def __init__(self, args, *more, **options):
        if "--log-dir" in args:
            raise OSError(errno.EMFILE, os.strerror(errno.EMFILE))
        super().__init__(args, *more, **options)
subprocess.Popen = Popen"""


def test_run_that_cannot_start_leaves_nothing(tmp_path):
    """A run whose process cannot be started: the worker stops with the error in one line (exit 1), its trial
    failed and queued again, and the directory made for the run removed."""
    journal = str(tmp_path / "o.journal")
    w = Worker(
        tmp_path, "o", *TINY, "--seeds", "1", "--study", "o", "--storage", journal, "--trials", "1", prelude=POPEN_FAILS
    )
    assert w.proc.wait(60) == 1, w.text()
    last = w.text().strip().splitlines()[-1]
    assert last.startswith("tune.py: error: OSError: [Errno 24] Too many open files"), last
    assert "Traceback" not in w.text()
    assert not run_dirs(tmp_path)
    states = by_state(journal_study(journal, "o"))
    assert [t.number for t in states["FAIL"]] == [0] and states["WAITING"][0].user_attrs == {"retry_of": 0}


def test_hung_run_fails_its_trial(tmp_path):
    """A run that stops making progress (SIGSTOP from outside: alive, no output, no exit) is stopped at
    --run-timeout and fails its trial, with a line that says so; the worker goes on."""
    journal = str(tmp_path / "h.journal")
    w = Worker(
        tmp_path,
        "h",
        *TINY,
        "--seeds",
        "1",
        "--study",
        "h",
        "--storage",
        journal,
        "--trials",
        "1",
        "--run-timeout",
        "4",
    )
    hung = int(w.wait_for(r"trial 0: CartPole-v1 seed 1 started \(pid (\d+)\)").group(1))
    os.kill(hung, signal.SIGSTOP)
    w.wait_for(
        r"trial 0 failed: CartPole-v1 seed 1 ran past the run time limit, 4 s \(--run-timeout\), and is "
        r"taken as hung\n",
        timeout=30,
    )
    wait_dead([hung], timeout=2)
    w.wait_for(r"trial 1 started")  # the worker goes on
    w.proc.send_signal(signal.SIGTERM)
    assert w.proc.wait(30) == 130, w.text()
    assert not run_dirs(tmp_path)
    trial = journal_study(journal, "h").get_trials()[0]
    assert trial.state.name == "FAIL" and "run time limit" in trial.user_attrs["error"]
    assert trial.user_attrs["runs"][0]["ended"] == "stopped"


def test_nan_objective_fails_and_counts(tmp_path):
    """Without --target, a trial whose runs end no episode has a NaN objective: it fails as that (not as "failed
    by another worker"), and three in a row stop the worker. MountainCar's episodes last 200 steps; each of 8 envs
    takes 128."""
    journal = str(tmp_path / "n.journal")
    w = Worker(
        tmp_path,
        "n",
        "--script",
        "ppo_discrete.py",
        "--env",
        "MountainCar-v0",
        "--total-timesteps",
        "1024",
        "--seeds",
        "1",
        "--space",
        "learning-rate=loguniform:1e-4:3e-3",
        "--fixed",
        "--num-envs 8 --num-steps 32 --update-epochs 1",
        "--study",
        "n",
        "--storage",
        journal,
        "--trials",
        "5",
    )
    assert w.proc.wait(120) == 1, w.text()
    nan = "no episode ended in MountainCar-v0 seed 1: the objective is NaN"
    assert [n for n in range(3) if f"trial {n} failed: {nan}" in w.text()] == [0, 1, 2]
    assert "was failed by another worker" not in w.text() and "Traceback" not in w.text()
    last = w.text().strip().splitlines()[-1]
    assert last.startswith(f"tune.py: error: 3 trials in a row failed, the last with: {nan}"), last
    states = by_state(journal_study(journal, "n"))
    assert len(states["FAIL"]) == 3 and not any(states[s] for s in ("COMPLETE", "PRUNED", "RUNNING", "WAITING"))


def test_total_timesteps_per_env(tmp_path):
    """One budget per env: each run gets its own, checkpoints are fractions of each run's own budget (the trial is
    pruned at 30%, after the 25% warmup: CartPole past 307 of 1,024 steps, Acrobot past 2,458 of 8,192), and a run that
    misses the target costs twice its own budget."""
    journal = str(tmp_path / "m.journal")
    w = Worker(
        tmp_path,
        "m",
        "--script",
        "ppo_discrete.py",
        "--env",
        "CartPole-v1",
        "Acrobot-v1",
        "--target",
        "500",
        "-100",
        "--total-timesteps",
        "1024",
        "8192",
        "--seeds",
        "1",
        "--study",
        "m",
        "--storage",
        journal,
        "--space",
        "learning-rate=loguniform:1e-4:3e-3",
        "--fixed",
        "--num-envs 2 --num-steps 64 --update-epochs 2",
        "--trials",
        "1",
        "--pruner",
        "threshold:1",
    )
    w.finish()
    study = journal_study(journal, "m")
    assert study.user_attrs["config"]["total_timesteps"] == [1024, 8192]
    (trial,) = study.get_trials()
    assert trial.state.name == "PRUNED"
    # reported at 10%, 20%, 30% of the mean budget; no run can reach its target: (2 x 1,024 + 2 x 8,192) / 2
    assert trial.intermediate_values == {460: 9216.0, 921: 9216.0, 1382: 9216.0}
    cartpole, acrobot = trial.user_attrs["commands"]
    assert "--env CartPole-v1 --seed 1 --total-timesteps 1024" in cartpole
    assert "--env Acrobot-v1 --seed 1 --total-timesteps 8192" in acrobot
    steps = {r["env"]: r["env_steps"] for r in trial.user_attrs["runs"]}
    # CartPole's short run may end within one poll; Acrobot's episodes end every 1,000 steps (2 envs x 500), so
    # judged at 30% of a budget not its own it would stop at 1,000 or 2,000
    assert 307 <= steps["CartPole-v1"] <= 1024 and 2458 <= steps["Acrobot-v1"] < 8192, steps


def test_study_left_without_configuration(tmp_path):
    """A study whose creating worker died before storing its configuration (it had enqueued a trial) is refused in
    one line that gives the command removing it; that command removes it, and the first command then makes it
    anew. A study with its configuration is not removed so."""
    journal = str(tmp_path / "o.journal")
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(journal))
    study = optuna.create_study(study_name="o", storage=storage, direction="maximize")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    study.set_user_attr("creator", {"host": socket.gethostname(), "pid": int(dead.stdout), "start": "0"})
    study.enqueue_trial({"learning-rate": 1e-3})
    command = [sys.executable, TUNE, *TINY, "--study", "o", "--storage", journal, "--trials", "0"]
    out = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    creator = f"{socket.gethostname()}:{dead.stdout.strip()}"
    orphan = f"study 'o' has no tune.py configuration (its creating worker {creator} died before storing it): remove"
    assert orphan in out.stderr, out.stderr
    remove = shlex.split(re.search(r"remove it with `([^`]+)`", out.stderr).group(1))
    assert remove[:2] == ["python", "benchmark/tune.py"] and remove[-1] == "--delete-study"
    removed = subprocess.run([sys.executable, *remove[1:]], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert removed.returncode == 0 and "study 'o' removed" in removed.stdout, removed.stderr
    out = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    study = journal_study(journal, "o")
    assert study.user_attrs["config"]["seeds"] == 2 and not study.get_trials()
    again = subprocess.run([sys.executable, *remove[1:]], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert again.returncode == 2 and "has its configuration" in again.stderr


# %% In one process: the report, the search space, a worker's steps


def test_report_importances_and_intermediate_values(tmp_path):
    """The report ranks the parameters by Optuna's importances once there are 10 complete trials (here the
    objective follows the learning rate only), says there are too few before, and lists every trial's
    intermediate values, a pruned one's ending where it was pruned."""
    tune = load_tune()
    setup = tune.Setup(
        "ppo_discrete.py",
        ["CartPole-v1"],
        None,
        1000,
        2,
        [["learning-rate", "loguniform", [1e-4, 1e-2]], ["num-minibatches", "choice", ["1", "2", "4"]]],
        "",
    )
    lr = optuna.distributions.FloatDistribution(1e-4, 1e-2, log=True)
    mb = optuna.distributions.CategoricalDistribution(["1", "2", "4"])
    study = optuna.create_study(study_name="r", direction="maximize")
    for i in range(12):
        rate = 1e-4 * 100 ** (i / 11)
        study.add_trial(
            optuna.trial.create_trial(
                params={"learning-rate": rate, "num-minibatches": "124"[i % 3]},
                distributions={"learning-rate": lr, "num-minibatches": mb},
                value=100 * rate,
                intermediate_values={100: rate, 200: 2 * rate},
            )
        )
        if i == 2:
            md = (tmp_path / f"{tune.write_report(study, setup, 'memory', str(tmp_path))}").read_text()
            assert "Too few complete trials to rank the parameters (3; at least 10)." in md
    study.add_trial(
        optuna.trial.create_trial(
            params={"learning-rate": 1e-4, "num-minibatches": "1"},
            distributions={"learning-rate": lr, "num-minibatches": mb},
            state=optuna.trial.TrialState.PRUNED,
            intermediate_values={100: -5.0},
        )
    )
    md = open(tune.write_report(study, setup, "memory", str(tmp_path))).read()
    table = re.search(r"\| parameter \| importance \|\n\|---\|---\|\n((?:\|.*\n)+)", md).group(1)
    ranked = re.findall(r"\| (\S+) \| ([\d.]+) \|", table)
    assert [name for name, _ in ranked] == ["learning-rate", "num-minibatches"]
    assert float(ranked[0][1]) > 0.5
    assert "| trial | state | 100 | 200 |" in md
    assert f"| 11 | complete | {1e-2:.4g} | {2e-2:.4g} |" in md and "| 12 | pruned | -5 |  |" in md
    assert (tmp_path / "r.png").stat().st_size > 1000


def test_log1m_space():
    """`gamma=log1m:0.98:0.9995` samples 1 - gamma log-uniformly (half of the draws above 1 - sqrt(0.02 x 0.0005),
    where a uniform gamma would put 14%), gives the run 4 digits of 1 - gamma, maps a flag's gamma to Optuna's
    value and back, and is both default spaces' gamma."""
    tune = load_tune()
    p = tune.parse_param("gamma=log1m:0.98:0.9995")
    assert p.key == "1-gamma" and p.args == (0.98, 0.9995)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    gammas = []
    for _ in range(400):
        trial = study.ask()
        gammas.append(float(p.flags(p.suggest(trial))[1]))
        study.tell(trial, 0.0)
    assert all(0.98 <= g <= 0.9995 for g in gammas)
    assert 0.4 < sum(g > 1 - (0.02 * 0.0005) ** 0.5 for g in gammas) / len(gammas) < 0.6
    assert study.trials[0].distributions["1-gamma"] == optuna.distributions.FloatDistribution(0.0005, 0.02, log=True)
    assert p.flags(0.001234) == ["--gamma", "0.998766"]
    assert p.value_of(["0.99"], "test") == 0.01 and p.flags(p.value_of(["0.99"], "test")) == ["--gamma", "0.99"]
    for space in tune.DEFAULT_SPACES.values():
        assert "gamma=log1m:0.98:0.9995" in space


def test_enqueue_flag_sets(capsys):
    """--enqueue's flag sets as Optuna's values: the script's defaults where a flag is left out, `--x=v` and
    `--x v`, --hidden-sizes for hidden-width, a bool's two forms, a choice matched as a number, 1 - gamma for
    log1m; each flag set that does not fit the space refused in one line, exit 2."""
    tune = load_tune()
    params = [
        tune.parse_param(spec)
        for spec in (
            "learning-rate=loguniform:1e-4:3e-3",
            "num-minibatches=choice:1,2,4",
            "gamma=log1m:0.98:0.9995",
            "hidden-width=choice:32,64",
            "norm-obs=bool",
        )
    ]
    defaults = {
        "learning-rate": 0.0025,
        "num-minibatches": 4,
        "gamma": 0.99,
        "hidden-sizes": [64, 64],
        "norm-obs": False,
        "clip-coef": 0.2,
    }
    defaults_trial = {
        "learning-rate": 0.0025,
        "num-minibatches": "4",
        "1-gamma": 0.01,
        "hidden-width": "64",
        "norm-obs": False,
    }
    assert tune.enqueued_params("", params, defaults) == defaults_trial
    given = "--gamma=0.9995 --hidden-sizes 32 32 --norm-obs --num-minibatches 2.0 --learning-rate 0"
    given_trial = {
        "learning-rate": 1e-4,
        "num-minibatches": "2",
        "1-gamma": 0.0005,
        "hidden-width": "32",
        "norm-obs": True,
    }
    assert tune.enqueued_params(given, params, defaults) == given_trial
    assert "--learning-rate 0 is outside the searched 0.0001 to 0.003: it runs with 0.0001" in capsys.readouterr().out
    for flag_set, message in [
        ("--clip-coef 0.3", "--clip-coef is not searched (--space)"),
        ("--num-minibatches 3", "--num-minibatches 3 is not one of the searched choices 1,2,4"),
        ("--hidden-sizes 64 32", "is not two equal widths"),
        ("--norm-obs=1", "takes no value"),
        ("--gamma x", "--gamma 'x' is not a number"),
        ("0.1", "'0.1' is not a flag"),
    ]:
        with pytest.raises(SystemExit) as exit_:
            tune.enqueued_params(flag_set, params, defaults)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1, err
        assert err[0].startswith(f"tune.py: error: --enqueue {flag_set!r}: ") and message in err[0], err


def test_worker_steps_when_another_worker_failed_the_trial(tmp_path, capsys):
    """The worker's steps on their own, a trial failed by another worker while this one was paused: between its
    last look and its study.tell, the trial is not told over (nor left as this worker's); between study.ask and
    the trial's first attribute, it is dropped in the same one line."""
    tune = load_tune()
    space = [["learning-rate", "float", [1e-4, 1e-3]]]
    setup = tune.Setup("ppo_discrete.py", ["CartPole-v1"], None, 1000, 1, space, "")
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(tmp_path / "t.journal")))
    study = optuna.create_study(study_name="t", storage=storage, direction="maximize")
    worker = tune.Worker(study, storage, setup, 2, 1, 60, None, tune.worker_identity())
    tr = worker.new_trial()
    assert worker.active == [tr]
    fail = lambda trial: storage.set_trial_state_values(trial._trial_id, optuna.trial.TrialState.FAIL)  # noqa: E731
    fail(tr.trial)
    with pytest.raises(optuna.exceptions.UpdateFinishedTrialError):
        worker.tell(tr, optuna.trial.TrialState.PRUNED)
    assert worker.active == [] and study.get_trials()[0].state.name == "FAIL"
    ask = study.ask
    study.ask = lambda: (trial := ask(), fail(trial))[0]
    assert worker.new_trial() is None and worker.active == []
    assert DROPPED.format(1) in capsys.readouterr().out


def test_a_trials_outcome_stays_for_a_second_poll(tmp_path):
    """A storage error between finding a trial's outcome and storing it (the database lost there) makes the worker
    poll the trial again: it must find the same outcome, not read its ended runs anew (a run that failed with an
    error has ended, and would read as a trial with no episodes)."""
    tune = load_tune()
    setup = tune.Setup(
        "ppo_discrete.py", ["CartPole-v1"], None, 1000, 1, [["learning-rate", "float", [1e-4, 1e-3]]], "--num-envs 0"
    )
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(tmp_path / "o.journal")))
    study = optuna.create_study(study_name="o", storage=storage, direction="maximize")
    tr = tune.TrialRun(study.ask(), setup, tune.worker_identity(), None)
    run = tr.start_next()
    run.proc.wait(60)
    assert tr.poll() == "failed" and "exit 2: ppo_discrete.py: error: --num-envs must be > 0" in tr.failure
    failure = tr.failure
    assert tr.poll() == "failed" and tr.failure == failure
    tr.close(kill=True)


# %% Bad input


@pytest.fixture(scope="module")
def existing_study(tmp_path_factory):
    """A journal holding study `s`: ppo_discrete.py on CartPole-v1, no target (so it maximizes), no trials."""
    journal = str(tmp_path_factory.mktemp("existing") / "s.journal")
    out = subprocess.run(
        [sys.executable, TUNE, *TINY, "--study", "s", "--storage", journal, "--trials", "0"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    return journal


BAD = {
    "unknown script": (["--script", "ppo_nope.py", "--env", "CartPole-v1"], "unknown script"),
    "unknown env": (
        ["--script", "ppo_discrete.py", "--env", "CartPol-v1"],
        "unknown env id 'CartPol-v1'; did you mean",
    ),
    "unreachable storage": (
        [*TINY, "--storage", "postgresql+psycopg://u:pw-4711@127.0.0.1:1/optuna"],
        "cannot open storage postgresql+psycopg://u:***@127.0.0.1:1/optuna",
    ),
    "other direction": ([*TINY, "--study", "s", "--target", "100"], "exists and maximizes"),
    "other script": (
        ["--script", "ppo_continuous.py", "--env", "Pendulum-v1", "--study", "s", "--space", "gamma=float:0.9:0.99"],
        "exists with --script ppo_discrete.py",
    ),
    "other seeds": ([*TINY, "--study", "s", "--seeds", "3"], "exists with --seeds 2"),
    "bad space kind": ([*TINY[:8], "--space", "learning-rate=uniform:1e-4:1e-3"], "bad --space entry"),
    "bad space range": ([*TINY[:8], "--space", "learning-rate=loguniform:0:1e-3"], "LO > 0"),
    "unknown flag": ([*TINY[:8], "--space", "learning-rat=float:1e-4:1e-3"], "has no flag --learning-rat"),
    "report, no study": (["--report", "--study", "nope"], "no study 'nope'"),
    "log1m up to 1": ([*TINY[:8], "--space", "gamma=log1m:0.9:1"], "log1m samples 1 - value on a log scale"),
    "budgets per env": (
        ["--script", "ppo_discrete.py", "--env", "CartPole-v1", "Acrobot-v1", "--total-timesteps", "1", "2", "3"],
        "--total-timesteps takes one value, or one per --env (2), got 3",
    ),
    "enqueue unsearched": ([*TINY, "--enqueue", "--gamma 0.9"], "--gamma is not searched (--space)"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_one_line_exit_2(case, existing_study, tmp_path):
    args, message = BAD[case]
    args = [*args, "--storage", existing_study] if "--storage" not in args else args
    out = subprocess.run(
        [sys.executable, TUNE, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        env={**os.environ, "TMPDIR": str(tmp_path)},
    )
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tune.py: error: ") and message in lines[0], out.stderr
    assert "pw-4711" not in out.stderr + out.stdout
    assert not run_dirs(tmp_path)  # nothing ran


# %% The default spaces and the script defaults a study records

SPACE_PY = os.path.join(BENCHMARK, "tuning", "space.py")


def default_space_comments() -> dict[str, dict[str, str]]:
    """Per script, each DEFAULT_SPACES entry's flag and the default its comment names (the text before any " (")."""
    out, script = {}, None
    for line in open(SPACE_PY).read().splitlines():
        if match := re.fullmatch(r'\s+"(ppo_\w+\.py)": \[', line):
            script = match.group(1)
            out[script] = {}
        elif script and (match := re.fullmatch(r'\s+"([a-z-]+)=[^"]+",\s+# (.+)', line)):
            out[script][match.group(1)] = match.group(2).split(" (")[0]
    return out


def default_words(value) -> str:
    """A script default as the space's comments write it: `64 64`, `on`/`off`, a number."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return " ".join(map(str, value)) if isinstance(value, list) else str(value)


@pytest.mark.parametrize("script", ["ppo_discrete.py", "ppo_continuous.py"])
def test_default_space_holds_the_script_defaults(script):
    """Every script default lies inside its script's default space (a 0 on a log scale excepted: its low end,
    1e-5 or less, stands for it), each entry's comment names that default, every num-minibatches choice divides
    the smallest rollout and leaves 16 rows a minibatch or more."""
    tune = load_tune()
    defaults = tune.script_defaults(script)
    params = [tune.parse_param(spec) for spec in tune.DEFAULT_SPACES[script]]
    comments = default_space_comments()[script]
    assert set(comments) == {p.name for p in params}
    for p in params:
        value = defaults["hidden-sizes" if p.name == "hidden-width" else p.name]
        if p.name == "hidden-width":
            assert len(value) == 2 and value[0] == value[1], value
            value = value[0]
        if p.kind == "choice":
            assert any(float(c) == float(value) for c in p.args), (p, value)
        elif p.kind != "bool":
            low, high = p.args
            zero_on_log = p.kind == "loguniform" and value == 0 and low <= 1e-5
            assert low <= value <= high or zero_on_log, (p, value)
        words = default_words(defaults["hidden-sizes" if p.name == "hidden-width" else p.name])
        comment = comments[p.name]
        same = comment == words or (tune.numeric(comment) and float(comment) == float(words))
        assert same, f"{script} {p.name}: the comment says {comment}, the default is {words}"
    shape = {p.name: [int(c) for c in p.args] for p in params if p.kind == "choice" and p.name.startswith("num-")}
    smallest = min(shape["num-envs"]) * min(shape["num-steps"])
    assert all(smallest % m == 0 for m in shape["num-minibatches"])
    assert smallest // max(shape["num-minibatches"]) >= 16


def test_study_records_its_defaults_and_refuses_others(tmp_path):
    """A study stores the script's defaults of every flag neither searched, nor fixed, nor set by tune.py; a
    worker whose script has other defaults is refused in one line that names them (exit 2), and goes on with
    --mix-defaults, saying so."""
    journal = str(tmp_path / "d.journal")
    command = [sys.executable, TUNE, *TINY, "--study", "d", "--storage", journal, "--trials", "0"]
    out = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    study = journal_study(journal, "d")
    config = study.user_attrs["config"]
    recorded = config["defaults"]
    assert {"gae-lambda", "ent-coef", "anneal-ent", "hidden-sizes", "target-window"} <= set(recorded)
    searched, fixed, own = {"learning-rate", "num-minibatches"}, {"num-envs", "num-steps", "update-epochs"}, {"seed"}
    assert not (searched | fixed | own) & set(recorded), recorded
    today = recorded["gae-lambda"]
    study.set_user_attr("config", {**config, "defaults": {**recorded, "gae-lambda": 0.5}})  # made on another day
    out = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=60)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert f"study 'd' began with other ppo_discrete.py defaults (--gae-lambda 0.5 then, {today} now)" in lines[0]
    assert "--mix-defaults" in lines[0]
    out = subprocess.run([*command, "--mix-defaults"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert f"(--gae-lambda 0.5 then, {today} now); --mix-defaults: this worker runs today's" in out.stdout
    study = journal_study(journal, "d")
    assert study.user_attrs["config"]["defaults"]["gae-lambda"] == 0.5  # the study's own stay
    md = open(
        load_tune().write_report(study, load_tune().Setup(**study.user_attrs["config"]), "j", str(tmp_path))
    ).read()
    assert re.search(r"Script defaults at the study's start .*: `[^`]*--gae-lambda 0.5 [^`]*--no-norm-obs", md)


def test_rooms_import_in_one_direction():
    """Each room of benchmark/tuning/ imports only the rooms listed above it in the package's docstring, so
    there is no import cycle, and Optuna is imported in one of them only."""
    import ast

    rooms = re.findall(r"^([a-z]+) {2,}", open(os.path.join(BENCHMARK, "tuning", "__init__.py")).read(), re.M)
    files = [name[:-3] for name in os.listdir(os.path.join(BENCHMARK, "tuning")) if name.endswith(".py")]
    assert sorted(rooms) == sorted(set(files) - {"__init__"})
    optuna_imports = []
    for i, room in enumerate(rooms):
        tree = ast.parse(open(os.path.join(BENCHMARK, "tuning", f"{room}.py")).read())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                assert node.module in rooms[:i], f"{room} imports {node.module}, which is not above it"
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if any(n.split(".")[0] == "optuna" for n in names) or getattr(node, "module", "") == "optuna":
                optuna_imports.append(room)
    assert optuna_imports == ["common"], optuna_imports
