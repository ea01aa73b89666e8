"""The benchmark's aggregation, on hand-made per-episode CSVs whose table numbers are known."""

import importlib.util
import json
import os

import pytest

from conftest import ROOT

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
    import numpy as np

    x = np.arange(1.0, 31.0)
    r = bench.rolling_mean(x, 20)
    assert r[0] == 1.0 and r[19] == np.mean(x[:20]) and r[29] == np.mean(x[10:30])
