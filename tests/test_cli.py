"""The scripts as a user runs them: flags, bad input, logs, checkpoints, evaluation, determinism."""

import ast
import csv
import dataclasses
import glob
import json
import os
import re

import gymnasium
import numpy as np
import pytest
import torch

from conftest import ROOT, SCRIPTS, require_module, run_main, run_script, small_args, spy

FILES = {"discrete": "ppo_discrete.py", "continuous": "ppo_continuous.py"}
# Several iterations in a few thousand steps: the continuous defaults take 2048 steps an iteration on 256x256 MLPs.
SMALL = {
    "discrete": [],
    "continuous": ["--num-envs", "2", "--num-steps", "256", "--num-minibatches", "8", "--hidden-sizes", "64", "64"],
}
CONTINUOUS_ONLY = {"norm_reward", "init_log_std"}
# Defaults that differ on purpose: the env and run name, and hyperparameters tuned per action space (measured:
# benchmark/README.md). Observation normalization helps Pendulum and costs Acrobot a few points of final return,
# so it is on for continuous control only; the continuous defaults are the MuJoCo preset (one env x 2048 steps,
# 256x256 ReLU networks), which the discrete envs' short episodes and small networks do not want.
DEFAULTS_MAY_DIFFER = {
    "env",
    "exp_name",
    "num_envs",
    "num_steps",
    "num_minibatches",
    "update_epochs",
    "learning_rate",
    "gamma",
    "gae_lambda",
    "ent_coef",
    "hidden_sizes",
    "activation",
    "norm_obs",
}


def args_fields(path: str) -> dict:
    """(annotation, default, docstring) of each Args field, read from the source as a reader sees it."""
    tree = ast.parse(open(os.path.join(ROOT, path)).read())
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args").body
    fields = {}
    for node, nxt in zip(body, body[1:] + [None], strict=True):
        if isinstance(node, ast.AnnAssign):
            doc = nxt.value.value if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) else None
            fields[node.target.id] = (ast.unparse(node.annotation), ast.unparse(node.value), doc)
    return fields


def test_shared_flags_are_identical():
    discrete, continuous = args_fields(FILES["discrete"]), args_fields(FILES["continuous"])
    assert set(continuous) - set(discrete) == CONTINUOUS_ONLY
    assert set(discrete) <= set(continuous)
    for name, (annotation, default, doc) in discrete.items():
        c_annotation, c_default, c_doc = continuous[name]
        assert doc and c_doc, f"--{name} has no docstring"
        assert annotation == c_annotation, name
        if name not in ("env",):  # the env docstring names the action space it takes
            assert doc == c_doc, f"--{name}: docstrings differ"
        if name not in DEFAULTS_MAY_DIFFER:
            assert default == c_default, f"--{name}: defaults differ ({default} vs {c_default})"
    for name in CONTINUOUS_ONLY:
        assert continuous[name][2], f"--{name} has no docstring"


HELP_PROBE = """
import sys
sys.argv = [{script!r}, "--help"]
import {module} as m
try:
    m.main()
except SystemExit as e:
    print("exit", e.code)
print("tensorboard imported:", "torch.utils.tensorboard" in sys.modules)
"""


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_help_describes_the_script_and_builds_nothing(kind, tmp_path):
    """--help (tyro's listing of Args) opens with the script's own one-line description, exits 0, and builds
    nothing: no run directory, and TensorBoard, which only training needs, is not even imported."""
    import subprocess
    import sys

    code = HELP_PROBE.format(script=FILES[kind], module=FILES[kind][:-3])
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": ROOT},
    )
    assert out.returncode == 0, out.stderr
    description = SCRIPTS[kind].__doc__.split("\n\n")[0]
    assert description in out.stdout and "--total-timesteps" in out.stdout
    assert out.stdout.strip().splitlines()[-2:] == ["exit 0", "tensorboard imported: False"]
    assert os.listdir(tmp_path) == []


