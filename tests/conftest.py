"""Shared helpers: the two scripts as modules, toy environments that expose the pitfalls, a subprocess runner; worker
processes of the tuner and of the spread suites, and a PostgreSQL server of their own."""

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
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import ppo_continuous
import ppo_discrete

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = {"discrete": ppo_discrete, "continuous": ppo_continuous}


class StepIndexEnv(gym.Env):
    """Observation = index of the step within the episode; the episode terminates after `length` steps.

    Reward 1 every step. With `terminate=False` it never terminates and only a TimeLimit ends it, which is
    the truncation toy of pitfall 1. `continuous` picks a Box action space instead of a Discrete one.
    """

    def __init__(self, length: int = 5, terminate: bool = True, continuous: bool = False):
        self.length, self.terminate = length, terminate
        self.observation_space = gym.spaces.Box(0.0, np.inf, (1,), np.float32)
        if continuous:
            self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        else:
            self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        terminated = self.terminate and self.t >= self.length
        return np.array([self.t], np.float32), 1.0, terminated, False, {}


gym.register("StepIndex-v0", entry_point=StepIndexEnv, kwargs={"length": 5})
gym.register("StepIndexCont-v0", entry_point=StepIndexEnv, kwargs={"length": 5, "continuous": True})
gym.register("StepIndexOne-v0", entry_point=StepIndexEnv, kwargs={"length": 1})
gym.register("StepIndexContOne-v0", entry_point=StepIndexEnv, kwargs={"length": 1, "continuous": True})
gym.register("ForeverTen-v0", entry_point=StepIndexEnv, kwargs={"terminate": False}, max_episode_steps=10)
gym.register(
    "ForeverTenCont-v0", entry_point=StepIndexEnv, kwargs={"terminate": False, "continuous": True}, max_episode_steps=10
)


