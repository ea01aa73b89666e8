"""PPO for continuous (Box) action spaces, in one file: clipped surrogate, GAE, Gaussian policy,
observation and reward normalization, vectorized Gymnasium 1.x envs.

Usage:
    python ppo_continuous.py --env Pendulum-v1                     # train; stops at --total-timesteps
    python ppo_continuous.py --env Pendulum-v1 --target-return -200  # ...or once the last 20 episodes average -200
    python ppo_continuous.py --env HalfCheetah-v5 --total-timesteps 1000000 --save-model  # needs the mujoco extra
    python ppo_continuous.py --eval-checkpoint runs/<run>/agent.pt --eval-episodes 10 --capture-video
    python ppo_continuous.py --help                                 # every flag, with its meaning

Each run writes to `runs/<env>__<exp-name>__<seed>__<time>/`:
    events.out.tfevents.*  TensorBoard (`tensorboard --logdir runs`): charts/episodic_return, charts/SPS,
                           losses/policy_loss, losses/value_loss, losses/entropy, losses/approx_kl, ...
    episodes.csv           one row per finished training episode (raw env return, length, how it ended)
    agent.pt               with --save-model: weights, normalization statistics, optimizer, args, global
                           step (torch.load-able with weights_only=True)

References: Schulman et al. 2017 (PPO, arXiv:1707.06347), Schulman et al. 2016 (GAE, arXiv:1506.02438),
Huang et al. 2022, "The 37 Implementation Details of PPO" (ICLR blog track), Engstrom et al. 2020,
"Implementation Matters in Deep Policy Gradients" (reward scaling).
"""

import csv
import dataclasses
import difflib
import math
import os
import random
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro

SCRIPT = "ppo_continuous.py"


@dataclass
class Args:
    env: str = "Pendulum-v1"
    """Gymnasium environment id with a Box action space and a flat Box observation space."""
    seed: int = 1
    """Seed for the environments, torch, numpy and Python's `random`; same seed, same run (on CPU)."""
    total_timesteps: int = 100_000
    """Environment steps to train for, summed over all parallel envs."""
    num_envs: int = 8
    """Parallel environments; one rollout collects `num_envs * num_steps` transitions."""
    num_steps: int = 128
    """Steps each environment takes per rollout (the horizon T of the paper). Typical: 16 to 2048."""
    learning_rate: float = 1e-3
    """Adam learning rate (shared by actor and critic). Typical: 1e-4 to 3e-3."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over `total_timesteps`."""
    gamma: float = 0.95
    """Discount factor. Typical: 0.9 (short-horizon control) to 0.999."""
    gae_lambda: float = 0.95
    """GAE lambda: 0 is one-step TD (low variance, biased), 1 is Monte Carlo (unbiased, high variance)."""
    num_minibatches: int = 16
    """Minibatches per epoch; must divide `num_envs * num_steps`."""
    update_epochs: int = 10
    """Passes over each rollout (K in the paper). Typical: 3 to 20."""
    norm_adv: bool = True
    """Normalize advantages to zero mean, unit std within each minibatch."""
    clip_coef: float = 0.2
    """Surrogate clipping epsilon: the probability ratio is kept within [1 - eps, 1 + eps]. Typical: 0.1 to 0.3."""
    clip_vloss: bool = False
    """Also clip the value-function update to `clip_coef` around the rollout's value predictions."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient (c2 in the paper). Typical: 0 to 0.01."""
    vf_coef: float = 0.5
    """Value loss coefficient (c1 in the paper)."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm (actor and critic together) to this value."""
    target_kl: float | None = None
    """Stop this rollout's update as soon as a minibatch's approximate KL exceeds this (typical: 0.01 to 0.05);
    left out, no early stop."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor and of the critic MLP (two separate networks)."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Hidden-layer activation of both networks."""
    device: Literal["auto", "cpu", "cuda", "mps"] = "auto"
    """Torch device. `auto` picks the CPU: for MLPs this small, a GPU spends more time on transfers than it saves."""
    threads: int = 1
    """Torch intra-op threads; 0 keeps torch's default (all cores). 1 is fastest for small MLPs: more threads
    fight the env loop for the cores."""
    torch_deterministic: bool = True
    """On a GPU, ask torch for deterministic kernels (`torch.use_deterministic_algorithms`). CPU runs with the
    same seed match exactly either way: the kernels these MLPs use are deterministic there, so the call (about
    2 s of imports) is skipped on CPU."""
    vectorization: Literal["auto", "native", "sync", "async"] = "auto"
    """How envs run in parallel: `native` (a batched implementation of the env, e.g. CartPole), `sync` (one
    process, in turn), `async` (a subprocess per env: pays off only for slow envs). `auto`: native where the
    env has one, else sync."""
    exp_name: str = "ppo_continuous"
    """Experiment name, part of the run directory name."""
    log_dir: str = "runs"
    """Parent directory of the run directories."""
    save_model: bool = False
    """Save a checkpoint (`agent.pt` in the run directory) at the end of training. A run stopped by Ctrl-C or
    SIGTERM always saves one."""
    save_every: int = 0
    """Also write the checkpoint every this many iterations, so a crash loses at most that much (0: never)."""
    capture_video: bool = False
    """Record the evaluation episodes to `<run dir>/videos/` (needs the `video` extra)."""
    target_return: float | None = None
    """Stop training once the mean return of the last `target_window` training episodes reaches this
    (CartPole-v1: 500); left out, train for `total_timesteps`."""
    target_window: int = 20
    """Episodes averaged for `target_return` and for the progress line (R20 in the report)."""
    eval_episodes: int = 10
    """Evaluation episodes played after training (0: none) and by `--eval-checkpoint`, with the deterministic
    policy (discrete: most likely action; continuous: mean action)."""
    eval_checkpoint: str | None = None
    """Skip training: load this checkpoint, play `eval_episodes` episodes, print mean and std of the return."""
    resume: str | None = None
    """Continue the run that wrote this checkpoint, with its saved flags, in its run directory (TensorBoard run
    and episodes.csv appended): weights, optimizer, normalization statistics, RNGs, env states and counters
    are restored, so on CPU it ends exactly as an uninterrupted run would. Needs sync or native vectorization."""
    norm_obs: bool = True
    """Normalize observations by a running mean and variance (clipped to +-10); the statistics are saved in
    the checkpoint and frozen during evaluation."""
    norm_reward: bool = True
    """Scale rewards by the running std of the discounted return (discount `gamma`), clipped to +-10. Logged
    episode returns stay the raw env returns."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian policy, in units of half the action range (0: std 1,
    i.e. the whole range)."""


