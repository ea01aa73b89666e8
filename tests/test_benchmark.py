"""The benchmark's aggregation on hand-made per-episode CSVs whose table numbers are known, and benchmark/run.py and
benchmark/throughput.py end to end on their tiny suite and preset."""

import csv
import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from conftest import ROOT, SCRIPTS, missing

spec = importlib.util.spec_from_file_location("bench_run", os.path.join(ROOT, "benchmark", "run.py"))
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

HEADER = "global_step,env_index,return,length,terminated,truncated\n"


def write_run(out_dir, name, seed, episodes, wall_s):
    """episodes: (return, length, terminated) per episode, one env, so global steps add up the lengths."""
    os.makedirs(out_dir / "episodes", exist_ok=True)
    step, lines = 0, [HEADER]
    for ret, length, term in episodes:
        step += length
        lines.append(f"{step},0,{ret},{length},{int(term)},{int(not term)}\n")
    (out_dir / "episodes" / f"{name}__{seed}.csv").write_text("".join(lines))
    (out_dir / "episodes" / f"{name}__{seed}.json").write_text(json.dumps({"wall_s": wall_s}))


def test_table_numbers_from_hand_made_csvs(tmp_path):
    # seed 1: 19 short terminated episodes, then 20 full ones: R20 reaches 500 exactly at episode 39.
    seed1 = [(10.0, 10, True)] * 19 + [(500.0, 500, False)] * 20
    # seed 2: never reaches 500 (the 20 last average 255).
    seed2 = [(10.0, 10, True)] * 30 + [(500.0, 500, False)] * 10
    write_run(tmp_path, "exp", 1, seed1, wall_s=2.0)
    write_run(tmp_path, "exp", 2, seed2, wall_s=4.0)
    exp = bench.Experiment("exp", "ppo_discrete.py", "CartPole-v1", [], seeds=2, target=500.0)
    summary = bench.aggregate([exp], str(tmp_path))
    r1, r2 = summary["exp"]["runs"]
    assert r1["episodes"] == 39 and r2["episodes"] == 40
    assert r1["r20"] == 500.0 and r2["r20"] == pytest.approx(255.0)
    assert r1["r_avg"] == pytest.approx((19 * 10 + 20 * 500) / 39)
    assert r1["t_avg"] == pytest.approx((19 * 10 + 20 * 500) / 39)
    assert (r1["terminations"], r1["truncations"]) == (19, 20)
    assert r1["steps_to_target"] == 19 * 10 + 20 * 500 and r1["episodes_to_target"] == 39
    assert r2["steps_to_target"] != r2["steps_to_target"]  # NaN: never reached
    assert r1["sps"] == pytest.approx((19 * 10 + 20 * 500) / 2.0)
    table = bench.markdown(summary, "test", "python benchmark/run.py --suite test")
    row = next(line for line in table.splitlines() if line.startswith("| exp |"))
    assert "| 39.5 ± 0.5 |" in row  # episodes over the two seeds
    assert "1/2 seeds reached it" in row


def test_rolling_mean_matches_definition():
    x = np.arange(1.0, 31.0)
    r = bench.rolling_mean(x, 20)
    assert r[0] == 1.0 and r[19] == np.mean(x[:20]) and r[29] == np.mean(x[10:30])


def run_bench(*args: str, tmp: str) -> subprocess.CompletedProcess:
    """A benchmark script as documented; its temporary run directories go under `tmp`."""
    env = {**os.environ, "TMPDIR": tmp}
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def table_rows(path) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in path.read_text().splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in rows[1:]}  # rows[0]: the header


def test_report_suite_spells_out_what_the_report_fixed():
    """Every configuration of the report suite sets, as flags, what the report's tables give (gamma 0.99, GAE 0.95,
    a constant learning rate and entropy bonus, its epochs), so a change of the scripts' defaults never changes
    the report's experiments: each one's flags parsed as the script parses them."""
    import tyro

    epochs = {"cartpole": 4, "acrobot": 16, "pendulum": 16}
    for exp in bench.report_suite(1):
        kind = "continuous" if exp.script == "ppo_continuous.py" else "discrete"
        args = tyro.cli(SCRIPTS[kind].Args, args=["--env", exp.env, *exp.flags])
        assert (args.gamma, args.gae_lambda, args.anneal_lr) == (0.99, 0.95, False), exp.name
        assert not (args.anneal_ent and args.ent_coef), exp.name  # the report's c2 is a constant
        assert args.update_epochs == epochs[exp.name.split("_")[0]], exp.name


