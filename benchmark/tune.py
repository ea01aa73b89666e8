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
    python benchmark/tune.py --script ppo_discrete.py --env CartPole-v1 Acrobot-v1 --target 500 -100 \
        --total-timesteps 50000 200000 --enqueue ""       # a budget per env; the defaults as the first trial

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
worker process is gone fails it and queues it again. Either way a trial is retried once (a deliberate stop
uses up no retry). A worker that was only paused past the heartbeat (a suspended laptop, a database outage)
drops that trial when it goes on; Ctrl-Z pauses its runs with it. A worker that loses the database keeps its runs
going and tries again every second, for up to 10 minutes. A worker that stops (Ctrl-C, SIGTERM, an
error) kills its runs, removes their directories and queues its trials again; a run past --run-timeout is
taken as hung and fails its trial.
"""

import argparse
import contextlib
import ctypes
import datetime
import decimal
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
import traceback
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
OUTAGE_POLL_S = 1.0  # while the database is unreachable, a try every second
OUTAGE_LIMIT_S = 600.0  # ... and after 10 minutes the worker stops (its trials are lost by then: the heartbeat)
MAX_RERUNS = 3  # deliberate stops a trial may have before a stop uses up its retry
TMP_PREFIX = "ppo_tune_"  # run directories are <tmp>/ppo_tune_<worker pid>_*: a dead worker's can be found
# Flags tune.py sets itself on every run; --space and --fixed may not name them.
OWN_FLAGS = {"env", "seed", "total-timesteps", "eval-episodes", "log-dir", "target-return"}
# Where a worker's database URL or password may be; its runs get an environment without them.
STORAGE_VARS = {"TUNE_STORAGE", "PGPASSWORD", "PGPASSFILE"}
RUN_GRACE_S, SLOWEST_STEPS_PER_S = 600, 100  # default --run-timeout: 10 min + the budget at 100 env steps a second
IMPORTANCE_MIN_TRIALS = 10  # fewer complete trials: PED-ANOVA's best 10% is a single trial, no ranking

# The default search spaces, one `flag=kind:args` per searched flag (the grammar of --space):
#   float:LO:HI, loguniform:LO:HI, int:LO:HI (both ends included), choice:A,B,C (each choice may hold several
#   words, "64 64"), bool (--flag or --no-flag), log1m:LO:HI (HI < 1: 1 - value is log-uniform, for discounts:
#   0.99 to 0.999 is as wide as 0.9 to 0.99; Optuna's parameter is named 1-<flag> and holds 1 - value).
#   `hidden-width=...` stands for `--hidden-sizes W W`.
# The rollout shapes are powers of two from 256 transitions up, so every num-minibatches choice divides them,
# and minibatches hold 16 rows or more: the costliest corner takes about 10x the gradient steps of the defaults.
DEFAULT_SPACES = {
    "ppo_discrete.py": [
        "learning-rate=loguniform:1e-4:1e-2",  # default 2.5e-3
        "num-envs=choice:4,8,16",  # 8
        "num-steps=choice:64,128,256",  # 64
        "update-epochs=int:2:12",  # 10
        "num-minibatches=choice:1,2,4,8,16",  # 4
        "gamma=log1m:0.98:0.9995",  # 0.99
        "gae-lambda=float:0.8:1.0",  # 0.95
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-5:0.05",  # 0 (a log scale cannot hold 0; 1e-5 is as good as none)
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:32,64,128,256",  # 64 64
    ],
    "ppo_continuous.py": [
        "learning-rate=loguniform:1e-4:5e-3",  # default 3e-4
        "num-envs=choice:1,4,8,16",  # 1
        "num-steps=choice:256,512,1024,2048",  # 2048
        "update-epochs=int:2:12",  # 10
        "num-minibatches=choice:1,2,4,8,16,32",  # 32
        "gamma=log1m:0.98:0.9995",  # 0.995
        "gae-lambda=float:0.8:1.0",  # 0.95
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-6:1e-2",  # 0
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:64,128,256",  # 256 256
        "norm-obs=bool",  # on
        "norm-reward=bool",  # on
        "init-log-std=float:-2.0:0.5",  # -0.5
    ],
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = OneLineErrorParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="--space kinds: float:LO:HI, loguniform:LO:HI, int:LO:HI (ends included), choice:A,B,C, bool, and\n"
        "  log1m:LO:HI (HI < 1) for discounts: 1 - value is log-uniform (gamma=log1m:0.98:0.9995 is as likely\n"
        "  between 0.98 and 0.995 as between 0.995 and 0.9995); Optuna's parameter is 1-gamma\n"
        "default search spaces:\n"
        + "\n".join(f"  {script}:\n    " + "\n    ".join(space) for script, space in DEFAULT_SPACES.items()),
    )
    study = parser.add_argument_group("the study (stored with it; every worker of a study must give the same)")
    study.add_argument("--script", help=f"the training script: {' or '.join(SCRIPTS)}")
    study.add_argument("--env", nargs="+", help="Gymnasium env id(s); several: one flag set for all of them")
    study.add_argument("--target", type=float, nargs="+", help="per env: minimize env steps to R20 >= this")
    study.add_argument("--total-timesteps", type=int, nargs="+", help="budget of each run in env steps, one for "
                       "all envs or one per --env (default 100000)")  # fmt: skip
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
    study.add_argument("--enqueue", nargs="+", metavar="FLAGS",
                       help='flag sets run first, then the search goes on ("": the defaults; flags left out take '
                       "the script's defaults); each flag must be searched, a number outside its range is moved "
                       "to the nearest end")  # fmt: skip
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
    run.add_argument("--run-timeout", type=float, metavar="SECONDS",
                     help="a run still going after this long (not counting its pauses) is taken as hung and fails "
                     f"its trial (default {RUN_GRACE_S} s + its budget at {SLOWEST_STEPS_PER_S} env steps a "
                     "second)")  # fmt: skip
    run.add_argument("--report", action="store_true", help="write <study>.md and <study>.png and print the table")
    run.add_argument("--out", default=RESULTS, help="where --report writes (default benchmark/results/tune)")
    run.add_argument("--delete-study", action="store_true", help="remove a study left without its configuration "
                     "(its creating worker died first)")  # fmt: skip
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


def run_env() -> dict[str, str]:
    """The environment of the scripts this worker starts: its own, without the database's URL and password."""
    # A value is dropped if it is the password or a URL holding it; a substring test alone would drop PATH or HOME
    # for a short password.
    leaks = lambda v: any(v == s or ("://" in v and s in v) for s in SECRETS)  # noqa: E731
    return {k: v for k, v in os.environ.items() if k not in STORAGE_VARS and not leaks(v)}