def fail(message: str) -> None:
    """Bad input ends the program with one line on stderr and exit code 2, before anything is built."""
    print(f"{SCRIPT}: error: {message}", file=sys.stderr)
    sys.exit(2)


def check_args(args: Args) -> None:
    positive = ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs", "target_window")
    for name in positive:
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm"):
        if not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if not 0 < args.gamma <= 1 or not 0 <= args.gae_lambda <= 1:
        fail("--gamma must be in (0, 1] and --gae-lambda in [0, 1]")
    if args.ent_coef < 0 or args.vf_coef < 0:
        fail("--ent-coef and --vf-coef must be >= 0")
    if args.target_kl is not None and not args.target_kl > 0:
        fail(f"--target-kl must be > 0 (or left out), got {args.target_kl}")
    if args.save_every < 0:
        fail(f"--save-every must be >= 0 (0: only at the end), got {args.save_every}")
    if args.eval_episodes < 0 or any(h <= 0 for h in args.hidden_sizes):
        fail("--eval-episodes must be >= 0 and every --hidden-sizes entry > 0")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        fail(
            f"--num-envs * --num-steps = {batch_size} is not divisible by --num-minibatches {args.num_minibatches}; "
            f"pick a divisor of {batch_size}"
        )
    if args.total_timesteps < batch_size:
        fail(f"--total-timesteps {args.total_timesteps} is less than one rollout of {batch_size} steps; raise it")
    if args.norm_adv and batch_size // args.num_minibatches < 2:
        fail("a minibatch of 1 sample makes advantage normalization divide by zero: lower --num-minibatches")
    if args.resume is not None and args.eval_checkpoint is not None:
        fail("--resume and --eval-checkpoint exclude each other: give one")
    if args.device == "cuda" and not torch.cuda.is_available():
        fail("--device cuda was asked for but CUDA is not available; use --device cpu")
    if args.device == "mps" and not torch.backends.mps.is_available():
        fail("--device mps was asked for but MPS is not available; use --device cpu")


def check_env(env_id: str, capture_video: bool = False) -> None:
    """Fail early, with a useful line, on an unknown id, spaces this script cannot handle, or a video that
    could not be recorded (better now than after hours of training)."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        fail(f"--env {env_id!r} is not a registered Gymnasium environment{hint}")
    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as e:
        fail(f"--env {env_id} needs an optional dependency: {str(e).splitlines()[0]}")
    except Exception as e:  # a third-party env can fail in any way; the user needs the reason, not a trace
        fail(f"--env {env_id} could not be created: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    action_space, observation_space = env.action_space, env.observation_space
    env.close()
    if capture_video:
        try:
            import moviepy  # noqa: F401  (RecordVideo's encoder)

            env = gym.make(env_id, render_mode="rgb_array")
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
        fail(
            f"--env {env_id} observations are {observation_space}; the MLP needs a flat Box "
            "(wrap images or dicts into a flat vector first)"
        )


def make_envs(args: Args) -> gym.vector.VectorEnv:
    mode = args.vectorization
    if mode == "auto":
        mode = "native" if gym.spec(args.env).vector_entry_point else "sync"
    if mode == "native":
        # A batched implementation steps all envs in a few numpy ops: CartPole runs ~10x faster than sync.
        return gym.make_vec(args.env, args.num_envs, vectorization_mode="vector_entry_point")
    # Gymnasium 1.x defaults to the NEXT_STEP autoreset mode, which the rollout below is written for.
    return gym.make_vec(args.env, args.num_envs, vectorization_mode=mode)


def mujoco_arrays(data) -> dict:
    """Every writable array of a MuJoCo env's MjData: positions, velocities, controls, the solver's warm start,
    and the quantities derived from them (body positions, contact forces) that some envs read before they
    step (Ant's and Humanoid's rewards do). With them all restored, the next step is bit-identical."""
    arrays = {}
    for name in dir(data):
        try:
            value = getattr(data, name)
        except Exception:  # a few MjData properties raise for some models
            continue
        if not name.startswith("_") and isinstance(value, np.ndarray) and value.flags.writeable:
            arrays[name] = value
    return arrays


def env_layers(envs: gym.vector.VectorEnv) -> list:
    """The objects that hold the envs' state: a native vector env itself; a sync one and every layer (each
    wrapper and the env) of each of its envs. Async envs live in other processes: none."""
    if isinstance(envs, gym.vector.AsyncVectorEnv):
        return []
    layers = [envs]
    for env in getattr(envs, "envs", []):
        layers.append(env)
        while isinstance(env, gym.Wrapper):
            env = env.env
            layers.append(env)
    return layers


def env_state(envs: gym.vector.VectorEnv) -> list[dict] | None:
    """Snapshot every env's state for --resume, as tensors and plain values (the checkpoint stays
    weights_only): its numeric arrays and numbers (CartPole's `state`, the time limit's step counter), its
    numpy RNGs, and a MuJoCo env's simulator data. None under async vectorization."""
    layers = env_layers(envs)
    if not layers:
        return None
    snapshot = []
    for layer in layers:
        state = {}
        for name, value in vars(layer).items():
            if isinstance(value, np.random.Generator):
                state[name] = {"bit_generator": value.bit_generator.state}
            elif isinstance(value, (np.ndarray, np.generic)) and value.dtype.kind in "biuf":
                state[name] = torch.from_numpy(np.array(value))
            elif value is None or isinstance(value, (bool, int, float)):
                state[name] = value
        if hasattr(getattr(layer, "data", None), "qacc_warmstart"):  # a MuJoCo env: its simulator's data
            arrays = {k: torch.from_numpy(v.copy()) for k, v in mujoco_arrays(layer.data).items()}
            state["mujoco"] = {"time": float(layer.data.time), **arrays}
        snapshot.append(state)
    return snapshot


