"""Multi-seed hyperparameter search for the two PPO scripts on Optuna: one laptop, or many machines on one study.

Usage:
    # a laptop: the study lives in a journal file, benchmark/results/tune/<study>.journal
    python benchmark/tune.py --script ppo_discrete.py --env CartPole-v1 --target 500 \
        --total-timesteps 60000 --seeds 3 --trials 40 --workers 2
    # many machines: the same command on each, one PostgreSQL database (keep the password out of `ps`)
    export TUNE_STORAGE=postgresql+psycopg://tuner:PASSWORD@dbhost/optuna
    python benchmark/tune.py --script ppo_discrete.py --env CartPole-v1 --target 500 ... --study cartpole
    python benchmark/tune.py --study cartpole --report      # best trials as command lines, <study>.md and .png
    python benchmark/tune.py --grid report --seeds 5 --workers 2   # the report's Tables 1-2 grid as one study
    python benchmark/tune.py --script ppo_discrete.py --env CartPole-v1 --target 500 --seeds 8 \
        --compare "" "--num-envs 4 --num-steps 128"       # fixed flag sets side by side (what sweep.py did)

A trial is one set of flags. It runs the real script once per seed, `python ppo_discrete.py --env E --seed s
--total-timesteps B --eval-episodes 0 ...` exactly as a user would type it, up to --workers processes at a
time; when a trial has no seed left to start, the next trial's seeds take the free slots. The objective is
over all seeds (and envs):
  - with --target T: env steps until the mean return of the last 20 training episodes reaches T (the
    scripts' --target-return, which also ends the run there); a seed that never gets there counts as
    PENALTY (2) times the budget. Lower is better. Steps are one unit on every env: several --env values
    are averaged as they are.
  - without: the mean return of the last 100 training episodes, higher is better. With several --env
    values each run's return is normalized first, (R - random policy) / (reference - random policy), where
    the reference is --reference or gymnasium's `reward_threshold` for the env: 0 is random, 1 the reference.
Pruning: the runs' episodes.csv files are read while they train; at 10%, 20%, ... of the budget, once every
run of the trial has got there (they go in lockstep: one that is ahead is paused while another waits for a
slot), the trial reports the objective its runs would have if they ended at that step, and Optuna's median
pruner (after 5 complete trials, from 25% of the budget on) stops the trial if it is worse than the median of
the complete ones there: its processes are killed and their directories removed.
A worker that dies mid-trial: with a database, Optuna's heartbeat marks its trial failed after twice
--heartbeat seconds and the trial is queued to run again; with a journal file (one machine, no heartbeat),
every trial records its worker's host and pid, and a worker that finds a running trial of this host whose
worker process is gone fails it and queues it again. Either way a trial is retried once.
"""

import argparse
import ctypes
import datetime
import glob
import inspect
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmark", "results", "tune")
SCRIPTS = ("ppo_discrete.py", "ppo_continuous.py")
PENALTY = 2.0  # a seed that never reaches --target costs this many budgets of env steps
CHECKPOINTS = 10  # intermediate values at 10%, 20%, ..., 90% of the budget
TARGET_WINDOW = 20  # the scripts' --target-window default: R20, as in the report
FINAL_EPISODES = 100  # without --target: the mean of the last 100 training episodes
POLL_S = 0.25  # how often runs are read: a run passes a checkpoint by at most this before it can be paused
TMP_PREFIX = "ppo_tune_"  # run directories are <tmp>/ppo_tune_<worker pid>_*: a dead worker's can be found
# Flags tune.py sets itself on every run; --space and --fixed may not name them.
OWN_FLAGS = {"env", "seed", "total-timesteps", "eval-episodes", "log-dir", "target-return"}

# The default search spaces, one `flag=kind:args` per searched flag (the grammar of --space):
#   float:LO:HI, loguniform:LO:HI, int:LO:HI (both ends included), choice:A,B,C (each choice may hold several
#   words, "64 64"), bool (--flag or --no-flag). `hidden-width=...` stands for `--hidden-sizes W W`.
# The rollout shapes are powers of two from 256 transitions up, so every num-minibatches choice divides them,
# and minibatches hold 16 rows or more: the costliest corner takes about 10x the gradient steps of the defaults.
DEFAULT_SPACES = {
    "ppo_discrete.py": [
        "learning-rate=loguniform:1e-4:1e-2",  # default 2.5e-3
        "num-envs=choice:4,8,16",  # 8
        "num-steps=choice:64,128,256",  # 64
        "update-epochs=int:2:12",  # 10
        "num-minibatches=choice:1,2,4,8,16",  # 4
        "gamma=float:0.95:0.999",  # 0.99
        "gae-lambda=float:0.8:1.0",  # 0.95
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-5:0.05",  # 0 (a log scale cannot hold 0; 1e-5 is as good as none)
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:32,64,128,256",  # 64 64
    ],
    "ppo_continuous.py": [
        "learning-rate=loguniform:1e-4:5e-3",  # default 1e-3
        "num-envs=choice:1,4,8,16",  # 8
        "num-steps=choice:256,512,1024,2048",  # 128
        "update-epochs=int:2:12",  # 10
        "num-minibatches=choice:1,2,4,8,16",  # 16
        "gamma=float:0.9:0.999",  # 0.95
        "gae-lambda=float:0.8:1.0",  # 0.95
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-6:1e-2",  # 0
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:64,128,256",  # 64 64
        "norm-obs=bool",  # on
        "norm-reward=bool",  # on
        "init-log-std=float:-2.0:0.5",  # 0
    ],
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = OneLineErrorParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="default search spaces:\n"
        + "\n".join(f"  {script}:\n    " + "\n    ".join(space) for script, space in DEFAULT_SPACES.items()),
    )
    study = parser.add_argument_group("the study (stored with it; every worker of a study must give the same)")
    study.add_argument("--script", help=f"the training script: {' or '.join(SCRIPTS)}")
    study.add_argument("--env", nargs="+", help="Gymnasium env id(s); several: one flag set for all of them")
    study.add_argument("--target", type=float, nargs="+", help="per env: minimize env steps to R20 >= this")
    study.add_argument("--total-timesteps", type=int, help="budget of each run in env steps (default 100000)")
    study.add_argument("--seeds", type=int, default=3, help="seeds 1..N per trial (default 3)")
    study.add_argument("--space", nargs="+", metavar="SPEC",
                       help="flags to search, `flag=kind:args` (see below); `default` is the script's own space; "
                       "left out: the script's default space")  # fmt: skip
    study.add_argument("--fixed", default="", help='flags for every run, e.g. "--activation relu" (one flag with '
                       'no value: --fixed=--no-anneal-lr)')  # fmt: skip
    study.add_argument("--reference", type=float, nargs="+",
                       help="per env, several --env without --target: the return that normalizes to 1 "
                       "(default: gymnasium's reward_threshold)")  # fmt: skip
    study.add_argument("--grid", choices=["report"], help="enqueue the report's CartPole grid (Tables 1-2)")
    study.add_argument("--compare", nargs="+", metavar="FLAGS", help='fixed flag sets as trials ("": defaults)')
    run = parser.add_argument_group("this worker")
    run.add_argument("--study", help="study name (default: <script>-<env>, or report-grid)")
    run.add_argument("--storage", help="journal file or database URL (default: $TUNE_STORAGE, else "
                     "benchmark/results/tune/<study>.journal); a password may come from $PGPASSWORD")  # fmt: skip
    run.add_argument("--trials", type=int, help="finished (complete or pruned) trials the study stops at "
                     "(default 20; with --grid or --compare: one per flag set)")  # fmt: skip
    run.add_argument("--workers", type=int, default=1, help="training processes at once (default 1)")
    run.add_argument("--pruner", default="median", help="median (default), none, or threshold:X (prune what is "
                     "worse than X at a checkpoint)")  # fmt: skip
    run.add_argument("--no-prune", action="store_true", help="same as --pruner none")
    run.add_argument("--heartbeat", type=int, default=60, help="database: seconds between heartbeats; a trial "
                     "silent for twice that is failed and retried (default 60)")  # fmt: skip
    run.add_argument("--report", action="store_true", help="write <study>.md and <study>.png and print the table")
    run.add_argument("--out", default=RESULTS, help="where --report writes (default benchmark/results/tune)")
    return parser.parse_args(argv)


