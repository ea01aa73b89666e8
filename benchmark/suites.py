"""The experiments of `benchmark/run.py`, suite by suite: which script, env, flags, seeds and target each runs.

A suite is a list of `Experiment`s; `suite(name, seeds)` builds one. `run.py` runs them and tabulates the results.
"""

import dataclasses
from dataclasses import dataclass, field


@dataclass
class Experiment:
    name: str
    script: str
    env: str
    flags: list[str]
    seeds: int
    target: float | None = None  # R20 that counts as solved (and stops the run when `stop_at_target`)
    stop_at_target: bool = False
    report: dict = field(default_factory=dict)  # the report's own row, where it has one
    first_seed: int = 1  # seeds first_seed, first_seed + 1, ...: past the tuner's seeds where a study chose the flags

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


# The report's shared CartPole settings: one env, an update every 20 steps (the usual choice in the style
# it describes), minibatches of 5 (20 / 4), 4 epochs, constant learning rate and entropy bonus, ReLU hidden layers.
REPORT_CARTPOLE = (
    "--num-envs 1 --num-steps 20 --num-minibatches 4 --update-epochs 4 --no-anneal-lr --no-anneal-ent "
    "--gamma 0.99 --gae-lambda 0.95 --activation relu --total-timesteps 1000000"
).split()
# Tables 3 and 4 (Tables 1 and 2 give the configurations): episodes, R20, R_avg, T_avg, terminations, truncations.
REPORT_CARTPOLE_ROWS = {
    (0.1, 0.5, 0.001): (564, 500.0, 151.48, 151.48, 535, 29),
    (0.1, 0.5, 0.01): (524, 500.0, 171.55, 171.55, 469, 55),
    (0.1, 1.0, 0.001): (2465, 500.0, 172.69, 172.69, 2403, 62),
    (0.1, 1.0, 0.01): (457, 500.0, 144.03, 144.03, 419, 38),
    (0.2, 0.5, 0.001): (345, 500.0, 136.00, 136.00, 313, 32),
    (0.2, 0.5, 0.01): (380, 500.0, 124.48, 124.48, 354, 26),
    (0.2, 1.0, 0.001): (475, 500.0, 157.61, 157.61, 421, 54),
    (0.2, 1.0, 0.01): (441, 500.0, 142.35, 142.35, 409, 32),
}
ROW_KEYS = ("episodes", "r20", "r_avg", "t_avg", "terminations", "truncations")


def report_row(values: tuple) -> dict:
    return dict(zip(ROW_KEYS, values, strict=True))


def report_suite(seeds: int) -> list[Experiment]:
    exps = []
    # Table 1 (eps 0.1) gives lr 1e-3 and Table 2 (eps 0.2) 1e-4, while the text calls 1e-3 common to all
    # experiments: the eps 0.2 rows are run both ways (the `_lr1e-3` experiments).
    grid = [(key, "1e-3" if key[0] == 0.1 else "1e-4", "") for key in REPORT_CARTPOLE_ROWS]
    grid += [(key, "1e-3", "_lr1e-3") for key in REPORT_CARTPOLE_ROWS if key[0] == 0.2]
    for (clip, c1, c2), lr, suffix in grid:
        coefs = f"--learning-rate {lr} --clip-coef {clip} --vf-coef {c1} --ent-coef {c2} --target-return 500"
        row = REPORT_CARTPOLE_ROWS[(clip, c1, c2)]
        name = f"cartpole_eps{clip}_c1{c1}_c2{c2}{suffix}"
        flags = [*REPORT_CARTPOLE, *coefs.split()]
        exps.append(Experiment(name, "ppo_discrete.py", "CartPole-v1", flags, seeds, 500.0, True, report_row(row)))
    # Table 5 / Table 6: 16 epochs, minibatch 5, lr 1e-3; ~991 episodes of ~108 steps = about 107k steps.
    acrobot = (
        "--num-envs 1 --num-steps 20 --num-minibatches 4 --update-epochs 16 --learning-rate 1e-3 --no-anneal-lr "
        "--clip-coef 0.2 --vf-coef 0.5 --ent-coef 0.001 --no-anneal-ent --gamma 0.99 --gae-lambda 0.95 "
        "--activation relu --total-timesteps 110000"
    ).split()
    row = report_row((991, -82.05, -106.88, 107.86, 971, 20))
    exps.append(Experiment("acrobot_table5", "ppo_discrete.py", "Acrobot-v1", acrobot, seeds, -80.0, False, row))
    # Table 7 / Tables 8, 9: minibatch 64, 16 epochs, lr 3e-4, no entropy bonus, 5800 episodes = 1.16M steps.
    # The report gives no update interval; 2048 steps is the usual one for this setting. Config 1 had no
    # normalization and no gradient clipping; config 2 added a fixed reward scale of 0.01 and clipping at 50,
    # mapped here to our adaptive reward scaling and --max-grad-norm 50.
    pendulum = (
        "--num-envs 1 --num-steps 2048 --num-minibatches 32 --update-epochs 16 --learning-rate 3e-4 --no-anneal-lr "
        "--clip-coef 0.2 --vf-coef 0.5 --ent-coef 0 --gamma 0.99 --gae-lambda 0.95 --activation relu "
        "--no-norm-obs --total-timesteps 1160000 --target-return -200"
    ).split()
    configs = (
        ("pendulum_table7", "--no-norm-reward --max-grad-norm 1e9", (5800, -297.1, -1021.26, 200.0, 0, 5795)),
        ("pendulum_table7_scaled_clip50", "--norm-reward --max-grad-norm 50", (5800, -359.77, -676.36, 200.0, 0, 5722)),
    )
    for name, extra, row in configs:
        flags = [*pendulum, *extra.split()]
        exps.append(Experiment(name, "ppo_continuous.py", "Pendulum-v1", flags, seeds, -200.0, True, report_row(row)))
    return exps