BAD_INPUTS = [
    ("discrete", ["--env", "CartPole-v9"], "CartPole-v1"),
    ("discrete", ["--env", "NoSuchEnv-v0"], "not a registered"),
    ("discrete", ["--env", "Pendulum-v1"], "ppo_continuous.py"),
    ("continuous", ["--env", "CartPole-v1"], "ppo_discrete.py"),
    ("discrete", ["--num-envs", "3", "--num-steps", "5", "--num-minibatches", "4"], "--num-minibatches"),
    ("continuous", ["--num-steps", "0"], "--num-steps"),
    ("discrete", ["--num-envs", "-1"], "--num-envs"),
    ("continuous", ["--learning-rate", "0"], "--learning-rate"),
    ("continuous", ["--save-every", "-1"], "--save-every"),
    ("discrete", ["--total-timesteps", "100"], "--total-timesteps"),
    ("discrete", ["--env", "Blackjack-v1"], "flat Box"),  # a Tuple observation space
    ("continuous", ["--env", "FrozenLake-v1"], "ppo_discrete.py"),
    *([("discrete", ["--device", "cuda"], "CUDA is not available")] if not torch.cuda.is_available() else []),
    ("discrete", ["--eval-checkpoint", "does/not/exist.pt"], "no such file"),
    ("continuous", ["--eval-checkpoint", "does/not/exist.pt"], "no such file"),
    ("discrete", ["--resume", "does/not/exist.pt"], "no such file"),
    ("continuous", ["--resume", "a.pt", "--eval-checkpoint", "b.pt"], "exclude each other"),
    ("discrete", ["--log-dir", "/dev/null/runs"], "cannot be written"),  # under a file: unwritable even as root
    # check_args, one case per message (test_every_check_args_message_has_a_bad_input_case keeps it so)
    ("continuous", ["--total-timesteps", "0"], "--total-timesteps must be > 0"),
    ("discrete", ["--num-minibatches", "0"], "--num-minibatches must be > 0"),
    ("continuous", ["--update-epochs", "0"], "--update-epochs must be > 0"),
    ("discrete", ["--target-window", "0"], "--target-window must be > 0"),
    ("continuous", ["--clip-coef", "0"], "--clip-coef must be > 0"),
    ("discrete", ["--max-grad-norm", "-1"], "--max-grad-norm must be > 0"),
    ("discrete", ["--gamma", "0"], "--gamma must be in (0, 1]"),
    ("continuous", ["--gae-lambda", "1.5"], "--gae-lambda in [0, 1]"),
    ("continuous", ["--ent-coef", "-0.01"], "--ent-coef and --vf-coef must be >= 0"),
    ("discrete", ["--vf-coef", "-1"], "--ent-coef and --vf-coef must be >= 0"),
    ("discrete", ["--target-kl", "0"], "--target-kl must be > 0"),
    ("discrete", ["--eval-episodes", "-1"], "--eval-episodes must be >= 0"),
    ("continuous", ["--hidden-sizes", "64", "0"], "every --hidden-sizes entry > 0"),
    ("discrete", ["--eval-checkpoint", "a.pt", "--eval-episodes", "0"], "--eval-checkpoint needs --eval-episodes >= 1"),
    ("continuous", ["--eval-every", "-1"], "--eval-every must be >= 0"),
    ("discrete", ["--eval-every", "5", "--eval-episodes", "0"], "--eval-every needs --eval-episodes >= 1"),
    *([("continuous", ["--device", "mps"], "MPS is not available")] if not torch.backends.mps.is_available() else []),
    (
        "discrete",
        ["--env-kwargs", "sutton_barto_reward", "True", "--vectorization", "native"],
        "--env-kwargs are the env's, not",
    ),
    ("continuous", ["--env-kwargs", "render_mode", "human"], "--env-kwargs render_mode is this script's to set"),
]


# check_env's refusals, on envs conftest registers: one that cannot be made, unbounded actions, action spaces
# neither Discrete nor a flat Box.
BAD_ENVS = [
    ("discrete", ["--env", "Unmakeable-v0"], "could not be created: RuntimeError: this env needs a simulator"),
    ("continuous", ["--env", "Unmakeable-v0"], "could not be created: RuntimeError: this env needs a simulator"),
    ("continuous", ["--env", "UnboundedActions-v0"], "unbounded actions"),
    ("discrete", ["--env", "MultiDiscreteActions-v0"], "MultiDiscrete action space; this script needs Discrete"),
    ("continuous", ["--env", "MultiDiscreteActions-v0"], "this script needs a flat Box"),
    ("continuous", ["--env", "MatrixActions-v0"], "this script needs a flat Box"),
    ("discrete", ["--env", "MatrixActions-v0"], "ppo_continuous.py"),
    ("discrete", ["--env-kwargs", "bogus", "1"], "with --env-kwargs {'bogus': 1} could not be created: TypeError"),
    ("continuous", ["--env-kwargs", "bogus", "1"], "unexpected keyword argument 'bogus'"),
]
# Run as a user runs them, in a process of their own; the rest through main() in this process (the same code
# path from the command line on, without a second's import of torch per case).
IN_A_PROCESS = {0, 5}


