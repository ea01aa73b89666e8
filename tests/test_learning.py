"""Short learning checks with the default flags: far above a random policy within a small step budget, on any
machine.

A CPU other than the one that chose a threshold rounds floats differently and trains along another trajectory,
as another seed would; so each threshold is one that every seed of the defaults suite (benchmark/results/defaults,
10 seeds per env) clears with room to spare at that budget, not one seed's value. Random policies score about 22
on CartPole-v1 and about -1,200 on Pendulum-v1."""

import numpy as np

from conftest import SCRIPTS


def returns_of(run_dir: str) -> np.ndarray:
    return np.loadtxt(f"{run_dir}/episodes.csv", delimiter=",", skiprows=1, usecols=2)


def test_cartpole_learns(tmp_path):
    """R20 at 16,384 steps: 283 to 440 over the suite's 10 seeds."""
    mod = SCRIPTS["discrete"]
    result = mod.train(mod.Args(total_timesteps=16_384, log_dir=str(tmp_path), eval_episodes=0))
    assert returns_of(result["run_dir"])[-20:].mean() > 150


def test_pendulum_learns(tmp_path):
    """R20 at 51,200 steps (25 iterations; a suite run that reached -200 sooner counts with its R20 then): -683
    to -185 over the suite's 10 seeds, median -194 (seed 1 ends at -476 on the machine that ran the suite); the
    first 20 episodes' mean: -1,351 to -1,137; the gain between the two: 463 to 1,151."""
    mod = SCRIPTS["continuous"]
    result = mod.train(mod.Args(total_timesteps=51_200, log_dir=str(tmp_path), eval_episodes=0))
    returns = returns_of(result["run_dir"])
    assert returns[-20:].mean() > -1000 and returns[-20:].mean() - returns[:20].mean() > 300