# The discrete defaults came from a study on seeds 1 and 2 of these envs (issue 17): they are measured on others.
DISCRETE_FIRST_SEED = 11


def defaults_suite(seeds: int | None) -> list[Experiment]:
    """Default flags only, beside `--env` and the budget or stopping rule."""
    first = {"first_seed": DISCRETE_FIRST_SEED}
    return [
        Experiment(
            "cartpole", "ppo_discrete.py", "CartPole-v1", ["--target-return", "500"], seeds or 10, 500.0, True, **first
        ),
        Experiment(
            "acrobot", "ppo_discrete.py", "Acrobot-v1", ["--total-timesteps", "500000"], seeds or 5, -80.0, **first
        ),
        Experiment(
            "lunarlander",
            "ppo_discrete.py",
            "LunarLander-v3",
            ["--total-timesteps", "1000000"],
            seeds or 5,
            200.0,
            **first,
        ),
        Experiment(
            "pendulum", "ppo_continuous.py", "Pendulum-v1", ["--target-return", "-200"], seeds or 10, -200.0, True
        ),
        Experiment(
            "lunarlandercontinuous",
            "ppo_continuous.py",
            "LunarLanderContinuous-v3",
            ["--total-timesteps", "1000000"],
            seeds or 3,
            200.0,
        ),
    ]


# env, target, first seed: the preset was found on HalfCheetah, Hopper and Walker2d (seed 1); Ant-v5 and
# Humanoid-v5 were probed on seeds 1 and 2 (results/mujoco-v5-probes), so their seeds start at 101.
MUJOCO = (
    ("HalfCheetah-v5", 5000.0, 1),
    ("Hopper-v5", 2500.0, 1),
    ("Walker2d-v5", 3500.0, 1),
    ("Ant-v5", 2000.0, 101),
    ("Humanoid-v5", 700.0, 101),
)


# Ant-v5 with the contact forces out of its observation, as Ant-v4 had it: what the defaults lack there
# (results/mujoco-v5-probes/NOTES.md).
NO_CONTACT_FORCES = ["--env-kwargs", "include_cfrc_ext_in_observation", "False"]


def mujoco_suite(seeds: int | None) -> list[Experiment]:
    """The MuJoCo envs of MUJOCO at 1M steps with default flags (the MuJoCo preset became the defaults), and
    Ant-v5 again with NO_CONTACT_FORCES."""
    budget = ["--total-timesteps", "1000000"]
    exps = [
        Experiment(env.split("-")[0].lower(), "ppo_continuous.py", env, budget, seeds or 3, target, first_seed=first)
        for env, target, first in MUJOCO
    ]
    flags = [*budget, *NO_CONTACT_FORCES]
    exps.append(Experiment("ant_nocfrc", "ppo_continuous.py", "Ant-v5", flags, seeds or 3, 2000.0, first_seed=101))
    return exps


def as_peer(ours: list[Experiment]) -> list[Experiment]:
    """The peer, SB3's PPO with rl-zoo3's hyperparameters (benchmark/sb3_zoo.py), on each of these experiments that
    runs an env as Gymnasium defines it: the same name, env, budget or target, and seeds."""
    return [dataclasses.replace(e, script="benchmark/sb3_zoo.py") for e in ours if "--env-kwargs" not in e.flags]


def peers_suite(seeds: int | None) -> list[Experiment]:
    """The peer on the experiments of the defaults and mujoco suites."""
    return as_peer(defaults_suite(seeds) + mujoco_suite(seeds))