class OneLineErrorParser(argparse.ArgumentParser):
    def error(self, message: str):
        fail(message)


def fail(message: str, code: int = 2):
    """Bad input: one line on stderr, exit code 2, before any trial runs. Passwords are masked."""
    print(f"tune.py: error: {mask(message)}", file=sys.stderr)
    sys.exit(code)


SECRETS: set[str] = set()  # the database password, wherever it came from: never printed or stored


def mask(text: str) -> str:
    for secret in SECRETS:
        text = text.replace(secret, "***")
    return text


def say(message: str) -> None:
    print(mask(message), flush=True)


# %% The search space


@dataclass(frozen=True)
class Param:
    """One searched flag. `args`: (low, high) for float, loguniform and int; the choices for choice; () for bool."""

    name: str
    kind: str
    args: tuple

    def suggest(self, trial):
        if self.kind in ("float", "loguniform"):
            return trial.suggest_float(self.name, *self.args, log=self.kind == "loguniform")
        if self.kind == "int":
            return trial.suggest_int(self.name, *self.args)
        if self.kind == "bool":
            return trial.suggest_categorical(self.name, [True, False])
        return trial.suggest_categorical(self.name, list(self.args))

    def flags(self, value) -> list[str]:
        if self.kind == "bool":
            return [f"--{self.name}" if value else f"--no-{self.name}"]
        if self.kind in ("float", "loguniform"):
            value = f"{value:.4g}"  # what the run gets, and what its command line says
        words = shlex.split(str(value))
        if self.name == "flags":  # --compare: the value is a whole flag set
            return words
        if self.name == "hidden-width":
            return ["--hidden-sizes", *words, *words]
        return [f"--{self.name}", *words]


def parse_param(spec: str) -> Param:
    name, _, rest = spec.partition("=")
    kind, _, args = rest.partition(":")
    name = name.strip().removeprefix("--")
    if not name or kind not in ("float", "loguniform", "int", "choice", "bool"):
        raise ValueError(f"bad --space entry {spec!r}: expected flag=float|loguniform|int:LO:HI, flag=choice:A,B "
                         "or flag=bool")  # fmt: skip
    if kind == "bool":
        return Param(name, kind, ())
    if kind == "choice":
        choices = tuple(c.strip() for c in args.split(","))
        if not all(choices):
            raise ValueError(f"bad --space entry {spec!r}: empty choice")
        return Param(name, kind, choices)
    try:
        low, high = (int(a) if kind == "int" else float(a) for a in args.split(":"))
    except ValueError:
        raise ValueError(f"bad --space entry {spec!r}: {kind} takes LO:HI numbers") from None
    if not low < high or (kind == "loguniform" and low <= 0):
        raise ValueError(f"bad --space entry {spec!r}: needs LO < HI" + (" and LO > 0" if kind == "loguniform" else ""))
    return Param(name, kind, (low, high))


def fit_minibatches(flags: list[str]) -> list[str]:
    """A sampled --num-minibatches that does not divide the rollout (possible only with a user's own shapes) is
    replaced by the largest number that divides both; the scripts would refuse it."""
    value = {
        f: flags[i + 1] for i, f in enumerate(flags[:-1]) if f in ("--num-envs", "--num-steps", "--num-minibatches")
    }
    if len(value) == 3:
        batch = int(value["--num-envs"]) * int(value["--num-steps"])
        i = len(flags) - 1 - flags[::-1].index("--num-minibatches")
        flags = [*flags[: i + 1], str(math.gcd(int(flags[i + 1]), batch)), *flags[i + 2 :]]
    return flags


def script_flags(script: str) -> set[str]:
    """The script's own flag names, from its --help (booleans appear as `x` and `no-x`)."""
    out = subprocess.run([sys.executable, os.path.join(ROOT, script), "--help"], capture_output=True, text=True,
                         cwd=ROOT, env={**os.environ, "COLUMNS": "200"})  # fmt: skip
    return set(re.findall(r"--([a-z][a-z0-9-]*)", out.stdout))


# %% What a study measures


