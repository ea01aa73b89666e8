"""What spreading a suite over machines costs, and what it keeps (benchmark/spread.py, `run.py --storage`).

    python benchmark/spread_bench.py --storage URL check     # the defaults suite's CartPole and Pendulum, 10 seeds
                                                             #   each, two workers, one killed mid-way
    python benchmark/spread_bench.py --storage URL load      # dummy runs: the storage's cost per run, 1 to 16
                                                             #   workers at once

`check`: two `run.py --storage` workers, each in a folder of its own (working directory, TMPDIR, --results) and
sharing only the URL, run the defaults suite's cartpole and pendulum experiments; the first is killed with SIGKILL
once the suite has `--kill-after` finished runs. Then `--aggregate-only` gathers them in a third folder, and each
run's episodes.csv is compared byte for byte with a one-machine run of the same seed (`run.py` without
`--storage`, two runs at a time, in a fourth folder).

`load`: N worker processes (spread.SuiteWorker, the worker run.py starts) take dummy runs that return at once with
an episodes.csv of `--rows` rows, until the study's `--runs` are done: runs per second through the storage, and the
seconds each run spends in it (taking it, its heartbeat, storing its episodes), for N = 1, 2, 4, 8, 16. Every
number is for this machine, the server on it too: its cores are shared by the server and the workers.
"""

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmark/, for spread.py and tuning/
import spread  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN = os.path.join(ROOT, "benchmark", "run.py")


def start_worker(home: str, storage: str, *flags: str) -> subprocess.Popen:
    os.makedirs(os.path.join(home, "tmp"), exist_ok=True)
    command = [sys.executable, RUN, "--suite", "defaults", "--storage", storage, "--results", home + "/results", *flags]
    with open(os.path.join(home, "log.txt"), "w") as log:
        env = {**os.environ, "TMPDIR": os.path.join(home, "tmp")}
        return subprocess.Popen(command, cwd=home, stdout=log, stderr=subprocess.STDOUT, env=env)


def check(opts) -> None:
    base = tempfile.mkdtemp(prefix="spread_check_")
    flags = ["--only", *opts.only, "--study", opts.study, "--workers", "1", "--heartbeat", str(opts.heartbeat)]
    start = time.time()
    a = start_worker(os.path.join(base, "a"), opts.storage, *flags)
    time.sleep(5)
    b = start_worker(os.path.join(base, "b"), opts.storage, *flags)
    logs = [os.path.join(base, w, "log.txt") for w in ("a", "b")]
    while True:
        finished = sum(open(log).read().count(") finished:") for log in logs)
        if finished >= opts.kill_after:
            break
        time.sleep(1)
    a.send_signal(signal.SIGKILL)
    a.wait()
    print(f"worker a killed after {finished} finished runs, {time.time() - start:.0f} s in")
    if b.wait() != 0:
        raise SystemExit(f"worker b failed:\n{open(logs[1]).read()[-3000:]}")
    wall = time.time() - start
    gathered = start_worker(os.path.join(base, "c"), opts.storage, *flags, "--aggregate-only")
    assert gathered.wait() == 0, open(os.path.join(base, "c", "log.txt")).read()[-3000:]
    with open(os.path.join(base, "c", "results", "defaults", "results.json")) as f:
        summary = json.load(f)
    text_b = open(logs[1]).read()
    retried = re.findall(r"trial (\d+): the heartbeat of its worker \S+ stopped", text_b)
    one = os.path.join(base, "one")
    one_machine = [sys.executable, RUN, "--suite", "defaults", "--only", *opts.only, "--results", one, "--workers", "2"]
    subprocess.run(one_machine, cwd=ROOT, check=True, capture_output=True)
    rows = []
    for name, s in summary.items():
        for seed in s["seeds"]:
            stem = f"{name}__{seed}"
            with open(os.path.join(base, "c", "results", "defaults", "episodes", stem + ".csv"), "rb") as f:
                mine = f.read()
            with open(os.path.join(one, "defaults", "episodes", stem + ".csv"), "rb") as f:
                same = mine == f.read()
            rows.append((stem, same))
    counts = ", ".join(f"{name}: {len(s['seeds'])}" for name, s in summary.items())
    print(f"{len(rows)} runs in results.json ({counts}),")
    print(f"each once: {len(rows) == len({r for r, _ in rows})}; the killed worker's run retried: trials {retried}")
    print(f"episodes identical to the one-machine run's: {sum(same for _, same in rows)} of {len(rows)}")
    print(f"wall time, two workers: {wall:.0f} s; folders in {base}")
    if not opts.keep:
        shutil.rmtree(base, ignore_errors=True)


