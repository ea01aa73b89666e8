"""Run a named suite of experiments with the real scripts, then tabulate and plot the results.

Usage:
    python benchmark/run.py --suite defaults --workers 2     # our defaults: CartPole, Acrobot, LunarLander,
                                                             #   Pendulum, LunarLanderContinuous
    python benchmark/run.py --suite beyond --workers 1       # both scripts, new and old defaults, on unnamed envs
    python benchmark/run.py --suite report --seeds 5         # the report's configurations on our flags
    python benchmark/run.py --suite mujoco --workers 1       # HalfCheetah, Hopper, Walker2d, Ant (twice), Humanoid:
                                                             #   1M steps each (long)
    python benchmark/run.py --suite peers --workers 2        # SB3 + rl-zoo3's hyperparameters on the envs, budgets
                                                             #   and seeds of defaults and mujoco (sb3_zoo.py)
    python benchmark/run.py --suite fresh --workers 1        # the continuous rows of defaults and mujoco on the
                                                             #   seeds after theirs: where the bars are judged
    python benchmark/run.py --suite fresh-peers --workers 1  # the peer on the fresh suite's envs and seeds
    python benchmark/run.py --suite defaults --aggregate-only  # rebuild tables and plots from saved CSVs
    python benchmark/run.py --suite mujoco --storage URL       # on each of many machines, a database between them;
                                                             #   with --aggregate-only, the tables (spread.py)
    python benchmark/run.py --grid                           # README's picture: the defaults' curves, every env
    python benchmark/run.py --readme                         # rewrite README's results table, ours and the peer's
    python benchmark/run.py --suite tiny --results /tmp/bench  # seconds: what tests/test_benchmark.py runs

Each run is `python ppo_*.py ...` (or `benchmark/sb3_zoo.py`, the peer) in a subprocess, exactly what a user would
type, ending with EVAL_EPISODES episodes of the deterministic policy. Its per-episode CSV is copied to
`benchmark/results/<suite>/episodes/<experiment>__<seed>.csv` with a `<...>.json` beside it (command, wall time,
the evaluation); a restarted suite skips every run that has both. Then `results.md`, `results.json`
and the plots are written to `benchmark/results/<suite>/` (`--results DIR`: to `DIR/<suite>/` instead).
"""

import argparse
import concurrent.futures
import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmark/, for suites.py
from suites import REPORT_CARTPOLE, REPORT_CARTPOLE_ROWS, Experiment, report_suite, suite  # noqa: E402, F401

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmark", "results")
# Each run ends with this many episodes of its deterministic policy (the mean action, or the argmax), on env seeds
# seed + 10,000 + i that training never saw, observation statistics frozen: the second score of every table.
EVAL_EPISODES = 10
RUN_DIR_PREFIX = "ppo_bench_"  # each run's temporary directory: <tmp>/ppo_bench_<this process's pid>_*
EVAL_LINE = re.compile(r"^eval: (\d+) episodes, return (\S+) \+- (\S+)$", re.M)  # what the scripts print


def run_command(exp: Experiment, seed: int) -> list[str]:
    """The run as a user would type it; run_one adds `--log-dir`, a temporary directory."""
    command = ["python", exp.script, "--env", exp.env, "--seed", str(seed), "--exp-name", exp.name]
    return [*command, "--eval-episodes", str(EVAL_EPISODES), *exp.flags]


