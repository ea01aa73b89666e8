"""Train ppo_continuous.py with a change its flags cannot make, for one-change-at-a-time probes; tabulate them.

Usage:
    python benchmark/probe_env.py Ant-v5 -- --total-timesteps 1000000 --seed 1 --probe-obs-clip 5
    python benchmark/probe_env.py --table   # results.md from the runs' CSVs in the results folder below

The first argument is an env id; after `--` come ppo_continuous.py's own flags, and `--probe-obs-clip C`, which
clips normalized observations to +-C instead of the script's 10, and `--probe-std-floor F`, which divides each
observation feature by max(its running std, F) whether it is sparse or not (F = 0: by its std, as the defaults did
before their sparse rule), and `--probe-layernorm`, which puts a LayerNorm
after each hidden layer's Linear, before its activation, and `--probe-actor-sees N` (`--probe-critic-sees N`),
which feeds the actor (the critic) only the first N observation features, and `--probe-adam-eps E`, Adam's eps
instead of the script's 1e-5, and `--probe-obs-prior N`, which starts the observation statistics from N
observations of mean 0 and variance 1 instead of the script's 1e-4, so a feature's std leaves 1 only as its
data outweighs them, and `--probe-sparse-floor F`, which divides the features that are exactly 0 in most of the
observations seen so far (a contact force) by max(std, F), not by the script's max(std, 1), and
`--probe-recompute-adv`, probe_discrete.py's: fresh values and advantages before each epoch after the first.
The changes the script's flags make need no probe. The rows made before the script took the sparse rule
(2026-12-22) name the defaults of then: `ppo_continuous` there is `--probe-std-floor 0` today, `sparsefloor1` the
defaults.
The runs and their table are in benchmark/results/mujoco-v5-probes/: copy a finished run's episodes.csv to its
episodes/<env>__<exp-name>__<seed>.csv, name the probe in CHANGES, then write the table with --table. The env
Ant-v5-nocfrc in a file's name stands for Ant-v5 with NO_CONTACT_FORCES, the flag that leaves them out.
"""

import csv
import glob
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from probe_discrete import recompute_advantages_each_epoch  # noqa: E402

import ppo_continuous  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "mujoco-v5-probes")
RUN = "python ppo_continuous.py --env {env} --total-timesteps 1000000 --seed {seed}"
PROBE = "python benchmark/probe_env.py {env} -- --total-timesteps 1000000 --seed {seed}"
BEFORE_THE_RULE = "none (the defaults before the sparse rule)"
# <exp-name>: (the change from the defaults, or None to show the flags; the flags that make it)
CHANGES = {
    # The defaults until the sparse rule (commit 67efc17): --probe-std-floor 0 gives them today, byte for byte.
    "ppo_continuous": (BEFORE_THE_RULE, "--probe-std-floor 0"),
    "tanh": (None, "--activation tanh"),
    "obsclip5": ("normalized observations clipped to +-5, not 10", "--probe-obs-clip 5"),
    "nonormobs": (None, "--no-norm-obs"),
    "stdfloor0.3": ("normalized by max(std, 0.3), not by std", "--probe-std-floor 0.3"),
    "stdfloor0.5": ("normalized by max(std, 0.5), not by std", "--probe-std-floor 0.5"),
    "obsprior1e5": ("observation statistics start from 100k observations of variance 1", "--probe-obs-prior 1e5"),
    "stdfloor1": ("normalized by max(std, 1), not by std: never scaled up", "--probe-std-floor 1"),
    "logstd-1": (None, "--init-log-std -1"),
    "logstd-0.75": (None, "--init-log-std -0.75"),
    "envs4": ("`--num-envs 4 --num-steps 512` (the same 2,048 steps a rollout)", "--num-envs 4 --num-steps 512"),
    "gamma0.99": (None, "--gamma 0.99"),
    "layernorm": ("a LayerNorm after each hidden Linear", "--probe-layernorm"),
    "nonormobs-logstd-1": ("`--no-norm-obs --init-log-std -1` (two changes)", "--no-norm-obs --init-log-std -1"),
    "logstd-1-ent0.01": ("`--init-log-std -1 --ent-coef 0.01` (two changes)", "--init-log-std -1 --ent-coef 0.01"),
    "nonormrew": (None, "--no-norm-reward"),
    "lambda0.9": ("`--gae-lambda 0.9`, from today's defaults (the sparse rule)", "--gae-lambda 0.9"),
    "lambda0.9-recompute": (
        "`--gae-lambda 0.9`, and values and advantages recomputed before each epoch, from today's defaults",
        "--gae-lambda 0.9 --probe-recompute-adv",
    ),
    "lambda0.95": (
        "`--gae-lambda 0.95`, the default until issue 35, from today's defaults (lambda 0.9)",
        "--gae-lambda 0.95",
    ),
    "targetkl0.03": ("`--target-kl 0.03`, from today's defaults (lambda 0.9)", "--target-kl 0.03"),
    "epochs5": ("`--update-epochs 5`, from today's defaults (lambda 0.9)", "--update-epochs 5"),
    "gamma0.999": (
        "`--gamma 0.999`, rl-zoo3's discount for LunarLander, from today's defaults (5 epochs)",
        "--gamma 0.999",
    ),
    "gamma0.997": ("`--gamma 0.997`, from today's defaults (5 epochs)", "--gamma 0.997"),
    "actor27": (
        "the actor sees the first 27 features, not the contact forces; the critic sees all",
        "--probe-actor-sees 27",
    ),
    "critic27": (
        "the critic sees the first 27 features, not the contact forces; the actor sees all",
        "--probe-critic-sees 27",
    ),
    "adameps1e-3": ("Adam's eps 1e-3, not 1e-5", "--probe-adam-eps 1e-3"),
    "sparsefloor1": (
        "features exactly 0 in most observations divided by max(std, 1), the others by std (today's defaults)",
        "--probe-sparse-floor 1",
    ),
    "sparsefloor10": (
        "features exactly 0 in most observations divided by max(std, 10), the others by std",
        "--probe-sparse-floor 10",
    ),
    "nonormobs-nonormrew": ("`--no-norm-obs --no-norm-reward` (two changes)", "--no-norm-obs --no-norm-reward"),
    "sb3recipe": (
        "SB3's plain PPO recipe, all of it: no normalization, 64x64 tanh, log-std 0, gamma 0.99, constant lr",
        "--no-norm-obs --no-norm-reward --hidden-sizes 64 64 --activation tanh --init-log-std 0 --gamma 0.99 "
        "--no-anneal-lr",
    ),
    "sb3recipe-vf1": (
        "SB3's plain recipe, and its value weight (its value loss has no 0.5: `--vf-coef 1.0`)",
        "--no-norm-obs --no-norm-reward --hidden-sizes 64 64 --activation tanh --init-log-std 0 --gamma 0.99 "
        "--no-anneal-lr --vf-coef 1.0",
    ),
}
# The contact forces out of the observation, as v4 had them (runs made before the flag registered this env
# variant under the name <env>-nocfrc; the episodes are the same, byte for byte).
NO_CONTACT_FORCES = "--env-kwargs include_cfrc_ext_in_observation False"