# %% The search space


@dataclass(frozen=True)
class Param:
    """One searched flag. `args`: (low, high) for float, loguniform, log1m and int; the choices for choice; () for
    bool."""

    name: str
    kind: str
    args: tuple

    @property
    def key(self) -> str:
        """Optuna's name for it: a log1m parameter holds 1 - the flag's value, and its name says so."""
        return f"1-{self.name}" if self.kind == "log1m" else self.name

    def suggest(self, trial):
        if self.kind in ("float", "loguniform"):
            return trial.suggest_float(self.name, *self.args, log=self.kind == "loguniform")
        if self.kind == "log1m":
            low, high = self.args
            return trial.suggest_float(self.key, one_minus(high), one_minus(low), log=True)
        if self.kind == "int":
            return trial.suggest_int(self.name, *self.args)
        if self.kind == "bool":
            return trial.suggest_categorical(self.name, [True, False])
        return trial.suggest_categorical(self.name, list(self.args))

    def flags(self, value) -> list[str]:
        """The flags for Optuna's value of this parameter."""
        if self.kind == "bool":
            return [f"--{self.name}" if value else f"--no-{self.name}"]
        if self.kind in ("float", "loguniform"):
            value = f"{value:.4g}"  # what the run gets, and what its command line says
        if self.kind == "log1m":  # 4 digits of 1 - gamma, not of gamma: 0.998766, not 0.9988
            value = str(decimal.Decimal(1) - decimal.Decimal(f"{value:.4g}"))
        words = shlex.split(str(value))
        if self.name == "flags":  # --compare: the value is a whole flag set
            return words
        if self.name == "hidden-width":
            return ["--hidden-sizes", *words, *words]
        return [f"--{self.name}", *words]

    def value_of(self, words: list[str], where: str):
        """Optuna's value for the flag's words as a user gives them (--enqueue): a number out of range is moved to
        the nearest end (a log scale cannot hold a 0), a choice must be one of the choices."""
        text = " ".join(words)
        if self.name == "hidden-width":
            if len(words) != 2 or words[0] != words[1]:
                fail(f"{where}: --hidden-sizes {text} is not two equal widths, which the searched hidden-width is")
            text = words[0]
        if self.kind == "choice":
            for choice in self.args:
                if choice == text or (numeric(choice) and numeric(text) and float(choice) == float(text)):
                    return choice
            fail(f"{where}: --{self.name} {text} is not one of the searched choices {','.join(self.args)}")
        try:
            number = int(text) if self.kind == "int" else float(text)
        except ValueError:
            fail(f"{where}: --{self.name} {text!r} is not {'an integer' if self.kind == 'int' else 'a number'}")
        low, high = self.args
        if not low <= number <= high:
            moved = min(max(number, low), high)
            say(f"{where}: --{self.name} {text} is outside the searched {low:g} to {high:g}: it runs with {moved:g}")
            number = moved
        return one_minus(number) if self.kind == "log1m" else number


def one_minus(x: float) -> float:
    """1 - x in decimal, so that 1 - 0.9995 is 0.0005 and not 0.0005000000000000004."""
    return float(decimal.Decimal(1) - decimal.Decimal(repr(x)))


def numeric(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def parse_param(spec: str) -> Param:
    name, _, rest = spec.partition("=")
    kind, _, args = rest.partition(":")
    name = name.strip().removeprefix("--")
    if not name or kind not in ("float", "loguniform", "log1m", "int", "choice", "bool"):
        raise ValueError(f"bad --space entry {spec!r}: expected flag=float|loguniform|log1m|int:LO:HI, "
                         "flag=choice:A,B or flag=bool")  # fmt: skip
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
    if kind == "log1m" and high >= 1:
        raise ValueError(f"bad --space entry {spec!r}: log1m samples 1 - value on a log scale, so needs HI < 1")
    return Param(name, kind, (low, high))


def enqueued_params(flag_set: str, params: list[Param], defaults: dict) -> dict:
    """An --enqueue flag set as Optuna's values of the space's parameters: the flags it gives, the script's
    defaults for the others."""
    where = f"--enqueue {flag_set!r}"
    try:
        words = shlex.split(flag_set)
    except ValueError as e:
        fail(f"{where}: {e}")
    given: dict[str, list[str]] = {}  # flag name -> its words, as a user would type them (a later one wins)
    for word in words:
        if word.startswith("--"):
            name, eq, value = word[2:].partition("=")
            given[name] = [value] if eq else []
        elif not given:
            fail(f"{where}: {word!r} is not a flag")
        else:
            given[list(given)[-1]].append(word)
    by_name = {p.name: p for p in params}
    values = {}
    for name, flag_words in given.items():
        bare = name.removeprefix("no-")
        if bare in by_name and by_name[bare].kind == "bool":
            if flag_words:
                fail(f"{where}: --{name} takes no value")
            values[bare] = name == bare
            continue
        if name == "hidden-sizes" and "hidden-width" in by_name:
            name = "hidden-width"
        if name not in by_name:
            fail(f"{where}: --{name} is not searched (--space): it cannot be set per trial; put it in --fixed")
        values[name] = flag_words
    out = {}
    for p in params:
        value = values.get(p.name)
        if value is None:  # the script's default
            value = defaults.get("hidden-sizes" if p.name == "hidden-width" else p.name)
            if value is None:
                fail(f"{where}: --{p.name} has no default to run with: give it")
            if p.kind != "bool":
                value = [str(v) for v in value] if isinstance(value, list) else [str(value)]
        out[p.key] = value if p.kind == "bool" else p.value_of(value, where)
    return out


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
                         cwd=ROOT, env={**run_env(), "COLUMNS": "200"})  # fmt: skip
    return set(re.findall(r"--([a-z][a-z0-9-]*)", out.stdout))