# %% Load: dummy runs


def dummy_worker(opts) -> None:
    """One worker process of `load`: the suite's dummy runs, each an episodes.csv of --rows rows at once."""
    storage = spread.connect(opts.storage, 60)
    study = spread.optuna.load_study(study_name=opts.study, storage=storage)
    folder = tempfile.mkdtemp(prefix="spread_dummy_")
    rows = "".join(f"{100 * i},{i % 8},{i % 500}.0,{i % 500},1,0\r\n" for i in range(opts.rows))
    path = os.path.join(folder, "episodes.csv")
    with open(path, "w", newline="") as f:
        f.write("global_step,env_index,return,length,terminated,truncated\r\n" + rows)
    record = {"command": "dummy", "wall_s": 0.0, "summary": "dummy", "eval": {"episodes": 0, "mean": 0.0, "std": 0.0}}
    spread.say = lambda message: None  # a line per run would time the terminal
    worker = spread.SuiteWorker(study, storage, lambda stem, tick: (record, path), heartbeat=60)
    started = time.time()
    worker.work(1)
    print(json.dumps({"start": started, "end": time.time()}))
    shutil.rmtree(folder)


def load(opts) -> None:
    storage = spread.connect(opts.storage, 60)
    results = []
    for n in opts.workers:
        name = f"{opts.study}-load-{n}-{int(time.time())}"
        commands = {f"dummy__{i}": "dummy" for i in range(opts.runs)}
        config = spread.configuration("dummy", name, commands, 60)
        spread.open_suite(storage, config, spread.studies.storage_label(opts.storage))
        me = [sys.executable, os.path.abspath(__file__), "--storage", opts.storage, "--study", name]
        args = [*me, "--rows", str(opts.rows), "dummy-worker"]
        procs = [subprocess.Popen(args, stdout=subprocess.PIPE, text=True) for _ in range(n)]
        spans = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
        wall = max(s["end"] for s in spans) - min(s["start"] for s in spans)
        rate = opts.runs / wall
        results.append({"workers": n, "runs": opts.runs, "wall_s": wall, "runs_per_s": rate, "s_per_run": n / rate})
        print(f"{n:>3} workers: {rate:7.1f} runs/s through the storage, {n / rate:.3f} s of storage per run")
    if opts.out:
        with open(opts.out, "w") as f:
            json.dump({"rows": opts.rows, "results": results}, f, indent=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--storage", required=True, help="a PostgreSQL URL (password from $PGPASSWORD)")
    parser.add_argument("--study", default="spread-bench", help="the study's name (load: the prefix of its names)")
    parser.add_argument("--only", nargs="+", default=["cartpole", "pendulum"], help="check: run.py's --only")
    parser.add_argument("--kill-after", type=int, default=6, help="check: finished runs before the kill")
    parser.add_argument("--heartbeat", type=int, default=10, help="check: the workers' --heartbeat")
    parser.add_argument("--keep", action="store_true", help="check: keep the workers' folders")
    parser.add_argument("--runs", type=int, default=200, help="load: dummy runs per measurement")
    parser.add_argument("--rows", type=int, default=2000, help="load: episodes per dummy run")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8, 16], help="load: worker counts")
    parser.add_argument("--out", default=None, help="load: write the figures as JSON here")
    parser.add_argument("what", choices=["check", "load", "dummy-worker"])
    opts = parser.parse_args()
    {"check": check, "load": load, "dummy-worker": dummy_worker}[opts.what](opts)


if __name__ == "__main__":
    main()