def assert_refused(kind, code: int, err: str, needle: str, tmp_path, old) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert needle in lines[0] and lines[0].startswith(f"{FILES[kind]}: error:"), lines[0]
    assert os.listdir(tmp_path) == ["earlier_run"] and old.read_bytes() == b"an earlier run's checkpoint"


@pytest.mark.parametrize(
    "case",
    range(len(BAD_INPUTS) + len(BAD_ENVS)),
    ids=[f"{kind}{''.join(flags)}" for kind, flags, _ in BAD_INPUTS + BAD_ENVS],
)
def test_bad_input_is_one_line_exit_2(case, tmp_path, monkeypatch, capsys):
    """Refused before anything is built: one line, exit 2, and the log directory (with an earlier run's
    checkpoint in it) exactly as it was: no new run directory, the old checkpoint untouched."""
    kind, flags, needle = (BAD_INPUTS + BAD_ENVS)[case]
    old = tmp_path / "earlier_run" / "agent.pt"
    old.parent.mkdir()
    old.write_bytes(b"an earlier run's checkpoint")
    log_dir = [] if "--log-dir" in flags else ["--log-dir", str(tmp_path)]
    if case in IN_A_PROCESS:
        out = run_script(FILES[kind], *flags, *log_dir)
        code, err = out.returncode, out.stderr
    else:
        code, _, err = run_main(SCRIPTS[kind], monkeypatch, capsys, *flags, *log_dir)
    assert_refused(kind, code, err, needle, tmp_path, old)


def check_args_messages(path: str) -> list[str]:
    """The leading text of every message `check_args` can fail with, read from the source: one per name in its
    `positive` tuple, and the constant start of every other `fail(...)` call in it."""
    tree = ast.parse(open(os.path.join(ROOT, path)).read())
    function = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "check_args")
    assigned = {n.targets[0].id: n.value for n in function.body if isinstance(n, ast.Assign)}
    messages = [f"--{e.value.replace('_', '-')} must be > 0" for e in assigned["positive"].elts]
    loop = next(n for n in function.body if isinstance(n, ast.For))  # the positive names' loop: covered above
    in_loop = {id(n) for n in ast.walk(loop)}
    for node in ast.walk(function):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "fail" and id(node) not in in_loop:
            message = node.args[0]
            messages.append((message if isinstance(message, ast.Constant) else message.values[0]).value)
    return messages


def test_every_check_args_message_has_a_bad_input_case(capsys):
    """Each message check_args has (identical in both scripts) is what some case of BAD_INPUTS gets: a check added
    without a case fails here."""
    import tyro

    messages = check_args_messages(FILES["discrete"])
    assert messages == check_args_messages(FILES["continuous"]) and len(messages) == 23
    covered = set()
    for kind, flags, _ in BAD_INPUTS:
        try:
            SCRIPTS[kind].check_args(tyro.cli(SCRIPTS[kind].Args, args=flags))
            continue  # refused later (env, checkpoint, log directory)
        except SystemExit as e:
            assert e.code == 2
        line = capsys.readouterr().err.strip().removeprefix(f"{FILES[kind]}: error: ")
        covered.add(max((m for m in messages if line.startswith(m)), key=len))
    assert covered == set(messages), set(messages) - covered


