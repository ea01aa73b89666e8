"""benchmark/tune.py with real storages and real processes: a journal file shared by two workers, a PostgreSQL
server started here, a worker killed mid-trial, a pruned trial's processes, bad input. Tiny CartPole budgets."""

import glob
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import pytest

from conftest import ROOT

optuna = pytest.importorskip("optuna")

TUNE = os.path.join(ROOT, "benchmark", "tune.py")
# 2 seeds x 2,048 CartPole steps a trial, a run in about 3 s (most of it importing torch)
TINY = ["--script", "ppo_discrete.py", "--env", "CartPole-v1", "--total-timesteps", "2048", "--seeds", "2",
        "--space", "learning-rate=loguniform:1e-4:3e-3", "num-minibatches=choice:1,2,4",
        "--fixed", "--num-envs 2 --num-steps 64 --update-epochs 2"]  # fmt: skip


class Worker:
    """One `tune.py` process, its stdout and stderr in a file that the test reads while it runs."""

    def __init__(self, tmp_path, name: str, *args: str, env: dict | None = None):
        self.log = tmp_path / f"{name}.log"
        with open(self.log, "w") as out:
            self.proc = subprocess.Popen([sys.executable, TUNE, *args], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
                                         env={**os.environ, "TMPDIR": str(tmp_path), **(env or {})})  # fmt: skip

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, pattern: str, timeout: float = 60) -> re.Match:
        deadline = time.time() + timeout
        while time.time() < deadline:
            match = re.search(pattern, self.text())
            if match:
                return match
            assert self.proc.poll() is None, f"worker ended before {pattern!r}:\n{self.text()}"
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} after {timeout} s:\n{self.text()}")

    def finish(self, timeout: float = 120) -> str:
        assert self.proc.wait(timeout) == 0, self.text()
        return self.text()

    def started_trials(self) -> list[int]:
        return [int(n) for n in re.findall(r"^trial (\d+) started", self.text(), re.M)]

    def run_pids(self) -> list[int]:
        return [int(p) for p in re.findall(r"started \(pid (\d+)\)", self.text())]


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
    journal = str(tmp_path / "j.journal")
    args = [*TINY, "--study", "j", "--storage", journal, "--trials", "4", "--workers", "1"]
    a, b = Worker(tmp_path, "a", *args), Worker(tmp_path, "b", *args)
    a.finish(), b.finish()
    study = optuna.load_study(study_name="j", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(journal)))  # fmt: skip
    check_finished(study, [a, b], 4)
    assert a.started_trials() and b.started_trials()  # both took part
    assert not run_dirs(tmp_path)
    report = subprocess.run([sys.executable, TUNE, "--study", "j", "--storage", journal, "--report", "--out",
                             str(tmp_path)], capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert report.returncode == 0, report.stderr
    md = (tmp_path / "j.md").read_text()
    for t in study.get_trials():
        assert f"| {t.number} | complete |" in md
    assert "python ppo_discrete.py --env CartPole-v1 --seed 1 --total-timesteps 2048" in md
    assert "4 complete, 0 pruned, 0 failed" in md or "5 complete, 0 pruned, 0 failed" in md
    assert (tmp_path / "j.png").stat().st_size > 1000


def test_killed_worker_journal(tmp_path):
    """SIGKILL one worker mid-trial: its runs die with it, the other worker fails that trial, runs it again and
    finishes the study; the killed worker's directories are removed."""
    journal = str(tmp_path / "k.journal")
    args = [*TINY, "--total-timesteps", "4096", "--study", "k", "--storage", journal, "--trials", "3"]
    a = Worker(tmp_path, "a", *args)
    a.wait_for(r"seed 1 started \(pid \d+\)")
    b = Worker(tmp_path, "b", *args)
    time.sleep(2.0)  # a's first run is importing torch or training: mid-trial
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    wait_dead(a.run_pids())  # its runs got SIGKILL when it died (PR_SET_PDEATHSIG)
    out = b.finish()
    assert "died; marked failed and queued to run again" in out
    study = optuna.load_study(study_name="k", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(journal)))  # fmt: skip
    check_finished(study, [a, b], 3, killed=a)
    assert not run_dirs(tmp_path)


