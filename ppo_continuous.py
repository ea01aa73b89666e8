"""PPO for continuous (Box) action spaces, in one file.

The clipped surrogate objective, GAE, a Gaussian policy, observation and reward normalization
and vectorized Gymnasium 1.x envs, with the details that make PPO work: time-limit
bootstrapping, the autoreset rule, exact resume.

Usage:
    python ppo_continuous.py --env Pendulum-v1                       # train for --total-timesteps
    python ppo_continuous.py --env Pendulum-v1 --target-return -200  # ...or until the last 20 average -200
    python ppo_continuous.py --env HalfCheetah-v5 --total-timesteps 1000000  # the mujoco extra
    python ppo_continuous.py --eval-checkpoint runs/<run>/agent.pt --capture-video
    python ppo_continuous.py --help                                  # every flag, with its meaning

Each run writes to `runs/<env>__<exp-name>__<seed>__<time>/`:
    events.out.tfevents.*  TensorBoard (`tensorboard --logdir runs`): charts/episodic_return,
                           losses/policy_loss, losses/value_loss, losses/approx_kl, ...
    episodes.csv           a row per finished training episode: raw return, length, how it ended
    agent.pt               with --save-model: everything --resume needs, normalization
                           statistics included (loads weights_only=True)

The file reads top to bottom in PPO's order, in `# %%` cells (VS Code, PyCharm, Jupytext):
    Args           the flags, the algorithm's first
    Envs           the vectorized environments
    Agent          actor, critic, the Gaussian policy; action, observation and reward scaling
    Rollout        acting in the envs
    GAE            advantages and value targets
    Update         the clipped loss, term by term
    Training loop  Algorithm 1 of the paper
    Plumbing       the rollout's fast sampler, validation, logs, checkpoints, resume, evaluation:
                   nothing that learns

If you have read ppo_discrete.py: its twin on purpose. The Envs, GAE and Update cells are the
same, byte for byte. What differs is what a continuous action space changes: the Gaussian
policy and its initial std (Agent, --init-log-std), to_env_action's clip and rescale to the
env's bounds, RewardScaler (--norm-reward), the rollout's action buffers and scaled rewards,
and the sampler. `diff ppo_discrete.py ppo_continuous.py` shows each line.

References:
    PPO: Schulman et al. 2017, "Proximal Policy Optimization Algorithms", arXiv:1707.06347
    GAE: Schulman et al. 2016, "High-Dimensional Continuous Control Using GAE", arXiv:1506.02438
    Huang et al. 2022, "The 37 Implementation Details of Proximal Policy Optimization", ICLR blog
    Reward scaling: Engstrom et al. 2020, "Implementation Matters in Deep Policy Gradients"
    Pitfall numbers in comments: the list in tests/README.md, each with the test that guards it."""

import contextlib
import csv
import dataclasses
import difflib
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Annotated, Literal, TypedDict

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.distributions import Normal

SCRIPT = "ppo_continuous.py"


# %% Args
@dataclass
class Args:
    env: str = "Pendulum-v1"
    """Gymnasium environment id, with a Box action space and a flat Box observation space."""
    env_kwargs: Annotated[
        dict[str, bool | int | float | str],
        tyro.conf.arg(metavar="KEY VALUE ..."),
    ] = field(default_factory=dict)
    """Keyword arguments for `gym.make`, as KEY VALUE pairs: `--env-kwargs max_episode_steps 200`
    cuts episodes at 200 steps."""
    seed: int = 1
    """Seed for the envs, torch, numpy and Python's `random`: same seed, same run (on CPU)."""
    total_timesteps: int = 100_000
    """Environment steps to train for, summed over all parallel envs."""
    num_envs: int = 1
    """Parallel environments: a rollout collects `num_envs * num_steps` transitions."""
    num_steps: int = 2048
    """Steps each env takes per rollout (the horizon T of the paper). Typical: 16 to 2048."""
    learning_rate: float = 3e-4
    """Adam learning rate, shared by actor and critic. Typical: 1e-4 to 3e-3."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over `total_timesteps`."""
    gamma: float = 0.995
    """Discount factor. Typical: 0.9 (short-horizon control) to 0.999."""
    gae_lambda: float = 0.9
    """GAE lambda: 0 is one-step TD (low variance, biased), 1 is Monte Carlo (unbiased, noisy)."""
    num_minibatches: int = 32
    """Minibatches per epoch; must divide `num_envs * num_steps`."""
    update_epochs: int = 5
    """Passes over each rollout (K in the paper). Typical: 3 to 20."""
    norm_adv: bool = True
    """Normalize advantages to zero mean and unit std within each minibatch."""
    clip_coef: float = 0.2
    """Surrogate clipping epsilon: the probability ratio is clipped to [1 - eps, 1 + eps].
    Typical: 0.1 to 0.3."""
    clip_vloss: bool = False
    """Also clip the value update to `clip_coef` around the rollout's value predictions."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient (c2 in the paper). Typical: 0 to 0.02."""
    anneal_ent: bool = True
    """Decay `ent_coef` linearly to 0 over `total_timesteps`, like `anneal_lr`:
    explore early, act surely late."""
    vf_coef: float = 0.5
    """Value loss coefficient (c1 in the paper)."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm (actor and critic together) to this value."""
    target_kl: float | None = None
    """Stop a rollout's update once a minibatch's approximate KL exceeds this
    (typical: 0.01 to 0.05); off if unset."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor MLP and of the critic MLP (two separate networks)."""
    activation: Literal["tanh", "relu"] = "relu"
    """Hidden-layer activation of both networks."""
    norm_obs: bool = True
    """Normalize observations by a running mean and std, then clip to +-10; a feature that is 0
    in most rows is never scaled up. The statistics are saved with the model."""
    norm_reward: bool = True
    """Scale rewards by the running std of the discounted return (then clip to +-10);
    the logged returns stay raw."""
    init_log_std: float = -0.5
    """Initial log-std of the Gaussian policy. Actions are in units of half the action range,
    so 0 is a std of half the range; -0.5, a std of 0.61 half ranges."""
    # Run flags: they change where and how fast a run goes and what it writes, not what it learns.
    device: Literal["auto", "cpu", "cuda", "mps"] = "auto"
    """Torch device. `auto` picks the CPU: for MLPs this small, a GPU spends more time on
    transfers than it saves."""
    threads: int = 1
    """Torch intra-op threads (0: torch's default, all cores). 1 is fastest for small MLPs
    beside the env loop."""
    torch_deterministic: bool = True
    """On a GPU, use deterministic kernels (`torch.use_deterministic_algorithms`). CPU runs
    with the same seed match exactly either way (the call, 2 s of imports, is skipped there)."""
    vectorization: Literal["auto", "native", "sync", "async"] = "auto"
    """`native`: the env's batched implementation (CartPole has one); `sync`: one process;
    `async`: a process per env, only for slow envs. `auto`: native where the env has one
    and `--env-kwargs` is empty, else sync."""
    target_return: float | None = None
    """Stop once the mean return of the last `target_window` training episodes reaches this
    (CartPole-v1: 500)."""
    target_window: int = 20
    """Episodes averaged for `target_return` and for the progress line (R20 in the report)."""
    exp_name: str = "ppo_continuous"
    """Experiment name, part of the run directory name."""
    log_dir: str = "runs"
    """Parent directory of the run directories."""
    save_model: bool = False
    """Save a checkpoint (`agent.pt` in the run directory) at the end.
    Ctrl-C or SIGTERM always saves one."""
    save_every: int = 0
    """Also write the checkpoint every this many iterations, so a crash loses at most that
    much (0: never)."""
    save_best: bool = False
    """Also keep the best policy in `agent_best.pt` (a checkpoint like `agent.pt`), rewritten
    after each iteration whose mean return of the last `target_window` training episodes is a
    new high. Training returns cost no extra episodes, but score a stochastic policy over recent
    updates; with `--eval-every`, the evaluations pick the best instead."""
    eval_every: int = 0
    """Every this many iterations, play `eval_episodes` deterministic-policy episodes on a
    separate env and log eval/mean_return; with `--save-best`, they pick the best checkpoint
    (0: never)."""
    resume: str | None = None
    """Continue the run that wrote this checkpoint, with its flags, in its run directory. On CPU
    it ends exactly as an uninterrupted run would. Not for async envs."""
    eval_episodes: int = 10
    """Episodes played with the deterministic policy after training (0: none) and by
    `--eval-checkpoint`."""
    eval_checkpoint: str | None = None
    """Skip training: load this checkpoint, play `eval_episodes` episodes, print the mean and
    std of the return."""
    capture_video: bool = False
    """Record the evaluation episodes to `<run dir>/videos/` (needs the `video` extra)."""


