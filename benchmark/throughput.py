"""How fast a script turns env steps into learning on this machine, next to the floors that bound it.

Usage:
    python benchmark/throughput.py --preset cartpole     # the issue's CartPole setting (4 x 128, 4 x 4 updates)
    python benchmark/throughput.py --preset pendulum     # 1 env x 2048 steps, 10 epochs x 32 minibatches
    python benchmark/throughput.py --script ppo_discrete.py --env Acrobot-v1 --flags "--num-envs 8"
    python benchmark/throughput.py --preset tiny --repeats 1 --train-steps 1024 --out /tmp/tp  # seconds: the test's

Measured `--repeats` times, interleaved (floors, then a training run, per repetition), and reported as
medians; each floor repetition runs for at least a second:
    env floor       the vector env stepped with pre-sampled random actions (no torch)
    rollout floor   the script's own `collect_rollout` (env steps plus action selection), no learning
    update floor    the script's own `ppo_update` on one fixed, pre-collected batch, as env steps per second
    training        the real script in a subprocess: env steps per second after a burn-in (the first 20% of
                    iterations), split into rollout and update time from its `perf/*` TensorBoard scalars,
                    and its peak resident memory
    time to solve   wall time of `python <script> --target-return T` with default flags, process start
                    included (median of 3 seeds)
The machine is shared and noisy: compare numbers from one invocation, not across days.
"""

import argparse
import importlib.util
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRESETS = {
    "cartpole": (
        "ppo_discrete.py",
        "CartPole-v1",
        "--num-envs 4 --num-steps 128 --update-epochs 4 --num-minibatches 4 --learning-rate 2.5e-4 --ent-coef 0.01",
        500.0,
    ),
    "pendulum": (
        "ppo_continuous.py",
        "Pendulum-v1",
        "--num-envs 1 --num-steps 2048 --update-epochs 10 --num-minibatches 32",
        -200.0,
    ),
    # Seconds, not a measurement: what tests/test_benchmark.py runs end to end (no time-to-solve target).
    "tiny": (
        "ppo_discrete.py",
        "CartPole-v1",
        "--num-envs 2 --num-steps 32 --update-epochs 1 --num-minibatches 2 --hidden-sizes 16 16",
        None,
    ),
}


def load_script(script: str):
    spec = importlib.util.spec_from_file_location(script[:-3], os.path.join(ROOT, script))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def median_rate(fn, repeats: int, min_seconds: float = 1.0) -> float:
    """fn() -> (work done, seconds). Each repetition calls fn until `min_seconds` have passed (one CartPole
    rollout takes ~15 ms, short enough for a scheduler hiccup to halve it); returns the median of the
    repetitions' work / seconds."""
    fn()  # warm-up: first calls pay for lazy initialization
    rates = []
    for _ in range(repeats):
        work, seconds = 0, 0.0
        while seconds < min_seconds:
            w, s = fn()
            work, seconds = work + w, seconds + s
        rates.append(work / seconds)
    return statistics.median(rates)


def floors(mod, args, repeats: int) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    envs = mod.make_envs(args.env, args.env_kwargs, args.num_envs, args.vectorization)
    batch = args.num_envs * args.num_steps
    actions = [envs.action_space.sample() for _ in range(args.num_steps)]
    envs.reset(seed=args.seed)

    def env_floor():
        start = time.perf_counter()
        for a in actions:
            envs.step(a)
        return batch, time.perf_counter() - start

    obs_dim, space = envs.single_observation_space.shape[0], envs.single_action_space
    if hasattr(mod, "RewardScaler"):  # the continuous script
        agent = mod.Agent(obs_dim, space.shape[0], args.hidden_sizes, args.activation, args.init_log_std)
    else:
        agent = mod.Agent(obs_dim, int(space.n), args.hidden_sizes, args.activation)
    extra = (None,) if hasattr(mod, "RewardScaler") else ()
    obs_rms = mod.RunningMeanStd(envs.single_observation_space.shape) if args.norm_obs else None
    state = {"obs": envs.reset(seed=args.seed)[0], "autoreset": np.zeros(args.num_envs, dtype=bool)}

    def rollout_floor():
        start = time.perf_counter()
        rollout, state["obs"], state["autoreset"] = mod.collect_rollout(
            envs, agent, state["obs"], state["autoreset"], args.num_steps, device, obs_rms, *extra
        )
        state["rollout"] = rollout
        return batch, time.perf_counter() - start

    rollout_sps = median_rate(rollout_floor, repeats)
    r = state["rollout"]
    adv, ret = mod.compute_gae(
        r["rewards"], r["values"], r["next_values"], r["terminations"], r["truncations"], args.gamma, args.gae_lambda
    )
    fixed = mod.flatten_valid(r, adv, ret)
    optimizer = torch.optim.Adam(agent.parameters(), args.learning_rate, eps=1e-5, fused=True)  # what train builds
    generator = torch.Generator().manual_seed(0)

    def update_floor():
        start = time.perf_counter()
        mod.ppo_update(agent, optimizer, fixed, generator, args, args.ent_coef)  # the first iteration's ent_coef
        return batch, time.perf_counter() - start

    out = {
        "env_floor_sps": median_rate(env_floor, repeats),
        "rollout_floor_sps": rollout_sps,
        "update_floor_sps": median_rate(update_floor, repeats),
    }
    envs.close()
    return out