@dataclass
class Setup:
    """Everything that defines a study's objective, stored with it (study user attribute `config`), so that
    every worker and the report agree; a worker whose command says otherwise is refused."""

    script: str
    envs: list[str]
    targets: list[float] | None
    total_timesteps: int
    seeds: int
    space: list[list]  # [name, kind, args] per Param
    fixed: str
    references: list[float] | None = None  # several envs, no target: the returns that normalize to 1
    baselines: list[float] | None = None  # ... and a random policy's: 0 (measured once, by the study's creator)

    @property
    def direction(self) -> str:
        return "minimize" if self.targets else "maximize"

    @property
    def params(self) -> list[Param]:
        return [Param(name, kind, tuple(args)) for name, kind, args in self.space]

    def command(self, env_index: int, seed: int, trial_flags: list[str]) -> list[str]:
        """A run exactly as a user would type it (the worker adds --log-dir, a temporary directory)."""
        cmd = ["python", self.script, "--env", self.envs[env_index], "--seed", str(seed),
               "--total-timesteps", str(self.total_timesteps), "--eval-episodes", "0"]  # fmt: skip
        if self.targets:
            cmd += ["--target-return", f"{self.targets[env_index]:g}"]
        return [*cmd, *shlex.split(self.fixed), *trial_flags]

    def run_score(self, env_index: int, returns: list[float], steps: list[int], solved_at: int | None) -> float:
        """The score of one run from its episodes so far (pass those up to a checkpoint for that checkpoint)."""
        if self.targets:
            return float(solved_at) if solved_at is not None else PENALTY * self.total_timesteps
        if not returns:
            return math.nan
        value = sum(returns[-FINAL_EPISODES:]) / len(returns[-FINAL_EPISODES:])
        if self.baselines:
            base, ref = self.baselines[env_index], self.references[env_index]
            value = (value - base) / (ref - base)
        return value

    def describe(self) -> str:
        if self.targets:
            goal = ", ".join(f"{e} {t:g}" for e, t in zip(self.envs, self.targets, strict=True))
            return (f"mean over runs of the env steps until R{TARGET_WINDOW} reaches the target ({goal}); a run "
                    f"that never does counts {PENALTY:g} x {self.total_timesteps:,} = "
                    f"{PENALTY * self.total_timesteps:,.0f}. Lower is better.")  # fmt: skip
        text = f"mean over runs of the mean return of the last {FINAL_EPISODES} training episodes"
        if self.baselines:
            norms = ", ".join(f"{e}: random {b:.1f}, reference {r:g}"
                              for e, b, r in zip(self.envs, self.baselines, self.references, strict=True))  # fmt: skip
            text += f", each normalized as (R - random) / (reference - random) ({norms})"
        return text + ". Higher is better."


def random_return(env_id: str, episodes: int = 10) -> float:
    """Mean return of uniformly random actions (seeds 0..episodes-1): the 0 of the multi-env normalization."""
    import gymnasium as gym

    env, total = gym.make(env_id), 0.0
    for i in range(episodes):
        env.reset(seed=i)
        env.action_space.seed(i)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    env.close()
    return total / episodes


def report_grid() -> tuple[list[str], int, list[list], list[dict]]:
    """The report's Tables 1-2: clip x c1 x c2, learning rate 1e-3 for clip 0.1 and 1e-4 for clip 0.2, on its
    shared CartPole flags (REPORT_CARTPOLE and the `report` suite in benchmark/run.py, the one source of both)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from run import REPORT_CARTPOLE, REPORT_CARTPOLE_ROWS

    i = REPORT_CARTPOLE.index("--total-timesteps")
    fixed, budget = REPORT_CARTPOLE[:i] + REPORT_CARTPOLE[i + 2 :], int(REPORT_CARTPOLE[i + 1])
    trials = [{"clip-coef": str(clip), "vf-coef": str(c1), "ent-coef": str(c2),
               "learning-rate": "1e-3" if clip == 0.1 else "1e-4"}
              for clip, c1, c2 in REPORT_CARTPOLE_ROWS]  # fmt: skip
    space = [[name, "choice", sorted({t[name] for t in trials})] for name in trials[0]]
    return fixed, budget, space, trials


# %% Storage and study


def storage_label(spec: str) -> str:
    """The storage as it may be shown: a database URL with its password masked."""
    if "://" not in spec:
        return os.path.relpath(spec, ROOT) if os.path.abspath(spec).startswith(ROOT) else spec
    from sqlalchemy.engine import make_url

    return make_url(spec).render_as_string(hide_password=True)


def retry(study, trial, why: str = "") -> None:
    """Queue again, once, a failed trial whose worker died (found by the heartbeat check or the journal's
    dead-pid check) or was stopped."""
    worker = trial.user_attrs.get("worker", {})
    why = why or f"its worker {worker.get('host', '?')}:{worker.get('pid', '?')} died"
    if "retry_of" in trial.user_attrs:
        say(f"trial {trial.number} (a retry of trial {trial.user_attrs['retry_of']}): {why}; marked failed, not "
            "retried again")  # fmt: skip
        return
    study.enqueue_trial(trial.params, user_attrs={"retry_of": trial.number})
    say(f"trial {trial.number}: {why}; marked failed and queued to run again")


def open_storage(spec: str, heartbeat: int):
    """A journal file (a path), or a database (a URL) whose heartbeat fails and retries a dead worker's trial."""
    import optuna

    if "://" not in spec:
        from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

        os.makedirs(os.path.dirname(os.path.abspath(spec)), exist_ok=True)
        # The open() lock works where symlinks do not (some network and container filesystems).
        return optuna.storages.JournalStorage(JournalFileBackend(spec, lock_obj=JournalFileOpenLock(spec)))
    import sqlalchemy.exc
    from sqlalchemy.engine import make_url

    connect = {"connect_timeout": 10} if make_url(spec).get_backend_name() == "postgresql" else {}
    callback = "heartbeat_stale_trial_callback"  # Optuna 4.9's name for failed_trial_callback; we take 4.2 on
    if callback not in inspect.signature(optuna.storages.RDBStorage).parameters:
        callback = "failed_trial_callback"
    for attempt in range(5):
        try:
            return optuna.storages.RDBStorage(spec, engine_kwargs={"pool_pre_ping": True, "connect_args": connect},
                                              heartbeat_interval=heartbeat, grace_period=2 * heartbeat,
                                              **{callback: retry})  # fmt: skip
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            # Workers started together on an empty database race to create Optuna's tables; the loser retries.
            if attempt == 4:
                raise
            time.sleep(0.5 + attempt)


def make_sampler_and_pruner(setup: Setup, pruner: str):
    import optuna

    # constant_liar: running trials count as bad guesses for now, so parallel workers do not all sample one point.
    sampler = optuna.samplers.TPESampler(multivariate=True, constant_liar=True)
    warmup = setup.total_timesteps // 4
    if pruner == "none":
        return sampler, optuna.pruners.NopPruner()
    if pruner == "median":
        return sampler, optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=warmup)
    threshold = float(pruner.removeprefix("threshold:"))
    side = {"lower": threshold} if setup.direction == "maximize" else {"upper": threshold}
    return sampler, optuna.pruners.ThresholdPruner(**side, n_warmup_steps=warmup)


