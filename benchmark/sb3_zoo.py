"""The peer: Stable-Baselines3's PPO with the hyperparameters rl-zoo3 ships for the env, run like our scripts.

Usage:
    python benchmark/sb3_zoo.py --env CartPole-v1 --seed 11 --target-return 500
    python benchmark/sb3_zoo.py --env Hopper-v5 --total-timesteps 1000000   # the zoo's Hopper-v4 entry
    python benchmark/sb3_zoo.py --env Hopper-v5 --show                      # the entry and what it becomes

`benchmark/run.py --suite peers` runs it on the envs, budgets and seeds of our `defaults` and `mujoco` suites. It
takes our scripts' run flags (`--env`, `--seed`, `--total-timesteps`, `--target-return`, `--exp-name`, `--log-dir`,
`--eval-episodes`) and writes what they write for a run: `<log-dir>/<env>__<exp-name>__<seed>__<time>/episodes.csv`,
a row per finished training episode with the same columns, the same summary line, then `--eval-episodes`
deterministic episodes on env seeds `seed + 10,000 + i` with the observation statistics frozen, printed as they print
them. So the same code tabulates both sides.

The hyperparameters are read at run time from the installed rl-zoo3 package (`rl_zoo3/hyperparams/ppo.yml`; nothing
of it is copied here) and applied as rl-zoo3's `ExperimentManager` applies them: `n_envs` copies of the env in a
`DummyVecEnv`, each in a `Monitor`; `normalize` as a `VecNormalize` whose gamma is the entry's; `lin_<x>` as a
linear schedule from x to 0; `policy_kwargs` evaluated with `nn` in scope. Where the zoo has no entry for the id, the
newest older version of the same env it has one for is used, and the summary says which. What is ours, not the zoo's:
the budget (`--total-timesteps`, not the entry's `n_timesteps`), one torch thread (as our scripts run), no evaluation
during training, and the stop at `--target-return`.

Needs the `peers` extra: `pip install -e ".[peers]"` (stable-baselines3 and rl-zoo3).
"""

import argparse
import csv
import importlib.metadata
import importlib.util
import os
import re
import sys
import time

import gymnasium as gym
import numpy as np

# Entry keys that change the env or add callbacks: none of our suites' envs has one, and an entry with one is refused.
REFUSED = {"env_wrapper", "vec_env_wrapper", "frame_stack", "callback", "env_kwargs", "monitor_kwargs"}


def fail(message: str) -> None:
    print(f"sb3_zoo.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def zoo_hyperparams_file() -> str:
    """rl-zoo3's PPO hyperparameter file, found without importing the package (which imports Optuna and more)."""
    try:
        spec = importlib.util.find_spec("rl_zoo3")
    except ValueError:  # a module blanked out in sys.modules, as the tests do
        spec = None
    if spec is None or spec.submodule_search_locations is None:
        fail("needs stable-baselines3 and rl-zoo3, the peers extra: pip install -e '.[peers]'")
    return os.path.join(list(spec.submodule_search_locations)[0], "hyperparams", "ppo.yml")


def zoo_entry(env_id: str, entries: dict) -> tuple[str, dict]:
    """The zoo's entry for `env_id`, else for the newest older version of the same env: (its key, a copy of it)."""
    if env_id in entries:
        return env_id, dict(entries[env_id])
    match = re.fullmatch(r"(.+)-v(\d+)", env_id)
    if match is not None:
        name, version = match.group(1), int(match.group(2))
        for older in range(version - 1, -1, -1):
            key = f"{name}-v{older}"
            if key in entries:
                return key, dict(entries[key])
    fail(f"rl-zoo3 has no PPO hyperparameters for {env_id} or an older version of it ({zoo_hyperparams_file()})")


def linear_schedule(initial: float):
    """rl-zoo3's `lin_<x>`: x times the fraction of training left (SB3 calls it with that fraction, 1 down to 0)."""

    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial

    return schedule


def ppo_kwargs(entry: dict) -> tuple[int, dict | None, dict]:
    """An entry as rl-zoo3 turns it into PPO's arguments: (n_envs, VecNormalize's kwargs or None, PPO's kwargs)."""
    import torch.nn as nn

    unknown = set(entry) & REFUSED
    if unknown:
        fail(f"the zoo entry sets {', '.join(sorted(unknown))}, which this runner does not apply")
    kwargs = {k: v for k, v in entry.items() if k not in ("n_envs", "n_timesteps", "normalize")}
    for key in ("learning_rate", "clip_range", "clip_range_vf"):
        if isinstance(kwargs.get(key), str):
            schedule, value = kwargs[key].split("_")
            if schedule != "lin":
                fail(f"the zoo entry's {key} {kwargs[key]!r} is not a linear schedule")
            kwargs[key] = linear_schedule(float(value))
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"nn": nn, "dict": dict})  # as rl-zoo3 does
    normalize = entry.get("normalize", False)
    if isinstance(normalize, str):
        normalize = eval(normalize, {"dict": dict})  # "dict(norm_obs=True, norm_reward=False)"
    vec_normalize = None
    if normalize:
        vec_normalize = dict(normalize) if isinstance(normalize, dict) else {}
        if "gamma" in entry:
            vec_normalize["gamma"] = entry["gamma"]  # the return the rewards are scaled by: the algorithm's
    return int(entry.get("n_envs", 1)), vec_normalize, kwargs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="Gymnasium env id")
    parser.add_argument("--seed", type=int, default=1, help="seed of the envs (env i gets seed + i) and of torch")
    parser.add_argument("--total-timesteps", type=int, default=100_000, help="env steps, summed over the envs")
    parser.add_argument("--target-return", type=float, default=None, help="stop once R20 reaches this")
    parser.add_argument("--target-window", type=int, default=20, help="episodes averaged for --target-return")
    parser.add_argument("--exp-name", default="sb3_zoo", help="part of the run directory's name")
    parser.add_argument("--log-dir", default="runs", help="parent of the run directory")
    parser.add_argument("--eval-episodes", type=int, default=10, help="deterministic episodes after training")
    parser.add_argument("--show", action="store_true", help="print the zoo entry and what it becomes, then exit")
    opts = parser.parse_args()
    if opts.env not in gym.registry:
        fail(f"--env {opts.env!r} is not a registered Gymnasium environment")
    try:
        import stable_baselines3  # noqa: F401
        import yaml
    except ImportError as e:
        fail(f"needs stable-baselines3 and rl-zoo3, the peers extra: pip install -e '.[peers]' ({e})")
    with open(zoo_hyperparams_file()) as f:
        key, entry = zoo_entry(opts.env, yaml.safe_load(f))
    n_envs, vec_normalize, kwargs = ppo_kwargs(entry)
    if opts.show:
        print(f"{opts.env}: rl-zoo3's {key} entry {entry}")
        print(f"n_envs {n_envs}, VecNormalize {vec_normalize}, PPO {kwargs}")
        return
    train_and_evaluate(opts, key, n_envs, vec_normalize, kwargs)