def read_episodes(run_dir: str) -> list[dict]:
    with open(os.path.join(run_dir, "episodes.csv")) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_short_run_writes_tensorboard_and_csv(kind, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    shape = ["--num-steps", "512", "--hidden-sizes", "64", "64"] if kind == "continuous" else []  # 4 iterations
    out = run_script(
        FILES[kind], "--total-timesteps", "2048", "--log-dir", str(tmp_path), "--eval-episodes", "1", *shape
    )
    assert out.returncode == 0, out.stderr
    (run_dir,) = glob.glob(str(tmp_path / "*"))
    acc = EventAccumulator(run_dir)
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in [
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "charts/learning_rate",
        "charts/ent_coef",
        "losses/policy_loss",
        "losses/value_loss",
        "losses/entropy",
        "losses/approx_kl",
        "losses/old_approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
    ]:
        assert tag in tags, tag
    assert acc.Tags()["tensors"], "hyperparameter text table missing"
    # Scalars reach the writer in batches, each event with the time it was logged at, not its batch's: one per
    # iteration, an iteration apart (benchmark/throughput.py reads SPS off them), not microseconds.
    sps = acc.Scalars("charts/SPS")
    assert [e.step for e in sps] == list(range(2048 // len(sps), 2049, 2048 // len(sps))) and len(sps) >= 2
    assert all(b.wall_time - a.wall_time > 5e-3 for a, b in zip(sps[:-1], sps[1:], strict=True))
    rows = read_episodes(run_dir)
    assert list(rows[0]) == ["global_step", "env_index", "return", "length", "terminated", "truncated"]
    assert all(int(r["terminated"]) + int(r["truncated"]) == 1 for r in rows)
    # pitfall 9: the CSV and TensorBoard hold the same episodes, with raw returns.
    logged = [e.value for e in acc.Scalars("charts/episodic_return")]
    assert [float(r["return"]) for r in rows] == pytest.approx(logged, rel=1e-6)  # TensorBoard keeps float32
    if kind == "discrete":  # CartPole's raw return is the episode length
        assert all(float(r["return"]) == int(r["length"]) for r in rows)
    else:  # Pendulum: 200 steps of reward in [-16.3, 0], so raw returns are far below normalized ones
        assert all(int(r["length"]) == 200 and int(r["truncated"]) == 1 for r in rows)
        assert min(float(r["return"]) for r in rows) < -500
    assert "episodes," in out.stdout and "eval:" in out.stdout


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_same_seed_same_episodes(kind, tmp_path):
    runs = []
    for name in ("a", "b"):
        out = run_script(
            FILES[kind],
            "--total-timesteps",
            "1536",
            "--seed",
            "7",
            "--log-dir",
            str(tmp_path / name),
            "--eval-episodes",
            "0",
            *SMALL[kind],
        )
        assert out.returncode == 0, out.stderr
        (run_dir,) = glob.glob(str(tmp_path / name / "*"))
        runs.append([(r["global_step"], r["return"]) for r in read_episodes(run_dir)])
    assert runs[0] == runs[1] and len(runs[0]) >= 6


def test_another_seed_another_run(mod, monkeypatch, tmp_path):
    """--seed reaches each RNG: torch's (the initial weights), the envs' (the first observations) and the
    minibatch shuffles' generator; so seed 8's run differs from seed 7's in each, and in its episodes."""
    import copy

    first: dict[int, dict] = {}  # seed -> what its run started from
    seed = [0]

    def on_rollout(args, kwargs):  # collect_rollout(envs, agent, next_obs, ...)
        first[seed[0]].setdefault("weights", copy.deepcopy(args[1].state_dict()))
        first[seed[0]].setdefault("obs", args[2].copy())

    def on_update(args, kwargs):  # ppo_update(agent, optimizer, batch, generator, ...)
        first[seed[0]].setdefault("generator", args[3].get_state())

    spy(monkeypatch, mod, "collect_rollout", on_rollout)
    spy(monkeypatch, mod, "ppo_update", on_update)
    for seed[0] in (7, 8):
        first[seed[0]] = {}
        args = small_args(
            mod,
            env="CartPole-v1" if mod is SCRIPTS["discrete"] else "Pendulum-v1",
            seed=seed[0],
            total_timesteps=640,
            log_dir=str(tmp_path / str(seed[0])),
        )
        with open(os.path.join(mod.train(args)["run_dir"], "episodes.csv")) as f:
            first[seed[0]]["episodes"] = f.read()
    a, b = first[7], first[8]
    assert not all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])
    assert not np.array_equal(a["obs"], b["obs"]) and not torch.equal(a["generator"], b["generator"])
    assert a["episodes"] != b["episodes"] and a["episodes"].count("\n") > 2


PROBE = """
import json, sys, torch
sys.path.insert(0, {root!r})
import {module} as m
sys.argv = ["x"]
state = torch.load({path!r}, weights_only=True)
args = m.Args(**{{k: tuple(v) if isinstance(v, list) else v for k, v in state["args"].items()}})
import gymnasium as gym
env = gym.make(args.env)
action_dim = env.action_space.n if hasattr(env.action_space, "n") else env.action_space.shape[0]
agent = m.Agent(env.observation_space.shape[0], int(action_dim), args.hidden_sizes, args.activation)
agent.load_state_dict(state["agent"])
obs = torch.tensor({obs!r})
if state.get("obs_rms") is not None:
    rms = m.load_rms(m.RunningMeanStd(), state["obs_rms"])
    before = (rms.mean.tolist(), rms.var.tolist(), rms.count)
    m.evaluate(agent, args.env, args.env_kwargs, 2, 0, torch.device("cpu"), None, rms)
    assert before == (rms.mean.tolist(), rms.var.tolist(), rms.count), "evaluation changed the statistics"
    obs = torch.tensor(rms.normalize(obs.numpy()), dtype=torch.float32)
    print(json.dumps({{"rms": before}}))
print(json.dumps({{"actions": agent.act(obs, greedy=True).tolist()}}))
"""


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_checkpoint_round_trip_in_fresh_process(kind, tmp_path):
    import subprocess
    import sys

    mod = SCRIPTS[kind]
    args = mod.Args(total_timesteps=2048, log_dir=str(tmp_path), save_model=True, eval_episodes=0)
    result = mod.train(args)
    path = os.path.join(result["run_dir"], "agent.pt")
    state = torch.load(path, weights_only=True)  # pitfall 10: loads under the safe loader
    assert state["global_step"] == result["global_step"] and state["args"]["env"] == args.env
    assert "optimizer" in state and not os.path.exists(path + ".tmp")
    obs = torch.randn(16, 4 if kind == "discrete" else 3).tolist()
    code = PROBE.format(root=ROOT, module=FILES[kind][:-3], path=path, obs=obs)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(line) for line in out.stdout.strip().splitlines()]
    agent = result["agent"]
    obs_t = torch.tensor(obs)
    if kind == "continuous":
        rms = result["obs_rms"]
        assert lines[0]["rms"] == [rms.mean.tolist(), rms.var.tolist(), rms.count]
        obs_t = torch.tensor(rms.normalize(obs_t.numpy()), dtype=torch.float32)
    with torch.no_grad():
        assert lines[-1]["actions"] == agent.act(obs_t, greedy=True).tolist()
    # and the documented evaluation command runs on it
    out = run_script(FILES[kind], "--eval-checkpoint", path, "--eval-episodes", "2")
    assert out.returncode == 0, out.stderr
    assert "2 episodes, return" in out.stdout


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_env_kwargs_reach_training_evaluation_and_the_checkpoint(kind, tmp_path, monkeypatch, capsys):
    """`--env-kwargs peak 2` on Peak-v0, whose n-th episode returns n up to its peak and falls after it (plus at
    most 0.4 of action bonus): the training episodes, the final evaluation's fresh env and --eval-checkpoint's
    all turn down after episode 2, where the default peak of 30 would have them rise."""
    env = "Peak-v0" if kind == "discrete" else "PeakCont-v0"
    small = ["--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2", "--hidden-sizes", "8", "8"]
    flags = [*small, "--total-timesteps", "128", "--eval-episodes", "4", "--save-model", "--log-dir", str(tmp_path)]
    code, out, err = run_main(SCRIPTS[kind], monkeypatch, capsys, "--env", env, "--env-kwargs", "peak", "2", *flags)
    assert code == 0, err
    (run_dir,) = glob.glob(os.path.join(tmp_path, f"{env}__*"))
    returns = [float(row["return"]) for row in csv.DictReader(open(os.path.join(run_dir, "episodes.csv")))]
    # each env: 13 episodes (4 steps, then an autoreset step) returning about 1, 2, 1, 0, ..., -9
    assert len(returns) == 26 and max(returns) <= 2.4 and min(returns) <= -9 + 0.4
    # four fresh episodes return about 1, 2, 1, 0: a mean in [0.6, 1.4], where a peak of 30 gives [2.1, 2.9]
    eval_mean = float(re.search(r"eval: 4 episodes, return (\S+)", out).group(1))
    assert 0.6 <= eval_mean <= 1.4, out
    checkpoint = os.path.join(run_dir, "agent.pt")
    code, out, err = run_main(
        SCRIPTS[kind], monkeypatch, capsys, "--eval-checkpoint", checkpoint, "--eval-episodes", "4"
    )
    assert code == 0, err
    assert 0.6 <= float(re.search(r"return (\S+)", out).group(1)) <= 1.4, out


