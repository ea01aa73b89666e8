"""The command line: its flags, every check of what it says before anything runs, then one of a worker, a
report or the removal of a study left without its configuration."""

import argparse
import os
import re
import shlex
import signal
import sys
import traceback

from .common import RESULTS, OneLineErrorParser, fail, optuna, say
from .objective import CHECKPOINTS, Setup, report_grid
from .report import write_report
from .space import (
    DEFAULT_SPACES,
    OWN_FLAGS,
    Param,
    enqueued_params,
    parse_param,
    script_defaults,
    script_flags,
    unset_defaults,
)
from .studies import connect, delete_study, open_study, storage_label, stored_setup, worker_identity
from .trial import RUN_GRACE_S, SLOWEST_STEPS_PER_S
from .worker import Stop, Worker

SCRIPTS = ("ppo_discrete.py", "ppo_continuous.py")
DESCRIPTION = (
    "Multi-seed hyperparameter search for the two PPO scripts on Optuna: one laptop, or many machines on one study."
)
SPACE_KINDS = """--space kinds: float:LO:HI, loguniform:LO:HI, int:LO:HI (ends included), choice:A,B,C, bool, and
  log1m:LO:HI (HI < 1) for discounts: 1 - value is log-uniform (gamma=log1m:0.98:0.9995 is as likely
  between 0.98 and 0.995 as between 0.995 and 0.9995); Optuna's parameter is 1-gamma
default search spaces:
"""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    spaces = [f"  {script}:\n    " + "\n    ".join(space) for script, space in DEFAULT_SPACES.items()]
    epilog = SPACE_KINDS + "\n".join(spaces)
    formatter = argparse.RawDescriptionHelpFormatter
    parser = OneLineErrorParser(description=DESCRIPTION, formatter_class=formatter, epilog=epilog)
    add_study_flags(parser.add_argument_group("the study (stored with it; every worker of a study must give the same)"))
    add_worker_flags(parser.add_argument_group("this worker"))
    return parser.parse_args(argv)


def add_study_flags(study) -> None:
    study.add_argument("--script", help=f"the training script: {' or '.join(SCRIPTS)}")
    study.add_argument("--env", nargs="+", help="Gymnasium env id(s); several: one flag set for all of them")
    study.add_argument("--target", type=float, nargs="+", help="per env: minimize env steps to R20 >= this")
    budgets = "budget of each run in env steps, one for all envs or one per --env (default 100000)"
    study.add_argument("--total-timesteps", type=int, nargs="+", help=budgets)
    study.add_argument("--seeds", type=int, default=3, help="seeds 1..N per trial (default 3)")
    space = (
        "flags to search, `flag=kind:args` (see below); `default` is the script's own space; left out: the script's "
        "default space"
    )
    study.add_argument("--space", nargs="+", metavar="SPEC", help=space)
    fixed = 'flags for every run, e.g. "--activation relu" (one flag with no value: --fixed=--no-anneal-lr)'
    study.add_argument("--fixed", default="", help=fixed)
    reference = (
        "per env, several --env without --target: the return that normalizes to 1 (default: gymnasium's "
        "reward_threshold)"
    )
    study.add_argument("--reference", type=float, nargs="+", help=reference)
    study.add_argument("--grid", choices=["report"], help="enqueue the report's CartPole grid (Tables 1-2)")
    study.add_argument("--compare", nargs="+", metavar="FLAGS", help='fixed flag sets as trials ("": defaults)')
    enqueue = (
        'flag sets run first, then the search goes on ("": the defaults; flags left out take the script\'s '
        "defaults); each flag must be searched, a number outside its range is moved to the nearest end"
    )
    study.add_argument("--enqueue", nargs="+", metavar="FLAGS", help=enqueue)