# %% Envs
def make_envs(
    env_id: str,
    env_kwargs: dict,
    num_envs: int,
    vectorization: str = "auto",
) -> gym.vector.VectorEnv:
    """`num_envs` copies of the env, made with `env_kwargs`, stepped as one. Gymnasium's default
    autoreset (NEXT_STEP)."""
    if vectorization == "auto":
        # A batched implementation takes its own keyword arguments, not the env's: it gets none.
        has_native = gym.spec(env_id).vector_entry_point is not None
        vectorization = "native" if has_native and not env_kwargs else "sync"
    if vectorization == "native":
        # A batched implementation steps all envs at once: CartPole about 10x faster.
        return gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point")
    return gym.make_vec(env_id, num_envs, vectorization_mode=vectorization, **env_kwargs)


# %% Agent
def layer_init(layer: nn.Linear, gain: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    # Orthogonal weights, scaled by `gain`, and constant biases: the init of the PPO paper's code.
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(sizes: list[int], activation: type[nn.Module], out_gain: float) -> nn.Sequential:
    """Linear layers of the given sizes, `activation` between them; the last layer's init gain
    is `out_gain`."""
    layers: list[nn.Module] = []
    for n_in, n_out in zip(sizes[:-2], sizes[1:-1], strict=True):
        layers.append(layer_init(nn.Linear(n_in, n_out)))
        layers.append(activation())
    layers.append(layer_init(nn.Linear(sizes[-2], sizes[-1]), gain=out_gain))
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """Two separate MLPs: the critic estimates V(s), the actor gives the mean of a diagonal
    Gaussian policy whose log-std is learned and state-independent. Actions are in [-1, 1]
    units: `to_env_action` maps them onto the env's bounds."""

    def __init__(self, obs_dim: int, action_dim: int, hidden_sizes=(64, 64), activation="tanh", init_log_std=0.0):
        super().__init__()
        act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
        self.critic = mlp([obs_dim, *hidden_sizes, 1], act, out_gain=1.0)
        # Gain 0.01 on the policy head: the first mean action is near 0, mid-range.
        self.actor = mlp([obs_dim, *hidden_sizes, action_dim], act, out_gain=0.01)
        self.actor_logstd = nn.Parameter(torch.full((action_dim,), init_log_std))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def policy(self, obs: torch.Tensor) -> Normal:
        """The action distribution at `obs`."""
        return Normal(self.actor(obs), self.actor_logstd.exp())

    def act(self, obs: torch.Tensor, greedy: bool = False) -> torch.Tensor:
        """A sampled action; with `greedy`, the mean action (for evaluation)."""
        policy = self.policy(obs)
        if greedy:
            return policy.mean
        return policy.sample()

    def evaluate_actions(self, obs: torch.Tensor, action: torch.Tensor):
        """What the loss needs: log pi(action | obs), the policy's entropy, and V(obs).

        The same numbers as `policy(obs).log_prob(action).sum(-1)` and `.entropy().sum(-1)` up
        to float rounding (a test checks), written out as the committed results were made. The
        action dimensions are independent: their log-densities and entropies add up."""
        mean = self.actor(obs)
        z = (action - mean) / self.actor_logstd.exp()
        logprob = (-0.5 * z.square() - self.actor_logstd - 0.5 * math.log(2 * math.pi)).sum(-1)
        # A Gaussian's entropy depends on its std alone: the same for every row.
        entropy_per_dim = 0.5 + 0.5 * math.log(2 * math.pi) + self.actor_logstd
        entropy = entropy_per_dim.sum().expand(mean.shape[:-1])
        return logprob, entropy, self.value(obs)


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Clip the [-1, 1]-unit action and rescale it to the env's bounds. Only what the env gets
    is clipped: the rollout keeps the sampled action, for its log-probability (pitfall 6)."""
    clipped = np.clip(action, -1.0, 1.0)
    return space.low + (clipped + 1.0) * 0.5 * (space.high - space.low)


class RunningMeanStd:
    """Mean and variance of everything seen so far, merged batch by batch (Chan et al. 1979),
    in float64; and in how many rows each feature was not exactly 0."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = 1e-4  # a tiny prior count: no division by zero, and the first batch rules
        self.nonzero = np.zeros(shape)

    def update(self, x: np.ndarray) -> None:
        n = x.shape[0]
        # What np.mean and np.var compute, without their wrappers' cost on a few rows.
        batch_mean = x.sum(axis=0) / n
        batch_var = np.square(x - batch_mean).sum(axis=0) / n
        total = self.count + n
        delta = batch_mean - self.mean
        merged = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var = merged / total
        self.mean = self.mean + delta * n / total
        self.count = total
        self.nonzero = self.nonzero + (x != 0).sum(axis=0)

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        std = np.sqrt(self.var + 1e-8)
        # A feature that is 0 in most rows (a contact force) is never scaled up: divided by its small
        # std, its rare non-zero values jump to +-clip, and Ant-v5 learns half as well
        # (benchmark/results/mujoco-v5-probes/NOTES.md).
        sparse = self.nonzero < 0.5 * self.count
        std = np.where(sparse, np.maximum(std, 1.0), std)
        return np.clip((x - self.mean) / std, -clip, clip)


class RewardScaler:
    """Divide rewards by the running std of the return, discounted with the training `gamma`
    (pitfall 8)."""

    def __init__(self, num_envs: int, gamma: float):
        self.gamma = gamma
        self.rms = RunningMeanStd()
        self.returns = np.zeros(num_envs)

    def __call__(self, reward: np.ndarray, valid: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + reward
        if valid.any():  # reset steps carry no reward and no return
            self.rms.update(self.returns[valid])
        self.returns[done] = 0.0
        return np.clip(reward / np.sqrt(self.rms.var + 1e-8), -10.0, 10.0)


# %% Rollout
def collect_rollout(envs, agent, next_obs, autoreset, num_steps, device, obs_rms=None, reward_scaler=None):
    """Step every env `num_steps` times with the current policy.

    `next_obs` and `autoreset` are where the last rollout left the envs; `obs_rms` and
    `reward_scaler`, if given, normalize observations and rewards and are updated on the way.
    Returns the rollout, a dict of tensors shaped (num_steps, num_envs, ...), and the
    `next_obs` and `autoreset` to go on from. `rewards` are the scaled rewards the loss learns
    from; `raw_rewards` what the env gave.

    Gymnasium's NEXT_STEP autoreset: the step that ends an episode returns its real final
    observation; the env's next step() ignores its action and only resets. That row is no
    transition: `valid` is False there, and `flatten_valid` drops it (pitfall 2: training on
    it would join two episodes)."""
    mode = envs.metadata.get("autoreset_mode")
    if mode != gym.vector.AutoresetMode.NEXT_STEP:
        raise ValueError(f"collect_rollout needs NEXT_STEP autoreset, got {mode}")
    num_envs = envs.num_envs
    obs_shape = envs.single_observation_space.shape
    action_space = envs.single_action_space
    # Numpy buffers: cheaper to write a row into than tensors.
    # obs has one row more: the observation after the last step, for its value.
    obs = np.zeros((num_steps + 1, num_envs, *obs_shape), dtype=np.float32)
    actions = np.zeros((num_steps, num_envs, *action_space.shape), dtype=np.float32)
    rewards = np.zeros((num_steps, num_envs), dtype=np.float32)
    raw_rewards = np.zeros((num_steps, num_envs), dtype=np.float32)
    terminations = np.zeros((num_steps, num_envs), dtype=bool)
    truncations = np.zeros((num_steps, num_envs), dtype=bool)
    valid = np.zeros((num_steps, num_envs), dtype=bool)

    # sample(obs) draws an action per env from agent.policy(obs), as agent.act(obs) does, at a
    # fraction of its cost per step: the fast path is in Plumbing (policy_sampler).
    with torch.inference_mode():  # acting needs no gradients
        sample = policy_sampler(agent, device)
        for t in range(num_steps):
            if obs_rms is not None:
                obs_rms.update(next_obs)
            obs[t] = next_obs if obs_rms is None else obs_rms.normalize(next_obs)
            actions[t] = sample(obs[t])
            valid[t] = ~autoreset  # False where this step only resets an env whose episode ended
            env_action = to_env_action(actions[t], action_space)
            next_obs, reward, terminated, truncated, _ = envs.step(env_action)
            raw_rewards[t] = reward
            terminations[t] = terminated
            truncations[t] = truncated
            autoreset = terminated | truncated
            if reward_scaler is None:
                rewards[t] = reward
            else:
                rewards[t] = reward_scaler(reward, valid[t], autoreset)
    obs[num_steps] = next_obs if obs_rms is None else obs_rms.normalize(next_obs)

    arrays = {
        "obs": obs,
        "actions": actions,
        "rewards": rewards,
        "terminations": terminations,
        "truncations": truncations,
        "valid": valid,
        "raw_rewards": raw_rewards,
    }
    rollout = {key: torch.from_numpy(array).to(device) for key, array in arrays.items()}
    # In one batched pass, with the parameters that acted: the log-probability of each action
    # taken, and the value of each observation.
    all_obs = rollout.pop("obs")
    rollout["obs"] = all_obs[:-1]
    with torch.no_grad():
        logprobs, _, values = agent.evaluate_actions(rollout["obs"], rollout["actions"])
        last_value = agent.value(all_obs[-1:])  # V of the observation after the last step
    rollout["logprobs"] = logprobs
    rollout["values"] = values
    # next_values[t] is V of the observation after step t: the next row's value, or last_value.
    # Where an episode ends at step t, row t+1 is its reset row, and what that row holds is the
    # real final observation step t returned (the reset comes one step later): so values[t+1]
    # is V(final), the value a truncated episode bootstraps from.
    rollout["next_values"] = torch.cat([values[1:], last_value])
    return rollout, next_obs, autoreset


# %% GAE
def compute_gae(rewards, values, next_values, terminations, truncations, gamma, gae_lambda):
    """Generalized Advantage Estimation (eqs. 11-12 of the PPO paper), one backward pass.

    Inputs are (num_steps, num_envs) tensors laid out as `collect_rollout` returns them;
    `next_values[t]` is V of the observation after step t: for a truncated episode, of its
    real final observation. A NEXT_STEP reset row gets a meaningless advantage: drop it
    (`flatten_valid`). Returns the advantages and the value targets (advantage + value):

        delta_t = r_t + gamma * V(s_t+1) * (1 - terminated_t) - V(s_t)
        A_t = delta_t + gamma * lambda * (1 - done_t) * A_t+1
    """
    if not rewards.shape == values.shape == next_values.shape == terminations.shape:
        raise ValueError("compute_gae takes (num_steps, num_envs) tensors of one shape")
    # A terminated episode has no future. A truncated one does, worth V of its final
    # observation: the time limit is not part of the task (pitfall 1: bootstrapping no
    # truncated episode teaches the critic that the time limit ends the world).
    not_terminated = 1.0 - terminations.float()
    # Terminated or truncated, the episode ends there: the recursion must not carry the next
    # episode's advantage into it (pitfall 3: the done flag of the wrong step does).
    not_done = 1.0 - torch.maximum(terminations, truncations).float()
    deltas = rewards + gamma * next_values * not_terminated - values
    # num_steps dependent steps on rows of num_envs floats: numpy does them at a tenth of
    # torch's cost, with the same float32 results.
    deltas = deltas.cpu().numpy()
    discounts = (gamma * gae_lambda * not_done).cpu().numpy()
    advantages = np.zeros_like(deltas)
    next_advantage = np.zeros_like(deltas[0])  # A_t+1: 0 after the rollout's last step
    for t in reversed(range(len(deltas))):
        advantages[t] = deltas[t] + discounts[t] * next_advantage
        next_advantage = advantages[t]
    advantages = torch.from_numpy(advantages).to(values.device)
    returns = advantages + values
    return advantages, returns


def flatten_valid(rollout: dict, advantages: torch.Tensor, returns: torch.Tensor) -> dict:
    """Flatten (num_steps, num_envs) to (batch,) and drop the reset rows, which hold no
    transition (pitfall 2: their action was ignored by the env)."""
    keep = rollout["valid"].reshape(-1)
    batch = {}
    for key in ("obs", "actions", "logprobs", "values"):
        rows = rollout[key].reshape(-1, *rollout[key].shape[2:])
        batch[key] = rows[keep]
    batch["advantages"] = advantages.reshape(-1)[keep]
    batch["returns"] = returns.reshape(-1)[keep]
    return batch


# %% Update
def approx_kl(logratio: torch.Tensor) -> torch.Tensor:
    """Estimate KL(old || new) as the mean of (r - 1) - log r, with r = new / old probability:
    unbiased and low-variance (Schulman 2020, "Approximating KL divergence"). The naive
    estimator, the mean of -log r, is logged as old_approx_kl."""
    return (logratio.exp() - 1 - logratio).mean()


def check_finite(loss: torch.Tensor, grad_norm: torch.Tensor, terms: dict) -> None:
    """Raise FloatingPointError, naming the first non-finite term, before a bad step is taken.
    One check, so one device sync, per step; the loss too, as a term can overflow to inf."""
    if torch.isfinite(loss.detach() + grad_norm):
        return
    culprit = "gradient"
    for name, term in terms.items():
        if not torch.isfinite(term):
            culprit = name
            break
    raise FloatingPointError(f"non-finite {culprit}")


class UpdateResult(TypedDict):
    logratios: list[torch.Tensor]  # log(new / old probability) of each minibatch, for the logs
    grad_steps: int
    # The loss terms of the last step taken; None if target_kl stopped the first step.
    policy_loss: torch.Tensor | None
    value_loss: torch.Tensor | None
    entropy: torch.Tensor | None


def ppo_update(agent, optimizer, batch, generator, args, ent_coef: float) -> UpdateResult:
    """`args.update_epochs` passes over the batch in shuffled minibatches, a gradient step on the
    PPO loss for each. `args` supplies the update's flags (num_minibatches, clip_coef, vf_coef,
    max_grad_norm, norm_adv, clip_vloss, target_kl); `ent_coef` is the entropy coefficient of
    this iteration, annealed. With `target_kl`, the update stops early: see the rule below."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    logratios = []
    grad_steps = 0
    pg_loss = None
    v_loss = None
    entropy_loss = None
    kl_too_high = False
    for _ in range(args.update_epochs):
        # A new shuffle each epoch, cut into minibatches. tensor_split, not split: with the reset
        # rows dropped, the batch size need not be a multiple of num_minibatches.
        order = torch.randperm(len(batch["obs"]), generator=generator, device=batch["obs"].device)
        shuffled = {key: rows[order] for key, rows in batch.items()}
        minibatches = {key: rows.tensor_split(args.num_minibatches) for key, rows in shuffled.items()}
        for i in range(args.num_minibatches):
            mb = {key: chunks[i] for key, chunks in minibatches.items()}
            if len(mb["obs"]) == 0:  # more minibatches than rows, once the reset rows are dropped
                continue
            newlogprob, entropy, newvalue = agent.evaluate_actions(mb["obs"], mb["actions"])
            logratio = newlogprob - mb["logprobs"]
            ratio = logratio.exp()
            logratios.append(logratio.detach())

            # Target KL: once the policy has moved too far from the one that collected the batch,
            # stop the whole update, both loops, before this step. The KL is measured on the
            # parameters this step would change, not on a stale estimate (pitfall 7: a stop that
            # leaves only the inner loop, or checks the KL of the step before, lets it run on).
            if args.target_kl is not None and approx_kl(logratio.detach()) > args.target_kl:
                kl_too_high = True
                break

            # Advantages normalized per minibatch, so every step's gradient has the same scale.
            mb_advantages = mb["advantages"]
            if args.norm_adv and len(mb_advantages) > 1:
                mean = mb_advantages.mean()
                std = mb_advantages.std()
                mb_advantages = (mb_advantages - mean) / (std + 1e-8)
            elif args.norm_adv:
                # One row has no spread: its normalized advantage is 0, not 0 / 0 (pitfall 5: NaN).
                mb_advantages = mb_advantages * 0

            # Policy loss: the clipped surrogate objective (eq. 7 of the paper), negated.
            # The max of the two negated terms is the min of the objective's two terms.
            pg_loss1 = -mb_advantages * ratio
            pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
            pg_loss = torch.max(pg_loss1, pg_loss2).mean()

            # Value loss: squared error to the GAE returns. With clip_vloss, the new value may
            # move at most clip_coef from the rollout's, and the larger of the two errors counts.
            v_loss_unclipped = (newvalue - mb["returns"]) ** 2
            if args.clip_vloss:
                v_change = torch.clamp(newvalue - mb["values"], -args.clip_coef, args.clip_coef)
                v_loss_clipped = (mb["values"] + v_change - mb["returns"]) ** 2
                v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
            else:
                v_loss = 0.5 * v_loss_unclipped.mean()

            # The combined loss (eq. 9 of the paper, negated): the entropy bonus rewards
            # a policy that still explores.
            entropy_loss = entropy.mean()
            loss = pg_loss + args.vf_coef * v_loss - ent_coef * entropy_loss

            optimizer.zero_grad()
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(params, args.max_grad_norm)
            terms = {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy_loss}
            check_finite(loss, grad_norm, terms)
            optimizer.step()
            grad_steps += 1
        if kl_too_high:
            break
    return UpdateResult(
        logratios=logratios,
        grad_steps=grad_steps,
        policy_loss=pg_loss,
        value_loss=v_loss,
        entropy=entropy_loss,
    )


# %% Training loop
@dataclass
class LoopState:
    """What the training loop carries from one iteration to the next; --resume restores it."""

    next_obs: np.ndarray  # (num_envs, obs_dim): the observation each env's next step starts from
    autoreset: np.ndarray  # (num_envs,): True where the env's next step() only resets it
    episode_return: np.ndarray  # (num_envs,): the raw return of each env's unfinished episode
    episode_length: np.ndarray  # (num_envs,): and its length so far
    iteration: int = 0
    global_step: int = 0  # env steps so far, summed over the envs
    num_episodes: int = 0
    solved: bool = False  # --target-return reached
    recent_returns: list[float] = field(default_factory=list)  # of the last target_window episodes
    eval_return: float = math.nan  # the last --eval-every evaluation's mean return
    best_return: float = -math.inf  # --save-best: the score of the policy in agent_best.pt
    best_step: int = -1  # and the step it was saved at

    @classmethod
    def begin(cls, first_obs: np.ndarray) -> "LoopState":
        num_envs = len(first_obs)
        return cls(
            next_obs=first_obs,
            autoreset=np.zeros(num_envs, dtype=bool),
            episode_return=np.zeros(num_envs),
            episode_length=np.zeros(num_envs, dtype=np.int64),
        )


def track_episodes(state: LoopState, rollout: dict, target_return, target_window) -> tuple[list, int]:
    """Add a rollout's raw rewards to each env's episode; count the episodes that ended.

    Returns those episodes, as (global step, env index, return, length, terminated), and the env
    steps of the rollout that are part of the run: all of them, unless the last `target_window`
    returns average `target_return` or more. Then the run is solved, and it ends with the episode
    that got there."""
    rewards = rollout["raw_rewards"].cpu().numpy()  # what the env gave, not the scaled rewards
    valid = rollout["valid"].cpu().numpy()
    terminations = rollout["terminations"].cpu().numpy()
    ends = terminations | rollout["truncations"].cpu().numpy()
    num_steps, num_envs = rewards.shape
    steps_used = num_steps * num_envs
    any_end = ends.any(axis=1).tolist()  # most steps end no episode: skip them cheaply
    episodes = []
    for t in range(num_steps):
        state.episode_return += rewards[t]
        state.episode_length += valid[t]
        if not any_end[t]:
            continue
        for i in np.flatnonzero(ends[t]):
            step = state.global_step + (t + 1) * num_envs
            episode_return = float(state.episode_return[i])
            episode_length = int(state.episode_length[i])
            terminated = bool(terminations[t, i])
            episodes.append((step, int(i), episode_return, episode_length, terminated))
            state.recent_returns.append(episode_return)
            state.num_episodes += 1
            state.episode_return[i] = 0.0
            state.episode_length[i] = 0
            window = state.recent_returns[-target_window:]
            full = len(window) == target_window
            if target_return is not None and full and np.mean(window) >= target_return:
                state.solved = True
                break
        if state.solved:
            steps_used = (t + 1) * num_envs
            break
    state.recent_returns = state.recent_returns[-target_window:]
    return episodes, steps_used


def train(args: Args, resume: tuple[str, dict] | None = None) -> dict:
    """PPO, Algorithm 1 of the paper: collect a rollout, estimate advantages with GAE, take K
    epochs of minibatch steps on the clipped loss; repeat. `resume`: (path, checkpoint). A
    non-finite loss raises FloatingPointError, the logs and the last checkpoint kept."""
    device = torch.device("cpu" if args.device == "auto" else args.device)
    num_iterations = args.total_timesteps // (args.num_envs * args.num_steps)
    seed_everything(args.seed, args.torch_deterministic and device.type != "cpu", args.threads)
    generator = torch.Generator(device=device).manual_seed(args.seed)  # minibatch shuffles
    envs = make_envs(args.env, args.env_kwargs, args.num_envs, args.vectorization)
    obs_dim = envs.single_observation_space.shape[0]
    action_dim = envs.single_action_space.shape[0]
    agent = Agent(obs_dim, action_dim, args.hidden_sizes, args.activation, args.init_log_std).to(device)
    obs_rms = RunningMeanStd((obs_dim,)) if args.norm_obs else None
    reward_scaler = RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None
    # Adam's eps 1e-5, not torch's 1e-8, as in the PPO paper's code; fused: one kernel for all.
    optimizer = torch.optim.Adam(agent.parameters(), args.learning_rate, eps=1e-5, fused=device.type in ("cpu", "cuda"))
    state = LoopState.begin(first_obs=envs.reset(seed=args.seed)[0])
    if resume is not None:
        state = restore_run(resume, envs, agent, optimizer, obs_rms, reward_scaler, generator)

    def checkpoint(path: str) -> None:
        save_checkpoint(path, agent, optimizer, args, obs_rms, reward_scaler, envs, generator, state)

    # What the run writes and keeps (the run directory, logs, evaluations, checkpoints): Plumbing.
    out = RunOutput(args, resume, state, checkpoint)
    with stop_on_signal() as interrupted, out.on_divergence(state):
        while state.iteration < num_iterations and not state.solved:  # resumed: from its checkpoint
            state.iteration += 1
            # The learning rate and the entropy bonus decay linearly to 0 over the run.
            frac = 1.0 - (state.iteration - 1.0) / num_iterations
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = args.learning_rate * frac
            ent_coef = args.ent_coef * frac if args.anneal_ent else args.ent_coef

            # 1. Run the policy for num_steps steps in each env.
            out.timer("rollout")
            rollout, state.next_obs, state.autoreset = collect_rollout(
                envs, agent, state.next_obs, state.autoreset, args.num_steps, device, obs_rms, reward_scaler
            )
            episodes, steps = track_episodes(state, rollout, args.target_return, args.target_window)
            state.global_step += steps
            out.log_episodes(episodes)
            if state.solved:
                break

            # 2. Estimate the advantages and the value targets.
            advantages, returns = compute_gae(
                rollout["rewards"],
                rollout["values"],
                rollout["next_values"],
                rollout["terminations"],
                rollout["truncations"],
                args.gamma,
                args.gae_lambda,
            )
            batch = flatten_valid(rollout, advantages, returns)

            # 3. Optimize the clipped loss for K epochs of minibatch steps.
            out.timer("update")
            update = ppo_update(agent, optimizer, batch, generator, args, ent_coef)
            out.log_iteration(state, optimizer.param_groups[0]["lr"], ent_coef, batch, update)
            out.evaluate_and_save(state, agent, obs_rms, device)  # as --eval-every and --save-* ask
            if interrupted:
                break
        out.save_at_end(state, interrupted)
    envs.close()
    return finish(args, out, state, interrupted, agent, obs_rms, reward_scaler, device)


# %% Plumbing: the rollout's fast sampler, validation, seeding, logging, checkpoints and exact resume, evaluation, main
def policy_sampler(agent: Agent, device: torch.device):
    """A function obs -> actions that draws one action per env from `agent.policy(obs)`, as
    `agent.act(obs)` does, with the very same numbers (a test checks), at a fraction of its cost
    on a few rows (benchmark/acting.py times both): the actor runs as a plain function
    (`plain_forward`), and the std is computed once. Build and call it in torch.inference_mode(),
    anew for each rollout."""
    actor = plain_forward(agent.actor)
    std = agent.actor_logstd.exp()

    def sample(obs: np.ndarray) -> np.ndarray:
        mean = actor(torch.from_numpy(obs).to(device))
        return (mean + std * torch.randn_like(mean)).cpu().numpy()

    return sample


def plain_forward(net: nn.Sequential):
    """`net`'s forward pass as a plain function: the same ops (a test checks), without nn.Module's
    per-call machinery, which costs as much as the arithmetic on a few rows. It holds the
    parameters themselves, so it stays current through the updates. A layer other than Linear,
    Tanh and ReLU runs as the module it is."""
    activations = {nn.Tanh: torch.tanh, nn.ReLU: torch.relu}
    layers = []
    for module in net:
        if isinstance(module, nn.Linear):
            layers.append((module.weight, module.bias))
        else:
            layers.append(activations.get(type(module), module))

    def forward(x: torch.Tensor) -> torch.Tensor:
        for layer in layers:
            if isinstance(layer, tuple):
                weight, bias = layer
                x = nn.functional.linear(x, weight, bias)
            else:
                x = layer(x)
        return x

    return forward


def fail(message: str) -> None:
    """Bad input ends the program with one line on stderr and exit code 2, before anything is built."""
    print(f"{SCRIPT}: error: {message}", file=sys.stderr)
    sys.exit(2)


def check_args(args: Args) -> None:
    """Every flag's range, and the flags that exclude each other, checked in order."""
    positive = (
        "total_timesteps",
        "num_envs",
        "num_steps",
        "num_minibatches",
        "update_epochs",
        "target_window",
        "learning_rate",
        "clip_coef",
        "max_grad_norm",
    )
    for name in positive:
        if not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    available = {"cuda": torch.cuda.is_available, "mps": torch.backends.mps.is_available}
    if not (0 < args.gamma <= 1 and 0 <= args.gae_lambda <= 1):
        fail("--gamma must be in (0, 1] and --gae-lambda in [0, 1]")
    if not (args.ent_coef >= 0 and args.vf_coef >= 0):
        fail("--ent-coef and --vf-coef must be >= 0")
    if not (args.target_kl is None or args.target_kl > 0):
        fail(f"--target-kl must be > 0 (or left out), got {args.target_kl}")
    if args.save_every < 0:
        fail(f"--save-every must be >= 0 (0: only at the end), got {args.save_every}")
    if args.eval_every < 0:
        fail(f"--eval-every must be >= 0 (0: never), got {args.eval_every}")
    if args.eval_every and args.eval_episodes <= 0:
        fail("--eval-every needs --eval-episodes >= 1")
    if args.eval_episodes < 0 or not all(h > 0 for h in args.hidden_sizes):
        fail("--eval-episodes must be >= 0 and every --hidden-sizes entry > 0")
    if batch_size % args.num_minibatches != 0:
        fail(
            f"--num-envs * --num-steps = {batch_size} is not divisible by "
            f"--num-minibatches {args.num_minibatches}; pick a divisor of {batch_size}"
        )
    if args.total_timesteps < batch_size:
        fail(f"--total-timesteps {args.total_timesteps} is less than one rollout of {batch_size} steps; raise it")
    if args.resume is not None and args.eval_checkpoint is not None:
        fail("--resume and --eval-checkpoint exclude each other")
    if args.eval_checkpoint is not None and args.eval_episodes <= 0:
        fail("--eval-checkpoint needs --eval-episodes >= 1")
    if args.env_kwargs and args.vectorization == "native":
        fail("--env-kwargs are the env's, not its batched implementation's: use --vectorization sync or async")
    if "render_mode" in args.env_kwargs:
        fail("--env-kwargs render_mode is this script's to set (--capture-video records the evaluation)")
    if args.device in available and not available[args.device]():
        fail(f"--device {args.device} was asked for but {args.device.upper()} is not available; use --device cpu")


def check_env(env_id: str, env_kwargs: dict, capture_video: bool = False) -> None:
    """Fail now, in a line, on an unknown id, spaces this script cannot handle, or a video it could not record."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        fail(f"--env {env_id!r} is not a registered Gymnasium environment{hint}")
    try:
        env = gym.make(env_id, **env_kwargs)
    except Exception as e:  # a missing extra (its message names it), an unknown kwarg, a third-party env failing
        made = f"--env {env_id} with --env-kwargs {env_kwargs}" if env_kwargs else f"--env {env_id}"
        fail(f"{made} could not be created: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    action_space, observation_space = env.action_space, env.observation_space
    env.close()
    if capture_video:
        try:
            import moviepy  # noqa: F401  (RecordVideo's encoder)

            env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
            env.reset(seed=0)
            env.render()
            env.close()
        except (ImportError, gym.error.DependencyNotInstalled) as e:
            fail(f"--capture-video needs the video extra (pip install -e '.[video]'): {str(e).splitlines()[0]}")
    if isinstance(action_space, gym.spaces.Discrete):
        fail(f"--env {env_id} has a discrete action space; use ppo_discrete.py for it")
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        fail(f"--env {env_id} has a {action_space} action space; this script needs a flat Box")
    if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
        fail(f"--env {env_id} has unbounded actions; this script needs finite bounds to scale its actions to")
    if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
        fail(f"--env {env_id} observations are {observation_space}; the MLP needs a flat Box (flatten them first)")


def seed_everything(seed: int, deterministic_kernels: bool, threads: int) -> None:
    """Python, numpy and torch; each env is seeded through reset(seed=...)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if deterministic_kernels:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS needs it (torch docs)
        torch.use_deterministic_algorithms(True)
    if threads > 0:
        torch.set_num_threads(threads)


def update_stats(batch: dict, update: dict, clip_coef: float) -> dict:
    """The update's logged diagnostics: KL estimates, clip fraction, explained variance, the last step's losses."""
    out = dict.fromkeys(("approx_kl", "old_approx_kl", "clipfrac", "explained_variance"), float("nan"))
    out["grad_steps"] = update["grad_steps"]
    if update["logratios"]:
        logratio = torch.cat(update["logratios"])
        stats = [approx_kl(logratio), -logratio.mean(), ((logratio.exp() - 1.0).abs() > clip_coef).float().mean()]
        out.update(zip(("approx_kl", "old_approx_kl", "clipfrac"), torch.stack(stats).tolist(), strict=True))
    y_pred, y_true = batch["values"], batch["returns"]
    var_y = y_true.var().item() if len(y_true) > 1 else 0.0
    if var_y != 0:
        out["explained_variance"] = 1 - (y_true - y_pred).var().item() / var_y
    if update["grad_steps"]:
        out.update({key: update[key].item() for key in ("policy_loss", "value_loss", "entropy")})
    return out


@contextlib.contextmanager
def stop_on_signal():
    """Ctrl-C or SIGTERM: stop after this iteration, with a checkpoint; a second one aborts. Yields the names."""
    received: list[str] = []

    def on_signal(signum, frame):
        name = signal.Signals(signum).name
        if received:  # a line, not a traceback; os.write, as print may be mid-write to stderr already
            os.write(2, f"\n{SCRIPT}: a second {name}: aborted, no checkpoint written\n".encode())
            raise SystemExit(128 + signum)  # the shell's code for death by that signal
        received.append(name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class RunOutput:
    """What a run writes and keeps: TensorBoard events, episodes.csv and the progress line (resumed: appended), the
    evaluations and the checkpoints, which `checkpoint(path)`, the run's own save, writes."""

    def __init__(self, args: Args, resume: tuple[str, dict] | None, state: LoopState, checkpoint):
        self.args, self.eval_seed = args, args.seed + 10_000  # evaluation episodes the training never saw
        name = f"{args.env.replace('/', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
        self.run_dir = os.path.dirname(os.path.abspath(resume[0])) if resume else os.path.join(args.log_dir, name)
        self.checkpoint_path, self.best_path = (os.path.join(self.run_dir, f) for f in ("agent.pt", "agent_best.pt"))
        try:
            os.makedirs(self.run_dir, exist_ok=True)
        except OSError as e:
            fail(f"--log-dir {args.log_dir!r} cannot be written: {e.strerror}")
        from torch.utils.tensorboard import SummaryWriter  # only training needs it, not --help or evaluation

        # purge_step: a resumed run hides what was logged after its checkpoint; max_queue: room for a batch.
        self.writer = SummaryWriter(self.run_dir, max_queue=1000, purge_step=state.global_step + 1 if resume else None)
        # Scalars wait here and reach the writer about once a second, stamped when logged (benchmark/README.md).
        self.events: list[tuple[int, float, dict[str, float]]] = []  # step, wall time, {tag: value}
        if resume is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        # episodes.csv, rewritten atomically: a resumed run keeps the rows up to its checkpoint and appends.
        csv_path = os.path.join(self.run_dir, "episodes.csv")
        rows = [["global_step", "env_index", "return", "length", "terminated", "truncated"]]
        if resume is not None and os.path.exists(csv_path):
            with open(csv_path, newline="") as f:
                rows += [row for row in list(csv.reader(f))[1:] if int(row[0]) <= state.global_step]
        with open(f"{csv_path}.tmp", "w", newline="") as f:
            csv.writer(f).writerows(rows)
        os.replace(f"{csv_path}.tmp", csv_path)
        self.csv_file = open(csv_path, "a", newline="")
        self.csv = csv.writer(self.csv_file)
        if resume is not None:
            print(f"resuming {self.run_dir} at step {state.global_step:,} of {args.total_timesteps:,}")
        self.start_time, self.start_step = time.time(), state.global_step
        self.last_print, self.tty = 0.0, sys.stderr.isatty()
        self.checkpoint = checkpoint  # path -> None: writes the run's checkpoint there
        self.timers: dict[str, float] = {}  # phase -> when it started, for perf/*_seconds

    def timer(self, phase: str) -> None:
        """Mark the start of an iteration's "rollout" (env steps, acting, episodes, GAE) or "update"."""
        self.timers[phase] = time.perf_counter()

    def save(self, path: str) -> None:
        self.flush()  # the TensorBoard events up to this step first: a resume finds them all
        self.checkpoint(path)

    def evaluate_and_save(self, state: LoopState, agent, obs_rms, device) -> None:
        """After an iteration: --eval-every's evaluation, then --save-best's and --save-every's checkpoints. They
        change what a run keeps, not what it learns."""
        args = self.args
        if args.eval_every and state.iteration % args.eval_every == 0:
            evaluate_now(agent, args, self, device, obs_rms, state)
        if args.save_best and is_new_best(state, args):
            self.save(self.best_path)  # after the update that ended the best iteration
        if args.save_every and state.iteration % args.save_every == 0:
            self.save(self.checkpoint_path)

    def save_at_end(self, state: LoopState, interrupted: list[str]) -> None:
        """The policy that reached --target-return, if a new best; agent.pt with --save-model, --save-every, Ctrl-C."""
        if self.args.save_best and state.solved and is_new_best(state, self.args):
            self.save(self.best_path)
        if self.args.save_model or self.args.save_every or interrupted:
            self.save(self.checkpoint_path)

    @contextlib.contextmanager
    def on_divergence(self, state: LoopState):
        """A FloatingPointError from ppo_update: say where in a line, keep the logs that show how; re-raise it."""
        try:
            yield
        except FloatingPointError as error:
            self.diverged(error, state)
            raise

    def progress(self, step: int, recent: float, sps: float, final: bool = False) -> None:
        """One live console line, redrawn at most 4 times a second (every 10 s when not a tty); `final` ends it."""
        if final or time.time() - self.last_print >= (0.25 if self.tty else 10.0):
            self.last_print, total = time.time(), self.args.total_timesteps
            eta = (total - step) / max(sps, 1e-9)
            line = f"step {step:>9,}/{total:,}  recent return {recent:9.2f}  SPS {sps:7,.0f}  ETA {eta:5.0f}s"
            end = "" if self.tty and not final else "\n"  # a tty's line is redrawn in place until the last
            print(f"\r{line}" if self.tty else line, end=end, file=sys.stderr, flush=True)

    def flush(self) -> None:
        for step, wall, values in self.events:
            for tag, value in values.items():
                self.writer.add_scalar(tag, value, step, walltime=wall)
        self.events.clear()
        self.writer.flush()

    def log_episodes(self, episodes: list) -> None:
        """episodes.csv rows and TensorBoard scalars for the episodes `track_episodes` returned."""
        for step, env_index, episode_return, length, terminated in episodes:
            self.csv.writerow([step, env_index, episode_return, length, int(terminated), int(not terminated)])
            scalars = {"charts/episodic_return": episode_return, "charts/episodic_length": length}
            self.events.append((step, time.time(), scalars))
        self.csv_file.flush()

    def log_scalar(self, tag: str, value: float, step: int) -> None:
        self.events.append((step, time.time(), {tag: value}))

    def log_iteration(self, state: LoopState, lr: float, ent_coef: float, batch: dict, update: UpdateResult):
        """The progress line, and the iteration's schedules, update diagnostics and timings in TensorBoard."""
        update_end = time.perf_counter()
        stats = update_stats(batch, update, self.args.clip_coef)
        sps = (state.global_step - self.start_step) / (time.time() - self.start_time)
        recent = float(np.mean(state.recent_returns)) if state.recent_returns else float("nan")
        self.progress(state.global_step, recent, sps)
        scalars = {
            "charts/learning_rate": lr,
            "charts/ent_coef": ent_coef,
            "charts/SPS": sps,
            "perf/rollout_seconds": self.timers["update"] - self.timers["rollout"],
            "perf/update_seconds": update_end - self.timers["update"],
        }
        for key, value in stats.items():
            scalars[f"losses/{key}"] = value
        self.events.append((state.global_step, time.time(), scalars))
        if time.time() - self.events[0][1] >= 1.0:
            self.flush()

    def diverged(self, error: FloatingPointError, state: LoopState) -> None:
        """A non-finite loss or gradient: say where, and keep what was logged, which shows how."""
        path = self.checkpoint_path
        saved = f"the last checkpoint, {path}, is untouched" if os.path.exists(path) else "no checkpoint was written"
        where = f"in iteration {state.iteration} (step {state.global_step:,})"
        print(f"{SCRIPT}: error: {error} {where}; {saved}", file=sys.stderr)
        self.flush()
        self.writer.close()

    def summary(self, state, interrupted: list[str]) -> None:
        """Print how the run ended; close episodes.csv."""
        self.flush()
        wall = time.time() - self.start_time
        recent = float(np.mean(state.recent_returns)) if state.recent_returns else float("nan")
        self.progress(state.global_step, recent, (state.global_step - self.start_step) / wall, final=True)
        if interrupted:
            print(
                f"{interrupted[0]} received: stopped at step {state.global_step:,}; "
                f"continue with --resume {self.checkpoint_path}"
            )
        self.csv_file.close()
        if interrupted:
            status = "interrupted"
        elif state.solved:
            status = "solved"
        else:
            status = "not solved" if self.args.target_return is not None else "done"
        best = ""
        score = "eval return" if self.args.eval_every else f"R{self.args.target_window}"
        if self.args.save_best and state.best_step >= 0:
            best = f"; best {score} {state.best_return:.2f} at step {state.best_step:,} in {self.best_path}"
        elif self.args.save_best:
            best = f"; no {score} to pick a best policy by, agent_best.pt not written"
        print(
            f"{state.num_episodes} episodes, R{self.args.target_window} {recent:.2f}, "
            f"{state.global_step:,} steps, {wall:.1f} s, {status}{best}; logs in {self.run_dir}"
        )


def evaluate_now(agent, args: Args, out: RunOutput, device, obs_rms, state: LoopState) -> None:
    """--eval-every: the deterministic policy's mean return on the final evaluation's episodes,
    logged and kept in `state.eval_return`, which --save-best reads."""
    returns = evaluate(agent, args.env, args.env_kwargs, args.eval_episodes, out.eval_seed, device, None, obs_rms)
    state.eval_return = float(returns.mean())
    out.log_scalar("eval/mean_return", state.eval_return, state.global_step)


def is_new_best(state: LoopState, args: Args) -> bool:
    """--save-best: does this iteration set a record? The score is the evaluation's mean return on
    the iterations that ran one with --eval-every, else the mean return of the last
    `target_window` training episodes. A record is kept in `state`."""
    if args.eval_every:
        evaluated = state.iteration % args.eval_every == 0 and not state.solved
        score = state.eval_return if evaluated else math.nan
    else:
        full = len(state.recent_returns) == args.target_window
        score = float(np.mean(state.recent_returns)) if full else math.nan
    if not score > state.best_return:  # NaN, nothing to score, is no record either
        return False
    state.best_return = score
    state.best_step = state.global_step
    return True


def finish(args: Args, out: RunOutput, state: LoopState, interrupted: list[str], agent, obs_rms, reward_scaler, device):
    """The summary line, then (unless interrupted) the final evaluation; the run's result."""
    out.summary(state, interrupted)
    result = {
        "run_dir": out.run_dir,
        "global_step": state.global_step,
        "solved": state.solved,
        "episodes": state.num_episodes,
        "agent": agent,
        "obs_rms": obs_rms,
        "reward_scaler": reward_scaler,
    }
    if args.eval_episodes > 0 and not interrupted:
        videos = os.path.join(out.run_dir, "videos") if args.capture_video else None
        returns = evaluate(agent, args.env, args.env_kwargs, args.eval_episodes, out.eval_seed, device, videos, obs_rms)
        out.writer.add_scalar("eval/mean_return", returns.mean(), state.global_step)
        print(f"eval: {len(returns)} episodes, return {returns.mean():.2f} +- {returns.std():.2f}")
        result["eval_returns"] = returns
    out.writer.close()
    return result


def save_checkpoint(path: str, agent, optimizer, args: Args, obs_rms, reward_scaler, envs, generator, state: LoopState):
    """Everything --resume needs: weights, optimizer, statistics, the loop's state, every RNG and the env states,
    as tensors and plain values (pitfall 10). Atomic: a crash mid-save leaves the previous checkpoint."""
    loop = {k: torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v for k, v in vars(state).items()}
    loop["reward_returns"] = None if reward_scaler is None else torch.from_numpy(reward_scaler.returns.copy())
    name, keys, *rest = np.random.get_state()
    numpy_state = (name, torch.from_numpy(keys.astype(np.int64)), *rest)
    loop["rng"] = {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": numpy_state,
        "python": random.getstate(),
    }
    loop["envs"] = []  # per env layer: numbers (CartPole's `state`, a TimeLimit's count), numpy RNGs, MuJoCo data
    for layer in env_layers(envs):
        saved = {}
        for attr, value in vars(layer).items():
            if isinstance(value, np.random.Generator):
                saved[attr] = {"bit_generator": value.bit_generator.state}
            elif isinstance(value, (np.ndarray, np.generic)) and value.dtype.kind in "biuf":
                saved[attr] = torch.from_numpy(np.array(value))
            elif value is None or isinstance(value, (bool, int, float)):
                saved[attr] = value
        if hasattr(getattr(layer, "data", None), "qacc_warmstart"):  # a MuJoCo env: its simulator's data
            arrays = {k: torch.from_numpy(v.copy()) for k, v in mujoco_arrays(layer.data).items()}
            saved["mujoco"] = {"time": float(layer.data.time), **arrays}
        loop["envs"].append(saved)
    loop["envs"] = loop["envs"] or None  # async vectorization: no env state within reach
    contents = {
        "script": SCRIPT,
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "args": dataclasses.asdict(args),
        "global_step": loop["global_step"],
        "obs_rms": None if obs_rms is None else rms_state(obs_rms),
        "loop": loop,
        "reward_rms": None if reward_scaler is None else rms_state(reward_scaler.rms),
    }
    torch.save(contents, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def rms_state(rms: RunningMeanStd) -> dict:
    """Tensors and floats, so the checkpoint loads with torch.load(weights_only=True) (pitfall 10)."""
    return {
        "mean": torch.tensor(rms.mean),
        "var": torch.tensor(rms.var),
        "count": float(rms.count),
        "nonzero": torch.tensor(rms.nonzero),
    }


def load_rms(rms: RunningMeanStd, state: dict) -> RunningMeanStd:
    rms.mean, rms.var, rms.count = state["mean"].numpy(), state["var"].numpy(), float(state["count"])
    # A checkpoint from before the count of non-zero rows: every feature dense, as it was normalized then.
    rms.nonzero = state["nonzero"].numpy() if "nonzero" in state else np.full_like(rms.mean, rms.count)
    return rms


def restore_run(resume: tuple[str, dict], envs, agent, optimizer, obs_rms, reward_scaler, generator) -> LoopState:
    """--resume: put a checkpoint's contents back into freshly built objects; return the loop's state.
    `resume` is (the checkpoint's path, its contents)."""
    path, contents = resume
    agent.load_state_dict(contents["agent"])
    optimizer.load_state_dict(contents["optimizer"])
    if obs_rms is not None:
        load_rms(obs_rms, contents["obs_rms"])
    if reward_scaler is not None:
        load_rms(reward_scaler.rms, contents["reward_rms"])
        reward_scaler.returns = contents["loop"]["reward_returns"].numpy().copy()
    loop = dict(contents["loop"])
    for layer, saved in zip(env_layers(envs), loop.pop("envs"), strict=True):  # what save_checkpoint took of each
        for attr, value in saved.items():
            if attr == "mujoco":
                layer.data.time = value["time"]
                for key, array in mujoco_arrays(layer.data).items():
                    if array.shape == value[key].shape:  # the rest: per-contact scratch that mj_step rebuilds
                        array[...] = value[key].numpy()
            elif isinstance(value, dict):
                getattr(layer, attr).bit_generator.state = value["bit_generator"]
            elif isinstance(value, torch.Tensor):
                setattr(layer, attr, value.numpy().copy()[()])  # [()]: a 0-d array back to a numpy scalar
            else:
                setattr(layer, attr, value)
    rng = loop.pop("rng")
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["generator"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    random.setstate(rng["python"])
    loop = {k: v.numpy().copy() if isinstance(v, torch.Tensor) else v for k, v in loop.items()}
    state = LoopState(**{f.name: loop[f.name] for f in dataclasses.fields(LoopState) if f.name in loop})
    # --save-best may have written agent_best.pt after this checkpoint: its record is the one to beat.
    best_path = os.path.join(os.path.dirname(os.path.abspath(path)), "agent_best.pt")
    if os.path.exists(best_path):
        best = torch.load(best_path, map_location="cpu", weights_only=True)["loop"]
        if best.get("best_return", -math.inf) > state.best_return:
            state.best_return = best["best_return"]
            state.best_step = best["best_step"]
    return state


def mujoco_arrays(data) -> dict:
    """Every writable array of a MuJoCo env's MjData (positions, velocities, the solver's warm start, derived
    quantities some rewards read): with them restored, the next step is bit-identical."""
    arrays = {}
    for name in dir(data):
        with contextlib.suppress(Exception):  # a few MjData properties raise for some models
            value = getattr(data, name)
            if not name.startswith("_") and isinstance(value, np.ndarray) and value.flags.writeable:
                arrays[name] = value
    return arrays


def env_layers(envs: gym.vector.VectorEnv) -> list:
    """What holds the envs' state: a native vector env; a sync one and each wrapper and env in it (async: none)."""
    if isinstance(envs, gym.vector.AsyncVectorEnv):
        return []
    layers = [envs]
    for env in getattr(envs, "envs", []):
        layers.append(env)
        while isinstance(env, gym.Wrapper):
            layers.append(env := env.env)
    return layers


def load_checkpoint(path: str, flag: str) -> tuple[dict, Args]:
    """The checkpoint and the Args it was trained with, or one line and exit 2."""
    if not os.path.isfile(path):
        fail(f"{flag} {path!r}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)  # tensors and plain values: safe to load
    except Exception as e:
        fail(f"{flag} {path!r} is not a readable checkpoint ({type(e).__name__}); was it fully written?")
    if not isinstance(state, dict) or state.get("script") != SCRIPT:
        other = state.get("script") if isinstance(state, dict) else None
        fail(f"{flag} {path!r} was written by {other or 'something else'}, not {SCRIPT}; load it with that script")
    saved = {"anneal_ent": False, **state["args"]}  # a checkpoint older than --anneal-ent kept its bonus constant
    return state, Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})  # lists: tuples


def evaluate(
    agent, env_id: str, env_kwargs: dict, episodes: int, seed: int, device, video_dir: str | None, obs_rms
) -> np.ndarray:
    """Play deterministic-policy episodes in a fresh env; return their raw returns. `obs_rms` is only read."""
    env = gym.make(env_id, render_mode="rgb_array" if video_dir else None, **env_kwargs)
    if video_dir:
        env = gym.wrappers.RecordVideo(env, video_dir, episode_trigger=lambda _: True, disable_logger=True)
    returns = []
    for episode in range(episodes):
        (obs, _), done, total = env.reset(seed=seed + episode), False, 0.0
        while not done:
            with torch.no_grad():
                obs = obs if obs_rms is None else obs_rms.normalize(obs)
                obs_tensor = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                action = agent.act(obs_tensor, greedy=True)
            obs, reward, terminated, truncated, _ = env.step(to_env_action(action[0].cpu().numpy(), env.action_space))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.array(returns)


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    check_args(args)
    if args.eval_checkpoint is not None:  # rebuild the agent from the checkpoint's own args, play, report
        state, saved = load_checkpoint(args.eval_checkpoint, "--eval-checkpoint")
        check_env(saved.env, saved.env_kwargs, args.capture_video)
        seed_everything(args.seed, False, args.threads)
        env = gym.make(saved.env, **saved.env_kwargs)
        agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], saved.hidden_sizes, saved.activation)
        env.close()
        agent.load_state_dict(state["agent"])
        obs_rms = None if state["obs_rms"] is None else load_rms(RunningMeanStd(), state["obs_rms"])
        run_dir = os.path.dirname(os.path.abspath(args.eval_checkpoint))  # a video folder per evaluation, beside it
        video_dir = os.path.join(run_dir, "videos", f"eval_{int(time.time())}") if args.capture_video else None
        returns = evaluate(
            agent, saved.env, saved.env_kwargs, args.eval_episodes, args.seed, torch.device("cpu"), video_dir, obs_rms
        )
        print(f"{saved.env}: {len(returns)} episodes, return {returns.mean():.2f} +- {returns.std():.2f}")
    elif args.resume is not None:
        state, saved = load_checkpoint(args.resume, "--resume")
        if (state.get("loop") or {}).get("envs") is None:
            fail(
                f"--resume {args.resume!r} holds no env state to continue from (async vectorization, or an "
                "older version of this script); it can still be evaluated with --eval-checkpoint"
            )
        if "param_groups" not in (state.get("optimizer") or {}):
            fail(
                f"--resume {args.resume!r} holds the optimizer state of an older version of this script "
                "(its own Adam); it can still be evaluated with --eval-checkpoint"
            )
        check_env(saved.env, saved.env_kwargs, saved.capture_video)
        train_or_exit(saved, resume=(args.resume, state))
    else:
        check_env(args.env, args.env_kwargs, args.capture_video)
        train_or_exit(args)


def train_or_exit(args: Args, resume: tuple[str, dict] | None = None) -> None:
    """`train`, and exit code 1 if it diverged: its line on stderr already says where."""
    try:
        train(args, resume)
    except FloatingPointError:
        sys.exit(1)


if __name__ == "__main__":
    main()