def test_env_kwargs_go_to_each_env_not_to_a_batched_implementation():
    """CartPole's native batched env does not take the env's kwargs: with any, `auto` steps the envs one by one,
    each made with them (Sutton and Barto's reward: 0 a step until the pole falls)."""
    mod = SCRIPTS["discrete"]
    native = mod.make_envs("CartPole-v1", {}, 2)
    kwargs = {"sutton_barto_reward": True}
    envs = mod.make_envs("CartPole-v1", kwargs, 2)
    assert not isinstance(native, type(envs)) and isinstance(envs, gymnasium.vector.SyncVectorEnv)
    envs.reset(seed=0)
    _, rewards, terminated, _, _ = envs.step(np.zeros(2, dtype=np.int64))
    assert rewards.tolist() == [0.0, 0.0] and not terminated.any()
    native.close()
    envs.close()


@pytest.mark.parametrize("flag", ["--eval-checkpoint", "--resume"])
@pytest.mark.parametrize("kind,other", [("discrete", "continuous"), ("continuous", "discrete")])
def test_checkpoint_from_other_script_is_refused(kind, other, flag, tmp_path, monkeypatch, capsys):
    mod = SCRIPTS[other]
    result = mod.train(mod.Args(total_timesteps=512, log_dir=str(tmp_path), save_model=True, eval_episodes=0))
    run_dir = result["run_dir"]

    def contents():  # a refused --resume must not touch the run it was pointed at (it would write into it)
        return {name: open(os.path.join(run_dir, name), "rb").read() for name in sorted(os.listdir(run_dir))}

    before = contents()
    code, _, err = run_main(SCRIPTS[kind], monkeypatch, capsys, flag, os.path.join(run_dir, "agent.pt"))
    assert code == 2 and FILES[other] in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert contents() == before


