"""Compare flag sets across seeds by env steps to a target: the tool the defaults were chosen with.

Usage:
    python benchmark/sweep.py ppo_discrete.py CartPole-v1 500 --seeds 8 "" "--num-envs 4 --num-steps 128"
    python benchmark/sweep.py ppo_continuous.py Pendulum-v1 -200 --seeds 8 "--gamma 0.99" "--gamma 0.95"

Each quoted flag set ("" is the defaults) runs once per seed with `--target-return`; the summary gives, per
flag set, how many seeds reached the target and the median and worst steps to it (a seed that never did
counts as infinitely slow). Runs go two at a time; only steps are compared, never wall times.
"""

import argparse
import concurrent.futures
import os
import re
import shlex
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUMMARY = re.compile(r"R\d+ ([-\d.na]+), ([\d,]+) steps, ([\d.]+) s, (solved|not solved)")


def run(script: str, env: str, target: str, flags: str, seed: int) -> tuple[int, bool]:
    cmd = [sys.executable, script, "--env", env, "--seed", str(seed), "--target-return", target,
           "--eval-episodes", "0", "--log-dir", tempfile.mkdtemp(prefix="ppo_sweep_"), *shlex.split(flags)]  # fmt: skip
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    match = SUMMARY.search(out.stdout)
    if out.returncode != 0 or match is None:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stderr[-1000:]}")
    steps, solved = int(match.group(2).replace(",", "")), match.group(4) == "solved"
    print(f"  {flags or '(defaults)'} seed {seed}: {steps:,} steps, {'solved' if solved else 'not solved'}", flush=True)
    return steps, solved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("script")
    parser.add_argument("env")
    parser.add_argument("target")
    parser.add_argument("flag_sets", nargs="+")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    opts = parser.parse_args()
    jobs = [(flags, seed) for flags in opts.flag_sets for seed in range(1, opts.seeds + 1)]
    with concurrent.futures.ThreadPoolExecutor(opts.workers) as pool:
        results = list(pool.map(lambda j: run(opts.script, opts.env, opts.target, *j), jobs))
    for flags in opts.flag_sets:
        runs = [r for (f, _), r in zip(jobs, results, strict=True) if f == flags]
        steps = sorted(s if ok else float("inf") for s, ok in runs)
        solved = sum(ok for _, ok in runs)
        print(f"{flags or '(defaults)':<60} solved {solved}/{len(runs)}  median {statistics.median(steps):,.0f}  "
              f"worst {steps[-1]:,.0f}  all {[f'{s:,.0f}' for s in steps]}")  # fmt: skip


if __name__ == "__main__":
    main()