def load_env_state(envs: gym.vector.VectorEnv, snapshot: list[dict]) -> None:
    for layer, state in zip(env_layers(envs), snapshot, strict=True):
        for name, value in state.items():
            if name == "mujoco":
                layer.data.time = value["time"]
                for key, array in mujoco_arrays(layer.data).items():
                    if array.shape == value[key].shape:  # the rest: per-contact scratch that mj_step rebuilds
                        array[...] = value[key].numpy()
            elif isinstance(value, dict):
                getattr(layer, name).bit_generator.state = value["bit_generator"]
            elif isinstance(value, torch.Tensor):
                setattr(layer, name, value.numpy().copy()[()])  # [()]: a 0-d array back to a numpy scalar
            else:
                setattr(layer, name, value)


def layer_init(layer: nn.Linear, gain: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)  # orthogonal init: implementation detail 2 of the 37
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(sizes: list[int], activation: type[nn.Module], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for n_in, n_out in zip(sizes[:-2], sizes[1:-1], strict=True):
        layers += [layer_init(nn.Linear(n_in, n_out)), activation()]
    layers.append(layer_init(nn.Linear(sizes[-2], sizes[-1]), gain=out_gain))
    return nn.Sequential(*layers)


def as_function(net: nn.Sequential) -> Callable[[torch.Tensor], torch.Tensor]:
    """`net` as a plain function: the same ops in the same order, so the same results (a test checks), for the
    rollout's per-step calls on a few rows. There nn.Module's call machinery (hook checks and parameter lookups
    in every layer) costs as much as the arithmetic: acting takes a fifth less time. It holds the parameters
    themselves, which the optimizer updates in place, so it stays current."""
    activations = {nn.Tanh: torch.tanh, nn.ReLU: torch.relu}  # any other layer is called as the module it is
    layers = [(m.weight, m.bias) if isinstance(m, nn.Linear) else activations.get(type(m), m) for m in net]

    def forward(x: torch.Tensor) -> torch.Tensor:
        for layer in layers:
            x = nn.functional.linear(x, *layer) if isinstance(layer, tuple) else layer(x)
        return x

    return forward


class Agent(nn.Module):
    """Separate actor and critic MLPs; the policy is a diagonal Gaussian with the actor's output as its mean
    and a learned, state-independent log-std. It acts in [-1, 1] units: `to_env_action` maps those onto the
    env's bounds, so one `init_log_std` means the same exploration for every env."""

    def __init__(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box, args: Args):
        super().__init__()
        obs_dim, act = observation_space.shape[0], {"tanh": nn.Tanh, "relu": nn.ReLU}[args.activation]
        self.critic = mlp([obs_dim, *args.hidden_sizes, 1], act, out_gain=1.0)
        # Gain 0.01 makes the initial mean near 0, the middle of the action range.
        self.actor = mlp([obs_dim, *args.hidden_sizes, action_space.shape[0]], act, out_gain=0.01)
        self.actor_logstd = nn.Parameter(torch.full((action_space.shape[0],), args.init_log_std))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def log_prob(self, action: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Gaussian log-density, summed over the independent action dimensions."""
        z = (action - mean) / self.actor_logstd.exp()
        return (-0.5 * z.square() - self.actor_logstd - 0.5 * math.log(2 * math.pi)).sum(-1)

    def evaluate(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probability of given actions, entropy and value under the current parameters."""
        mean = self.actor(obs)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.actor_logstd).sum().expand(mean.shape[:-1])
        return self.log_prob(action, mean), entropy, self.value(obs)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action, for evaluation."""
        return self.actor(obs)


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Clip the policy's [-1, 1]-unit action and rescale it to the env's bounds. Only this copy is clipped:
    the rollout stores and scores the sampled action, so its log-probability stays exact (PITFALLS 6)."""
    return space.low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (space.high - space.low)


class RunningMeanStd:
    """Mean and variance of everything seen so far, merged batch by batch (Chan et al. 1979), in float64."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x: np.ndarray) -> None:
        # Called every step on a few rows, where np.mean and np.var cost more in their Python wrappers than
        # in arithmetic; sum / n is what they compute, so the statistics are the same to the last bit.
        n = x.shape[0]
        batch_mean = x.sum(axis=0) / n
        batch_var = np.square(x - batch_mean).sum(axis=0) / n
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip)

    def state_dict(self) -> dict:
        # Tensors and floats only, so the checkpoint loads with torch.load(weights_only=True) (PITFALLS 10).
        return {
            "mean": torch.tensor(self.mean),
            "var": torch.tensor(self.var),
            "count": float(self.count),
        }

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"].numpy(), state["var"].numpy(), float(state["count"])


def normalized(obs: np.ndarray, obs_rms: RunningMeanStd | None) -> np.ndarray:
    return obs if obs_rms is None else obs_rms.normalize(obs)


class RewardScaler:
    """Divide rewards by the running std of the discounted return, so value targets have about unit scale
    whatever the env's reward units. Its discount is the training `gamma` (PITFALLS 8)."""

    def __init__(self, num_envs: int, gamma: float):
        self.gamma, self.rms, self.returns = gamma, RunningMeanStd(), np.zeros(num_envs)

    def __call__(self, reward: np.ndarray, valid: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + reward
        if valid.any():  # reset steps carry no reward and no return
            self.rms.update(self.returns[valid])
        self.returns[done] = 0.0
        return np.clip(reward / np.sqrt(self.rms.var + 1e-8), -10.0, 10.0)


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminations: torch.Tensor,
    truncations: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized Advantage Estimation, one backward pass over time. All inputs are (T, num_envs).

    `next_values[t]` is V of the observation that followed step t: for a truncated episode that is the
    real final observation, so the cut-off tail is bootstrapped; a terminated episode has no future
    (delta = r - V). Either way the advantage recursion stops at an episode end, so two episodes
    collected back to back by one env never leak into each other. Returns (advantages, returns).
    """
    not_terminated = 1.0 - terminations.float()
    not_done = 1.0 - torch.maximum(terminations, truncations).float()
    deltas = rewards + gamma * next_values * not_terminated - values
    # The recursion is T dependent steps on rows of num_envs floats: as numpy row ops they cost a tenth of
    # what tensor ops do (per-op dispatch, not arithmetic), with the same float32 results.
    deltas, decay = deltas.cpu().numpy(), (gamma * gae_lambda * not_done).cpu().numpy()
    advantages = np.zeros_like(deltas)
    last = np.zeros_like(deltas[0])
    for t in reversed(range(len(deltas))):
        last = deltas[t] + decay[t] * last
        advantages[t] = last
    advantages = torch.from_numpy(advantages).to(values.device)
    return advantages, advantages + values


def collect_rollout(envs, agent, next_obs, autoreset, num_steps, device, obs_rms, reward_scaler):
    """Step all envs `num_steps` times with the current policy; `obs_rms` and `reward_scaler` (None: off)
    are updated along the way, and the rollout holds the normalized observations and scaled rewards.

    Gymnasium 1.x autoreset (NEXT_STEP mode): the step that ends an episode returns the episode's real
    final observation; the *next* step() call on that env ignores its action and only resets, returning
    the first observation of a new episode with reward 0. That reset step is not a transition, so its
    row is marked invalid and kept out of the loss; its value prediction, made on the final
    observation, is exactly the bootstrap value a truncated episode needs.

    Returns the rollout tensors, each (num_steps, num_envs, ...), and the observation and autoreset
    flags that the next rollout starts from.
    """
    num_envs = envs.num_envs
    # numpy buffers: a row written into a numpy array costs a fraction of a microsecond, into a torch tensor
    # several. Row T of `obs` holds the observation the next rollout starts from, for the bootstrap value.
    obs = np.zeros((num_steps + 1, num_envs, *envs.single_observation_space.shape), dtype=np.float32)
    actions = np.zeros((num_steps, num_envs, *envs.single_action_space.shape), dtype=np.float32)
    rewards = np.zeros((num_steps, num_envs), dtype=np.float32)
    raw_rewards = np.zeros((num_steps, num_envs), dtype=np.float32)
    terminations = np.zeros((num_steps, num_envs), dtype=bool)
    truncations = np.zeros((num_steps, num_envs), dtype=bool)
    valid = np.zeros((num_steps, num_envs), dtype=bool)
    with torch.inference_mode():
        # Acting is the rollout's only per-step network call, on a few rows: the actor as a plain function, and
        # the std computed once. The noise is drawn per step: unlike the discrete script's exponential noise, a
        # bulk torch.randn would give other numbers (CPU normal sampling fills a tensor in blocks). Torch here
        # rather than the discrete script's numpy version of the actor: numpy rounds differently, which there
        # changes an action only at a near-tie of the argmax but here moves every action in its last bits, and
        # so every trajectory after it, away from the results in benchmark/ (to switch, rerun those).
        actor, std = as_function(agent.actor), agent.actor_logstd.exp()
        for t in range(num_steps):
            if obs_rms is not None:
                obs_rms.update(next_obs)
            obs[t] = normalized(next_obs, obs_rms)
            mean = actor(torch.from_numpy(obs[t]).to(device))
            # A sample of the Gaussian policy in two tensor ops; a torch.distributions.Normal costs more than the net.
            actions[t] = (mean + std * torch.randn_like(mean)).cpu().numpy()
            valid[t] = ~autoreset
            next_obs, reward, terminated, truncated, _ = envs.step(to_env_action(actions[t], envs.single_action_space))
            raw_rewards[t], terminations[t], truncations[t] = reward, terminated, truncated
            autoreset = terminated | truncated
            rewards[t] = reward if reward_scaler is None else reward_scaler(reward, valid[t], autoreset)
    obs[num_steps] = normalized(next_obs, obs_rms)
    arrays = {"obs": obs, "actions": actions, "rewards": rewards, "terminations": terminations,
              "truncations": truncations, "valid": valid}  # fmt: skip
    arrays["raw_rewards"] = raw_rewards
    rollout = {key: torch.from_numpy(array).to(device) for key, array in arrays.items()}
    # Log-probabilities and values in one batched pass over the whole rollout, rather than T small ones: the
    # parameters have not changed since the actions were sampled, so these are the rollout policy's own.
    with torch.no_grad():
        rollout["logprobs"], _, rollout["values"] = agent.evaluate(rollout["obs"][:-1], rollout["actions"])
        rollout["next_values"] = torch.cat([rollout["values"][1:], agent.value(rollout["obs"][-1:])])
    rollout["obs"] = rollout["obs"][:-1]
    return rollout, next_obs, autoreset


def flatten_valid(rollout: dict, advantages: torch.Tensor, returns: torch.Tensor) -> dict:
    """Flatten (T, num_envs) to (batch,) and drop the autoreset rows, which hold no transition."""
    keep = rollout["valid"].reshape(-1)
    batch = {k: rollout[k].reshape(-1, *rollout[k].shape[2:])[keep] for k in ("obs", "actions", "logprobs", "values")}
    batch["advantages"] = advantages.reshape(-1)[keep]
    batch["returns"] = returns.reshape(-1)[keep]
    return batch


class Adam:
    """Adam (Kingma & Ba 2015) with global-norm gradient clipping: what torch.optim.Adam(fused=True) and
    nn.utils.clip_grad_norm_ compute, on the kernels they call (on CPU bit for bit; a test checks). Why not them:
    building a torch.optim optimizer imports torch._dynamo (about 1 s and 70 MB, a fifth of the time CartPole
    takes to solve), and their Python wrappers cost ~100 µs per gradient step, a tenth of the whole step here.
    `torch._fused_adam_` and `torch._foreach_*` are private ops: should a torch release change them, that test
    fails, and `torch.optim.Adam(params, lr=lr, eps=eps, fused=True)` with `clip_grad_norm_` is the drop-in
    replacement. Unlike torch.optim it expects a gradient on every parameter (the PPO loss reaches them all)."""

    def __init__(self, params, lr: float, eps: float, betas: tuple[float, float] = (0.9, 0.999)):
        self.params, self.lr, self.eps, self.betas = list(params), lr, eps, betas
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        # One step counter for all tensors, float32 on their device, as the fused kernel expects.
        self.steps = torch.zeros((), dtype=torch.float32, device=self.params[0].device)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None  # rather than zeroing: backward then writes the gradient instead of adding to it

    @torch.no_grad()
    def clip_grad_norm(self, max_norm: float) -> torch.Tensor:
        """Scale all gradients by one factor so that their joint L2 norm is at most `max_norm`; return the norm
        before clipping."""
        grads = [p.grad for p in self.params]
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        torch._foreach_mul_(grads, torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

    @torch.no_grad()
    def step(self) -> None:
        self.steps += 1
        grads = [p.grad for p in self.params]
        torch._fused_adam_(self.params, grads, self.exp_avg, self.exp_avg_sq, [], [self.steps] * len(self.params),
                           lr=self.lr, beta1=self.betas[0], beta2=self.betas[1], eps=self.eps, weight_decay=0.0,
                           amsgrad=False, maximize=False)  # fmt: skip

    def state_dict(self) -> dict:
        return {"steps": self.steps, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "lr": self.lr}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.steps.copy_(state["steps"])
            for mine, saved in zip(self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"], strict=True):
                mine.copy_(saved)
        self.lr = state["lr"]


def approx_kl(logratio: torch.Tensor) -> torch.Tensor:
    """Schulman's unbiased, low-variance estimator of KL(old || new): the mean of (r - 1) - log r, where
    r = new / old probability. The naive estimator, the mean of -log r, is logged as old_approx_kl."""
    return (logratio.exp() - 1 - logratio).mean()


def ppo_update(agent, optimizer, batch, args, generator) -> dict:
    """K epochs of minibatch gradient steps on the clipped surrogate; returns the logged statistics.

    Target-KL rule: before each gradient step the minibatch's approximate KL between the rollout
    policy and the current one is checked; once it exceeds `target_kl` the whole update stops (both
    loops), without taking that step. The estimate is never stale: it is computed on the parameters
    the step would change.
    """
    n = batch["obs"].shape[0]
    logratios = []  # every scored minibatch's log-ratio, for the logged statistics: computed once, at the end
    grad_steps = 0
    for _ in range(args.update_epochs):
        # One shuffled copy of the batch per epoch, cut into minibatch views: a gather per key per minibatch
        # costs more than the small MLP's matmuls. tensor_split: autoreset rows were dropped, so minibatches
        # may differ in size by one.
        perm = torch.randperm(n, generator=generator, device=batch["obs"].device)
        shuffled = {key: value[perm].tensor_split(args.num_minibatches) for key, value in batch.items()}
        for i in range(args.num_minibatches):
            mb = {key: chunks[i] for key, chunks in shuffled.items()}
            newlogprob, entropy, newvalue = agent.evaluate(mb["obs"], mb["actions"])
            logratio = newlogprob - mb["logprobs"]
            ratio = logratio.exp()
            logratios.append(logratio.detach())
            if args.target_kl is not None and approx_kl(logratios[-1]) > args.target_kl:
                break
            mb_adv = mb["advantages"]
            if args.norm_adv:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            # Clipped surrogate (eq. 7 of the paper), negated into a loss to minimize.
            pg_loss = -torch.min(mb_adv * ratio, mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
            v_err = (newvalue - mb["returns"]) ** 2
            if args.clip_vloss:
                v_clipped = mb["values"] + (newvalue - mb["values"]).clamp(-args.clip_coef, args.clip_coef)
                v_err = torch.max(v_err, (v_clipped - mb["returns"]) ** 2)
            v_loss = 0.5 * v_err.mean()
            entropy_loss = entropy.mean()
            loss = pg_loss + args.vf_coef * v_loss
            if args.ent_coef:  # without a bonus the entropy is only logged: keep it out of the backward pass
                loss = loss - args.ent_coef * entropy_loss
            optimizer.zero_grad()
            loss.backward()
            grad_norm = optimizer.clip_grad_norm(args.max_grad_norm)
            # One check (one sync) per step, before the parameters move. The loss is in it too: a term can
            # overflow to inf while its gradient, clipped, stays finite. The terms are looked at only once it
            # fails, to name the culprit.
            if not torch.isfinite(loss.detach() + grad_norm):
                terms = {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy_loss}
                name = next((k for k, term in terms.items() if not torch.isfinite(term)), "gradient")
                raise FloatingPointError(f"non-finite {name}")
            optimizer.step()
            grad_steps += 1
        else:
            continue
        break  # the inner loop stopped on target_kl: leave the epoch loop too (PITFALLS 7)
    y_pred, y_true = batch["values"], batch["returns"]
    var_y = y_true.var().item()
    logratio = torch.cat(logratios)
    ratio = logratio.exp()
    stats = [approx_kl(logratio), -logratio.mean(), ((ratio - 1.0).abs() > args.clip_coef).float().mean()]
    out = dict(zip(("approx_kl", "old_approx_kl", "clipfrac"), torch.stack(stats).tolist(), strict=True))
    out["explained_variance"] = float("nan") if var_y == 0 else 1 - (y_true - y_pred).var().item() / var_y
    if grad_steps:
        out.update(policy_loss=pg_loss.item(), value_loss=v_loss.item(), entropy=entropy_loss.item())
    out["grad_steps"] = grad_steps
    return out


def save_checkpoint(
    path: str, agent, optimizer, args: Args, global_step: int, obs_rms, reward_scaler, loop: dict
) -> None:
    """Atomic write: a crash mid-save leaves the previous checkpoint, never a truncated file."""
    state = {
        "script": SCRIPT,
        "agent": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "args": dataclasses.asdict(args),
        "global_step": global_step,
        "obs_rms": None if obs_rms is None else obs_rms.state_dict(),
        "reward_rms": None if reward_scaler is None else reward_scaler.rms.state_dict(),
        "loop": loop,  # for --resume: see resume_state
    }
    tmp = f"{path}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def resume_state(envs, generator: torch.Generator, **loop) -> dict:
    """What --resume needs besides the weights and statistics: the loop's counters and per-env episode
    progress (`loop`; arrays become tensors), every RNG the run draws from, and the env states."""
    state = {k: torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v for k, v in loop.items()}
    name, keys, *rest = np.random.get_state()
    state["rng"] = {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": (name, torch.from_numpy(keys.astype(np.int64)), *rest),
        "python": random.getstate(),
    }
    state["envs"] = env_state(envs)
    return state


def restore_run(state: dict, envs, agent, optimizer, obs_rms, reward_scaler, generator: torch.Generator) -> dict:
    """--resume: put a checkpoint back into freshly built objects; return the loop's counters and per-env
    episode progress, arrays as numpy again."""
    agent.load_state_dict(state["agent"])
    optimizer.load_state_dict(state["optimizer"])
    if obs_rms is not None:
        obs_rms.load_state_dict(state["obs_rms"])
    if reward_scaler is not None:
        reward_scaler.rms.load_state_dict(state["reward_rms"])
    loop = dict(state["loop"])
    load_env_state(envs, loop.pop("envs"))
    rng = loop.pop("rng")
    torch.set_rng_state(rng["torch"])
    generator.set_state(rng["generator"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    random.setstate(rng["python"])
    return {k: v.numpy().copy() if isinstance(v, torch.Tensor) else v for k, v in loop.items()}


def saved_args(state: dict) -> Args:
    """The Args a checkpoint was trained with (tuples come back from torch.load as lists)."""
    return Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["args"].items()})


def load_checkpoint(path: str, flag: str) -> dict:
    if not os.path.isfile(path):
        fail(f"{flag} {path!r}: no such file")
    try:
        # weights_only=True: the file holds only tensors and plain Python values, so it loads safely.
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"{flag} {path!r} is not a readable checkpoint ({type(e).__name__}); was it fully written?")
    if not isinstance(state, dict) or state.get("script") != SCRIPT:
        other = state.get("script") if isinstance(state, dict) else None
        fail(f"{flag} {path!r} was written by {other or 'something else'}, not {SCRIPT}; load it with that script")
    return state


def evaluate(agent, env_id: str, episodes: int, seed: int, device, video_dir: str | None, obs_rms) -> np.ndarray:
    """Play deterministic-policy episodes in a fresh single env and return their raw returns. `obs_rms` is
    only read, never updated: evaluation must not shift the statistics the policy was trained with."""
    env = gym.make(env_id, render_mode="rgb_array" if video_dir else None)
    if video_dir:
        env = gym.wrappers.RecordVideo(env, video_dir, episode_trigger=lambda _: True, disable_logger=True)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                obs_t = torch.as_tensor(normalized(obs, obs_rms), dtype=torch.float32, device=device)
                action = agent.deterministic(obs_t.unsqueeze(0))
            obs, reward, terminated, truncated, _ = env.step(to_env_action(action[0].cpu().numpy(), env.action_space))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.array(returns)


class Progress:
    """One live console line, redrawn at most 4 times a second (a plain line every 10 s when not a tty)."""

    def __init__(self, total: int):
        self.total, self.last = total, 0.0
        self.tty = sys.stderr.isatty()

    def update(self, step: int, recent: float, sps: float, force: bool = False) -> None:
        now = time.time()
        if not force and now - self.last < (0.25 if self.tty else 10.0):
            return
        self.last = now
        eta = (self.total - step) / max(sps, 1e-9)
        line = f"step {step:>9,}/{self.total:,}  recent return {recent:9.2f}  SPS {sps:7,.0f}  ETA {eta:5.0f}s"
        print(f"\r{line}" if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)


def train(args: Args, resume: tuple[str, dict] | None = None) -> dict:
    """Train with `args`; `resume` = (checkpoint path, its loaded contents) continues that run instead."""
    device = torch.device("cpu" if args.device == "auto" else args.device)
    batch_size = args.num_envs * args.num_steps
    num_iterations = args.total_timesteps // batch_size
    if resume is None:
        run_name = f"{args.env.replace('/', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join(args.log_dir, run_name)
    else:
        run_dir = os.path.dirname(os.path.abspath(resume[0]))
    checkpoint_path = os.path.join(run_dir, "agent.pt")
    # Ctrl-C or SIGTERM ends the run after the current iteration, with a checkpoint; a second one aborts.
    interrupted: list[str] = []

    def on_signal(signum, frame):
        if interrupted:
            raise KeyboardInterrupt
        interrupted.append(signal.Signals(signum).name)

    previous_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        fail(f"--log-dir {args.log_dir!r} cannot be written: {e.strerror}")

    # Only training needs these, not --help or --eval-checkpoint.
    from tensorboard.compat.proto.summary_pb2 import Summary
    from torch.utils.tensorboard import SummaryWriter

    resumed_step = None if resume is None else resume[1]["global_step"]
    # A resumed run appends to its TensorBoard run; purge_step hides anything logged after the checkpoint.
    # max_queue: room for a whole batch of events (below), so handing one over never waits on the writer thread.
    writer = SummaryWriter(run_dir, max_queue=1000, purge_step=None if resume is None else resumed_step + 1)
    # Logged scalars wait here and go to the writer in one batch about once a second, each event with the time
    # it was logged at. The writer's thread checksums every event in pure Python; handed events one by one it
    # woke up a few dozen times per iteration, and each wake-up slowed this thread for ~10 ms after it: the
    # rollout and the update ran about 25% slower on a 2-core machine.
    events: list[tuple[int, float, dict[str, float]]] = []  # step, wall time, {tag: value}

    def log(step: int, values: dict[str, float]) -> None:
        """Queue one TensorBoard event holding several scalars of one step (read back as if each had its own:
        an event costs ~70 µs to write whatever its size, and an iteration logs a dozen scalars)."""
        events.append((step, time.time(), values))

    def write_events() -> None:
        # Summary protos and `file_writer.add_summary` are what `add_scalar` builds on, one scalar at a time.
        for step, wall, values in events:
            summary = Summary(value=[Summary.Value(tag=tag, simple_value=value) for tag, value in values.items()])
            writer.file_writer.add_summary(summary, step, wall)
        events.clear()
        writer.flush()

    if resume is None:
        table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    # episodes.csv: a resumed run keeps the rows up to its checkpoint (later ones, written before a crash,
    # are about to be played again) and appends. Rewritten atomically, like the checkpoint.
    csv_path = os.path.join(run_dir, "episodes.csv")
    rows = [["global_step", "env_index", "return", "length", "terminated", "truncated"]]
    if resume is not None and os.path.exists(csv_path):
        with open(csv_path, newline="") as f:
            rows += [row for row in list(csv.reader(f))[1:] if int(row[0]) <= resumed_step]
    with open(f"{csv_path}.tmp", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    os.replace(f"{csv_path}.tmp", csv_path)
    csv_file = open(csv_path, "a", newline="")
    episodes_csv = csv.writer(csv_file)

    # Seeding: Python, numpy and torch here; each env is seeded through reset(seed=...) below.
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.torch_deterministic and device.type != "cpu":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS needs it (torch docs)
        torch.use_deterministic_algorithms(True)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    generator = torch.Generator(device=device).manual_seed(args.seed)  # minibatch shuffles

    envs = make_envs(args)
    agent = Agent(envs.single_observation_space, envs.single_action_space, args).to(device)
    obs_rms = RunningMeanStd(envs.single_observation_space.shape) if args.norm_obs else None
    reward_scaler = RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None
    optimizer = Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)  # eps 1e-5: detail 3 of the 37

    next_obs, _ = envs.reset(seed=args.seed)
    autoreset = np.zeros(args.num_envs, dtype=bool)
    episode_return = np.zeros(args.num_envs)
    episode_length = np.zeros(args.num_envs, dtype=np.int64)
    recent_returns: list[float] = []
    num_episodes, global_step, solved, iteration = 0, 0, False, 0
    if resume is not None:
        loop = restore_run(resume[1], envs, agent, optimizer, obs_rms, reward_scaler, generator)
        next_obs, autoreset = loop["next_obs"], loop["autoreset"]
        episode_return, episode_length = loop["episode_return"], loop["episode_length"]
        recent_returns, num_episodes = list(loop["recent_returns"]), loop["num_episodes"]
        global_step, solved, iteration = loop["global_step"], loop["solved"], loop["iteration"]
        if reward_scaler is not None:
            reward_scaler.returns = loop["reward_returns"]
        print(f"resuming {run_dir} at step {global_step:,} of {args.total_timesteps:,}")

    def checkpoint() -> None:
        """Write agent.pt with the loop's current state, everything --resume needs."""
        loop = resume_state(
            envs,
            generator,
            iteration=iteration,
            global_step=global_step,
            solved=solved,
            num_episodes=num_episodes,
            recent_returns=recent_returns,
            next_obs=next_obs,
            autoreset=autoreset,
            episode_return=episode_return,
            episode_length=episode_length,
            reward_returns=None if reward_scaler is None else reward_scaler.returns,
        )
        write_events()  # first the TensorBoard events up to this step, so a resume never finds them missing
        save_checkpoint(checkpoint_path, agent, optimizer, args, global_step, obs_rms, reward_scaler, loop)

    progress = Progress(args.total_timesteps)
    start_time, start_step = time.time(), global_step
    first_iteration, last_iteration = iteration + 1, iteration if solved else num_iterations  # solved: done
    for iteration in range(first_iteration, last_iteration + 1):
        if args.anneal_lr:
            optimizer.lr = args.learning_rate * (1.0 - (iteration - 1.0) / num_iterations)

        rollout_start = time.perf_counter()
        rollout, next_obs, autoreset = collect_rollout(
            envs, agent, next_obs, autoreset, args.num_steps, device, obs_rms, reward_scaler
        )

        # Episode statistics from the raw env rewards, computed here once per rollout rather than per step.
        rewards = rollout["raw_rewards"].cpu().numpy()
        valid = rollout["valid"].cpu().numpy()
        ends = (rollout["terminations"] | rollout["truncations"]).cpu().numpy()
        terms = rollout["terminations"].cpu().numpy()
        steps_used, any_end = batch_size, ends.any(axis=1).tolist()
        for t in range(args.num_steps):
            episode_return += rewards[t]
            episode_length += valid[t]
            if not any_end[t]:  # most steps end no episode; np.flatnonzero would cost more than the sums
                continue
            for i in np.flatnonzero(ends[t]):
                step = global_step + (t + 1) * args.num_envs
                ret, length = float(episode_return[i]), int(episode_length[i])
                episodes_csv.writerow([step, i, ret, length, int(terms[t, i]), int(not terms[t, i])])
                log(step, {"charts/episodic_return": ret, "charts/episodic_length": length})
                recent_returns.append(ret)
                num_episodes += 1
                episode_return[i], episode_length[i] = 0.0, 0
                window = recent_returns[-args.target_window :]
                if args.target_return is not None and len(window) == args.target_window:
                    solved = bool(np.mean(window) >= args.target_return)
                if solved:
                    break  # episodes after the one that reached the target are not part of this run
            if solved:
                steps_used = (t + 1) * args.num_envs  # the steps after the target was reached do not count
                break
        recent_returns = recent_returns[-args.target_window :]
        global_step += steps_used
        csv_file.flush()
        if solved:
            break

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
        update_start = time.perf_counter()
        try:
            stats = ppo_update(agent, optimizer, batch, args, generator)
        except FloatingPointError as e:
            saved = f"the last checkpoint, {checkpoint_path}, is untouched" if os.path.exists(checkpoint_path) else (
                "no checkpoint was written")  # fmt: skip
            print(f"{SCRIPT}: error: {e} in iteration {iteration} (step {global_step:,}); {saved}", file=sys.stderr)
            write_events()  # what was logged up to here is what shows how it diverged: write it out
            writer.close()
            sys.exit(1)
        update_end = time.perf_counter()

        sps = (global_step - start_step) / (time.time() - start_time)
        recent = float(np.mean(recent_returns)) if recent_returns else float("nan")
        progress.update(global_step, recent, sps)
        log(global_step, {
            "charts/learning_rate": optimizer.lr,
            "charts/SPS": sps,
            "perf/rollout_seconds": update_start - rollout_start,  # env steps, acting, episode stats, GAE
            "perf/update_seconds": update_end - update_start,
            **{f"losses/{key}": value for key, value in stats.items()},
        })  # fmt: skip
        oldest_wall = events[0][1]
        if time.time() - oldest_wall >= 1.0:
            write_events()
        if args.save_every and iteration % args.save_every == 0:
            checkpoint()
        if interrupted:
            break

    write_events()
    wall = time.time() - start_time
    r_window = float(np.mean(recent_returns)) if recent_returns else float("nan")
    progress.update(global_step, r_window, (global_step - start_step) / wall, force=True)
    if progress.tty:
        print(file=sys.stderr)
    if args.save_model or args.save_every or interrupted:
        checkpoint()
    envs.close()
    for sig, handler in previous_handlers.items():
        signal.signal(sig, handler)
    if interrupted:
        print(f"{interrupted[0]} received: stopped at step {global_step:,}; continue with --resume {checkpoint_path}")
    csv_file.close()
    status = "solved" if solved else ("not solved" if args.target_return is not None else "done")
    status = "interrupted" if interrupted else status
    print(
        f"{num_episodes} episodes, R{args.target_window} {r_window:.2f}, {global_step:,} steps, "
        f"{wall:.1f} s, {status}; logs in {run_dir}"
    )
    result = {
        "run_dir": run_dir,
        "global_step": global_step,
        "solved": solved,
        "episodes": num_episodes,
        "agent": agent,
        "obs_rms": obs_rms,
        "reward_scaler": reward_scaler,
    }
    if args.eval_episodes > 0 and not interrupted:
        video_dir = os.path.join(run_dir, "videos") if args.capture_video else None
        eval_returns = evaluate(agent, args.env, args.eval_episodes, args.seed + 10_000, device, video_dir, obs_rms)
        writer.add_scalar("eval/mean_return", eval_returns.mean(), global_step)
        print(f"eval: {len(eval_returns)} episodes, return {eval_returns.mean():.2f} +- {eval_returns.std():.2f}")
        result["eval_returns"] = eval_returns
    writer.close()
    return result


def evaluate_checkpoint(args: Args) -> np.ndarray:
    """`--eval-checkpoint`: rebuild the agent from the checkpoint's own args, play, report."""
    state = load_checkpoint(args.eval_checkpoint, "--eval-checkpoint")
    saved = saved_args(state)
    check_env(saved.env, args.capture_video)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    env = gym.make(saved.env)
    agent = Agent(env.observation_space, env.action_space, saved)
    env.close()
    agent.load_state_dict(state["agent"])
    obs_rms = None
    if state["obs_rms"] is not None:
        obs_rms = RunningMeanStd()
        obs_rms.load_state_dict(state["obs_rms"])
    # Next to the checkpoint, one folder per evaluation, so the training run's own videos are never overwritten.
    run_dir = os.path.dirname(os.path.abspath(args.eval_checkpoint))
    video_dir = os.path.join(run_dir, "videos", f"eval_{int(time.time())}") if args.capture_video else None
    returns = evaluate(agent, saved.env, args.eval_episodes, args.seed, torch.device("cpu"), video_dir, obs_rms)
    print(f"{saved.env}: {len(returns)} episodes, return {returns.mean():.2f} +- {returns.std():.2f}")
    return returns


def main() -> None:
    args = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    check_args(args)
    if args.eval_checkpoint is not None:
        if args.eval_episodes == 0:
            fail("--eval-checkpoint needs --eval-episodes >= 1")
        evaluate_checkpoint(args)
    elif args.resume is not None:
        state = load_checkpoint(args.resume, "--resume")
        if (state.get("loop") or {}).get("envs") is None:
            fail(f"--resume {args.resume!r} holds no env state to continue from (async vectorization, or an "
                 "older version of this script); it can still be evaluated with --eval-checkpoint")  # fmt: skip
        if "exp_avg" not in (state.get("optimizer") or {}):
            fail(f"--resume {args.resume!r} holds the optimizer state of an older version of this script "
                 "(torch.optim's); it can still be evaluated with --eval-checkpoint")  # fmt: skip
        saved = saved_args(state)
        check_env(saved.env, saved.capture_video)
        train(saved, resume=(args.resume, state))
    else:
        check_env(args.env, args.capture_video)
        train(args)


if __name__ == "__main__":
    main()