def run_training(script: str, env: str, flags: list[str], total: int) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with tempfile.TemporaryDirectory(prefix="ppo_tp_") as log_dir:
        cmd = [sys.executable, script, "--env", env, "--total-timesteps", str(total), "--eval-episodes", "0"]
        cmd += ["--log-dir", log_dir, *flags]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
        (run_dir,) = [os.path.join(log_dir, d) for d in os.listdir(log_dir)]
        acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
        acc.Reload()
    sps_events = acc.Scalars("charts/SPS")
    burn = len(sps_events) // 5
    first, last = sps_events[burn], sps_events[-1]
    rollout_s = sum(e.value for e in acc.Scalars("perf/rollout_seconds")[burn + 1 :])
    update_s = sum(e.value for e in acc.Scalars("perf/update_seconds")[burn + 1 :])
    return {
        "training_sps": (last.step - first.step) / (last.wall_time - first.wall_time),
        "rollout_fraction": rollout_s / (rollout_s + update_s),
        "peak_rss_mb": usage.ru_maxrss / 1024,  # Linux reports KiB
        "wall_s": wall,
    }


def time_to_solve(script: str, env: str, target: float, seeds: int) -> dict:
    walls, solved = [], 0
    for seed in range(1, seeds + 1):
        with tempfile.TemporaryDirectory(prefix="ppo_tts_") as log_dir:
            cmd = [sys.executable, script, "--env", env, "--seed", str(seed), "--target-return", str(target)]
            cmd += ["--eval-episodes", "0", "--log-dir", log_dir]
            start = time.perf_counter()
            out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            walls.append(time.perf_counter() - start)
        solved += ", solved;" in out.stdout
    return {"time_to_solve_s": statistics.median(walls), "time_to_solve_runs": walls, "solved": f"{solved}/{seeds}"}


def measure(script: str, env: str, flags: str, target: float | None, repeats: int, train_steps: int) -> dict:
    """Floors and training interleaved, one of each per repetition: this machine's speed drifts by 10-20% over
    minutes, and measuring all floors first and all training runs after would put that drift into the
    training / floor ratio. Medians, each repetition under `per_repetition`."""
    flag_list = shlex.split(flags)
    mod = load_script(script)
    sys.argv = [script, "--env", env, *flag_list]
    import tyro

    args = tyro.cli(mod.Args, args=["--env", env, *flag_list])
    result = {"script": script, "env": env, "flags": flags, "repeats": repeats}
    reps = []
    for _ in range(repeats):
        rep = floors(mod, args, repeats=1)
        rep.update(run_training(script, env, flag_list, train_steps))
        rep["combined_floor_sps"] = 1 / (1 / rep["rollout_floor_sps"] + 1 / rep["update_floor_sps"])
        rep["training_vs_floor"] = rep["training_sps"] / rep["combined_floor_sps"]
        reps.append(rep)
    for key in reps[0]:
        result[key] = statistics.median(r[key] for r in reps)
    result["per_repetition"] = reps
    if target is not None:
        result.update(time_to_solve(script, env, target, 3))
    return result


def table(result: dict, target: float | None) -> list[tuple[str, str]]:
    training = f"{result['training_sps']:,.0f} steps/s ({result['training_vs_floor']:.0%} of the combined floor)"
    rows = [
        ("env floor (random actions, no torch)", f"{result['env_floor_sps']:,.0f} steps/s"),
        ("rollout floor (env + acting)", f"{result['rollout_floor_sps']:,.0f} steps/s"),
        ("update floor (PPO update on a fixed batch)", f"{result['update_floor_sps']:,.0f} steps/s"),
        ("1 / (1/rollout + 1/update)", f"{result['combined_floor_sps']:,.0f} steps/s"),
        ("training, after burn-in", training),
        ("training time in the rollout", f"{result['rollout_fraction']:.0%}"),
        ("peak resident memory", f"{result['peak_rss_mb']:,.0f} MB"),
    ]
    if target is not None:
        solve = f"{result['time_to_solve_s']:.1f} s (median of 3, solved {result['solved']})"
        rows.append((f"time to R20 >= {target:g}, default flags", solve))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None)
    parser.add_argument("--script", default=None)
    parser.add_argument("--env", default=None)
    parser.add_argument("--flags", default="", help="flags for the script, one quoted string")
    parser.add_argument("--target", type=float, default=None, help="return for the time-to-solve measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--train-steps", type=int, default=200_000)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmark", "results", "throughput"))
    opts = parser.parse_args()
    script, env, flags, target = opts.script, opts.env, opts.flags, opts.target
    if opts.preset:
        script, env, flags, target = PRESETS[opts.preset]
    if script is None or env is None:
        parser.error("give --preset, or --script and --env")
    result = measure(script, env, flags, target, opts.repeats, opts.train_steps)
    print(f"{script} on {env} {flags}  (medians of {opts.repeats}; shared, noisy machine)")
    for name, value in table(result, target):
        print(f"  {name:<44} {value}")
    os.makedirs(opts.out, exist_ok=True)
    path = os.path.join(opts.out, f"{opts.preset or env}.json")
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(path + ".tmp", path)
    print("wrote", os.path.relpath(path, ROOT))


if __name__ == "__main__":
    main()