def run_script(script: str, *flags: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a script exactly as a user would, from the repo root."""
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, script), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


@pytest.fixture(params=["discrete", "continuous"])
def mod(request):
    return SCRIPTS[request.param]


class NaNRewardEnv(StepIndexEnv):
    """StepIndexEnv whose reward turns NaN from the 300th step on: a broken env that must stop the run cleanly."""

    steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        NaNRewardEnv.steps += 1
        return obs, (float("nan") if NaNRewardEnv.steps > 300 else reward), terminated, truncated, info


gym.register("NaNReward-v0", entry_point=NaNRewardEnv, kwargs={"length": 50})
gym.register("NaNRewardCont-v0", entry_point=NaNRewardEnv, kwargs={"length": 50, "continuous": True})


def make_envs(mod, args):
    return mod.make_envs(args.env, args.env_kwargs, args.num_envs, args.vectorization)


def make_agent(mod, envs, args):
    """The agent `train` builds for these args and envs."""
    obs_dim, space = envs.single_observation_space.shape[0], envs.single_action_space
    if mod is ppo_continuous:
        return mod.Agent(obs_dim, space.shape[0], args.hidden_sizes, args.activation, args.init_log_std)
    return mod.Agent(obs_dim, int(space.n), args.hidden_sizes, args.activation)


class GrowingEnv(StepIndexEnv):
    """StepIndexEnv whose n-th episode lasts n steps, so its return is n: recent returns rise episode by episode."""

    def __init__(self, continuous: bool = False):
        super().__init__(length=0, continuous=continuous)

    def reset(self, *, seed=None, options=None):
        self.length += 1
        return super().reset(seed=seed, options=options)


class CrashEnv(StepIndexEnv):
    """StepIndexEnv that never ends an episode and raises on its `crash_at`-th step: a simulator dying mid-run."""

    def __init__(self, crash_at: int, continuous: bool = False):
        super().__init__(terminate=False, continuous=continuous)
        self.crash_at, self.steps = crash_at, 0

    def step(self, action):
        self.steps += 1
        if self.steps >= self.crash_at:
            raise RuntimeError(f"the simulator died at step {self.steps}")
        return super().step(action)


gym.register("Growing-v0", entry_point=GrowingEnv)
gym.register("GrowingCont-v0", entry_point=GrowingEnv, kwargs={"continuous": True})
gym.register("Crash1000-v0", entry_point=CrashEnv, kwargs={"crash_at": 1000})
gym.register("Crash1000Cont-v0", entry_point=CrashEnv, kwargs={"crash_at": 1000, "continuous": True})


class PeakEnv(StepIndexEnv):
    """Episodes of 4 steps whose return is n for the n-th episode up to the `peak`-th and falls by 1 an episode
    after it, whatever the policy does, plus 0.1 a step for action 1 (discrete) or 0.1 x the action (continuous,
    clipped to [-1, 1]): a run whose training returns rise and fall on schedule, on any machine."""

    def __init__(self, peak: int = 30, continuous: bool = False, render_mode=None):  # evaluate() passes render_mode
        super().__init__(length=4, continuous=continuous)
        self.peak, self.episode, self.continuous = peak, 0, continuous

    def reset(self, *, seed=None, options=None):
        self.episode += 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        n = self.episode
        scheduled = (n if n <= self.peak else 2 * self.peak - n) / 4
        chosen = float(np.clip(action[0], -1.0, 1.0)) if self.continuous else float(action)
        return obs, scheduled + 0.1 * chosen, terminated, truncated, info


gym.register("Peak-v0", entry_point=PeakEnv)
gym.register("PeakCont-v0", entry_point=PeakEnv, kwargs={"continuous": True})


class UnmakeableEnv(gym.Env):
    """An env whose constructor fails, as a third-party env with a missing dependency does."""

    def __init__(self):
        raise RuntimeError("this env needs a simulator that is not installed")


class SpacesEnv(StepIndexEnv):
    """StepIndexEnv with the given action space: the spaces check_env refuses."""

    def __init__(self, action_space: gym.Space):
        super().__init__()
        self.action_space = action_space


gym.register("Unmakeable-v0", entry_point=UnmakeableEnv)
gym.register(
    "MultiDiscreteActions-v0", entry_point=SpacesEnv, kwargs={"action_space": gym.spaces.MultiDiscrete([2, 3])}
)
gym.register(
    "MatrixActions-v0", entry_point=SpacesEnv, kwargs={"action_space": gym.spaces.Box(-1.0, 1.0, (2, 2), np.float32)}
)
gym.register(
    "UnboundedActions-v0",
    entry_point=SpacesEnv,
    kwargs={"action_space": gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)},
)


class RecordingEnv(StepIndexEnv):
    """StepIndexEnv with actions in [0, 4] x [-5, 5] that keeps every action it is given, to compare with the
    rollout's stored ones; from `spike_at` on, one observation and one reward far outside the rest."""

    def __init__(self, spike_at: int = 10**9):
        super().__init__(terminate=False, continuous=True)
        self.action_space = gym.spaces.Box(np.array([0.0, -5.0], np.float32), np.array([4.0, 5.0], np.float32))
        self.received, self.spike_at, self.steps = [], spike_at, 0

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        self.steps += 1
        obs, reward, terminated, truncated, info = super().step(action)
        if self.steps == self.spike_at:
            return np.array([1e6], np.float32), 1e6, terminated, truncated, info
        return obs * 0.01, reward * 0.01, terminated, truncated, info


gym.register("Recording-v0", entry_point=RecordingEnv, max_episode_steps=20)
gym.register("Spike-v0", entry_point=RecordingEnv, kwargs={"spike_at": 150}, max_episode_steps=20)


def run_main(mod, monkeypatch, capsys, *flags: str) -> tuple[int, str, str]:
    """The script's main() in this process, as `python <script> <flags>` runs it: (exit code, stdout, stderr).
    A second or so faster than a subprocess, which spends it importing torch."""
    monkeypatch.setattr(sys, "argv", [os.path.basename(mod.__file__), *flags])
    capsys.readouterr()
    try:
        mod.main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def small_args(mod, **overrides):
    """Args for a fast run: 2 envs x 32 steps, 2 epochs of 2 minibatches, 16x16 networks, no final evaluation;
    everything else as given (never the continuous defaults' 2048 steps and 256x256 networks)."""
    small = {
        "num_envs": 2,
        "num_steps": 32,
        "num_minibatches": 2,
        "update_epochs": 2,
        "hidden_sizes": (16, 16),
        "eval_episodes": 0,
    }
    return mod.Args(**{**small, **overrides})


def spy(monkeypatch, mod, name: str, before=None) -> list:
    """Replace the script's function `name` by a wrapper that runs the real one and records each call
    (args, kwargs, result): what `train` passes and gets back, seen without a copy of its calls. `before(args,
    kwargs)`, if given, runs before each call."""
    real, calls = getattr(mod, name), []

    def wrapper(*args, **kwargs):
        if before is not None:
            before(args, kwargs)
        result = real(*args, **kwargs)
        calls.append(SimpleNamespace(args=args, kwargs=kwargs, result=result))
        return result

    monkeypatch.setattr(mod, name, wrapper)
    return calls


def interrupt_at(monkeypatch, mod, iteration: int) -> None:
    """Send this process SIGINT as the `iteration`-th rollout (counted over all runs) starts, once: the run takes
    the path Ctrl-C takes, stopping after that iteration with a checkpoint, at a known iteration."""
    count = [0]

    def before(args, kwargs):
        count[0] += 1
        if count[0] == iteration:
            signal.raise_signal(signal.SIGINT)

    spy(monkeypatch, mod, "collect_rollout", before)


IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def missing(reason: str) -> None:
    """A test's optional dependency (PostgreSQL, Optuna, MuJoCo, the video extra) is not here: skip it on a
    developer's machine, but fail it in CI (CI=true), where .ci/run installs them all, so a green CI means it ran."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: a test that needs it must run, not skip)", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


def require_module(name: str):
    """The module, or `missing` (skip locally, fail in CI)."""
    try:
        return __import__(name)
    except ImportError as e:
        missing(f"{name} is not installed ({e}); pip install -e '.[dev]'")


# %% Worker processes and a PostgreSQL server: benchmark/tune.py's and benchmark/run.py --storage's tests


class Worker:
    """One worker process of `script` (benchmark/tune.py, or benchmark/run.py with --storage), its stdout and stderr
    in a file that the test reads while it runs; TMPDIR is `tmp_path`, or `tmp` where given."""

    def __init__(
        self,
        tmp_path,
        name: str,
        *args: str,
        env: dict | None = None,
        prelude: str | None = None,
        script: str = "benchmark/tune.py",
        cwd: str = ROOT,
        tmp: str | None = None,
    ):
        self.log = tmp_path / f"{name}.log"
        # prelude: Python run in the worker's process first (to inject a fault), then the script as __main__
        then = "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
        start = ["-c", f"import runpy, sys\n{prelude}\n{then}"]
        with open(self.log, "w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, *(start if prelude else []), os.path.join(ROOT, script), *args],
                cwd=cwd,
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "TMPDIR": str(tmp or tmp_path), **(env or {})},
            )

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


def through_an_outage(worker: Worker, postgres: dict, seconds: float = 5) -> str:
    """Stop the PostgreSQL server under a running worker; once it has said so in a line, wait `seconds` (the worker
    must live on), start the server again, and wait for the worker's line that it is back: the worker's output."""
    postgres["stop"]()
    try:
        worker.wait_for(r"database unreachable \(.+\); the runs go on, trying again every 1 s\n", timeout=60)
        time.sleep(seconds)
        assert worker.proc.poll() is None
    finally:
        postgres["start"]()
    worker.wait_for(r"database reachable again after \d+ s")
    return worker.finish()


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
    psycopg = require_module("psycopg")
    bindir = pg_binaries()
    if bindir is None:
        missing("PostgreSQL server binaries (initdb, pg_ctl, postgres) not found; .ci/run installs them")
    as_user = []
    if os.geteuid() == 0:
        import pwd

        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            missing("running as root, and there is no `postgres` user to run the server as")
        as_user = ["runuser", "-u", "postgres", "--"]
    base = tempfile.mkdtemp(prefix="tune_pg_")  # not under pytest's tmp_path: that is private to root
    if as_user:
        os.chown(base, user.pw_uid, user.pw_gid)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = os.path.join(base, "data")

    def pg(name, *args):
        command = [*as_user, os.path.join(bindir, name), *args]
        return subprocess.run(command, check=True, capture_output=True, text=True, cwd=base)

    pg("initdb", "-D", data, "-U", "admin", "--auth-local=trust", "--auth-host=scram-sha-256")

    def start():
        options = f"-c listen_addresses=127.0.0.1 -p {port} -k {base}"
        return pg("pg_ctl", "-D", data, "-l", os.path.join(base, "log"), "-w", "-o", options, "start")

    start()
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

        yield {
            "url": f"postgresql+psycopg://tuner:{password}@127.0.0.1:{port}/optuna",
            "bare": f"postgresql+psycopg://tuner@127.0.0.1:{port}/optuna",
            "password": password,
            "dump": dump,
            "start": start,
            "stop": lambda: pg("pg_ctl", "-D", data, "-w", "stop", "-m", "fast"),
        }
    finally:
        pg("pg_ctl", "-D", data, "stop", "-m", "immediate")
        shutil.rmtree(base, ignore_errors=True)