def train_and_evaluate(opts, key: str, n_envs: int, vec_normalize: dict | None, kwargs: dict) -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)  # as our scripts run, and two runs side by side do not fight over the cores
    run_dir = os.path.join(
        opts.log_dir, f"{opts.env.replace('/', '_')}__{opts.exp_name}__{opts.seed}__{int(time.time())}"
    )
    os.makedirs(run_dir, exist_ok=True)
    csv_file = open(os.path.join(run_dir, "episodes.csv"), "w", newline="")
    writer = csv.writer(csv_file)
    writer.writerow(["global_step", "env_index", "return", "length", "terminated", "truncated"])
    returns: list[float] = []

    class RecordEpisodes(BaseCallback):
        """A row per finished episode, from the Monitor's info at the step that ended it; stops at the target."""

        solved_at: int | None = None  # the step whose episode brought R20 to the target

        def _on_step(self) -> bool:
            for i, info in enumerate(self.locals["infos"]):
                if "episode" not in info:
                    continue
                truncated = bool(info.get("TimeLimit.truncated", False))
                episode_return = float(info["episode"]["r"])
                writer.writerow(
                    [
                        self.num_timesteps,
                        i,
                        episode_return,
                        int(info["episode"]["l"]),
                        int(not truncated),
                        int(truncated),
                    ]
                )
                returns.append(episode_return)
                window = returns[-opts.target_window :]
                if (
                    opts.target_return is not None
                    and len(window) == opts.target_window
                    and np.mean(window) >= opts.target_return
                ):
                    self.solved_at = self.num_timesteps
                    return False
            return True

    envs = make_vec_env(opts.env, n_envs=n_envs, seed=opts.seed)
    if vec_normalize is not None:
        envs = VecNormalize(envs, **vec_normalize)
    model = PPO(env=envs, seed=opts.seed, device="cpu", verbose=0, **kwargs)
    recorder = RecordEpisodes()
    start = time.time()
    model.learn(opts.total_timesteps, callback=recorder)
    wall = time.time() - start
    csv_file.close()
    steps = recorder.solved_at or model.num_timesteps
    status = "solved" if recorder.solved_at else "not solved" if opts.target_return is not None else "done"
    recent = float(np.mean(returns[-opts.target_window :])) if returns else float("nan")
    used = f"{key} entry" if key == opts.env else f"{key} entry, the nearest it has"
    versions = (
        f"SB3 {importlib.metadata.version('stable-baselines3')} PPO, rl-zoo3 {importlib.metadata.version('rl-zoo3')}"
    )
    print(
        f"{len(returns)} episodes, R{opts.target_window} {recent:.2f}, {steps:,} steps, {wall:.1f} s, {status}; "
        f"{versions}'s {used}; logs in {run_dir}"
    )
    if opts.eval_episodes > 0:
        stats = model.get_vec_normalize_env()
        returns = evaluate(model, stats, opts.env, opts.eval_episodes, opts.seed + 10_000)
        print(f"eval: {len(returns)} episodes, return {returns.mean():.2f} +- {returns.std():.2f}")


def evaluate(model, stats, env_id: str, episodes: int, seed: int) -> np.ndarray:
    """Deterministic episodes on a fresh env, on seeds seed, seed + 1, ... as our scripts play them; the observations
    normalized with the training statistics, which stay as they are. Raw returns."""
    env = gym.make(env_id)
    returns = []
    for episode in range(episodes):
        (obs, _), done, total = env.reset(seed=seed + episode), False, 0.0
        while not done:
            seen = obs if stats is None else stats.normalize_obs(obs)
            action, _ = model.predict(seen, deterministic=True)  # the mean action, clipped to the bounds; argmax
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return np.array(returns)


if __name__ == "__main__":
    main()