def test_fresh_suite_is_the_continuous_experiments_on_seeds_no_other_suite_ran():
    """--suite fresh, where the continuous bars are judged: each continuous experiment of the defaults and mujoco
    suites, with its env, flags and number of seeds, on seeds that no other suite runs its env on (the tiny suite,
    a 2,048-step smoke test, aside)."""
    ours = [e for e in bench.suite("defaults", None) + bench.suite("mujoco", None) if e.script == "ppo_continuous.py"]
    fresh = {e.name: e for e in bench.suite("fresh", None)}
    assert sorted(fresh) == sorted(e.name for e in ours)
    every_seed = {}
    for name in ("report", "defaults", "mujoco", "peers", "beyond"):
        for e in bench.suite(name, None):
            every_seed.setdefault(e.env, set()).update(e.seed_list)
    for e in ours:
        twin = fresh[e.name]
        assert (twin.script, twin.env, twin.flags, twin.seeds) == (e.script, e.env, e.flags, e.seeds), e.name
        assert not set(twin.seed_list) & every_seed[e.env], e.name


def test_fresh_peers_suite_is_the_peer_on_the_fresh_suites_seeds():
    """--suite fresh-peers: each experiment of the peers suite (SB3 + rl-zoo3, its env and flags) that the fresh
    suite also runs, on the fresh suite's seeds, so the two sides meet on seeds no choice of ours looked at."""
    peers = {e.name: e for e in bench.suite("peers", None)}
    fresh = {e.name: e for e in bench.suite("fresh", None)}
    twins = bench.suite("fresh-peers", None)
    assert sorted(e.name for e in twins) == sorted(set(peers) & set(fresh))
    for e in twins:
        peer = peers[e.name]
        assert (e.script, e.env, e.flags) == (peer.script, peer.env, peer.flags), e.name
        assert e.seed_list == fresh[e.name].seed_list, e.name