def script_defaults(script: str) -> dict:
    """The script's flag defaults, {"learning-rate": 0.0025, "hidden-sizes": [64, 64], ...}, from its Args."""
    code = ("import dataclasses, json, sys; m = __import__(sys.argv[1]); "
            "print(json.dumps({k.replace('_', '-'): v for k, v in dataclasses.asdict(m.Args()).items()}))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code, script[:-3]], capture_output=True, text=True, cwd=ROOT,
                         env=run_env())  # fmt: skip
    if out.returncode != 0:
        fail(f"cannot read {script}'s defaults: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(out.stdout)


# %% What a study measures


@dataclass
class Setup:
    """Everything that defines a study's objective, stored with it (study user attribute `config`), so that
    every worker and the report agree; a worker whose command says otherwise is refused."""

    script: str
    envs: list[str]
    targets: list[float] | None
    total_timesteps: int | list[int]  # one budget for every env, or one per env
    seeds: int
    space: list[list]  # [name, kind, args] per Param
    fixed: str
    references: list[float] | None = None  # several envs, no target: the returns that normalize to 1
    baselines: list[float] | None = None  # ... and a random policy's: 0 (measured once, by the study's creator)
    enqueue: list[str] | None = None  # --enqueue: the flag sets enqueued, by its creator and on resumes

    @property
    def direction(self) -> str:
        return "minimize" if self.targets else "maximize"

    @property
    def params(self) -> list[Param]:
        return [Param(name, kind, tuple(args)) for name, kind, args in self.space]

    def budget(self, env_index: int) -> int:
        return self.total_timesteps if isinstance(self.total_timesteps, int) else self.total_timesteps[env_index]

    def budgets_text(self) -> str:
        if isinstance(self.total_timesteps, int):
            return f"{self.total_timesteps:,}"
        return ", ".join(f"{e} {b:,}" for e, b in zip(self.envs, self.total_timesteps, strict=True))

    def report_step(self, checkpoint: int) -> int:
        """The step a checkpoint (1..9) is reported at: that fraction of the mean budget, the env step itself with
        one budget; every run is at that fraction of its own budget."""
        budgets = [self.budget(e) for e in range(len(self.envs))]
        return sum(budgets) * checkpoint // (CHECKPOINTS * len(budgets))

    def command(self, env_index: int, seed: int, trial_flags: list[str]) -> list[str]:
        """A run exactly as a user would type it (the worker adds --log-dir, a temporary directory)."""
        cmd = ["python", self.script, "--env", self.envs[env_index], "--seed", str(seed),
               "--total-timesteps", str(self.budget(env_index)), "--eval-episodes", "0"]  # fmt: skip
        if self.targets:
            cmd += ["--target-return", f"{self.targets[env_index]:g}"]
        return [*cmd, *shlex.split(self.fixed), *trial_flags]

    def run_score(self, env_index: int, returns: list[float], steps: list[int], solved_at: int | None) -> float:
        """The score of one run from its episodes so far (pass those up to a checkpoint for that checkpoint)."""
        if self.targets:
            return float(solved_at) if solved_at is not None else PENALTY * self.budget(env_index)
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
            cost = (f"{PENALTY:g} x {self.total_timesteps:,} = {PENALTY * self.total_timesteps:,.0f}"
                    if isinstance(self.total_timesteps, int) else f"{PENALTY:g} x its budget")  # fmt: skip
            return (f"mean over runs of the env steps until R{TARGET_WINDOW} reaches the target ({goal}); a run "
                    f"that never does counts {cost}. Lower is better.")  # fmt: skip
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


def retry(study, trial, why: str = "", counts: bool = True) -> None:
    """Queue again a failed trial whose worker died (found by the journal's dead-pid check or the heartbeat) or
    stopped: once, as a trial that kills its worker must not kill every worker in turn. A deliberate stop (Ctrl-C,
    SIGTERM: `counts=False`) is not the trial's doing and uses up no retry: the rerun records `rerun_of`; after
    MAX_RERUNS of them (SIGTERM may also be a scheduler's eviction, again and again) a stop counts too."""
    worker, attrs = trial.user_attrs.get("worker", {}), trial.user_attrs
    why = why or f"its worker {worker.get('host', '?')}:{worker.get('pid', '?')} died"
    counts = counts or attrs.get("reruns", 0) >= MAX_RERUNS
    if counts and "retry_of" in attrs:
        say(f"trial {trial.number} (a retry of trial {attrs['retry_of']}): {why}; marked failed, not retried again")
        return
    kept = {k: attrs[k] for k in ("retry_of", "reruns") if k in attrs}  # a retry stays a retry
    more = {"retry_of": trial.number} if counts else {"rerun_of": trial.number, "reruns": attrs.get("reruns", 0) + 1}
    study.enqueue_trial(trial.params, user_attrs={**kept, **more})
    say(f"trial {trial.number}: {why}; marked failed and queued to run again")


def origin(attrs: dict) -> str:
    """Which trials a queued one runs again, for its start line and the report."""
    found = [
        f"{word} of trial {attrs[key]}" for key, word in (("rerun_of", "rerun"), ("retry_of", "retry")) if key in attrs
    ]
    return f" ({', '.join(found)})" if found else ""


def dropped(number: int) -> str:
    return (f"trial {number} was failed by another worker while this one's heartbeat had stopped (paused, stalled or "
            "cut off from the database); its result is dropped")  # fmt: skip


def heartbeat_stopped(study, trial) -> None:
    """Optuna's callback for a trial whose heartbeat is older than the grace period: its worker may be dead, or
    only paused (it then drops the trial when it goes on)."""
    worker = trial.user_attrs.get("worker", {})
    retry(study, trial, f"the heartbeat of its worker {worker.get('host', '?')}:{worker.get('pid', '?')} stopped "
          "(dead, paused, or cut off from the database)")  # fmt: skip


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
                                              **{callback: heartbeat_stopped})  # fmt: skip
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            # Workers started together on an empty database race to create Optuna's tables; the loser retries.
            if attempt == 4:
                raise
            time.sleep(0.5 + attempt)


def make_sampler_and_pruner(setup: Setup, pruner: str):
    import optuna

    # constant_liar: running trials count as bad guesses for now, so parallel workers do not all sample one point.
    sampler = optuna.samplers.TPESampler(multivariate=True, constant_liar=True)
    warmup = setup.report_step(CHECKPOINTS) // 4  # 25% of the (mean) budget
    if pruner == "none":
        return sampler, optuna.pruners.NopPruner()
    if pruner == "median":
        return sampler, optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=warmup)
    threshold = float(pruner.removeprefix("threshold:"))
    side = {"lower": threshold} if setup.direction == "maximize" else {"upper": threshold}
    return sampler, optuna.pruners.ThresholdPruner(**side, n_warmup_steps=warmup)