def describe(env: str, exp_name: str) -> tuple[str, str]:
    """The change a run <env>__<exp-name> makes from the defaults, and the command that makes it."""
    change, flags = CHANGES[exp_name]
    change = change or f"`{flags}`"
    if env.endswith("-nocfrc") and exp_name == "ppo_continuous":  # no sparse feature left: the rule changes nothing
        change, flags = "contact forces left out of the observation (v4's)", NO_CONTACT_FORCES
    elif env.endswith("-nocfrc"):
        change, flags = f"contact forces left out, and {change}", f"{NO_CONTACT_FORCES} {flags}"
    command = PROBE if "--probe-" in flags else RUN
    return change, command + (f" {flags}" if flags else "")


def last_100(episodes: list[dict], step: int) -> str:
    """The mean return of the last 100 episodes that ended by `step`, or a dash if the run stopped before it."""
    if int(episodes[-1]["global_step"]) < step - 10_000:  # a 1M run's last episode ends a few steps short
        return "-"
    returns = [float(e["return"]) for e in episodes if int(e["global_step"]) <= step][-100:]
    return f"{sum(returns) / len(returns):,.1f}"


def write_table() -> None:
    """results.md: a row per run in episodes/, the mean return of its last 100 episodes at 500k and at 1M steps
    (most probes were stopped at 500k), and the mean length of its last 100 episodes."""
    rows = []
    for path in sorted(glob.glob(os.path.join(RESULTS, "episodes", "*.csv"))):
        env, exp_name, seed = os.path.basename(path)[: -len(".csv")].split("__")
        change, command = describe(env, exp_name)
        episodes = list(csv.DictReader(open(path)))
        length = sum(int(e["length"]) for e in episodes[-100:]) / len(episodes[-100:])
        at_half, at_end = last_100(episodes, 500_000), last_100(episodes, 1_000_000)
        shown = env.replace("-nocfrc", "")
        rows.append((shown, change, seed, at_half, at_end, f"{length:,.0f}", command.format(env=shown, seed=seed)))
    rows.sort(key=lambda r: (r[0], r[1] != BEFORE_THE_RULE, r[1], int(r[2])))
    lines = [
        "# MuJoCo v5 probes, Ant-v5 most: one change from the continuous defaults at a time (and its side effects)",
        "",
        "Training returns (raw, stochastic policy) of runs made for 1M steps (the learning rate anneals over 1M); a",
        "dash at 1M: the run was stopped at 500k, where the probes already part. What they mean: NOTES.md.",
        "Each row changes one thing from the defaults before the sparse rule of issue 35 (commit 67efc17), and its",
        "command reproduces it there (a row that says \"from today's defaults\" reproduces on today's script); the",
        "rows of those defaults and of a sparse floor reproduce on either side.",
        "Made by `python benchmark/probe_env.py --table` from the CSVs in episodes/.",
        "",
        "| env | change from the defaults | seed | last-100 return at 500k | at 1M | episode length | command |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += ["| " + " | ".join(row[:-1]) + f" | `{row[-1]}` |" for row in rows]
    with open(os.path.join(RESULTS, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


class FirstFeatures(torch.nn.Module):
    """The first n features of its input (a layer the script's plain forward runs as the module it is)."""

    def __init__(self, n: int):
        super().__init__()
        self.n = n

    def forward(self, x):
        return x[..., : self.n]


def see_only(side: str, n: int) -> None:
    """Rebuild the agent's actor or critic so that it reads the first n observation features alone."""
    plain_init = ppo_continuous.Agent.__init__

    def init(self, obs_dim, action_dim, hidden_sizes=(64, 64), activation="tanh", init_log_std=0.0):
        plain_init(self, obs_dim, action_dim, hidden_sizes, activation, init_log_std)
        act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[activation]
        out, gain = (action_dim, 0.01) if side == "actor" else (1, 1.0)
        net = ppo_continuous.mlp([n, *hidden_sizes, out], act, out_gain=gain)
        setattr(self, side, torch.nn.Sequential(FirstFeatures(n), *net))

    ppo_continuous.Agent.__init__ = init


def floor_the_sparse_features(floor: float) -> None:
    """Observation features exactly 0 in most observations so far (the script counts them) are divided by
    max(std, floor), the rest by std."""

    def normalize(self, x, clip=10.0):
        std = np.sqrt(self.var + 1e-8)
        sparse = self.nonzero < 0.5 * self.count
        std = np.where(sparse, np.maximum(std, floor), std)
        return np.clip((x - self.mean) / std, -clip, clip)

    ppo_continuous.RunningMeanStd.normalize = normalize


def take(flags: list[str], name: str) -> tuple[str | None, list[str]]:
    """The value that follows `name` in `flags`, and the flags without the two; None and `flags` where it is absent."""
    if name not in flags:
        return None, flags
    i = flags.index(name)
    return flags[i + 1], flags[:i] + flags[i + 2 :]


def main() -> None:
    if sys.argv[1:] == ["--table"]:
        return write_table()
    if len(sys.argv) < 3 or sys.argv[2] != "--":
        raise SystemExit(__doc__.split("\n\n")[1])
    env_id, flags = sys.argv[1], sys.argv[3:]
    clip, flags = take(flags, "--probe-obs-clip")
    if clip is not None:
        ppo_continuous.RunningMeanStd.normalize.__defaults__ = (float(clip),)
    floor, flags = take(flags, "--probe-std-floor")
    if floor is not None:
        floor = float(floor)

        def normalize(self, x, clip=10.0):
            std = np.maximum(np.sqrt(self.var + 1e-8), floor)
            return np.clip((x - self.mean) / std, -clip, clip)

        ppo_continuous.RunningMeanStd.normalize = normalize
    if "--probe-layernorm" in flags:
        flags.remove("--probe-layernorm")
        plain_mlp = ppo_continuous.mlp

        def mlp_with_layernorm(sizes, activation, out_gain):
            layers = []
            for module in plain_mlp(sizes, activation, out_gain):
                layers.append(module)
                if isinstance(module, torch.nn.Linear) and module.out_features != sizes[-1]:
                    layers.append(torch.nn.LayerNorm(module.out_features))
            return torch.nn.Sequential(*layers)

        ppo_continuous.mlp = mlp_with_layernorm
    for side in ("actor", "critic"):
        n, flags = take(flags, f"--probe-{side}-sees")
        if n is not None:
            see_only(side, int(n))
    prior, flags = take(flags, "--probe-obs-prior")
    if prior is not None:
        prior = float(prior)
        plain_init = ppo_continuous.RunningMeanStd.__init__

        def init_with_prior(self, shape=()):
            plain_init(self, shape)
            if shape != ():  # the observations' statistics; the reward scaler's (a scalar) keep the tiny prior
                self.count = prior

        ppo_continuous.RunningMeanStd.__init__ = init_with_prior
    sparse_floor, flags = take(flags, "--probe-sparse-floor")
    if sparse_floor is not None:
        floor_the_sparse_features(float(sparse_floor))
    eps, flags = take(flags, "--probe-adam-eps")
    if eps is not None:
        eps = float(eps)
        adam = torch.optim.Adam

        def adam_with_eps(params, lr, **kwargs):
            return adam(params, lr, **{**kwargs, "eps": eps})

        torch.optim.Adam = adam_with_eps
    if "--probe-recompute-adv" in flags:
        flags.remove("--probe-recompute-adv")
        recompute_advantages_each_epoch(ppo_continuous)
    sys.argv = ["ppo_continuous.py", "--env", env_id, *flags]
    ppo_continuous.main()


if __name__ == "__main__":
    main()