def run_one(exp: Experiment, seed: int, out_dir: str, tick=None) -> dict:
    """One training run in a subprocess; its CSV and a small JSON record land in `out_dir/episodes/`. `tick`: see
    `execute`."""
    stem = os.path.join(out_dir, "episodes", f"{exp.name}__{seed}")
    log_dir = tempfile.mkdtemp(prefix=f"{RUN_DIR_PREFIX}{os.getpid()}_")
    command = run_command(exp, seed)
    start = time.time()
    try:
        returncode, stdout, stderr = execute([sys.executable, *command[1:], "--log-dir", log_dir], tick)
    except BaseException:
        shutil.rmtree(log_dir, ignore_errors=True)
        raise
    wall = time.time() - start
    if returncode != 0:
        shutil.rmtree(log_dir, ignore_errors=True)
        raise RuntimeError(f"{exp.name} seed {seed} failed:\n{stderr[-2000:]}")
    (run_dir,) = [os.path.join(log_dir, d) for d in os.listdir(log_dir)]
    os.makedirs(os.path.dirname(stem), exist_ok=True)
    shutil.copyfile(os.path.join(run_dir, "episodes.csv"), stem + ".csv.tmp")
    os.replace(stem + ".csv.tmp", stem + ".csv")
    shutil.rmtree(log_dir, ignore_errors=True)
    record = {"command": " ".join(command), "wall_s": wall, "summary": stdout.strip()}
    evaluation = EVAL_LINE.search(stdout)
    if evaluation is None:
        raise RuntimeError(f"{exp.name} seed {seed} printed no evaluation line:\n{stdout[-2000:]}")
    episodes, mean, std = evaluation.groups()
    record["eval"] = {"episodes": int(episodes), "mean": float(mean), "std": float(std)}
    with open(stem + ".json.tmp", "w") as f:
        json.dump(record, f, indent=1)
    os.replace(stem + ".json.tmp", stem + ".json")  # written last: its presence marks the run as finished
    return record


def execute(cmd: list[str], tick=None) -> tuple[int, str, str]:
    """A run to its end, its output captured. With `tick` (a storage worker's heartbeat and signals, spread.py),
    called every second: it may stop the run by raising. The run then has a session of its own, so that a Ctrl-C
    reaches only the worker, and dies with it, even by SIGKILL; stopped, it is killed with all it started."""
    if tick is None:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        return proc.returncode, proc.stdout, proc.stderr
    from tuning.common import run_env
    from tuning.process import die_with_parent

    pipe = subprocess.PIPE
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=pipe,
        stderr=pipe,
        text=True,
        env=run_env(),  # without the database's password
        start_new_session=True,
        preexec_fn=die_with_parent(os.getpid()),
    )
    try:
        while True:
            try:
                stdout, stderr = proc.communicate(timeout=1)
                return proc.returncode, stdout, stderr
            except subprocess.TimeoutExpired:
                tick()
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise


def load_episodes(path: str) -> dict[str, np.ndarray]:
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    cols = ("global_step", "env_index", "return", "length", "terminated", "truncated")
    return {c: data[:, i] for i, c in enumerate(cols)}