def open_study(storage, name: str, setup: Setup, enqueue: list[dict], pruner: str):
    """Create the study, or join it; a study made by another command (direction, script, envs, ...) is refused."""
    import optuna

    sampler, pruner_obj = make_sampler_and_pruner(setup, pruner)
    try:  # create_study(load_if_exists=True), but knowing whether this worker made it
        study = optuna.create_study(storage=storage, study_name=name, direction=setup.direction, sampler=sampler,
                                    pruner=pruner_obj)  # fmt: skip
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=name, storage=storage, sampler=sampler, pruner=pruner_obj)
        if study.direction.name.lower() != setup.direction:
            fail(f"study {name!r} exists and {study.direction.name.lower()}s (it was made "
                 f"{'with' if setup.direction == 'maximize' else 'without'} --target); this command "
                 f"{setup.direction}s: use another --study")  # fmt: skip
        stored = stored_setup(study, wait=True)
        mine, theirs = asdict(setup), asdict(stored)
        for key, value in json.loads(json.dumps(mine)).items():  # lists and tuples alike
            if key != "baselines" and value != theirs[key]:
                flag = {"envs": "env", "targets": "target", "space": "space (or --grid/--compare)",
                        "references": "reference"}.get(key, key.replace("_", "-"))  # fmt: skip
                fail(f"study {name!r} exists with --{flag} {theirs[key]} (this command: {value}); use another "
                     "--study or the same flags")  # fmt: skip
        return study, stored
    if setup.baselines is None and setup.references:
        setup.baselines = [random_return(env) for env in setup.envs]
    for params in enqueue:
        study.enqueue_trial(params)
    study.set_user_attr("config", asdict(setup))  # last: the other workers wait for it
    return study, setup


def stored_setup(study, wait: bool = False) -> Setup:
    deadline = time.time() + (30 if wait else 0)
    while "config" not in study.user_attrs and time.time() < deadline:
        time.sleep(0.5)  # the worker that created the study is still writing it
    if "config" not in study.user_attrs:
        fail(f"study {study.study_name!r} has no tune.py configuration: was it made by another tool?")
    return Setup(**study.user_attrs["config"])


# %% One training run


def process_start(pid: int) -> str | None:
    """A process's start time (Linux /proc), so that a reused pid is not taken for a living worker; None if the
    process is gone, a zombie, or there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    except OSError:
        return None
    return None if fields[0] == "Z" else fields[19]  # fields 3 (state) and 22 (starttime) of proc(5)


def alive(pid: int, start: str | None) -> bool:
    if os.path.isdir("/proc"):
        return process_start(pid) is not None and (start is None or process_start(pid) == start)
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def die_with_parent(parent: int):
    """preexec_fn: on Linux the run gets SIGKILL when this worker dies, even by SIGKILL: a killed worker
    leaves no training behind."""

    def set_signal() -> None:
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
            if os.getppid() != parent:  # the worker died before prctl
                os._exit(1)

    return set_signal


class Run:
    """One training run in its own process group and temporary directory; episodes.csv is read as it grows."""

    def __init__(self, command: list[str], target: float | None):
        self.command, self.target = command, target
        self.log_dir = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}_")
        self.output = open(os.path.join(self.log_dir, "output.txt"), "w")
        argv = [sys.executable, os.path.join(ROOT, command[1]), *command[2:], "--log-dir", self.log_dir]
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=self.output, stderr=subprocess.STDOUT,
                                     start_new_session=True, preexec_fn=die_with_parent(os.getpid()))  # fmt: skip
        self.steps: list[int] = []  # global step at the end of each episode
        self.returns: list[float] = []
        self.solved_at: int | None = None  # first step at which the last TARGET_WINDOW returns reach the target
        self.returncode: int | None = None
        self.killed = False
        self.paused = False  # stopped (SIGSTOP) at a checkpoint, waiting for its trial's other runs
        self._csv, self._offset, self._partial = None, 0, ""
        self._tail: str | None = None  # the end of the run's output, kept when its directory is removed

    def poll(self) -> None:
        """Read the rows written since the last poll, then whether the process has ended (then all its rows)."""
        returncode = self.proc.poll()
        if self._csv is None:
            found = glob.glob(os.path.join(self.log_dir, "*", "episodes.csv"))
            self._csv = found[0] if found else None
        if self._csv is not None:
            with open(self._csv) as f:
                f.seek(self._offset)
                text = self._partial + f.read()
                self._offset = f.tell()
            *lines, self._partial = text.split("\n")  # a row being written stays for the next poll
            for line in lines:
                cols = line.split(",")
                if len(cols) != 6 or cols[0] == "global_step":
                    continue
                self.steps.append(int(cols[0]))
                self.returns.append(float(cols[2]))
                window = self.returns[-TARGET_WINDOW:]
                # the scripts' own rule (np.mean of the window), so this is the step the run stopped at
                if self.target is not None and self.solved_at is None and len(window) == TARGET_WINDOW:
                    if np.mean(window) >= self.target:
                        self.solved_at = int(cols[0])
        self.returncode = returncode

    def signal(self, sig: int) -> None:
        """To the run's whole process group: envs in subprocesses too."""
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def pause(self) -> None:
        self.signal(signal.SIGSTOP)
        self.paused = True

    def resume(self) -> None:
        self.signal(signal.SIGCONT)
        self.paused = False

    def reached(self, step: int) -> bool:
        return self.returncode is not None or (bool(self.steps) and self.steps[-1] >= step)

    def episodes_until(self, step: int | None) -> tuple[list[float], list[int], int | None]:
        """Returns, steps and the solving step of the episodes that ended by `step` (None: all)."""
        if step is None:
            return self.returns, self.steps, self.solved_at
        n = next((i for i, s in enumerate(self.steps) if s > step), len(self.steps))
        solved = self.solved_at if self.solved_at is not None and self.solved_at <= step else None
        return self.returns[:n], self.steps[:n], solved

    def env_steps(self) -> int:
        """Env steps this run took: its summary line's, or (killed) the step of its last episode."""
        match = re.search(r"([\d,]+) steps, [\d.]+ s", self.last_output())
        return int(match.group(1).replace(",", "")) if match else (self.steps[-1] if self.steps else 0)

    def last_output(self, chars: int = 2000) -> str:
        if self._tail is not None:
            return self._tail[-chars:]
        self.output.flush()
        with open(self.output.name, errors="replace") as f:
            return f.read()[-chars:]

    def error(self) -> str | None:
        """None if the run ended well, or diverged (a non-finite loss stops a script with exit 1 and one
        `error:` line, and its episodes up to there are its result); else the last line it wrote."""
        lines = [line for line in self.last_output().replace("\r", "\n").splitlines() if line.strip()]
        if self.killed or self.returncode == 0 or (self.returncode == 1 and lines and ": error: " in lines[-1]):
            return None
        return f"exit {self.returncode}: {lines[-1] if lines else '(no output)'}"

    def close(self, kill: bool = False) -> None:
        """Stop the run if it is still going (SIGKILL, which a paused process gets too), read its last rows, and
        remove its directory."""
        if kill and self.proc.poll() is None:
            self.killed = True
            self.signal(signal.SIGKILL)
        self.proc.wait()
        self.poll()
        self._tail = self.last_output()
        self.output.close()
        shutil.rmtree(self.log_dir, ignore_errors=True)


