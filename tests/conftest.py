"""Shared helpers: the two scripts as modules, toy environments that expose the pitfalls, a subprocess runner."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import ppo_continuous
import ppo_discrete

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = {"discrete": ppo_discrete, "continuous": ppo_continuous}


class StepIndexEnv(gym.Env):
    """Observation = index of the step within the episode; the episode terminates after `length` steps.

    Reward 1 every step. With `terminate=False` it never terminates and only a TimeLimit ends it, which is
    the truncation toy of PITFALLS 1. `continuous` picks a Box action space instead of a Discrete one.
    """

    def __init__(self, length: int = 5, terminate: bool = True, continuous: bool = False):
        self.length, self.terminate = length, terminate
        self.observation_space = gym.spaces.Box(0.0, np.inf, (1,), np.float32)
        if continuous:
            self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        else:
            self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        terminated = self.terminate and self.t >= self.length
        return np.array([self.t], np.float32), 1.0, terminated, False, {}


gym.register("StepIndex-v0", entry_point=StepIndexEnv, kwargs={"length": 5})
gym.register("StepIndexCont-v0", entry_point=StepIndexEnv, kwargs={"length": 5, "continuous": True})
gym.register("StepIndexOne-v0", entry_point=StepIndexEnv, kwargs={"length": 1})
gym.register("StepIndexContOne-v0", entry_point=StepIndexEnv, kwargs={"length": 1, "continuous": True})
gym.register("ForeverTen-v0", entry_point=StepIndexEnv, kwargs={"terminate": False}, max_episode_steps=10)
gym.register(
    "ForeverTenCont-v0", entry_point=StepIndexEnv, kwargs={"terminate": False, "continuous": True}, max_episode_steps=10
)


def run_script(script: str, *flags: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a script exactly as a user would, from the repo root."""
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, script), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


@pytest.fixture(params=["discrete", "continuous"])
def mod(request):
    return SCRIPTS[request.param]


class NaNRewardEnv(StepIndexEnv):
    """StepIndexEnv whose reward turns NaN from the 300th step on: a broken env that must stop the run cleanly."""

    steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        NaNRewardEnv.steps += 1
        return obs, (float("nan") if NaNRewardEnv.steps > 300 else reward), terminated, truncated, info


gym.register("NaNReward-v0", entry_point=NaNRewardEnv, kwargs={"length": 50})
gym.register("NaNRewardCont-v0", entry_point=NaNRewardEnv, kwargs={"length": 50, "continuous": True})


def make_envs(mod, args):
    return mod.make_envs(args.env, args.num_envs, args.vectorization)


def make_agent(mod, envs, args):
    """The agent `train` builds for these args and envs."""
    obs_dim, space = envs.single_observation_space.shape[0], envs.single_action_space
    if mod is ppo_continuous:
        return mod.Agent(obs_dim, space.shape[0], args.hidden_sizes, args.activation, args.init_log_std)
    return mod.Agent(obs_dim, int(space.n), args.hidden_sizes, args.activation)


def make_optimizer(agent, lr: float = 1e-3):
    """The optimizer `train` builds (on CPU)."""
    import torch

    return torch.optim.Adam(agent.parameters(), lr, eps=1e-5, fused=True)


def update(mod, agent, optimizer, batch, args, generator):
    """`ppo_update` with the hyperparameters of `args`, as `train` calls it."""
    return mod.ppo_update(
        agent, optimizer, batch, generator, epochs=args.update_epochs, num_minibatches=args.num_minibatches,
        clip_coef=args.clip_coef, ent_coef=args.ent_coef, vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
        norm_adv=args.norm_adv, clip_vloss=args.clip_vloss, target_kl=args.target_kl,
    )  # fmt: skip


IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def missing(reason: str) -> None:
    """A test's optional dependency (PostgreSQL, Optuna, MuJoCo, the video extra) is not here: skip it on a
    developer's machine, but fail it in CI (CI=true), where .ci/run installs them all, so a green CI means it ran."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: a test that needs it must run, not skip)", pytrace=False)
    pytest.skip(reason)


def require_module(name: str):
    """The module, or `missing` (skip locally, fail in CI)."""
    try:
        return __import__(name)
    except ImportError as e:
        missing(f"{name} is not installed ({e}); pip install -e '.[dev]'")