def test_run_py_end_to_end_on_the_tiny_suite(tmp_path):
    """benchmark/run.py as documented, on its tiny suite (CartPole on seeds 1-2, Pendulum on 11), into --results: first
    `--only cartpole` (only its runs happen), then the whole suite (the finished runs are skipped, not redone), then
    `--aggregate-only` (nothing runs). The table's numbers are those of the runs' own CSVs (episodes, R20, R_avg,
    T_avg, terminations, truncations, as mean ± std over seeds), and each CSV agrees with the summary line its
    script printed, whose evaluation line the record and the table's evaluation column keep; nothing is written
    into the repository's benchmark/results."""
    results, suite = tmp_path / "results", tmp_path / "results" / "tiny"
    repo_results = sorted(os.listdir(os.path.join(ROOT, "benchmark", "results")))

    def bench(*flags):
        return run_bench("benchmark/run.py", "--suite", "tiny", *flags, "--results", str(results), tmp=str(tmp_path))

    out = bench("--only", "cartpole")
    assert "2 runs in suite 'tiny', 0 already done, 2 to run" in out.stdout
    assert sorted(os.listdir(suite / "episodes")) == [f"cartpole__{s}.{e}" for s in (1, 2) for e in ("csv", "json")]
    assert list(table_rows(suite / "results.md")) == ["cartpole"]
    done = {name: (suite / "episodes" / name).read_bytes() for name in os.listdir(suite / "episodes")}
    out = bench()
    assert "3 runs in suite 'tiny', 2 already done, 1 to run" in out.stdout and "pendulum seed 11:" in out.stdout
    assert all((suite / "episodes" / name).read_bytes() == data for name, data in done.items())
    out = bench("--aggregate-only")
    assert "runs in suite" not in out.stdout
    rows = table_rows(suite / "results.md")
    assert list(rows) == ["cartpole", "pendulum"]
    assert (suite / "CartPole-v1.png").stat().st_size > 0 and (suite / "Pendulum-v1.png").stat().st_size > 0
    summary = json.loads((suite / "results.json").read_text())
    for name, seeds, shown in (("cartpole", [1, 2], "2"), ("pendulum", [11], "1 (seed 11)")):
        per_seed, evals = [], []
        for i, seed in enumerate(seeds):
            with open(suite / "episodes" / f"{name}__{seed}.csv") as f:
                csv_rows = list(csv.DictReader(f))
            returns = np.array([float(r["return"]) for r in csv_rows])
            lengths = np.array([float(r["length"]) for r in csv_rows])
            terminated = sum(int(r["terminated"]) for r in csv_rows)
            per_seed.append(
                [
                    len(returns),
                    returns[-20:].mean(),
                    returns.mean(),
                    lengths.mean(),
                    terminated,
                    len(returns) - terminated,
                ]
            )
            record = json.loads((suite / "episodes" / f"{name}__{seed}.json").read_text())
            line = record["summary"]
            assert line.startswith(f"{len(returns)} episodes, R20 {returns[-20:].mean():.2f}, 2,048 steps"), line
            evaluation = record["eval"]  # the line the script printed last, as the record keeps it
            assert line.endswith(f"eval: 10 episodes, return {evaluation['mean']:.2f} +- {evaluation['std']:.2f}")
            evals.append(evaluation["mean"])
            assert summary[name]["runs"][i]["episodes"] == len(returns)
        values = np.array(per_seed, dtype=float)
        formats = ["{:.1f}", "{:.2f}", "{:.2f}", "{:.2f}", "{:.1f}", "{:.1f}"]
        stats = zip(formats, values.mean(0), values.std(0), strict=True)
        expected = [f"{fmt.format(m)} ± {fmt.format(s)}" for fmt, m, s in stats]
        assert rows[name][2] == shown and rows[name][3:9] == expected, (rows[name], expected)
        assert rows[name][-3] == f"{np.mean(evals):.1f} ± {np.std(evals):.1f}"  # the deterministic evaluation
    assert sorted(os.listdir(os.path.join(ROOT, "benchmark", "results"))) == repo_results
    assert not [d for d in os.listdir(tmp_path) if d.startswith("ppo_")]  # no run's temporary directory left


def test_throughput_py_end_to_end_on_the_tiny_preset(tmp_path):
    """benchmark/throughput.py on its tiny preset: the table, and the JSON in --out, with floors and a training run
    that make sense together (the training run's time splits into rollout and update; the combined floor is the
    harmonic sum of the rollout and update floors). No floor is compared with another: on a loaded machine (CI runs
    the suite in parallel) one repetition of a timing says nothing about their order."""
    flags = ["--preset", "tiny", "--repeats", "1", "--train-steps", "1024", "--out", str(tmp_path / "out")]
    out = run_bench("benchmark/throughput.py", *flags, tmp=str(tmp_path))
    assert os.listdir(tmp_path / "out") == ["tiny.json"]
    result = json.loads((tmp_path / "out" / "tiny.json").read_text())
    assert len(result["per_repetition"]) == 1 and "time_to_solve_s" not in result
    assert result["env_floor_sps"] > 0 and result["rollout_floor_sps"] > 0 and result["update_floor_sps"] > 0
    combined = 1 / (1 / result["rollout_floor_sps"] + 1 / result["update_floor_sps"])
    assert result["combined_floor_sps"] == pytest.approx(combined)
    assert result["training_sps"] > 0 and 0 < result["rollout_fraction"] < 1 and result["peak_rss_mb"] > 50
    for row in ("env floor", "rollout floor", "update floor", "training, after burn-in", "peak resident memory"):
        assert row in out.stdout, row
    assert not [d for d in os.listdir(tmp_path) if d.startswith("ppo_")]  # the runs' temporary directories are gone


def require_peers() -> None:
    """The peers extra (stable-baselines3, rl-zoo3), found without importing it: skip without it, fail in CI."""
    for name in ("stable_baselines3", "rl_zoo3"):
        if importlib.util.find_spec(name) is None:
            missing(f"{name} is not installed; pip install -e '.[peers]'")