# %% One trial: its runs, its checkpoints, its outcome


class TrialRun:
    """A trial in progress: its flags, its runs (one per env and seed, started as slots free up), the
    checkpoints reported so far.

    Its runs go through the checkpoints in lockstep: a run that has passed the next checkpoint while another
    run of the trial has not, and that one is waiting for a slot (not started yet, or paused), is paused
    (SIGSTOP) and gives it its slot. So a trial with more runs than slots is judged at 10% of the budget
    after about 10% of its compute, not after its first runs have finished."""

    def __init__(self, trial, setup: Setup, worker: dict):
        self.trial, self.setup = trial, setup
        self.flags = fit_minibatches([f for p in setup.params for f in p.flags(p.suggest(trial))])
        self.jobs = [(e, s) for e in range(len(setup.envs)) for s in range(1, setup.seeds + 1)]
        self.commands = [setup.command(e, s, self.flags) for e, s in self.jobs]
        self.runs: list[Run] = []  # started so far, in the order of self.jobs
        self.reported = 0  # checkpoints done
        self.pruned_at: tuple[int, float] | None = None  # (step, value) of the checkpoint that pruned it
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("flags", shlex.join(self.flags))
        trial.set_user_attr("commands", [shlex.join(c) for c in self.commands])  # no --log-dir, no password

    def pending(self) -> bool:
        return len(self.runs) < len(self.jobs)

    def running(self) -> int:
        return sum(r.returncode is None and not r.paused for r in self.runs)

    def checkpoint(self) -> int | None:
        """The env step of the next checkpoint to report; None once all are."""
        if self.reported >= CHECKPOINTS - 1:
            return None
        return self.setup.total_timesteps * (self.reported + 1) // CHECKPOINTS

    def may_resume(self) -> list[Run]:
        """Paused runs that are behind the next checkpoint, so may go on."""
        step = self.checkpoint()
        return [r for r in self.runs if r.paused and (step is None or not r.reached(step))]

    def hold(self) -> None:
        """Pause the runs that have passed the next checkpoint if a run behind it is waiting for a slot."""
        step = self.checkpoint()
        if step is not None and (self.pending() or self.may_resume()):
            for r in self.runs:
                if r.returncode is None and not r.paused and r.reached(step):
                    r.pause()

    def start_next(self) -> Run:
        env_index, seed = self.jobs[len(self.runs)]
        target = self.setup.targets[env_index] if self.setup.targets else None
        run = Run(self.commands[len(self.runs)], target)
        self.runs.append(run)
        say(f"trial {self.trial.number}: {self.setup.envs[env_index]} seed {seed} started (pid {run.proc.pid})")
        return run

    def value(self, until: int | None = None) -> float:
        """The objective over all runs, from their episodes up to env step `until` (None: all of them)."""
        started = zip(self.jobs, self.runs, strict=False)  # the runs started so far: the first jobs
        scores = [self.setup.run_score(e, *run.episodes_until(until)) for (e, _), run in started]
        return sum(scores) / len(scores) if scores and not any(math.isnan(s) for s in scores) else math.nan

    def poll(self) -> str | None:
        """Read the runs, report the checkpoints every run has passed; 'pruned', 'failed', 'complete' or None."""
        for run in self.runs:
            if run.returncode is None:
                run.poll()
                if run.returncode is not None and run.error():
                    return "failed"
        while self.reported < CHECKPOINTS - 1:
            step = self.setup.total_timesteps * (self.reported + 1) // CHECKPOINTS
            if self.pending() or not all(run.reached(step) for run in self.runs):
                break
            self.reported += 1
            value = self.value(step)
            if math.isnan(value):  # no episode has ended yet in some run
                continue
            self.trial.report(value, step)
            if self.trial.should_prune():
                self.pruned_at = (step, value)
                return "pruned"
        if not self.pending() and all(r.returncode is not None for r in self.runs):
            return "complete"
        self.hold()
        return None

    def results(self) -> list[dict]:
        """Per run: env, seed, env steps taken, score, and how it ended."""
        out = []
        for (e, seed), run in zip(self.jobs, self.runs, strict=False):
            last = run.returns[-FINAL_EPISODES:]
            ended = "stopped" if run.killed else "diverged" if run.returncode == 1 else "done"
            out.append({"env": self.setup.envs[e], "seed": seed, "env_steps": run.env_steps(),
                        "score": self.setup.run_score(e, run.returns, run.steps, run.solved_at),
                        "episodes": len(run.returns), "last100": sum(last) / max(1, len(last)),
                        "solved_at": run.solved_at, "ended": ended})  # fmt: skip
        return out

    def close(self, kill: bool) -> None:
        for run in self.runs:
            run.close(kill=kill)


# %% Workers that died


def reap_dead_workers(study, storage, me: dict) -> None:
    """Journal storage: fail the running trials of this host whose worker process is gone, and queue them
    again. A database does this through Optuna's heartbeat instead (any host)."""
    import optuna
    from optuna.trial import TrialState

    if isinstance(storage, optuna.storages.RDBStorage):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experimental
            optuna.storages.fail_stale_trials(study)  # calls retry() for each
        return
    now = datetime.datetime.now()
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = trial.user_attrs.get("worker")
        if worker is None:  # between ask() and its first attribute: only a worker killed right there stays so
            dead = (now - trial.datetime_start).total_seconds() > 120
        elif worker["host"] != me["host"] or worker == me:  # another machine's, or this worker's own
            continue
        else:
            dead = not alive(worker["pid"], worker["start"])
        if not dead:
            continue
        try:  # two workers may find it at once: the journal lets only the first write of FAIL through
            if not storage.set_trial_state_values(trial._trial_id, TrialState.FAIL):
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
        retry(study, trial)


