"""Short learning checks with the default flags: far above a random policy within a small step budget.

Random policies score about 22 on CartPole-v1 and about -1,200 on Pendulum-v1."""

import numpy as np

from conftest import SCRIPTS


def last_returns(run_dir: str, n: int) -> float:
    returns = np.loadtxt(f"{run_dir}/episodes.csv", delimiter=",", skiprows=1, usecols=2)
    return float(np.mean(returns[-n:]))


def test_cartpole_learns(tmp_path):
    mod = SCRIPTS["discrete"]
    result = mod.train(mod.Args(total_timesteps=16_384, log_dir=str(tmp_path), eval_episodes=0))
    assert last_returns(result["run_dir"], 20) > 150


def test_pendulum_learns(tmp_path):
    mod = SCRIPTS["continuous"]
    result = mod.train(mod.Args(total_timesteps=40_960, log_dir=str(tmp_path), eval_episodes=0))  # 20 iterations
    assert last_returns(result["run_dir"], 20) > -500  # seed 1 ends at -207