def open_study(storage, name: str, setup: Setup, enqueue: list[dict], pruner: str, me: dict, remove: str):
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
        stored = stored_setup(study, remove, wait=True)
        mine, theirs = asdict(setup), asdict(stored)
        for key, value in json.loads(json.dumps(mine)).items():  # lists and tuples alike
            if key not in ("baselines", "enqueue") and value != theirs[key]:
                flag = {"envs": "env", "targets": "target", "space": "space (or --grid/--compare)",
                        "references": "reference"}.get(key, key.replace("_", "-"))  # fmt: skip
                fail(f"study {name!r} exists with --{flag} {theirs[key]} (this command: {value}); use another "
                     "--study or the same flags")  # fmt: skip
        # Resumed or joined: its flag sets were enqueued when it was made; one new to it is enqueued now, once.
        known = stored.enqueue or []
        given = zip(setup.enqueue, enqueue, strict=True) if setup.enqueue else []  # --grid, --compare: none
        added = [(flags, params) for flags, params in given if flags not in known]
        for flags, params in added:
            study.enqueue_trial(params, user_attrs={"enqueued": flags})
        if added:
            stored.enqueue = [*known, *(flags for flags, _ in added)]
            study.set_user_attr("config", asdict(stored))
            say(f"--enqueue: {len(added)} flag set(s) new to this study, enqueued: "
                + ", ".join(repr(flags) for flags, _ in added))  # fmt: skip
        return study, stored
    study.set_user_attr("creator", me)  # so that a worker waiting for the configuration sees if this one died
    if setup.baselines is None and setup.references:
        setup.baselines = [random_return(env) for env in setup.envs]
    for params in enqueue:
        study.enqueue_trial(params)
    study.set_user_attr("config", asdict(setup))  # last: the other workers wait for it
    return study, setup


def stored_setup(study, remove: str, wait: bool = False) -> Setup:
    """The study's configuration; with `wait`, for up to 30 s while its creator writes it. A study left without
    one (its creator died first, or another tool made it) is refused with the command that removes it."""
    deadline = time.time() + (30 if wait else 0)
    while "config" not in study.user_attrs:
        creator = study.user_attrs.get("creator")
        if creator and creator["host"] == socket.gethostname() and not alive(creator["pid"], creator["start"]):
            why = f"its creating worker {creator['host']}:{creator['pid']} died before storing it"
            break  # no point waiting
        if time.time() >= deadline:
            why = f"{'none after 30 s: ' if wait else ''}its creator died before storing it, or another tool made it"
            break
        time.sleep(0.5)
    else:
        return Setup(**study.user_attrs["config"])
    fail(f"study {study.study_name!r} has no tune.py configuration ({why}): remove it with `{remove}` and run "
         "this command again")  # fmt: skip


def delete_study(storage, name: str, label: str) -> None:
    """--delete-study: remove a study left without its configuration (not one that has it, nor one being made)."""
    import optuna

    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        fail(f"no study {name!r} in {label}")
    attrs, trials = study.user_attrs, study.get_trials(deepcopy=False)
    if "config" in attrs:
        fail(f"study {name!r} has its configuration and {len(trials)} trials: --delete-study removes only a study "
             "left without one (optuna delete-study removes any)")  # fmt: skip
    creator = attrs.get("creator")
    if creator and creator["host"] == socket.gethostname() and alive(creator["pid"], creator["start"]):
        fail(f"study {name!r} is being created by the worker with pid {creator['pid']}: it is not left over")
    optuna.delete_study(study_name=name, storage=storage)
    say(f"study {name!r} removed from {label} (it held {len(trials)} trials)")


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

    def __init__(self, command: list[str], label: str, budget: int, target: float | None, limit_s: float):
        self.command, self.label, self.budget, self.target, self.limit_s = command, label, budget, target, limit_s
        self.log_dir = tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}_")
        argv = [sys.executable, os.path.join(ROOT, command[1]), *command[2:], "--log-dir", self.log_dir]
        self.output = None
        try:
            self.output = open(os.path.join(self.log_dir, "output.txt"), "w")
            self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=self.output, stderr=subprocess.STDOUT, env=run_env(),
                                         start_new_session=True, preexec_fn=die_with_parent(os.getpid()))  # fmt: skip
        except BaseException:  # no process (too many open files, a missing interpreter): no directory either
            if self.output is not None:
                self.output.close()
            shutil.rmtree(self.log_dir, ignore_errors=True)
            raise
        self.steps: list[int] = []  # global step at the end of each episode
        self.returns: list[float] = []
        self.solved_at: int | None = None  # first step at which the last TARGET_WINDOW returns reach the target
        self.returncode: int | None = None
        self.killed = False
        self.paused = False  # stopped (SIGSTOP) at a checkpoint, waiting for its trial's other runs
        # Time spent running, pauses left out; monotonic: a suspended machine's sleep does not count either.
        self._ran_s, self._since = 0.0, time.monotonic()
        self._csv, self._offset, self._partial = None, 0, ""
        self._tail: str | None = None  # the end of the run's output, kept when its directory is removed

    def checkpoint_step(self, checkpoint: int) -> int:
        """The env step of checkpoint 1..9 in this run: that fraction of its own budget."""
        return self.budget * checkpoint // CHECKPOINTS

    def running_s(self) -> float:
        return self._ran_s + (0.0 if self.paused else time.monotonic() - self._since)

    def hung(self) -> bool:
        return self.returncode is None and self.running_s() > self.limit_s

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
        self._ran_s, self.paused = self.running_s(), True

    def resume(self) -> None:
        self.signal(signal.SIGCONT)
        self._since, self.paused = time.monotonic(), False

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
        remove its directory. Once: a trial dropped while it ends may close it again."""
        if self._tail is not None:
            return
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

    def __init__(self, trial, setup: Setup, worker: dict, run_timeout: float | None):
        self.trial, self.setup, self.run_timeout = trial, setup, run_timeout
        self.flags = fit_minibatches([f for p in setup.params for f in p.flags(p.suggest(trial))])
        self.jobs = [(e, s) for e in range(len(setup.envs)) for s in range(1, setup.seeds + 1)]
        self.commands = [setup.command(e, s, self.flags) for e, s in self.jobs]
        self.runs: list[Run] = []  # started so far, in the order of self.jobs
        self.reported = 0  # checkpoints done
        self.pruned_at: tuple[int, float] | None = None  # (step, value) of the checkpoint that pruned it
        self.failure: str | None = None  # why it failed, once it has
        self.outcome: str | None = None  # 'complete', 'pruned' or 'failed', once found
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("flags", shlex.join(self.flags))
        trial.set_user_attr("commands", [shlex.join(c) for c in self.commands])  # no --log-dir, no password

    def pending(self) -> bool:
        return len(self.runs) < len(self.jobs)

    def running(self) -> int:
        return sum(r.returncode is None and not r.paused for r in self.runs)

    def checkpoint(self) -> int | None:
        """The next checkpoint to report, 1..9; None once all are."""
        return self.reported + 1 if self.reported < CHECKPOINTS - 1 else None

    def may_resume(self) -> list[Run]:
        """Paused runs that are behind the next checkpoint, so may go on."""
        k = self.checkpoint()
        return [r for r in self.runs if r.paused and (k is None or not r.reached(r.checkpoint_step(k)))]

    def hold(self) -> None:
        """Pause the runs that have passed the next checkpoint if a run behind it is waiting for a slot."""
        k = self.checkpoint()
        if k is not None and (self.pending() or self.may_resume()):
            for r in self.runs:
                if r.returncode is None and not r.paused and r.reached(r.checkpoint_step(k)):
                    r.pause()

    def start_next(self) -> Run:
        env_index, seed = self.jobs[len(self.runs)]
        target = self.setup.targets[env_index] if self.setup.targets else None
        budget = self.setup.budget(env_index)
        limit = self.run_timeout or RUN_GRACE_S + budget / SLOWEST_STEPS_PER_S
        label = f"{self.setup.envs[env_index]} seed {seed}"
        run = Run(self.commands[len(self.runs)], label, budget, target, limit)
        self.runs.append(run)
        say(f"trial {self.trial.number}: {label} started (pid {run.proc.pid})")
        return run

    def value(self, checkpoint: int | None = None) -> float:
        """The objective over all runs, from their episodes up to a checkpoint (None: all of them)."""
        started = zip(self.jobs, self.runs, strict=False)  # the runs started so far: the first jobs
        scores = [self.setup.run_score(e, *run.episodes_until(checkpoint and run.checkpoint_step(checkpoint)))
                  for (e, _), run in started]  # fmt: skip
        return sum(scores) / len(scores) if scores and not any(math.isnan(s) for s in scores) else math.nan

    def poll(self) -> str | None:
        """Read the runs, report the checkpoints every run has passed; 'pruned', 'failed' (with self.failure),
        'complete' or None. Storage errors propagate (UpdateFinishedTrialError: another worker failed it); an
        outcome, once found, stays, for the worker to store again after a storage error."""
        if self.outcome is None:
            self.outcome = self.read()
        return self.outcome

    def read(self) -> str | None:
        for run in self.runs:
            if run.returncode is None:
                run.poll()
                if run.returncode is not None and run.error():
                    self.failure = f"{run.label}: {run.error()}"
                    return "failed"
                if run.hung():
                    self.failure = (f"{run.label} ran past the run time limit, {run.limit_s:g} s (--run-timeout), "
                                    "and is taken as hung")  # fmt: skip
                    return "failed"
        while (k := self.checkpoint()) is not None:
            if self.pending() or not all(run.reached(run.checkpoint_step(k)) for run in self.runs):
                break
            value, step = self.value(k), self.setup.report_step(k)
            if not math.isnan(value):  # NaN: no episode has ended yet in some run
                self.trial.report(value, step)  # (a storage error here: reported again on the next poll)
                if self.trial.should_prune():
                    self.pruned_at = (step, value)
                    return "pruned"
            self.reported += 1
        if not self.pending() and all(r.returncode is not None for r in self.runs):
            if math.isnan(self.value()):
                empty = [r.label for r in self.runs if not r.returns]
                self.failure = (f"no episode ended in {', '.join(empty)}: the objective is NaN (raise "
                                "--total-timesteps, or shorten the env's episodes)")  # fmt: skip
                return "failed"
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


class Stop(Exception):
    """Trials keep failing: the worker stops (exit 1)."""


class DatabaseLost(Stop):
    """The database stayed unreachable for OUTAGE_LIMIT_S: the worker stops (exit 1)."""


def outage(error: BaseException | None) -> bool:
    """Is this a lost connection to the database (server down or restarting, network cut), anywhere in the chain
    of causes? Optuna wraps SQLAlchemy's errors in StorageInternalError."""
    import sqlalchemy.exc

    while error is not None:
        if isinstance(error, (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError)):
            return True
        if getattr(error, "connection_invalidated", False):
            return True
        error = error.__cause__ or error.__context__
    return False