def rolling_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each episode (fewer at the start), as the report plots it."""
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def run_metrics(ep: dict, wall_s: float, target: float | None, evaluation: dict | None = None) -> dict:
    """The report's per-run row, plus steps to the target, the final return, the deterministic evaluation's mean
    return (NaN for a run recorded without one), wall time and SPS."""
    returns, steps = ep["return"], ep["global_step"]
    r20 = rolling_mean(returns, 20)
    full = np.arange(len(returns)) >= 19  # R20 needs 20 episodes
    hit = np.flatnonzero(full & (r20 >= target)) if target is not None else np.array([])
    total_steps = float(steps[-1]) if len(steps) else 0.0
    return {
        "episodes": len(returns),
        "r20": float(returns[-20:].mean()),
        "r_avg": float(returns.mean()),
        "t_avg": float(ep["length"].mean()),
        "terminations": int(ep["terminated"].sum()),
        "truncations": int(ep["truncated"].sum()),
        "steps_to_target": float(steps[hit[0]]) if len(hit) else math.nan,
        "episodes_to_target": float(hit[0] + 1) if len(hit) else math.nan,
        "final_return_100": float(returns[-100:].mean()),
        "eval_return": math.nan if evaluation is None else evaluation["mean"],
        "wall_s": wall_s,
        "sps": total_steps / wall_s if wall_s > 0 else math.nan,
    }


def aggregate(exps: list[Experiment], out_dir: str) -> dict:
    summary = {}
    for exp in exps:
        runs, seeds = [], []
        for seed in exp.seed_list:
            stem = os.path.join(out_dir, "episodes", f"{exp.name}__{seed}")
            if os.path.exists(stem + ".json"):
                with open(stem + ".json") as f:
                    record = json.load(f)
                runs.append(run_metrics(load_episodes(stem + ".csv"), record["wall_s"], exp.target, record.get("eval")))
                seeds.append(seed)
        if runs:
            summary[exp.name] = {
                "env": exp.env,
                "target": exp.target,
                "flags": " ".join(exp.flags),
                "runs": runs,
                "seeds": seeds,
                "report": exp.report,
            }
    return summary


def mean_std(values: list[float], fmt: str = "{:.1f}", none: str = "never") -> str:
    """Mean ± std over the runs that have a value; `none` where none has one."""
    v = np.array(values, dtype=float)
    ok = v[~np.isnan(v)]
    if len(ok) == 0:
        return none
    text = f"{fmt.format(ok.mean())} ± {fmt.format(ok.std())}"
    return text if len(ok) == len(v) else f"{text} ({len(ok)}/{len(v)} seeds)"


def markdown(summary: dict, suite_name: str, command: str) -> str:
    lines = [
        f"# Suite `{suite_name}`",
        "",
        f"Made by `{command}` (mean ± std over seeds; the machine is shared and its timings are noisy).",
        "",
    ]
    head = (
        "| experiment | env | seeds | Episodes | R20 | R_avg | T_avg | Terminations | Truncations | "
        "steps to target | median steps to target | final return (last 100) | "
        f"deterministic eval ({EVAL_EPISODES} episodes) | wall s | SPS |"
    )
    lines += [head, "|" + "---|" * head.count(" | ") + "---|"]
    for name, s in summary.items():
        runs = s["runs"]
        col = lambda k, fmt="{:.1f}", runs=runs: mean_std([r[k] for r in runs], fmt)  # noqa: E731
        steps = np.array([r["steps_to_target"] for r in runs])
        solved = steps[~np.isnan(steps)]
        median = (
            f"{np.median(solved):,.0f} (max {solved.max():,.0f})"
            if len(solved) == len(steps)
            else (f"{len(solved)}/{len(steps)} seeds reached it")
        )
        target = "" if s["target"] is None else f" ({s['target']:g})"
        first, last = s["seeds"][0], s["seeds"][-1]
        seeds = (
            str(len(runs)) if first == 1 else f"1 (seed {first})" if first == last else f"{len(runs)} ({first}-{last})"
        )
        lines.append(
            f"| {name} | {s['env']} | {seeds} | {col('episodes')} | {col('r20', '{:.2f}')} | "
            f"{col('r_avg', '{:.2f}')} | {col('t_avg', '{:.2f}')} | {col('terminations')} | "
            f"{col('truncations')} | {col('steps_to_target', '{:,.0f}')}{target} | {median} | "
            f"{col('final_return_100', '{:.1f}')} | {mean_std([r['eval_return'] for r in runs], none='-')} | "
            f"{col('wall_s')} | {col('sps', '{:,.0f}')} |"
        )
        if s["report"]:
            r = s["report"]
            lines.append(
                f"| ↳ the report | {s['env']} | 1 | {r['episodes']} | {r['r20']:.2f} | {r['r_avg']:.2f} | "
                f"{r['t_avg']:.2f} | {r['terminations']} | {r['truncations']} | | | | | | |"
            )
    lines += ["", "Flags per experiment (beside `--env`, `--seed`):", ""]
    lines += [f"- `{name}`: `{s['flags'] or '(defaults)'}`" for name, s in summary.items()]
    return "\n".join(lines) + "\n"


def held_curves(name: str, seeds: list[int], out_dir: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each seed's (global_step, R20) per episode."""
    curves = []
    for seed in seeds:
        ep = load_episodes(os.path.join(out_dir, "episodes", f"{name}__{seed}.csv"))
        curves.append((ep["global_step"], rolling_mean(ep["return"], 20)))
    return curves