def remove_dead_run_dirs() -> None:
    """Temporary run directories left by workers of this machine that were killed (their runs died with them)."""
    for path in glob.glob(os.path.join(tempfile.gettempdir(), f"{TMP_PREFIX}*_*")):
        pid = os.path.basename(path)[len(TMP_PREFIX) :].split("_")[0]
        if pid.isdigit() and not alive(int(pid), None):
            shutil.rmtree(path, ignore_errors=True)


# %% The worker loop


def work(study, storage, setup: Setup, trials: int, workers: int, heartbeat: int) -> None:
    """Keep `workers` runs going until the study has `trials` finished (complete or pruned) trials. A new trial
    starts only while finished + running trials (any worker's) are fewer: at most one per worker over."""
    import optuna
    from optuna.trial import TrialState

    me = {"host": socket.gethostname(), "pid": os.getpid(), "start": process_start(os.getpid())}
    database = isinstance(storage, optuna.storages.RDBStorage)
    active: list[TrialRun] = []
    beats: dict[int, float] = {}  # trial number -> when this worker last recorded its heartbeat
    failures_in_row, next_check, waiting_said = 0, 0.0, False

    def counts() -> tuple[int, int]:
        states = [t.state for t in study.get_trials(deepcopy=False)]
        return states.count(TrialState.COMPLETE) + states.count(TrialState.PRUNED), states.count(TrialState.RUNNING)

    def start_trial() -> TrialRun:
        trial = study.ask()
        if database:  # what study.optimize's heartbeat thread does; at once, or a trial dying now goes unseen
            storage.record_heartbeat(trial._trial_id)
            beats[trial.number] = time.time()
        tr = TrialRun(trial, setup, me)
        retried = trial.user_attrs.get("retry_of")
        say(f"trial {trial.number} started{f' (retry of trial {retried})' if retried is not None else ''}: "
            f"{shlex.join(tr.flags) or '(defaults)'}")  # fmt: skip
        return tr

    def end(tr: TrialRun, outcome: str) -> None:
        nonlocal failures_in_row
        tr.close(kill=outcome != "complete")  # a complete trial's runs have all ended
        results = tr.results()
        tr.trial.set_user_attr("runs", results)
        tr.trial.set_user_attr("env_steps", sum(r["env_steps"] for r in results))
        try:
            if outcome == "complete":
                value = tr.value()
                study.tell(tr.trial, value)
                best = study.best_trial
                per_run = ", ".join(f"{r['score']:.4g}" for r in results)
                say(f"trial {tr.trial.number} complete: {value:.4g} (per run {per_run}); best: trial {best.number}, "
                    f"{best.value:.4g} [{counts()[0]}/{trials} finished]")  # fmt: skip
            elif outcome == "pruned":
                study.tell(tr.trial, state=TrialState.PRUNED)
                step, value = tr.pruned_at
                say(f"trial {tr.trial.number} pruned at step {step:,}: {value:.4g}; its runs are stopped "
                    f"[{counts()[0]}/{trials} finished]")  # fmt: skip
            else:
                error = next(r.error() for r in tr.runs if r.returncode is not None and r.error())
                tr.trial.set_user_attr("error", error)
                study.tell(tr.trial, state=TrialState.FAIL)
                say(f"trial {tr.trial.number} failed: {error}")
        except (ValueError, optuna.exceptions.UpdateFinishedTrialError):
            say(f"trial {tr.trial.number} was failed meanwhile by another worker (no heartbeat for too long); "
                "its result is dropped")  # fmt: skip
        failures_in_row = failures_in_row + 1 if outcome == "failed" else 0
        if failures_in_row >= 3:
            raise Stop(f"3 trials in a row failed, the last with: {tr.trial.user_attrs.get('error')}")

    try:
        remove_dead_run_dirs()
        reap_dead_workers(study, storage, me)
        while True:
            for tr in list(active):
                if database and time.time() - beats[tr.trial.number] >= heartbeat:
                    storage.record_heartbeat(tr.trial._trial_id)
                    beats[tr.trial.number] = time.time()
                outcome = tr.poll()
                if outcome:
                    active.remove(tr)
                    end(tr, outcome)
            free = workers - sum(tr.running() for tr in active)
            while free > 0:  # paused runs that may go on first, then the started trials' next runs, then a new trial
                paused = next((r for t in active for r in t.may_resume()), None)
                if paused is not None:
                    paused.resume()
                    free -= 1
                    continue
                tr = next((t for t in active if t.pending()), None)
                if tr is None:
                    if time.time() < next_check:
                        break
                    reap_dead_workers(study, storage, me)
                    remove_dead_run_dirs()
                    finished, running = counts()
                    if finished + running >= trials:
                        next_check = time.time() + 5
                        break
                    tr = start_trial()
                    active.append(tr)
                tr.start_next()
                free -= 1
            if not active:
                finished, running = counts()
                if finished >= trials:
                    say(f"study {study.study_name!r}: {finished} finished trials of {trials}; this worker is done")
                    return
                if not waiting_said:
                    say(f"{finished} of {trials} trials finished, {running} running elsewhere: waiting for them")
                    waiting_said = True
            time.sleep(POLL_S)
    except (KeyboardInterrupt, Stop) as stop:  # Ctrl-C, SIGTERM, failures: stop the runs, queue their trials again
        for tr in active:
            tr.close(kill=True)
            try:
                study.tell(tr.trial, state=TrialState.FAIL)
                frozen = next(t for t in study.get_trials(deepcopy=False) if t.number == tr.trial.number)
                retry(study, frozen, "its worker was stopped")
            except (ValueError, optuna.exceptions.UpdateFinishedTrialError):
                pass  # already failed by another worker, which queued it again
        if isinstance(stop, Stop):
            fail(str(stop), code=1)
        say("interrupted")
        sys.exit(130)


class Stop(Exception):
    """Trials keep failing: the worker stops (exit 1)."""


# %% The report