def worker_identity() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": process_start(os.getpid())}


class Worker:
    """Keeps `slots` runs going until the study has `trials` finished (complete or pruned) trials. A new trial
    starts only while finished + running trials (any worker's) are fewer: at most one per worker over.

    One pass of the loop: heartbeats, then each trial's runs read (a trial may end: finish, or drop it if another
    worker failed it meanwhile), then the free slots filled. Whatever ends the loop, `abandon` leaves nothing
    behind: runs killed, their directories removed, the running trials failed and queued again."""

    def __init__(self, study, storage, setup: Setup, trials: int, slots: int, heartbeat: int,
                 run_timeout: float | None, me: dict):  # fmt: skip
        import optuna

        self.study, self.storage, self.setup, self.trials, self.slots = study, storage, setup, trials, slots
        self.heartbeat, self.run_timeout, self.me = heartbeat, run_timeout, me
        self.database = isinstance(storage, optuna.storages.RDBStorage)
        self.active: list[TrialRun] = []
        self.beats: dict[int, float] = {}  # trial number -> when this worker last recorded its heartbeat
        self.failures_in_row, self.next_check, self.waiting_said = 0, 0.0, False
        self.stopping = False  # a Ctrl-C or SIGTERM came: stop at the next step
        self.suspending = self.in_suspend = False  # a Ctrl-Z came: pause the runs and stop at the next step
        self.outage_since: float | None = None  # when the database became unreachable, while it is

    def run(self) -> None:
        previous = {sig: signal.signal(sig, self.stop_soon) for sig in (signal.SIGINT, signal.SIGTERM)}
        previous[signal.SIGTSTP] = signal.signal(signal.SIGTSTP, self.suspend_soon)
        try:
            remove_dead_run_dirs()
            reap_dead_workers(self.study, self.storage, self.me)
            while True:
                self.check_stop()
                try:
                    self.beat()
                    self.poll_trials()
                    self.fill_slots()
                    done = self.done()
                except Exception as e:
                    if not (self.database and outage(e)):
                        raise
                    self.database_lost(e)
                    time.sleep(OUTAGE_POLL_S)
                    continue
                if self.outage_since is not None:
                    say(f"database reachable again after {time.monotonic() - self.outage_since:.0f} s")
                    self.outage_since = None
                if done:
                    return
                time.sleep(POLL_S)
                self.check_stop()
        finally:
            try:
                self.abandon(sys.exc_info()[1])
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    def database_lost(self, error: BaseException) -> None:
        """A lost database: the runs go on (they need none), the worker tries again every OUTAGE_POLL_S seconds and
        says so once; back within the heartbeat's grace period, nothing is lost. After OUTAGE_LIMIT_S it stops."""
        cause = error
        while cause.__cause__ is not None:
            cause = cause.__cause__
        text = mask(str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__)
        if self.outage_since is None:
            self.outage_since = time.monotonic()
            say(f"database unreachable ({text}); the runs go on, trying again every {OUTAGE_POLL_S:g} s")
        elif time.monotonic() - self.outage_since > OUTAGE_LIMIT_S:
            raise DatabaseLost(f"the database was unreachable for {OUTAGE_LIMIT_S:g} s, the last error: {text}")

    def stop_soon(self, signum, frame) -> None:
        """Ctrl-C, SIGTERM: stop between two steps, not in the middle of starting a run (which would leave its
        directory or its process unknown to the worker); a second one ends the worker at once."""
        if self.stopping:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        self.stopping = True

    def suspend_soon(self, signum, frame) -> None:
        """Ctrl-Z: suspend at the next step, with the runs; a second one (the worker is busy: a slow storage call)
        stops the worker at once, the runs going on."""
        if self.suspending and not self.in_suspend:  # (in suspend(), the worker is about to stop anyway)
            os.kill(os.getpid(), signal.SIGSTOP)
        self.suspending = True

    def check_stop(self) -> None:
        if self.stopping:
            raise KeyboardInterrupt
        if self.suspending:
            self.suspend()

    def suspend(self) -> None:
        """Ctrl-Z: the runs have their own sessions (so that a Ctrl-C reaches only the worker), out of the terminal's
        reach: pause them, stop, and on `fg` (SIGCONT) continue them. Paused, they do not count towards
        --run-timeout; with a database, a stop past twice the heartbeat loses the trials (dropped on `fg`)."""
        self.in_suspend = True
        runs = [r for tr in self.active for r in tr.runs if r.returncode is None and not r.paused]
        for run in runs:
            run.pause()
        say(f"suspended with its {len(runs)} running runs; `fg` (or SIGCONT) continues")
        os.kill(os.getpid(), signal.SIGSTOP)  # not SIGTSTP again: that one is dropped in an orphaned process group
        self.suspending = self.in_suspend = False  # after the stop: a second Ctrl-Z before it is one stop, not two
        for run in runs:
            run.resume()
        say("continued")

    def counts(self) -> tuple[int, int]:
        from optuna.trial import TrialState

        states = [t.state for t in self.study.get_trials(deepcopy=False)]
        return states.count(TrialState.COMPLETE) + states.count(TrialState.PRUNED), states.count(TrialState.RUNNING)

    def beat(self) -> None:
        """Database: each running trial's heartbeat every --heartbeat seconds (what study.optimize's thread does).
        A trial that is no longer running was failed by another worker while this one's beat had stopped: it is
        dropped here, before its next run could start."""
        from optuna.trial import TrialState

        for tr in list(self.active) if self.database else []:
            if time.time() - self.beats[tr.trial.number] >= self.heartbeat:
                if self.storage.get_trial(tr.trial._trial_id).state != TrialState.RUNNING:
                    self.drop(tr)
                    continue
                self.storage.record_heartbeat(tr.trial._trial_id)
                self.beats[tr.trial.number] = time.time()

    def poll_trials(self) -> None:
        import optuna

        for tr in list(self.active):
            try:
                outcome = tr.poll()
                if outcome:
                    self.finish(tr, outcome)
            except optuna.exceptions.UpdateFinishedTrialError:
                self.drop(tr)

    def fill_slots(self) -> None:
        """Paused runs that may go on first, then the started trials' next runs, then a new trial."""
        free = self.slots - sum(tr.running() for tr in self.active)
        while free > 0:
            paused = next((r for t in self.active for r in t.may_resume()), None)
            if paused is not None:
                paused.resume()
            else:
                tr = next((t for t in self.active if t.pending()), None) or self.new_trial()
                if tr is None:
                    return
                tr.start_next()
            free -= 1

    def new_trial(self) -> TrialRun | None:
        """A trial, if the study needs one (asked at most every 5 s once it did not), after failing the dead
        workers' trials (they may be run again first)."""
        import optuna
        from optuna.trial import TrialState

        if time.time() < self.next_check:
            return None
        reap_dead_workers(self.study, self.storage, self.me)
        remove_dead_run_dirs()
        finished, running = self.counts()
        if finished + running >= self.trials:
            self.next_check = time.time() + 5
            return None
        trial = self.study.ask()
        if self.database:  # at once, or a trial whose worker dies now goes unseen
            self.storage.record_heartbeat(trial._trial_id)
            self.beats[trial.number] = time.time()
        try:
            tr = TrialRun(trial, self.setup, self.me, self.run_timeout)
        except optuna.exceptions.UpdateFinishedTrialError:  # paused between ask() and its first attribute
            say(dropped(trial.number))
            return None
        except BaseException:
            with contextlib.suppress(Exception):  # its flags could not be made: failed, not worth a retry
                self.study.tell(trial, state=TrialState.FAIL)
            raise
        self.active.append(tr)
        say(f"trial {trial.number} started{origin(trial.user_attrs)}: {shlex.join(tr.flags) or '(defaults)'}")
        return tr

    def finish(self, tr: TrialRun, outcome: str) -> None:
        """Store a trial's outcome and its runs' results; three failures in a row stop the worker."""
        from optuna.trial import TrialState

        tr.close(kill=outcome != "complete")  # a complete trial's runs have all ended
        results = tr.results()
        tr.trial.set_user_attr("runs", results)
        tr.trial.set_user_attr("env_steps", sum(r["env_steps"] for r in results))
        if outcome == "complete":
            value = tr.value()
            self.tell(tr, TrialState.COMPLETE, value)
            best = self.study.best_trial
            per_run = ", ".join(f"{r['score']:.4g}" for r in results)
            say(f"trial {tr.trial.number} complete: {value:.4g} (per run {per_run}); best: trial {best.number}, "
                f"{best.value:.4g} [{self.counts()[0]}/{self.trials} finished]")  # fmt: skip
        elif outcome == "pruned":
            self.tell(tr, TrialState.PRUNED)
            step, value = tr.pruned_at
            say(f"trial {tr.trial.number} pruned at step {step:,}: {value:.4g}; its runs are stopped "
                f"[{self.counts()[0]}/{self.trials} finished]")  # fmt: skip
        else:
            tr.trial.set_user_attr("error", tr.failure)
            self.tell(tr, TrialState.FAIL)
            say(f"trial {tr.trial.number} failed: {tr.failure}")
        self.failures_in_row = self.failures_in_row + 1 if outcome == "failed" else 0
        if self.failures_in_row >= 3:
            raise Stop(f"3 trials in a row failed, the last with: {tr.failure}")

    def tell(self, tr: TrialRun, state, value: float | None = None) -> None:
        """study.tell; a trial another worker has failed meanwhile raises UpdateFinishedTrialError, as its
        attributes do. Told, it is no longer this worker's to abandon."""
        import optuna

        told = self.study.tell(tr.trial, value, state=state, skip_if_finished=True)
        self.active.remove(tr)
        if told.state != state:
            raise optuna.exceptions.UpdateFinishedTrialError(f"trial {tr.trial.number} is {told.state.name}")

    def drop(self, tr: TrialRun) -> None:
        """Another worker failed this trial and queued it again: this one's heartbeat had stopped (it was paused,
        or cut off from the database) for longer than the grace period."""
        if tr in self.active:
            self.active.remove(tr)
        tr.close(kill=True)
        say(dropped(tr.trial.number))

    def done(self) -> bool:
        if self.active:
            return False
        finished, running = self.counts()
        if finished >= self.trials:
            say(f"study {self.study.study_name!r}: {finished} finished trials of {self.trials}; this worker is done")
            return True
        if not self.waiting_said:
            say(f"{finished} of {self.trials} trials finished, {running} running elsewhere: waiting for them")
            self.waiting_said = True
        return False

    def abandon(self, error: BaseException | None) -> None:
        """The loop ended (Ctrl-C, SIGTERM, failures, any error): kill the runs, remove their directories, fail
        the running trials and queue them again. A Ctrl-C or SIGTERM now ends the worker at once."""
        import optuna
        from optuna.trial import TrialState

        if not self.active:
            return
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        why = {KeyboardInterrupt: "its worker was stopped", Stop: "its worker stopped after 3 failed trials",
               DatabaseLost: "its worker lost the database"}.get(
            type(error), f"its worker stopped on an error ({type(error).__name__})")  # fmt: skip
        for tr in self.active:
            tr.close(kill=True)
        for tr in self.active:
            try:
                self.study.tell(tr.trial, state=TrialState.FAIL)
                frozen = next(t for t in self.study.get_trials(deepcopy=False) if t.number == tr.trial.number)
                retry(self.study, frozen, why, counts=not isinstance(error, KeyboardInterrupt))
            except (ValueError, optuna.exceptions.UpdateFinishedTrialError):
                pass  # already failed by another worker, which queued it again
            except Exception as e:  # the storage itself may be what failed
                say(f"trial {tr.trial.number}: could not be marked failed ({type(e).__name__}); the heartbeat or the "
                    "journal's dead-pid check will")  # fmt: skip
        self.active = []