@pytest.mark.parametrize("flag", ["--eval-checkpoint", "--resume"])
@pytest.mark.parametrize("kind", ["discrete", "continuous"])
@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_checkpoint_is_refused(kind, flag, damage, tmp_path, monkeypatch, capsys):
    """Not a checkpoint at all, or a real one cut off mid-write (what a non-atomic save leaves after a crash):
    one line, exit 2, and the file left as it was."""
    path = tmp_path / "agent.pt"
    if damage == "garbage":
        path.write_bytes(b"not a checkpoint")
    else:
        mod = SCRIPTS[kind]
        result = mod.train(mod.Args(total_timesteps=512, log_dir=str(tmp_path), save_model=True, eval_episodes=0))
        whole = open(os.path.join(result["run_dir"], "agent.pt"), "rb").read()
        path.write_bytes(whole[: len(whole) // 2])
    before = path.read_bytes()
    code, _, err = run_main(SCRIPTS[kind], monkeypatch, capsys, flag, str(path))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "not a readable checkpoint" in lines[0] and path.read_bytes() == before


def test_checkpoint_without_env_state_cannot_be_resumed(tmp_path, monkeypatch, capsys):
    """Async sub-envs live in other processes, so their state is not in the checkpoint: --resume says so."""
    mod = SCRIPTS["discrete"]
    args = mod.Args(
        total_timesteps=512,
        num_envs=2,
        num_steps=256,
        vectorization="async",
        log_dir=str(tmp_path),
        save_model=True,
        eval_episodes=0,
    )
    result = mod.train(args)
    code, _, err = run_main(mod, monkeypatch, capsys, "--resume", os.path.join(result["run_dir"], "agent.pt"))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "no env state" in lines[0], err


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_checkpoint_with_the_old_hand_written_adam_state_cannot_be_resumed(kind, tmp_path, monkeypatch, capsys):
    """Checkpoints of the versions with their own Adam class hold its state layout (steps, exp_avg, exp_avg_sq,
    lr), not torch.optim's: --resume says so in one line and leaves the file alone; --eval-checkpoint, which
    needs only the weights, still plays it."""
    mod = SCRIPTS[kind]
    result = mod.train(mod.Args(total_timesteps=512, log_dir=str(tmp_path), save_model=True, eval_episodes=0))
    path = os.path.join(result["run_dir"], "agent.pt")
    state = torch.load(path, weights_only=True)
    params = list(result["agent"].parameters())
    zeros = [torch.zeros_like(p) for p in params]
    state["optimizer"] = {"steps": torch.tensor(4.0), "exp_avg": zeros, "exp_avg_sq": zeros, "lr": 1e-3}
    torch.save(state, path)
    before = open(path, "rb").read()
    code, _, err = run_main(mod, monkeypatch, capsys, "--resume", path)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "older version" in lines[0], err
    assert open(path, "rb").read() == before
    code, out, err = run_main(mod, monkeypatch, capsys, "--eval-checkpoint", path, "--eval-episodes", "1")
    assert code == 0 and "1 episodes, return" in out, err


def test_reward_scaler_discount_is_gamma(tmp_path):
    """pitfall 8: the return whose running std scales the rewards is discounted with --gamma, not a constant
    of its own; and a finished episode's return does not leak into the next one."""
    mod = SCRIPTS["continuous"]
    result = mod.train(mod.Args(total_timesteps=512, gamma=0.93, log_dir=str(tmp_path), eval_episodes=0))
    assert result["reward_scaler"].gamma == 0.93
    scaler = mod.RewardScaler(num_envs=1, gamma=0.93)
    valid, done = np.ones(1, dtype=bool), np.zeros(1, dtype=bool)
    returns = []
    for reward in (1.0, 2.0, -1.0):
        scaler(np.array([reward]), valid, done)
        returns.append(float(scaler.returns[0]))
    assert returns == pytest.approx([1.0, 0.93 + 2.0, 0.93 * 2.93 - 1.0])
    expected = np.array(returns)  # the statistics of exactly these returns (plus the 1e-4 prior count at var 1)
    assert scaler.rms.mean == pytest.approx(expected.mean(), rel=1e-3)
    assert scaler.rms.var == pytest.approx(expected.var(), rel=1e-3)
    scaler(np.array([5.0]), valid, np.ones(1, dtype=bool))
    assert scaler.returns[0] == 0.0  # the episode ended: the next one starts its return from 0


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_scripts_use_public_torch_and_tensorboard_api_only(kind):
    """A file people copy must keep working with the torch they have: no private torch ops (`torch._...`),
    no SummaryWriter internals (`file_writer`), and the optimizer is torch.optim's."""
    source = open(os.path.join(ROOT, FILES[kind])).read()
    tree = ast.parse(source)
    private = [
        ast.unparse(n)
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute)
        and n.attr.startswith("_")
        and not (n.attr.startswith("__") and n.attr.endswith("__"))
    ]
    assert not private, private
    assert "file_writer" not in source and "torch.optim.Adam(" in source and "clip_grad_norm_(" in source


def test_readme_tutorial_map_points_at_the_definitions():
    """README's map from the paper and the implementation details to the code: every linked name is defined
    (`def` or `class`) exactly at the linked line of that file, a row names the same function in both files
    unless a cell says the piece is not in that script, and the sections come in the documented order."""
    readme = open(os.path.join(ROOT, "README.md")).read()
    section = readme.split("## Reading the scripts", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "](ppo_" in line]
    assert len(rows) >= 15
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")][1:]
        names = []
        for cell, path in zip(cells, FILES.values(), strict=True):
            if cell == "(none)":
                names.append(None)
                continue

            name, linked, line = re.fullmatch(r"\[`(\w+)`\]\((ppo_\w+\.py)#L(\d+)\)", cell).groups()
            assert linked == path, row
            source = open(os.path.join(ROOT, path)).read().splitlines()
            assert re.match(rf"(def|class) {name}\b", source[int(line) - 1]), (path, name, line)
            names.append(name)
        assert None in names or names[0] == names[1], row
    for path in FILES.values():
        titles = [line[5:].strip() for line in open(os.path.join(ROOT, path)) if line.startswith("# %% ")]
        expected = ["Args", "Envs", "Agent", "Rollout", "GAE", "Update", "Training loop"]
        assert titles[:-1] == expected and titles[-1].startswith("Plumbing"), titles


@pytest.mark.parametrize("kind, env", [("discrete", "LunarLander-v3"), ("continuous", "LunarLanderContinuous-v3")])
def test_box2d_extra_runs_lunarlander(kind, env, tmp_path):
    """The `box2d` extra (in `dev` too) is what the LunarLander envs of the defaults suite need."""
    require_module("Box2D")
    out = run_script(
        FILES[kind],
        "--env",
        env,
        "--total-timesteps",
        "2048",
        "--log-dir",
        str(tmp_path),
        "--eval-episodes",
        "1",
        *SMALL[kind],
    )
    assert out.returncode == 0, out.stderr
    (run_dir,) = glob.glob(str(tmp_path / "*"))
    rows = read_episodes(run_dir)
    assert rows and all(int(r["terminated"]) + int(r["truncated"]) == 1 for r in rows)
    assert "eval: 1 episodes" in out.stdout


def readme_default(cell: str):
    """A flags-table cell of README.md as the value it claims: on/off, a number (100,000; 2.5e-3), a tuple of
    widths ("64 64"), a name ("auto (cpu)": auto), "off" (None) on a flag that takes a value, "none" (no
    --env-kwargs)."""
    cell = re.sub(r" \(.*\)$", "", cell.strip())
    if cell == "none":
        return {}
    if cell in ("on", "off"):
        return cell == "on"
    if re.fullmatch(r"\d+( \d+)+", cell):
        return tuple(int(w) for w in cell.split())
    try:
        return float(cell.replace(",", ""))
    except ValueError:
        return cell


def test_readme_flags_table_states_the_defaults():
    """Every default README.md's flags table gives is the one `Args` has, in each script ("same": as the
    discrete one, "(none)": the flag is not in that script), and every flag of `Args` is in the table but the few
    named below, which change no default anyone tunes."""
    readme = open(os.path.join(ROOT, "README.md")).read()
    table = readme.split("| flag | discrete default | continuous default | meaning |", 1)[1].split("\n\n", 1)[0]
    defaults = {kind: dataclasses.asdict(SCRIPTS[kind].Args()) for kind in FILES}
    listed = set()
    for row in table.strip().splitlines()[1:]:
        flags_cell, *values, _ = (c.strip() for c in row.strip("|").split("|"))
        names = [f[2:].replace("-", "_") for f in re.findall(r"`(--[a-z-]+)`", flags_cell)]
        listed.update(names)
        values[1] = values[0] if values[1] == "same" else values[1]
        for kind, cell in zip(FILES, values, strict=True):
            parts = [cell] if len(names) == 1 else re.split(r", | x ", cell)
            assert len(parts) == len(names), row
            for name, part in zip(names, parts, strict=True):
                if part == "(none)":
                    assert name not in defaults[kind], f"README: --{name} is not in {FILES[kind]}, yet it is"
                    continue
                claimed, actual = readme_default(part), defaults[kind][name]
                if claimed is False and actual is None:  # "off" for a flag with a value: not set
                    continue
                if isinstance(claimed, float) and not isinstance(actual, bool):
                    assert claimed == pytest.approx(actual), f"README: {FILES[kind]} {name} {part}, Args {actual}"
                else:
                    assert claimed == actual, f"README: {FILES[kind]} {name} {part}, Args {actual}"
    unlisted = {
        "seed",
        "torch_deterministic",
        "clip_vloss",
        "norm_adv",
        "max_grad_norm",
        "exp_name",
        "log_dir",
        "save_every",
        "resume",
        "eval_checkpoint",
        "capture_video",
    }
    assert set(defaults["continuous"]) - listed <= unlisted