def write_report(study, setup: Setup, label: str, out_dir: str) -> str:
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    by_state = {s: [t for t in trials if t.state == s] for s in TrialState}
    complete, pruned = by_state[TrialState.COMPLETE], by_state[TrialState.PRUNED]
    failed = by_state[TrialState.FAIL]
    best = sorted(complete, key=lambda t: t.value, reverse=setup.direction == "maximize")[:5]
    steps = lambda ts: sum(t.user_attrs.get("env_steps", 0) for t in ts)  # noqa: E731
    runs_per_trial = len(setup.envs) * setup.seeds
    unpruned = len(pruned) * runs_per_trial * setup.total_timesteps
    lines = [f"# Study `{study.study_name}`", "",
             f"`{setup.script}` on {', '.join(setup.envs)}, {setup.total_timesteps:,} env steps a run, seeds "
             f"1-{setup.seeds}; storage `{label}`.", "", f"Objective: {setup.describe()}", "",
             f"Trials: **{len(complete)} complete, {len(pruned)} pruned, {len(failed)} failed** "
             f"({len(by_state[TrialState.RUNNING])} running, {len(by_state[TrialState.WAITING])} waiting).",
             ""]  # fmt: skip
    lines.append(f"Compute: {steps(trials):,} env steps in all ({steps(complete):,} in complete trials, "
                 f"{steps(pruned):,} in pruned ones, {steps(failed):,} recorded in failed ones: a trial whose worker "
                 "died records none).")  # fmt: skip
    if pruned:
        bound = "at most " if setup.targets else ""  # with a target, runs may stop early
        lines.append(f"Pruning: the {len(pruned)} pruned trials ran {steps(pruned):,} env steps where run to the "
                     f"end they would have run {bound}{unpruned:,}: it saved {unpruned - steps(pruned):,} "
                     f"({(unpruned - steps(pruned)) / (steps(trials) + unpruned - steps(pruned)):.0%} of what the "
                     "study would have cost without it).")  # fmt: skip
    done = [t for t in complete + pruned if t.datetime_complete and t.datetime_start]
    if done:
        hours = (max(t.datetime_complete for t in done) - min(t.datetime_start for t in done)).total_seconds() / 3600
        lines.append(f"Wall time: {hours * 60:.1f} min from the first trial's start to the last one's end: "
                     f"{len(done) / hours:.1f} finished trials per hour.")  # fmt: skip
    lines += ["", "## Best trials", ""]
    for rank, t in enumerate(best, 1):
        runs = t.user_attrs.get("runs", [])
        per_run = ", ".join(f"{r['env'] + ' ' if len(setup.envs) > 1 else ''}seed {r['seed']}: "
                            f"{per_run_text(setup, r)}" for r in runs)  # fmt: skip
        lines += [f"{rank}. trial {t.number}: **{t.value:.6g}** ({per_run})", "", "   ```bash"]
        lines += [f"   {c}" for c in t.user_attrs.get("commands", [])[:: setup.seeds]]
        lines += ["   ```", f"   (seeds 1-{setup.seeds}: the same with --seed 2, ...)" if setup.seeds > 1 else "", ""]
    lines += ["## All trials", "", "| trial | state | objective | env steps | flags |", "|---|---|---|---|---|"]
    for t in trials:
        value = f"{t.value:.6g}" if t.value is not None else ""
        if t.state == TrialState.PRUNED and t.intermediate_values:
            step = max(t.intermediate_values)
            value = f"({t.intermediate_values[step]:.4g} at {step:,})"
        note = f" (retry of {t.user_attrs['retry_of']})" if "retry_of" in t.user_attrs else ""
        lines.append(f"| {t.number}{note} | {t.state.name.lower()} | {value} | {t.user_attrs.get('env_steps', 0):,} | "
                     f"`{t.user_attrs.get('flags', '') or '(defaults)'}` |")  # fmt: skip
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"{study.study_name}.md")
    try:
        png = plot(study, setup, path[:-3] + ".png")
        lines += ["", f"![objective over trials]({os.path.basename(png)})"]
    except ImportError:
        say("matplotlib is missing (pip install -e '.[bench]'): no plot")
    with open(path, "w") as f:
        f.write(mask("\n".join(lines) + "\n"))
    return path


def per_run_text(setup: Setup, run: dict) -> str:
    if setup.targets:
        return f"{run['solved_at']:,} steps" if run["solved_at"] is not None else "never"
    return f"{run['last100']:.2f}"