# ppo_continuous.py's defaults until the MuJoCo preset replaced them (issue 17), spelled out so that the two sets
# can be compared on envs nobody tuned either on.
OLD_CONTINUOUS = (
    "--num-envs 8 --num-steps 128 --num-minibatches 16 --update-epochs 10 --learning-rate 1e-3 --gamma 0.95 "
    "--gae-lambda 0.95 --hidden-sizes 64 64 --activation tanh --init-log-std 0"
).split()
# ppo_discrete.py's defaults until the study of issue 17 replaced them, every flag that study searched.
OLD_DISCRETE = (
    "--num-envs 8 --num-steps 64 --num-minibatches 4 --update-epochs 10 --learning-rate 2.5e-3 --anneal-lr "
    "--gamma 0.99 --gae-lambda 0.95 --ent-coef 0 --clip-coef 0.2 --hidden-sizes 64 64"
).split()
# Gymnasium envs that no default was tuned on, with their reward_threshold where they have one. The discrete
# script takes only flat Box observations: of Gymnasium's own envs that leaves MountainCar-v0 (and CartPole-v0,
# CartPole-v1 cut at 200 steps). MountainCar gets 1M steps: the old defaults needed most of them.
BEYOND_DISCRETE = (("MountainCar-v0", -110.0, 1_000_000), ("CartPole-v0", 195.0, 300_000))
BEYOND_CONTINUOUS = (
    ("MountainCarContinuous-v0", 90.0),
    ("BipedalWalker-v3", 300.0),
    ("InvertedPendulum-v5", 950.0),
    ("InvertedDoublePendulum-v5", 9100.0),
    ("Reacher-v5", -3.75),
    ("Swimmer-v5", 360.0),
)


def beyond_suite(seeds: int | None) -> list[Experiment]:
    """Today's defaults beside the previous ones on envs beyond the named ones (continuous: 300k steps each)."""
    exps = []
    for env, target, steps in BEYOND_DISCRETE:
        name, budget = env.split("-")[0].lower(), ["--total-timesteps", str(steps)]
        exps.append(Experiment(f"{name}_defaults", "ppo_discrete.py", env, budget, seeds or 2, target))
        exps.append(Experiment(f"{name}_old", "ppo_discrete.py", env, [*budget, *OLD_DISCRETE], seeds or 2, target))
    for env, target in BEYOND_CONTINUOUS:
        name, budget = env.split("-")[0].lower(), ["--total-timesteps", "300000"]
        exps.append(Experiment(f"{name}_defaults", "ppo_continuous.py", env, budget, seeds or 2, target))
        exps.append(Experiment(f"{name}_old", "ppo_continuous.py", env, [*budget, *OLD_CONTINUOUS], seeds or 2, target))
    return exps


def fresh_suite(seeds: int | None) -> list[Experiment]:
    """The continuous experiments of the defaults and mujoco suites again, on the seeds that follow theirs: seeds
    no choice of ppo_continuous.py's defaults looked at, where the bars of benchmark/README.md are judged."""
    ours = defaults_suite(None) + mujoco_suite(None)
    return [
        dataclasses.replace(e, seeds=seeds or e.seeds, first_seed=e.first_seed + e.seeds)
        for e in ours
        if e.script == "ppo_continuous.py"
    ]


def fresh_peers_suite(seeds: int | None) -> list[Experiment]:
    """The peer on the fresh suite's experiments: the side-by-side on seeds no choice of ours looked at."""
    return as_peer(fresh_suite(seeds))


# Small enough to run in seconds: the end-to-end test of this file, not a benchmark.
TINY = (
    "--num-envs 2 --num-steps 64 --num-minibatches 2 --update-epochs 2 --hidden-sizes 16 16 --total-timesteps 2048"
).split()


def tiny_suite(seeds: int | None) -> list[Experiment]:
    """One short run per script (CartPole on seeds 1 and 2, Pendulum on seed 11), a few seconds each."""
    return [
        Experiment("cartpole", "ppo_discrete.py", "CartPole-v1", TINY, seeds or 2, 30.0),
        Experiment("pendulum", "ppo_continuous.py", "Pendulum-v1", TINY, seeds or 1, -1000.0, first_seed=11),
    ]


def suite(name: str, seeds: int | None) -> list[Experiment]:
    if name == "report":
        return report_suite(seeds or 5)
    suites = {
        "defaults": defaults_suite,
        "mujoco": mujoco_suite,
        "peers": peers_suite,
        "beyond": beyond_suite,
        "fresh": fresh_suite,
        "fresh-peers": fresh_peers_suite,
        "tiny": tiny_suite,
    }
    return suites[name](seeds)