def test_pruned_trial_leaves_nothing(tmp_path):
    """A pruner that prunes every trial after warmup (threshold above any return): the pruned trial's processes
    are gone, and its directories removed, before the next trial starts. 3 seeds on 2 slots: the runs go through
    the checkpoints in lockstep (one paused while the third catches up), so all three stop near the checkpoint."""
    journal = str(tmp_path / "p.journal")
    w = Worker(tmp_path, "p", "--script", "ppo_discrete.py", "--env", "CartPole-v1", "--total-timesteps", "40000",
               "--seeds", "3", "--workers", "2", "--trials", "2", "--study", "p", "--storage", journal,
               "--space", "learning-rate=loguniform:1e-4:3e-3", "--fixed",
               "--num-envs 2 --num-steps 64 --update-epochs 2", "--pruner", "threshold:1e9")  # fmt: skip
    w.wait_for(r"trial 0 pruned at step [\d,]+: .*; its runs are stopped")  # printed once they are
    first = [int(p) for p in re.findall(r"trial 0: CartPole-v1 seed \d started \(pid (\d+)\)", w.text())]
    assert len(first) == 3 and not any(alive(p) for p in first)
    assert len(run_dirs(tmp_path)) <= 3  # trial 1's own, at most
    w.finish()
    wait_dead(w.run_pids(), timeout=1)
    assert not run_dirs(tmp_path)
    study = optuna.load_study(study_name="p", storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(journal)))  # fmt: skip
    for t in study.get_trials():
        assert t.state.name == "PRUNED"
        assert max(t.intermediate_values) == 12000  # checkpoint 3 of 10: the first after the 25% warmup
        runs = t.user_attrs["runs"]
        assert len(runs) == 3 and {r["ended"] for r in runs} == {"stopped"}
        # Without the lockstep the first two would run to 40,000 before the third starts; a run overshoots a
        # checkpoint by what it does between two polls, thousands of steps at these sizes.
        assert all(12000 <= r["env_steps"] < 30000 for r in runs)


# %% PostgreSQL


def pg_binaries() -> str | None:
    found = shutil.which("pg_ctl")  # often a link into /usr/lib/postgresql/<version>/bin
    for d in [
        os.path.dirname(os.path.realpath(found)) if found else "",
        *sorted(glob.glob("/usr/lib/postgresql/*/bin")),
    ]:
        if all(os.path.exists(os.path.join(d, b)) for b in ("initdb", "pg_ctl", "postgres")):
            return d
    return None


@pytest.fixture(scope="module")
def postgres():
    """A PostgreSQL server of our own: initdb into a temporary directory as an unprivileged user (`postgres` when
    the tests run as root), on 127.0.0.1 and a free port, a role with a password (scram-sha-256) and a database;
    stopped and removed at the end."""
    psycopg = pytest.importorskip("psycopg")
    bindir = pg_binaries()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl, postgres) not found; .ci/run installs them")
    as_user = []
    if os.geteuid() == 0:
        import pwd

        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root, and there is no `postgres` user to run the server as")
        as_user = ["runuser", "-u", "postgres", "--"]
    base = tempfile.mkdtemp(prefix="tune_pg_")  # not under pytest's tmp_path: that is private to root
    if as_user:
        os.chown(base, user.pw_uid, user.pw_gid)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = os.path.join(base, "data")
    pg = lambda name, *args: subprocess.run([*as_user, os.path.join(bindir, name), *args], check=True,  # noqa: E731
                                            capture_output=True, text=True, cwd=base)  # fmt: skip
    pg("initdb", "-D", data, "-U", "admin", "--auth-local=trust", "--auth-host=scram-sha-256")
    pg("pg_ctl", "-D", data, "-l", os.path.join(base, "log"), "-w", "-o",
       f"-c listen_addresses=127.0.0.1 -p {port} -k {base}", "start")  # fmt: skip
    password = "tune-" + secrets.token_hex(8)
    try:
        with psycopg.connect(host=base, port=port, user="admin", dbname="postgres", autocommit=True) as conn:
            conn.execute(f"CREATE ROLE tuner LOGIN PASSWORD '{password}'")
            conn.execute("CREATE DATABASE optuna OWNER tuner")

        def dump() -> str:
            """Every row of every table of the database, as text."""
            with psycopg.connect(host=base, port=port, user="admin", dbname="optuna") as conn:
                tables = conn.execute("SELECT tablename FROM pg_tables WHERE schemaname = 'public'").fetchall()
                return "\n".join(f"{t}: {conn.execute(f'SELECT * FROM {t}').fetchall()}" for (t,) in tables)

        yield {"url": f"postgresql+psycopg://tuner:{password}@127.0.0.1:{port}/optuna",
               "bare": f"postgresql+psycopg://tuner@127.0.0.1:{port}/optuna",
               "password": password, "dump": dump}  # fmt: skip
    finally:
        pg("pg_ctl", "-D", data, "stop", "-m", "immediate")
        shutil.rmtree(base, ignore_errors=True)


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
    args = [*TINY, "--study", "pg", "--trials", "4", "--workers", "1"]
    a = Worker(tmp_path, "a", *args, env={"TUNE_STORAGE": postgres["url"]})
    b = Worker(tmp_path, "b", *args, "--storage", postgres["bare"], env={"PGPASSWORD": postgres["password"]})
    a.finish(), b.finish()
    study = optuna.load_study(study_name="pg", storage=postgres["url"])
    check_finished(study, [a, b], 4)
    env = {**os.environ, "TUNE_STORAGE": postgres["url"]}
    report = subprocess.run([sys.executable, TUNE, "--study", "pg", "--report", "--out", str(tmp_path)],
                            capture_output=True, text=True, cwd=ROOT, env=env)  # fmt: skip
    assert report.returncode == 0, report.stderr
    md = (tmp_path / "pg.md").read_text()
    for t in study.get_trials():
        assert f"| {t.number} | complete |" in md
    assert "postgresql+psycopg://tuner:***@127.0.0.1" in md
    check_no_password(postgres, a.text(), b.text(), report.stdout, report.stderr, md)