@pytest.mark.parametrize(("env", "steps"), [("CartPole-v1", 2048), ("Pendulum-v1", 4096)])
def test_peer_runs_like_our_scripts_on_a_tiny_budget(tmp_path, monkeypatch, env, steps):
    """benchmark/sb3_zoo.py through run.py's own run_one, as `--suite peers` runs it: its episodes.csv has our
    columns and the tables read it (its summary line agrees with the CSV, as our scripts' does), and it ends with
    an evaluation of EVAL_EPISODES deterministic episodes that the record keeps and the table shows."""
    require_peers()
    budget = ["--total-timesteps", str(steps)]
    exp = bench.Experiment("peer", "benchmark/sb3_zoo.py", env, budget, seeds=1, first_seed=3)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # run_one's temporary run directory
    record = bench.run_one(exp, 3, str(tmp_path))
    stem = tmp_path / "episodes" / "peer__3"
    assert (stem.with_suffix(".csv").read_text().splitlines()[0] + "\n") == HEADER
    episodes = bench.load_episodes(str(stem) + ".csv")
    assert len(episodes["return"]) > 5 and set(episodes["terminated"] + episodes["truncated"]) == {1.0}
    if env == "Pendulum-v1":
        assert episodes["truncated"].all() and (episodes["length"] == 200).all()
    line = record["summary"].splitlines()[0]
    returns = episodes["return"]
    assert line.startswith(f"{len(returns)} episodes, R20 {returns[-20:].mean():.2f}, {steps:,} steps"), line
    assert f"rl-zoo3 {importlib.metadata.version('rl-zoo3')}'s {env} entry" in line
    assert record["eval"]["episodes"] == bench.EVAL_EPISODES and np.isfinite(record["eval"]["mean"])
    summary = bench.aggregate([exp], str(tmp_path))
    assert summary["peer"]["runs"][0]["eval_return"] == record["eval"]["mean"]
    row = table_rows_text(bench.markdown(summary, "peers", "test"))["peer"]
    assert row[-3] == f"{record['eval']['mean']:.1f} ± 0.0"
    assert not [d for d in os.listdir(tmp_path) if d.startswith("ppo_")]


def test_peer_refuses_an_env_the_zoo_lacks_and_a_missing_extra_in_one_line(tmp_path):
    """No zoo entry for the id or an older version of it, and stable-baselines3 or rl-zoo3 not installed: one line
    on stderr naming what to do, exit code 2, no run directory."""
    require_peers()
    script = os.path.join(ROOT, "benchmark", "sb3_zoo.py")
    run = [sys.executable, script, "--env", "FrozenLake-v1", "--log-dir", str(tmp_path)]
    out = subprocess.run(run, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "rl-zoo3 has no PPO hyperparameters for FrozenLake-v1 or an older version of it" in out.stderr
    for blanked in ("stable_baselines3", "rl_zoo3"):
        code = (
            f"import runpy, sys; sys.modules[{blanked!r}] = None; "
            f"sys.argv = [{script!r}, '--env', 'CartPole-v1', '--log-dir', {str(tmp_path)!r}]; "
            f"runpy.run_path({script!r}, run_name='__main__')"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
        assert "the peers extra: pip install -e '.[peers]'" in out.stderr, out.stderr
    assert os.listdir(tmp_path) == []


def table_rows_text(table: str) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in table.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in rows[1:]}


def test_peer_stops_at_the_episode_that_reaches_the_target(tmp_path):
    """--target-return, as our scripts read it: the peer's run ends with the first episode whose last 20 returns
    average the target or more, and its summary line says solved at that episode's step."""
    require_peers()
    script = os.path.join(ROOT, "benchmark", "sb3_zoo.py")
    flags = ["--env", "CartPole-v1", "--total-timesteps", "20000", "--target-return", "30", "--eval-episodes", "1"]
    out = subprocess.run([sys.executable, script, *flags, "--log-dir", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    (csv_path,) = [os.path.join(tmp_path, d, "episodes.csv") for d in os.listdir(tmp_path)]
    episodes = bench.load_episodes(csv_path)
    r20 = bench.rolling_mean(episodes["return"], 20)
    assert r20[-1] >= 30 and (r20[19:-1] < 30).all()
    assert f"{episodes['global_step'][-1]:,.0f} steps" in out.stdout and "solved" in out.stdout