# %% The report


def write_report(study, setup: Setup, label: str, out_dir: str) -> str:
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    by_state = {s: [t for t in trials if t.state == s] for s in TrialState}
    complete, pruned = by_state[TrialState.COMPLETE], by_state[TrialState.PRUNED]
    failed = by_state[TrialState.FAIL]
    best = sorted(complete, key=lambda t: t.value, reverse=setup.direction == "maximize")[:5]
    steps = lambda ts: sum(t.user_attrs.get("env_steps", 0) for t in ts)  # noqa: E731
    unpruned = len(pruned) * setup.seeds * sum(setup.budget(e) for e in range(len(setup.envs)))
    lines = [f"# Study `{study.study_name}`", "",
             f"`{setup.script}` on {', '.join(setup.envs)}, {setup.budgets_text()} env steps a run, seeds "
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
        note = origin(t.user_attrs).replace(" of trial ", " of ")
        lines.append(f"| {t.number}{note} | {t.state.name.lower()} | {value} | {t.user_attrs.get('env_steps', 0):,} | "
                     f"`{t.user_attrs.get('flags', '') or '(defaults)'}` |")  # fmt: skip
    lines += ["", "## Parameter importances", "", *importance_lines(study, len(complete))]
    lines += ["", "## Intermediate values", "", *intermediate_lines(trials)]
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


def importance_lines(study, complete: int) -> list[str]:
    """Optuna's parameter importances (PED-ANOVA, its default) over the complete trials, where there are enough."""
    import optuna

    if complete < IMPORTANCE_MIN_TRIALS:
        return [f"Too few complete trials to rank the parameters ({complete}; at least {IMPORTANCE_MIN_TRIALS})."]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "too few trials" and experimental warnings: the table says so itself
            # PED-ANOVA by name: Optuna 4's default, fANOVA, needs scikit-learn
            evaluator = optuna.importance.PedAnovaImportanceEvaluator()
            importances = optuna.importance.get_param_importances(study, evaluator=evaluator)
    except (RuntimeError, ValueError) as e:
        return [f"Parameter importances could not be computed: {e}"]
    lines = ["How much each parameter decides whether a complete trial is among the best 10% "
             "(`optuna.importance.get_param_importances`, PED-ANOVA; they sum to 1; with fewer than 50 complete "
             "trials the best 10% are a handful: a hint, not a measurement).", "",
             "| parameter | importance |", "|---|---|"]  # fmt: skip
    return lines + [f"| {name} | {value:.3f} |" for name, value in importances.items()]


def intermediate_lines(trials) -> list[str]:
    """What the pruner saw: each trial's objective at each checkpoint it reported."""
    steps = sorted({step for t in trials for step in t.intermediate_values})
    if not steps:
        return ["No trial reported a checkpoint (no run had ended an episode by one)."]
    lines = ["The objective at each checkpoint (env steps; with several budgets, that fraction of the mean "
             "budget); a pruned trial's row ends where it was pruned.", "",
             "| trial | state | " + " | ".join(f"{s:,}" for s in steps) + " |",
             "|---|---|" + "---|" * len(steps)]  # fmt: skip
    for t in trials:
        if t.intermediate_values:
            cells = [f"{t.intermediate_values[s]:.4g}" if s in t.intermediate_values else "" for s in steps]
            lines.append(f"| {t.number} | {t.state.name.lower()} | " + " | ".join(cells) + " |")
    return lines


def per_run_text(setup: Setup, run: dict) -> str:
    if setup.targets:
        return f"{run['solved_at']:,} steps" if run["solved_at"] is not None else "never"
    return f"{run['last100']:.2f}"


def plot(study, setup: Setup, path: str) -> str:
    """Left: the objective per trial (pruned trials at their last reported value) and the best so far. Right: the
    intermediate values, what the pruner compared."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    fig, (ax, curves) = plt.subplots(1, 2, figsize=(13, 4.5))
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
    objective = "env steps to target, lower is better" if setup.targets else "higher is better"
    ax.set_xlabel("trial")
    ax.set_ylabel(f"objective ({objective})")
    ax.set_title(f"{study.study_name}: {setup.script} on {', '.join(setup.envs)}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    for t in done + cut:
        steps = sorted(t.intermediate_values)
        style = {"color": "C0", "alpha": 0.6} if t.state == TrialState.COMPLETE else {"color": "gray", "ls": "--"}
        curves.plot(steps, [t.intermediate_values[s] for s in steps], marker=".", lw=1, **style)
    curves.set_xlabel("env steps (checkpoint)")
    curves.set_ylabel("objective so far")
    curves.set_title("intermediate values: complete (blue), pruned (gray, dashed)", fontsize=10)
    curves.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# %% Command line


def resolve(opts: argparse.Namespace) -> tuple[Setup, list[dict]]:
    """Check everything the command says before anything runs; the study's setup and the trials to enqueue."""
    enqueue: list[dict] = []
    if opts.grid:
        if opts.script or opts.env or opts.target or opts.space or opts.fixed or opts.compare or opts.enqueue:
            fail("--grid report sets --script, --env, --target, --space, --fixed and the trials itself")
        fixed, budget, grid_space, enqueue = report_grid()
        opts.script, opts.env, opts.target, opts.fixed = "ppo_discrete.py", ["CartPole-v1"], [500.0], shlex.join(fixed)
        opts.total_timesteps = opts.total_timesteps or [budget]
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
    budgets = opts.total_timesteps or [100_000]
    if len(budgets) not in (1, len(opts.env)):
        fail(f"--total-timesteps takes one value, or one per --env ({len(opts.env)}), got {len(budgets)}")
    if opts.seeds < 1 or opts.workers < 1 or (opts.trials is not None and opts.trials < 0) or opts.heartbeat < 1:
        fail("--seeds, --workers and --heartbeat must be >= 1 and --trials >= 0")
    if opts.run_timeout is not None and not opts.run_timeout > 0:
        fail("--run-timeout must be > 0 seconds")
    if min(budgets) < CHECKPOINTS:
        fail(f"--total-timesteps must be at least {CHECKPOINTS}")
    budget = budgets[0] if len(set(budgets)) == 1 else budgets  # one for all is stored as one number
    if opts.no_prune or opts.grid or opts.compare:  # a grid or a comparison is an experiment, not a search
        opts.pruner = "none"
    if not re.fullmatch(r"median|none|threshold:[-+]?[\d.]+(e[-+]?\d+)?", opts.pruner):
        fail(f"--pruner {opts.pruner!r}: use median, none or threshold:X")

    if opts.compare:
        if opts.space or opts.enqueue:
            fail("--compare goes with neither --space nor --enqueue: its flag sets are the trials")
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
    if len(largest) == 2 and largest["num-envs"] * largest["num-steps"] > min(budgets):
        fail(f"--total-timesteps {min(budgets)} is less than the largest rollout the space can sample, "
             f"{largest['num-envs']} x {largest['num-steps']}: raise it, or narrow --space")  # fmt: skip

    references = None
    if len(opts.env) > 1 and not opts.target:
        references = opts.reference or [gym.spec(e).reward_threshold for e in opts.env]
        if None in references:
            missing = opts.env[references.index(None)]
            fail(f"{missing} has no reward_threshold to normalize its return by: give --reference, one per --env")
    if opts.enqueue:
        defaults = script_defaults(opts.script)
        enqueue = [enqueued_params(flag_set, params, defaults) for flag_set in opts.enqueue]
    setup = Setup(opts.script, list(opts.env), opts.target, budget, opts.seeds,
                  [[p.name, p.kind, list(p.args)] for p in params], shlex.join(fixed), references,
                  enqueue=opts.enqueue)  # fmt: skip
    return setup, enqueue


def interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM stops a worker as Ctrl-C does


def main() -> None:
    opts = parse_args()
    setup, enqueue = (None, []) if (opts.report or opts.delete_study) and not opts.script else resolve(opts)
    if setup is None and not opts.study:
        fail(f"{'--report' if opts.report else '--delete-study'} needs --study (or the study's --script and --env)")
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
    if (opts.report or opts.delete_study) and "://" not in storage_spec and not os.path.exists(storage_spec):
        fail(f"no journal file {label}: give the study's --storage")
    # The command that removes a study left without its configuration ($TUNE_STORAGE, if used, stays as it is).
    storage_flag = ["--storage", storage_label(opts.storage)] if opts.storage else []
    remove = shlex.join(["python", "benchmark/tune.py", "--study", name, *storage_flag, "--delete-study"])

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
    # We record heartbeats ourselves (see Worker.beat); Optuna warns about them outside Study.optimize.
    warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")
    try:
        storage = open_storage(storage_spec, opts.heartbeat)
    except Exception as e:
        fail(f"cannot open storage {label}: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}")

    if opts.delete_study:
        delete_study(storage, name, label)
        return
    if opts.report:
        try:
            study = optuna.load_study(study_name=name, storage=storage)
        except KeyError:
            names = optuna.get_all_study_names(storage)
            fail(f"no study {name!r} in {label}" + (f" (it has {', '.join(names)})" if names else ""))
        path = write_report(study, stored_setup(study, remove), label, opts.out)
        with open(path) as f:
            say(f.read())
        say(f"written: {path} and its .png")
        return

    me = worker_identity()
    study, setup = open_study(storage, name, setup, enqueue, opts.pruner, me, remove)
    signal.signal(signal.SIGTERM, interrupt)
    say(f"study {name!r} in {label}, {setup.script} on {', '.join(setup.envs)}: {setup.describe()}")
    trials = opts.trials if opts.trials is not None else (len(enqueue) if opts.grid or opts.compare else 20)
    try:
        Worker(study, storage, setup, trials, opts.workers, opts.heartbeat, opts.run_timeout, me).run()
    except KeyboardInterrupt:
        say("interrupted")
        sys.exit(130)
    except Stop as e:
        fail(str(e), code=1)
    except Exception as e:  # cleaned up by Worker.run: one line, where it happened, no traceback
        where = traceback.extract_tb(e.__traceback__)[-1]
        text = (str(e).strip().splitlines() or [""])[0]
        fail(f"{type(e).__name__}{': ' + text if text else ''} (at {os.path.basename(where.filename)}:"
             f"{where.lineno}); this worker stopped", code=1)  # fmt: skip


if __name__ == "__main__":
    main()