def add_worker_flags(run) -> None:
    run.add_argument("--study", help="study name (default: <script>-<env>, or report-grid)")
    storage = (
        "journal file or database URL (default: $TUNE_STORAGE, else benchmark/results/tune/<study>.journal); a "
        "password may come from $PGPASSWORD"
    )
    run.add_argument("--storage", help=storage)
    trials = "finished (complete or pruned) trials the study stops at (default 20; with --grid or --compare: one per "
    run.add_argument("--trials", type=int, help=trials + "flag set)")
    run.add_argument("--workers", type=int, default=1, help="training processes at once (default 1)")
    pruner = "median (default), none, or threshold:X (prune what is worse than X at a checkpoint)"
    run.add_argument("--pruner", default="median", help=pruner)
    run.add_argument("--no-prune", action="store_true", help="same as --pruner none")
    heartbeat = "database: seconds between heartbeats; a trial silent for twice that is failed and retried (default 60)"
    run.add_argument("--heartbeat", type=int, default=60, help=heartbeat)
    timeout = (
        "a run still going after this long (not counting its pauses) is taken as hung and fails its trial "
        f"(default {RUN_GRACE_S} s + its budget at {SLOWEST_STEPS_PER_S} env steps a second)"
    )
    run.add_argument("--run-timeout", type=float, metavar="SECONDS", help=timeout)
    mix = (
        "join a study although the script's defaults (of the flags neither searched nor fixed) have changed since "
        "it began: this worker's trials run today's"
    )
    run.add_argument("--mix-defaults", action="store_true", help=mix)
    run.add_argument("--report", action="store_true", help="write <study>.md and <study>.png and print the table")
    run.add_argument("--out", default=RESULTS, help="where --report writes (default benchmark/results/tune)")
    delete = "remove a study left without its configuration (its creating worker died first)"
    run.add_argument("--delete-study", action="store_true", help=delete)


# %% Checking the command


def resolve(opts: argparse.Namespace) -> tuple[Setup, list[dict]]:
    """Check everything the command says before anything runs; the study's setup and the trials to enqueue."""
    grid_space, enqueue = take_grid(opts) if opts.grid else (None, [])
    check_script_and_envs(opts)
    budgets = check_numbers(opts)
    if opts.compare:
        if opts.space or opts.enqueue:
            fail("--compare goes with neither --space nor --enqueue: its flag sets are the trials")
        params, enqueue = [Param("flags", "choice", tuple(opts.compare))], [{"flags": s} for s in opts.compare]
    elif opts.grid:
        params = [Param(name, kind, tuple(args)) for name, kind, args in grid_space]
    else:
        params = space_params(opts.space, opts.script)
    try:
        fixed = shlex.split(opts.fixed)
    except ValueError as e:
        fail(f"--fixed: {e}")
    defaults = script_defaults(opts.script)
    check_flags(opts, params, fixed, script_flags(defaults) | {"hidden-width"})
    check_rollout(params, fixed, min(budgets))
    if opts.enqueue:
        enqueue = [enqueued_params(flag_set, params, defaults) for flag_set in opts.enqueue]
    setup = Setup(
        opts.script,
        list(opts.env),
        opts.target,
        budgets[0] if len(set(budgets)) == 1 else budgets,  # one for all is stored as one number
        opts.seeds,
        [[p.name, p.kind, list(p.args)] for p in params],
        shlex.join(fixed),
        references(opts),
        enqueue=opts.enqueue,
        defaults=unset_defaults(defaults, params, fixed),
    )
    return setup, enqueue


def take_grid(opts: argparse.Namespace) -> tuple[list[list], list[dict]]:
    """--grid report: the script, env, target, fixed flags and trials are the report's."""
    if opts.script or opts.env or opts.target or opts.space or opts.fixed or opts.compare or opts.enqueue:
        fail("--grid report sets --script, --env, --target, --space, --fixed and the trials itself")
    fixed, budget, grid_space, enqueue = report_grid()
    opts.script, opts.env, opts.target, opts.fixed = "ppo_discrete.py", ["CartPole-v1"], [500.0], shlex.join(fixed)
    opts.total_timesteps = opts.total_timesteps or [budget]
    return grid_space, enqueue


def check_script_and_envs(opts: argparse.Namespace) -> None:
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


def check_numbers(opts: argparse.Namespace) -> list[int]:
    """The per-env lists, the counts, the timeout and the pruner; the budgets, one or one per env."""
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
    if opts.no_prune or opts.grid or opts.compare:  # a grid or a comparison is an experiment, not a search
        opts.pruner = "none"
    if not re.fullmatch(r"median|none|threshold:[-+]?[\d.]+(e[-+]?\d+)?", opts.pruner):
        fail(f"--pruner {opts.pruner!r}: use median, none or threshold:X")
    return budgets


def space_params(space: list[str] | None, script: str) -> list[Param]:
    """--space as parameters; `default` (or no --space) is the script's default space; a later entry overrides."""
    specs = [s for item in space or ["default"] for s in (DEFAULT_SPACES[script] if item == "default" else [item])]
    try:
        return list({p.name: p for p in map(parse_param, specs)}.values())
    except ValueError as e:
        fail(str(e))