def test_killed_worker_postgresql(tmp_path, postgres):
    """SIGKILL a worker mid-trial: its heartbeat stops, the other worker fails the trial after the grace period
    (2 x --heartbeat 1 s) and runs it again."""
    args = [*TINY, "--total-timesteps", "4096", "--study", "pgkill", "--trials", "3", "--heartbeat", "1"]
    env = {"TUNE_STORAGE": postgres["url"]}
    a = Worker(tmp_path, "a", *args, env=env)
    a.wait_for(r"seed 1 started \(pid \d+\)")
    b = Worker(tmp_path, "b", *args, env=env)
    time.sleep(2.0)
    a.proc.send_signal(signal.SIGKILL)
    a.proc.wait()
    wait_dead(a.run_pids())
    out = b.finish()
    assert "died; marked failed and queued to run again" in out
    study = optuna.load_study(study_name="pgkill", storage=postgres["url"])
    check_finished(study, [a, b], 3, killed=a)
    check_no_password(postgres, a.text(), out)


# %% Bad input


@pytest.fixture(scope="module")
def existing_study(tmp_path_factory):
    """A journal holding study `s`: ppo_discrete.py on CartPole-v1, no target (so it maximizes), no trials."""
    journal = str(tmp_path_factory.mktemp("existing") / "s.journal")
    out = subprocess.run([sys.executable, TUNE, *TINY, "--study", "s", "--storage", journal, "--trials", "0"],
                         capture_output=True, text=True, cwd=ROOT)  # fmt: skip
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
    ),  # fmt: skip
    "other seeds": ([*TINY, "--study", "s", "--seeds", "3"], "exists with --seeds 2"),
    "bad space kind": ([*TINY[:8], "--space", "learning-rate=uniform:1e-4:1e-3"], "bad --space entry"),
    "bad space range": ([*TINY[:8], "--space", "learning-rate=loguniform:0:1e-3"], "LO > 0"),
    "unknown flag": ([*TINY[:8], "--space", "learning-rat=float:1e-4:1e-3"], "has no flag --learning-rat"),
    "report, no study": (["--report", "--study", "nope"], "no study 'nope'"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_one_line_exit_2(case, existing_study, tmp_path):
    args, message = BAD[case]
    args = [*args, "--storage", existing_study] if "--storage" not in args else args
    out = subprocess.run([sys.executable, TUNE, *args], capture_output=True, text=True, cwd=ROOT, timeout=60,
                         env={**os.environ, "TMPDIR": str(tmp_path)})  # fmt: skip
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tune.py: error: ") and message in lines[0], out.stderr
    assert "pw-4711" not in out.stderr + out.stdout
    assert not run_dirs(tmp_path)  # nothing ran