def plot(study, setup: Setup, path: str) -> str:
    """Objective per trial (pruned trials at their last reported value) and the best so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    fig, ax = plt.subplots(figsize=(8, 4.5))
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    cut = [t for t in trials if t.state == TrialState.PRUNED and t.intermediate_values]
    ax.scatter([t.number for t in done], [t.value for t in done], label="complete", zorder=3)
    ax.scatter([t.number for t in cut], [t.intermediate_values[max(t.intermediate_values)] for t in cut],
               marker="x", color="gray", label="pruned (last checkpoint)")  # fmt: skip
    best, xs, ys = None, [], []
    for t in sorted(done, key=lambda t: t.number):
        if best is None or (t.value < best if setup.direction == "minimize" else t.value > best):
            best = t.value
        xs.append(t.number)
        ys.append(best)
    ax.step(xs, ys, where="post", color="C1", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (" + ("env steps to target, lower is better" if setup.targets else "higher is better")
                  + ")")  # fmt: skip
    ax.set_title(f"{study.study_name}: {setup.script} on {', '.join(setup.envs)}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# %% Command line


def resolve(opts: argparse.Namespace) -> tuple[Setup, list[dict]]:
    """Check everything the command says before anything runs; the study's setup and the trials to enqueue."""
    enqueue: list[dict] = []
    if opts.grid:
        if opts.script or opts.env or opts.target or opts.space or opts.fixed or opts.compare:
            fail("--grid report sets --script, --env, --target, --space and --fixed itself")
        fixed, budget, grid_space, enqueue = report_grid()
        opts.script, opts.env, opts.target, opts.fixed = "ppo_discrete.py", ["CartPole-v1"], [500.0], shlex.join(fixed)
        opts.total_timesteps = opts.total_timesteps or budget
    if opts.script not in SCRIPTS:
        fail(f"unknown script {opts.script!r}: use --script {' or --script '.join(SCRIPTS)}")
    if not opts.env:
        fail("--env is required")
    import gymnasium as gym

    for env in opts.env:
        if env not in gym.registry:
            import difflib

            close = difflib.get_close_matches(env, list(gym.registry), n=3, cutoff=0.6)
            fail(f"unknown env id {env!r}" + (f"; did you mean {', '.join(close)}?" if close else ""))
    for name, values in (("--target", opts.target), ("--reference", opts.reference)):
        if values and len(values) != len(opts.env):
            fail(f"{name} takes one value per --env ({len(opts.env)}), got {len(values)}")
    if opts.seeds < 1 or opts.workers < 1 or (opts.trials is not None and opts.trials < 0) or opts.heartbeat < 1:
        fail("--seeds, --workers and --heartbeat must be >= 1 and --trials >= 0")
    budget = opts.total_timesteps or 100_000
    if budget < CHECKPOINTS:
        fail(f"--total-timesteps must be at least {CHECKPOINTS}")
    if opts.no_prune or opts.grid or opts.compare:  # a grid or a comparison is an experiment, not a search
        opts.pruner = "none"
    if not re.fullmatch(r"median|none|threshold:[-+]?[\d.]+(e[-+]?\d+)?", opts.pruner):
        fail(f"--pruner {opts.pruner!r}: use median, none or threshold:X")

    if opts.compare:
        if opts.space:
            fail("--compare and --space do not go together: --compare's flag sets are the trials")
        params, enqueue = [Param("flags", "choice", tuple(opts.compare))], [{"flags": s} for s in opts.compare]
    elif opts.grid:
        params = [Param(name, kind, tuple(args)) for name, kind, args in grid_space]
    else:
        specs = [s for item in opts.space or ["default"]
                 for s in (DEFAULT_SPACES[opts.script] if item == "default" else [item])]  # fmt: skip
        try:
            params = list({p.name: p for p in map(parse_param, specs)}.values())  # a later entry overrides
        except ValueError as e:
            fail(str(e))
    try:
        fixed = shlex.split(opts.fixed)
    except ValueError as e:
        fail(f"--fixed: {e}")
    known = script_flags(opts.script) | {"hidden-width"}
    for p in params:
        if p.name != "flags" and (p.name not in known or (p.kind == "bool" and f"no-{p.name}" not in known)):
            fail(f"--space: {opts.script} has no {'boolean ' if p.kind == 'bool' else ''}flag --{p.name}")
    words = [w.split("=")[0] for w in fixed if w.startswith("--")]
    words += [w.split("=")[0] for s in opts.compare or [] for w in shlex.split(s) if w.startswith("--")]
    for word in words:
        if word[2:] not in known:
            fail(f"{opts.script} has no flag {word}")
    for word in words + [f"--{p.name}" for p in params]:
        if word[2:] in OWN_FLAGS:
            fail(f"{word} is set by tune.py itself (from --env, --seeds, --total-timesteps, --target)")
    clash = {p.name for p in params} & {w[2:] for w in words}
    if clash:
        fail(f"--{clash.pop()} is both searched (--space) and fixed (--fixed)")
    largest = {}  # the largest --num-envs and --num-steps a trial can get, where the space or --fixed says
    for p in params:
        if p.kind in ("int", "choice") and p.name in ("num-envs", "num-steps"):
            values = [int(v) for v in (p.args if p.kind == "choice" else p.args[1:]) if str(v).isdigit()]
            largest[p.name] = max(values, default=0)
    for flag in ("num-envs", "num-steps"):
        if f"--{flag}" in fixed[:-1]:
            largest[flag] = int(fixed[fixed.index(f"--{flag}") + 1])
    if len(largest) == 2 and largest["num-envs"] * largest["num-steps"] > budget:
        fail(f"--total-timesteps {budget} is less than the largest rollout the space can sample, "
             f"{largest['num-envs']} x {largest['num-steps']}: raise it, or narrow --space")  # fmt: skip

    references = None
    if len(opts.env) > 1 and not opts.target:
        references = opts.reference or [gym.spec(e).reward_threshold for e in opts.env]
        if None in references:
            missing = opts.env[references.index(None)]
            fail(f"{missing} has no reward_threshold to normalize its return by: give --reference, one per --env")
    setup = Setup(opts.script, list(opts.env), opts.target, budget, opts.seeds,
                  [[p.name, p.kind, list(p.args)] for p in params], shlex.join(fixed), references)  # fmt: skip
    return setup, enqueue


def interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM stops a worker as Ctrl-C does


def main() -> None:
    opts = parse_args()
    setup, enqueue = (None, []) if opts.report and not opts.script else resolve(opts)
    if setup is None and not opts.study:
        fail("--report needs --study (or the study's --script and --env)")
    default_name = "report-grid" if opts.grid else setup and f"{setup.script[:-3]}-{'-'.join(setup.envs)}"
    name = opts.study or default_name
    storage_spec = opts.storage or os.environ.get("TUNE_STORAGE") or os.path.join(RESULTS, f"{name}.journal")
    if "://" in storage_spec:
        from sqlalchemy.engine import make_url

        try:
            password = make_url(storage_spec).password
        except Exception:
            fail("--storage is neither a database URL (dialect+driver://user@host/database) nor a file path")
        SECRETS.update(p for p in (password, os.environ.get("PGPASSWORD")) if p)
    label = storage_label(storage_spec)
    if opts.report and "://" not in storage_spec and not os.path.exists(storage_spec):
        fail(f"no journal file {label}: give the study's --storage")

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    # We record heartbeats ourselves (see work()); Optuna warns about them outside Study.optimize.
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")
    try:
        storage = open_storage(storage_spec, opts.heartbeat)
    except Exception as e:
        fail(f"cannot open storage {label}: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}")

    if opts.report:
        try:
            study = optuna.load_study(study_name=name, storage=storage)
        except KeyError:
            names = optuna.get_all_study_names(storage)
            fail(f"no study {name!r} in {label}" + (f" (it has {', '.join(names)})" if names else ""))
        path = write_report(study, stored_setup(study), label, opts.out)
        with open(path) as f:
            say(f.read())
        say(f"written: {path} and its .png")
        return

    study, setup = open_study(storage, name, setup, enqueue, opts.pruner)
    signal.signal(signal.SIGTERM, interrupt)
    say(f"study {name!r} in {label}, {setup.script} on {', '.join(setup.envs)}: {setup.describe()}")
    trials = opts.trials if opts.trials is not None else len(enqueue) or 20
    work(study, storage, setup, trials, opts.workers, opts.heartbeat)


if __name__ == "__main__":
    main()