def mean_band(curves: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over seeds at each of n points, a run that ended (solved, or out of budget) held at its
    last value: a mean over whichever seeds are left would end following the slowest one."""
    grid = np.array([np.concatenate([c, np.full(n - len(c), c[-1])]) for c in curves])
    return grid.mean(0), grid.std(0)


def plot_steps(ax, curves: list[tuple[np.ndarray, np.ndarray]], color: str) -> None:
    """R20 against env steps: the mean over seeds and a band of +- one std, each run held at its last value."""
    xs = np.linspace(0, max(st[-1] for st, _ in curves), 300)
    vals = [np.interp(xs, st, r) for st, r in curves]  # np.interp holds each run at its ends
    m, sd = np.mean(vals, 0), np.std(vals, 0)
    ax.plot(xs, m, color=color, lw=1.2)
    ax.fill_between(xs, m - sd, m + sd, color=color, alpha=0.2)


def plot_env(ax_ep, ax_steps, summary: dict, names: list[str], out_dir: str) -> None:
    """R20 against episodes and against env steps, a line per experiment, a band of +- one std over seeds."""
    for name in names:
        curves = held_curves(name, summary[name]["seeds"], out_dir)
        n = max(len(r) for _, r in curves)
        m, sd = mean_band([r for _, r in curves], n)
        (line,) = ax_ep.plot(np.arange(1, n + 1), m, label=name, lw=1.2)
        ax_ep.fill_between(np.arange(1, n + 1), m - sd, m + sd, color=line.get_color(), alpha=0.2)
        plot_steps(ax_steps, curves, line.get_color())
    for ax, xl in ((ax_ep, "episode"), (ax_steps, "env steps")):
        ax.set_xlabel(xl)
        ax.set_ylabel("mean return, last 20 episodes")
        ax.grid(alpha=0.3)
    ax_ep.legend(fontsize=7)


def plot_solve_grid(summary: dict, names: list[str], out_dir: str, env: str, suite_name: str, plt):
    """Many configurations with a target: episodes to solve per configuration (a dot per seed, the mean, and the
    report's own number where it has one), then one small panel of curves per configuration."""
    cols = 4
    rows = 1 + math.ceil(len(names) / cols)
    fig = plt.figure(figsize=(4 * cols, 3.2 * rows))
    grid = fig.add_gridspec(rows, cols)
    ax = fig.add_subplot(grid[0, :])
    for i, name in enumerate(names):
        eps = np.array([r["episodes_to_target"] for r in summary[name]["runs"]])
        solved = eps[~np.isnan(eps)]
        jitter = np.full(len(solved), i) + np.linspace(-0.15, 0.15, len(solved))
        ax.scatter(jitter, solved, s=14, color="C0", alpha=0.7, label="a seed" if i == 0 else None)
        if len(solved):
            ax.scatter([i], [solved.mean()], marker="_", s=400, color="C0", label="mean" if i == 0 else None)
        if summary[name]["report"]:
            theirs = [summary[name]["report"]["episodes"]]
            ax.scatter([i], theirs, marker="x", s=60, color="C3", label="the report" if i == 0 else None)
        if len(solved) < len(eps):
            ax.annotate(f"{len(eps) - len(solved)} never", (i, ax.get_ylim()[1]), ha="center", fontsize=7)
    labels = [n.replace(f"{env.split('-')[0].lower()}_", "") for n in names]
    ax.set_xticks(range(len(names)), labels, rotation=20, ha="right", fontsize=7)
    ax.set_yscale("log")  # the report's numbers reach 10x ours
    ax.set_ylabel(f"episodes to R20 {summary[names[0]]['target']:g}")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    n = max(len(r) for name in names for _, r in held_curves(name, summary[name]["seeds"], out_dir))
    for i, name in enumerate(names):
        sub = fig.add_subplot(grid[1 + i // cols, i % cols])
        curves = [r for _, r in held_curves(name, summary[name]["seeds"], out_dir)]
        for r in curves:
            sub.plot(np.arange(1, len(r) + 1), r, color="0.6", lw=0.6)
        m, _ = mean_band(curves, n)
        sub.plot(np.arange(1, n + 1), m, color="C0", lw=1.4)
        sub.set_title(name, fontsize=8)
        sub.set_xlim(0, n)
        sub.tick_params(labelsize=7)
        sub.grid(alpha=0.3)
    fig.suptitle(
        f"{env}: {suite_name} suite. Top: episodes to the target; below: R20 per seed (grey) and their "
        "mean (blue), a solved run held at its last value"
    )
    fig.tight_layout()
    return fig


def plot(summary: dict, out_dir: str, suite_name: str) -> list[str]:
    """One figure per env: with more than three configurations that stop at a target, episodes to solve and
    small multiples of the curves; otherwise R20 against episodes and env steps, mean +- std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for env in sorted({s["env"] for s in summary.values()}):
        names = [name for name, s in summary.items() if s["env"] == env]
        if len(names) > 3 and all(s["target"] is not None for n, s in summary.items() if n in names):
            fig = plot_solve_grid(summary, names, out_dir, env, suite_name, plt)
        else:
            fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
            plot_env(axes[0], axes[1], summary, names, out_dir)
            fig.suptitle(f"{env}: {suite_name} suite (mean ± std over seeds; a run that ended held at its last value)")
            fig.tight_layout()
        path = os.path.join(out_dir, f"{env.replace('/', '_')}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


# The suites whose envs README.md's picture shows: every env the defaults were tuned and measured on.
GRID_SUITES = ("defaults", "mujoco")
GRID_FILE = "defaults-curves.png"


def grid_panels(results: str) -> list[tuple[dict, list]]:
    """(summary, held curves) of each experiment of GRID_SUITES with finished runs, but those with `--env-kwargs`:
    the picture shows the envs as Gymnasium defines them."""
    panels = []
    for suite_name in GRID_SUITES:
        out_dir = os.path.join(results, suite_name)
        for name, s in aggregate(suite(suite_name, None), out_dir).items():
            if "--env-kwargs" not in s["flags"]:
                panels.append((s, held_curves(name, s["seeds"], out_dir)))
    return panels


def plot_defaults_grid(results: str) -> str:
    """One small panel per experiment of `grid_panels`, from the runs' saved CSVs: R20 against env steps, mean and
    a band of one std over seeds, the suite's target dashed. Written to `results/GRID_FILE`; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    panels = grid_panels(results)
    if not panels:
        raise SystemExit(f"run.py: no finished runs of the {' or '.join(GRID_SUITES)} suites under {results}")
    cols = min(len(panels), 4 if len(panels) <= 8 else 5)
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.5 * cols, 2.0 * rows + 0.4), squeeze=False)
    for ax, (s, curves) in zip(axes.flat[: len(panels)], panels, strict=True):
        plot_steps(ax, curves, "C0")
        if s["target"] is not None:
            ax.axhline(s["target"], color="0.4", lw=0.8, ls="--")
        ax.set_title(f"{s['env']}, {len(curves)} seeds", fontsize=8)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.tick_params(labelsize=6)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    fig.supxlabel("env steps", fontsize=8)
    fig.supylabel("mean return of the last 20 episodes", fontsize=8)
    fig.suptitle("Default flags: mean ± one std over seeds; dashed: the suite's target", fontsize=9)
    fig.tight_layout()
    path = os.path.join(results, GRID_FILE)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# README.md's results table: each experiment of GRID_SUITES, ours, beside the peers suite's experiment of the same name.
PEERS = "peers"
README_HEADER = (
    "| env | budget | seeds, ours / SB3 | ours: training | ours: eval | SB3 + zoo: training | SB3 + zoo: eval | "
    "SPS, ours / SB3 | minutes a run, ours / SB3 |"
)
MISSING = "—"  # a cell whose runs have not been made


def mean_and_std(values: list[float]) -> str:
    """Returns as the README shows them, `mean ± std` (one run: its value alone, not a std of 0): no decimals for a
    mean from 1,000 on, one below."""
    fmt = "{:,.0f}" if abs(np.mean(values)) >= 1000 else "{:,.1f}"
    if len(values) == 1:
        return fmt.format(values[0])
    return f"{fmt.format(np.mean(values))} ± {fmt.format(np.std(values))}"


def training_cell(s: dict | None) -> str:
    """Runs stopped at a target: how many reached it, and the median and worst steps to it; other runs: the mean ±
    std over seeds of the last-100-episode training return."""
    if s is None:
        return MISSING
    runs = s["runs"]
    if "--target-return" in s["flags"]:
        steps = np.array([r["steps_to_target"] for r in runs])
        reached = steps[~np.isnan(steps)]
        if len(reached) == 0:
            return f"0/{len(runs)}"
        return f"{len(reached)}/{len(runs)}, median {np.median(reached):,.0f} steps (worst {reached.max():,.0f})"
    return mean_and_std([r["final_return_100"] for r in runs])


def eval_cell(s: dict | None) -> str:
    """The deterministic evaluation's mean return, mean ± std over the seeds that have one (how many, if not all)."""
    values = [r.get("eval_return", math.nan) for r in s["runs"]] if s is not None else []
    ok = [v for v in values if not math.isnan(v)]
    if not ok:
        return MISSING
    cell = mean_and_std(ok)
    return cell if len(ok) == len(values) else f"{cell} ({len(ok)} of {len(values)} seeds)"


def budget_cell(s: dict) -> str:
    flags = s["flags"].split()
    if "--target-return" in flags:
        return f"R20 {float(flags[flags.index('--target-return') + 1]):g}"
    steps = int(flags[flags.index("--total-timesteps") + 1])
    return f"{steps // 1_000_000}M" if steps % 1_000_000 == 0 else f"{steps // 1000}k"


def side_by_side(ours: dict, peer: dict | None, value: Callable[[dict], float], fmt: str) -> str:
    """`ours / peer`: the mean over each side's runs of `value(run)`, formatted by `fmt` (no peer run: a dash)."""
    means = [fmt.format(np.mean([value(r) for r in side["runs"]])) if side else MISSING for side in (ours, peer)]
    return " / ".join(means)


def readme_table(results: str) -> str:
    """README.md's results table, from the committed results.json files: a row per experiment of GRID_SUITES, ours
    and the peer's side by side (the peer has no run with `--env-kwargs`)."""
    with open(os.path.join(results, PEERS, "results.json")) as f:
        peers = json.load(f)
    lines = [README_HEADER, "|" + "---|" * README_HEADER.count(" | ") + "---|"]
    for suite_name in GRID_SUITES:
        with open(os.path.join(results, suite_name, "results.json")) as f:
            ours = json.load(f)
        for name, s in ours.items():
            kwargs = re.search(r"--env-kwargs ((?:(?!--)\S+ ?)+)", s["flags"])
            label = s["env"] + (f" `--env-kwargs {kwargs.group(1).strip()}`" if kwargs else "")
            peer = None if kwargs else peers.get(name)
            n_peer = len(peer["runs"]) if peer else 0
            cells = [label, budget_cell(s), f"{len(s['runs'])} / {n_peer}", training_cell(s), eval_cell(s)]
            cells += [training_cell(peer), eval_cell(peer)]
            cells += [side_by_side(s, peer, lambda r: r["sps"], "{:,.0f}")]
            cells += [side_by_side(s, peer, lambda r: r["wall_s"] / 60, "{:.1f}")]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_readme_table(path: str, table: str) -> None:
    """Replace the results table in README.md (from its header to the blank line after it) with `table`."""
    with open(path) as f:
        text = f.read()
    start = text.index(README_HEADER)
    end = text.index("\n\n", start) + 1
    with open(path, "w") as f:
        f.write(text[:start] + table + text[end:])
    print(table, end="")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--suite", choices=["report", "defaults", "mujoco", "peers", "beyond", "fresh", "fresh-peers", "tiny"]
    )
    parser.add_argument("--seeds", type=int, default=None, help="seeds per experiment (default: the suite's own)")
    parser.add_argument("--workers", type=int, default=2, help="runs in parallel (each run uses one torch thread)")
    parser.add_argument("--only", nargs="+", default=None, help="run only experiments whose name contains one of these")
    parser.add_argument("--aggregate-only", action="store_true", help="skip running; rebuild tables and plots")
    parser.add_argument("--results", default=RESULTS, help="folder of the suites' results (default: benchmark/results)")
    parser.add_argument("--grid", action="store_true", help=f"only draw {GRID_FILE}: the defaults' curves, all envs")
    parser.add_argument("--readme", action="store_true", help="only rewrite README.md's results table from the runs")
    storage = "spread the suite over machines: a database URL (password from $PGPASSWORD) or a journal file"
    parser.add_argument("--storage", default=None, help=storage + " (benchmark/spread.py)")
    beat = "with a database: seconds between heartbeats; a run silent for twice that goes to another worker"
    parser.add_argument("--heartbeat", type=int, default=60, help=beat + " (default 60)")
    parser.add_argument("--study", default=None, help="with --storage: the suite's name there (default: suite-SUITE)")
    opts = parser.parse_args()
    if opts.workers < 1 or opts.heartbeat < 1:
        parser.error("--workers and --heartbeat must be >= 1")
    if opts.storage is not None and opts.suite is None:
        parser.error("--storage needs --suite")
    if opts.grid:
        print("plot:", os.path.relpath(plot_defaults_grid(opts.results), ROOT))
        return
    if opts.readme:
        write_readme_table(os.path.join(ROOT, "README.md"), readme_table(opts.results))
        return
    if opts.suite is None:
        parser.error("the following arguments are required: --suite (or --grid)")

    exps = [e for e in suite(opts.suite, opts.seeds) if opts.only is None or any(o in e.name for o in opts.only)]
    if not exps:
        parser.error(f"no experiment of suite {opts.suite!r} has {' or '.join(opts.only)} in its name")
    out_dir = os.path.join(opts.results, opts.suite)
    os.makedirs(os.path.join(out_dir, "episodes"), exist_ok=True)
    # Seed by seed across experiments, so a suite stopped early has the first seeds of every experiment.
    jobs = [(e, e.first_seed + i) for i in range(max(e.seeds for e in exps)) for e in exps if i < e.seeds]
    todo = [(e, s) for e, s in jobs if not os.path.exists(os.path.join(out_dir, "episodes", f"{e.name}__{s}.json"))]
    unfinished = run_spread(opts, jobs, out_dir) if opts.storage else []
    if not opts.storage and not opts.aggregate_only and todo:
        print(f"{len(jobs)} runs in suite {opts.suite!r}, {len(jobs) - len(todo)} already done, {len(todo)} to run")
        start, done = time.time(), 0
        with concurrent.futures.ThreadPoolExecutor(opts.workers) as pool:
            futures = {pool.submit(run_one, e, s, out_dir): (e, s) for e, s in todo}
            for fut in concurrent.futures.as_completed(futures):
                e, s = futures[fut]
                record = fut.result()
                done += 1
                eta = (time.time() - start) / done * (len(todo) - done)
                head = record["summary"].splitlines()[0].split(";")[0]
                print(
                    f"[{done}/{len(todo)}] {e.name} seed {s}: {head}, eval {record['eval']['mean']:.2f}  "
                    f"(ETA {eta / 60:.1f} min)",
                    flush=True,
                )
    summary = aggregate(suite(opts.suite, opts.seeds), out_dir)  # every finished run, whatever --only says
    command = "python benchmark/run.py " + " ".join(sys.argv[1:])
    if opts.storage:  # a password in the URL is not written into results.md
        from tuning.studies import storage_label

        command = command.replace(opts.storage, storage_label(opts.storage))
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(markdown(summary, opts.suite, command))
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(summary, f, indent=1)
    try:
        plots = plot(summary, out_dir, opts.suite)
    except ImportError:
        plots = []
        print("matplotlib is missing (pip install -e '.[bench]'): tables written, plots skipped")
    print(open(os.path.join(out_dir, "results.md")).read())
    for p in plots:
        print("plot:", os.path.relpath(p, ROOT))
    if unfinished and not opts.aggregate_only:  # the suite ended, but some runs failed: see their trials' `error`
        sys.exit(f"run.py: {len(unfinished)} runs of the suite have no result: {', '.join(unfinished)}")


def run_spread(opts: argparse.Namespace, jobs: list[tuple[Experiment, int]], out_dir: str) -> list[str]:
    """--storage: this machine's share of the suite (benchmark/spread.py), then every finished run's files from
    the storage into `out_dir/episodes/`; with --aggregate-only, only the files. Returns the runs with none."""
    import spread
    from tuning.process import remove_dead_run_dirs
    from tuning.studies import storage_label

    runs = {f"{e.name}__{s}": (e, s) for e, s in jobs}
    commands = {stem: " ".join(run_command(e, s)) for stem, (e, s) in runs.items()}
    config = spread.configuration(opts.suite, opts.study or f"suite-{opts.suite}", commands, opts.heartbeat)
    storage = spread.connect(opts.storage, opts.heartbeat)

    def run(stem: str, tick) -> tuple[dict, str]:
        exp, seed = runs[stem]
        return run_one(exp, seed, out_dir, tick), os.path.join(out_dir, "episodes", f"{stem}.csv")

    label = storage_label(opts.storage)
    if not opts.aggregate_only:
        remove_dead_run_dirs(RUN_DIR_PREFIX)  # those of this machine's workers that were killed
        spread.share(storage, label, config, run, opts.workers, opts.heartbeat)
    return spread.gather(storage, label, config, out_dir)


if __name__ == "__main__":
    main()