def check_flags(opts: argparse.Namespace, params: list[Param], fixed: list[str], known: set[str]) -> None:
    """Every flag searched, fixed or compared is the script's, none is tune.py's own, none both searched and fixed."""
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


def check_rollout(params: list[Param], fixed: list[str], budget: int) -> None:
    """The largest --num-envs x --num-steps a trial can get, where the space or --fixed says, fits the budget."""
    largest = {}
    for p in params:
        if p.kind in ("int", "choice") and p.name in ("num-envs", "num-steps"):
            values = [int(v) for v in (p.args if p.kind == "choice" else p.args[1:]) if str(v).isdigit()]
            largest[p.name] = max(values, default=0)
    for flag in ("num-envs", "num-steps"):
        if f"--{flag}" in fixed[:-1]:
            largest[flag] = int(fixed[fixed.index(f"--{flag}") + 1])
    if len(largest) == 2 and largest["num-envs"] * largest["num-steps"] > budget:
        fail(
            f"--total-timesteps {budget} is less than the largest rollout the space can sample, "
            f"{largest['num-envs']} x {largest['num-steps']}: raise it, or narrow --space"
        )


def references(opts: argparse.Namespace) -> list[float] | None:
    """Several envs without a target: the returns that normalize to 1, --reference or gymnasium's."""
    if len(opts.env) == 1 or opts.target:
        return None
    import gymnasium as gym

    found = opts.reference or [gym.spec(e).reward_threshold for e in opts.env]
    if None in found:
        missing = opts.env[found.index(None)]
        fail(f"{missing} has no reward_threshold to normalize its return by: give --reference, one per --env")
    return found


# %% Running it


def storage_spec(opts: argparse.Namespace, name: str) -> str:
    """--storage, $TUNE_STORAGE or the study's journal file."""
    spec = opts.storage or os.environ.get("TUNE_STORAGE") or os.path.join(RESULTS, f"{name}.journal")
    if "://" not in spec and (opts.report or opts.delete_study) and not os.path.exists(spec):
        fail(f"no journal file {storage_label(spec)}: give the study's --storage")
    return spec


def report(storage, name: str, label: str, remove: str, out: str) -> None:
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        names = optuna.get_all_study_names(storage)
        fail(f"no study {name!r} in {label}" + (f" (it has {', '.join(names)})" if names else ""))
    path = write_report(study, stored_setup(study, remove), label, out)
    with open(path) as f:
        say(f.read())
    say(f"written: {path} and its .png")


def interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM stops a worker as Ctrl-C does


def work(opts: argparse.Namespace, storage, name: str, label: str, setup: Setup, enqueue: list[dict], remove: str):
    """Create or join the study, then keep its runs going until it has its trials."""
    me = worker_identity()
    study, setup = open_study(storage, name, setup, enqueue, opts.pruner, me, remove, opts.mix_defaults)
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
        at = f"{os.path.basename(where.filename)}:{where.lineno}"
        fail(f"{type(e).__name__}{': ' + text if text else ''} (at {at}); this worker stopped", code=1)


def main() -> None:
    opts = parse_args()
    if optuna is None:
        fail("Optuna is not installed: pip install -e '.[tune]'")
    setup, enqueue = (None, []) if (opts.report or opts.delete_study) and not opts.script else resolve(opts)
    if setup is None and not opts.study:
        fail(f"{'--report' if opts.report else '--delete-study'} needs --study (or the study's --script and --env)")
    default_name = "report-grid" if opts.grid else setup and f"{setup.script[:-3]}-{'-'.join(setup.envs)}"
    name = opts.study or default_name
    spec = storage_spec(opts, name)
    label = storage_label(spec)
    # The command that removes a study left without its configuration ($TUNE_STORAGE, if used, stays as it is).
    storage_flag = ["--storage", storage_label(opts.storage)] if opts.storage else []
    remove = shlex.join(["python", "benchmark/tune.py", "--study", name, *storage_flag, "--delete-study"])
    storage = connect(spec, opts.heartbeat)
    if opts.delete_study:
        delete_study(storage, name, label)
    elif opts.report:
        report(storage, name, label, remove, opts.out)
    else:
        work(opts, storage, name, label, setup, enqueue, remove)
