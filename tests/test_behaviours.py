"""What the flags' help and the README promise, each checked against the scripts' own functions or the scripts run
as a user runs them: the learning-rate schedule, value clipping, the entropy bonus, --target-return, evaluation
with the saved statistics, the reward scaler's reset rows, videos."""

import dataclasses
import glob
import os
import re

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import ROOT, SCRIPTS, interrupt_at, require_module, run_script, small_args, spy

FILES = {"discrete": "ppo_discrete.py", "continuous": "ppo_continuous.py"}
CONTINUOUS = SCRIPTS["continuous"]
# A run of seconds, should the flag under test fail to stop it before training.
SMALL_FLAGS = [
    "--num-envs",
    "2",
    "--num-steps",
    "32",
    "--num-minibatches",
    "2",
    "--hidden-sizes",
    "16",
    "16",
    "--total-timesteps",
    "64",
    "--eval-episodes",
    "1",
]


def env_for(mod, discrete: str, continuous: str) -> str:
    return continuous if mod is CONTINUOUS else discrete


def schedule_spy(monkeypatch, mod) -> list[tuple[float, float]]:
    """(learning rate in the optimizer's param_groups, entropy coefficient) as each iteration's update starts."""
    seen = []

    def before(args, kwargs):  # ppo_update(agent, optimizer, batch, generator, args, ent_coef)
        seen.append((args[1].param_groups[0]["lr"], args[5]))

    spy(monkeypatch, mod, "ppo_update", before)
    return seen


def test_anneal_lr_and_ent_follow_the_linear_schedule_also_when_resumed(mod, monkeypatch, tmp_path):
    """--anneal-lr, --anneal-ent: iteration i of N updates with lr * (1 - (i - 1) / N) and the entropy coefficient
    times the same; a run stopped by SIGINT after iteration 4 and resumed from its checkpoint goes on with
    iteration 5's values, not the first one's. TensorBoard's charts/ent_coef is the coefficient used."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    args = small_args(
        mod,
        env=env_for(mod, "CartPole-v1", "Pendulum-v1"),
        total_timesteps=640,
        learning_rate=1e-3,
        anneal_lr=True,
        ent_coef=0.02,
        anneal_ent=True,
        log_dir=str(tmp_path / "full"),
    )
    fracs = [1 - (i - 1) / 10 for i in range(1, 11)]  # 640 steps / (2 x 32) = 10 iterations
    expected = [(1e-3 * f, 0.02 * f) for f in fracs]
    seen = schedule_spy(monkeypatch, mod)
    run_dir = mod.train(args)["run_dir"]
    assert seen == [pytest.approx(e, rel=1e-12, abs=0) for e in expected]
    acc = EventAccumulator(run_dir)
    acc.Reload()
    assert [e.value for e in acc.Scalars("charts/ent_coef")] == pytest.approx([0.02 * f for f in fracs], rel=1e-6)
    seen.clear()
    interrupt_at(monkeypatch, mod, 4)
    result = mod.train(dataclasses.replace(args, log_dir=str(tmp_path / "cut")))
    assert result["global_step"] == 4 * 64 and seen == [pytest.approx(e, rel=1e-12, abs=0) for e in expected[:4]]
    path = os.path.join(result["run_dir"], "agent.pt")
    contents, saved = mod.load_checkpoint(path, "--resume")
    seen.clear()
    assert mod.train(saved, resume=(path, contents))["global_step"] == 640
    assert seen == [pytest.approx(e, rel=1e-12, abs=0) for e in expected[4:]]


def test_a_checkpoint_older_than_anneal_ent_resumes_with_a_constant_bonus(mod, monkeypatch, tmp_path):
    """A checkpoint written before --anneal-ent existed (no such key in its args) was trained with a constant
    entropy bonus: resumed, it keeps it constant rather than taking today's default schedule."""
    args = small_args(
        mod,
        env=env_for(mod, "CartPole-v1", "Pendulum-v1"),
        total_timesteps=384,
        ent_coef=0.02,
        anneal_ent=True,
        log_dir=str(tmp_path),
    )
    interrupt_at(monkeypatch, mod, 2)
    path = os.path.join(mod.train(args)["run_dir"], "agent.pt")
    contents = torch.load(path, weights_only=True)
    del contents["args"]["anneal_ent"]
    torch.save(contents, path)
    contents, saved = mod.load_checkpoint(path, "--resume")
    assert saved.anneal_ent is False and mod.Args().anneal_ent is True
    seen = schedule_spy(monkeypatch, mod)
    assert mod.train(saved, resume=(path, contents))["global_step"] == 384
    assert [ent for _, ent in seen] == [0.02] * 4


def test_no_anneal_keeps_the_rate_and_the_bonus_constant(mod, monkeypatch, tmp_path):
    """--no-anneal-lr, --no-anneal-ent: every one of the 6 iterations updates with --learning-rate and --ent-coef
    themselves."""
    seen = schedule_spy(monkeypatch, mod)
    mod.train(
        small_args(
            mod,
            env=env_for(mod, "CartPole-v1", "Pendulum-v1"),
            total_timesteps=384,
            learning_rate=7e-4,
            anneal_lr=False,
            ent_coef=0.003,
            anneal_ent=False,
            log_dir=str(tmp_path),
        )
    )
    assert seen == [(7e-4, 0.003)] * 6


def test_clip_vloss_through_train_clips_by_clip_coef(mod, monkeypatch, tmp_path):
    """--clip-vloss --clip-coef 0.01 as parsed from the command line, through train: on each update's second
    gradient step (2 epochs of 1 minibatch; the first step moved the critic past the clip on many rows), the
    value loss ppo_update reports is 0.5 * mean(max((V - R)^2, (V_old + clip(V - V_old, -0.01, 0.01) - R)^2)),
    with V the critic's values on that step's minibatch, seen by a spy on Agent.evaluate_actions."""
    import tyro

    seen, checked = [], []

    def evaluate_actions(self, obs, action):  # the real method, recording what the loss steps see
        out = real_evaluate(self, obs, action)
        if torch.is_grad_enabled():
            seen.append((obs.detach().clone(), out[2].detach().clone()))
        return out

    def ppo_update(agent, optimizer, batch, generator, args, ent_coef):
        seen.clear()
        result = real_update(agent, optimizer, batch, generator, args, ent_coef)
        assert (args.clip_vloss, args.clip_coef) == (True, 0.01) and len(seen) == 2
        obs, new_value = seen[1]
        row_of = {row.numpy().tobytes(): i for i, row in enumerate(batch["obs"])}
        order = torch.tensor([row_of[row.numpy().tobytes()] for row in obs])  # the minibatch's shuffle
        old, target = batch["values"][order], batch["returns"][order]
        clipped = old + torch.clamp(new_value - old, -0.01, 0.01)
        expected = 0.5 * torch.max((new_value - target) ** 2, (clipped - target) ** 2).mean()
        unclipped = 0.5 * ((new_value - target) ** 2).mean()
        torch.testing.assert_close(result["value_loss"], expected, rtol=1e-5, atol=0)
        checked.append(((new_value - old).abs() > 0.01).float().mean().item())
        assert abs(expected - unclipped) > 1e-3 * unclipped  # the clip changes the loss: the check has teeth
        return result

    real_evaluate, real_update = mod.Agent.evaluate_actions, mod.ppo_update
    monkeypatch.setattr(mod.Agent, "evaluate_actions", evaluate_actions)
    monkeypatch.setattr(mod, "ppo_update", ppo_update)
    flags = [
        "--env",
        env_for(mod, "CartPole-v1", "Pendulum-v1"),
        "--num-envs",
        "2",
        "--num-steps",
        "32",
        "--num-minibatches",
        "1",
        "--update-epochs",
        "2",
        "--hidden-sizes",
        "16",
        "16",
        "--learning-rate",
        "0.01",
        "--total-timesteps",
        "192",
        "--eval-episodes",
        "0",
        "--clip-vloss",
        "--clip-coef",
        "0.01",
    ]
    mod.train(tyro.cli(mod.Args, args=[*flags, "--log-dir", str(tmp_path)]))
    assert len(checked) == 3 and min(checked) > 0.2


def test_truncation_bootstraps_through_trains_own_gae_call(mod, monkeypatch, tmp_path):
    """pitfall 1 in train itself: on ForeverTen (reward 1, every episode truncated by a time limit of 10, never
    terminated), the compute_gae call train makes gets the rollout's truncations as truncations and no
    terminations, with --gamma and --gae-lambda; so each truncated row's value target is 1 + gamma * V(its real
    final observation), the rollout's next value there, not the 1 of a termination."""
    calls = spy(monkeypatch, mod, "compute_gae")
    rollouts = spy(monkeypatch, mod, "collect_rollout")
    args = small_args(
        mod,
        env=env_for(mod, "ForeverTen-v0", "ForeverTenCont-v0"),
        vectorization="sync",
        total_timesteps=192,
        gamma=0.9,
        gae_lambda=0.8,
        log_dir=str(tmp_path),
    )
    mod.train(args)
    assert len(calls) == 3
    for call, rollout in zip(calls, rollouts, strict=True):
        rewards, values, next_values, terminations, truncations, gamma, lam = call.args
        assert (gamma, lam) == (0.9, 0.8) and not terminations.any()
        assert torch.equal(truncations, rollout.result[0]["truncations"]) and truncations.sum() >= 4
        assert torch.equal(next_values, rollout.result[0]["next_values"])
        _, returns = call.result
        expected = rewards[truncations] + 0.9 * next_values[truncations]
        torch.testing.assert_close(returns[truncations], expected, rtol=0, atol=1e-5)
        assert next_values[truncations].abs().min() > 1e-3  # bootstrapped or not: told apart


def test_target_return_stops_at_the_episode_that_reached_it(mod, tmp_path, capsys):
    """Growing-v0: 2 envs in lockstep, the n-th episode of each lasts n steps (return n). R3 first reaches 4 at the
    9th episode (returns 1, 1, 2, 2, 3, 3, 4, 4, 5: the last three average 4.33), env 0's fifth, which ends on
    the third step of the third rollout (8 steps each), global step 2 x (16 + 3) = 38. Env 1's fifth episode
    ends on the same step and the rollout goes on for 5 more steps: neither is part of the run."""
    args = small_args(
        mod,
        env=env_for(mod, "Growing-v0", "GrowingCont-v0"),
        num_steps=8,
        vectorization="sync",
        total_timesteps=1600,
        target_return=4.0,
        target_window=3,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    assert result["solved"] and result["global_step"] == 38 and result["episodes"] == 9
    with open(os.path.join(result["run_dir"], "episodes.csv")) as f:
        rows = [line.split(",") for line in f.read().splitlines()[1:]]
    assert [float(r[2]) for r in rows] == [1, 1, 2, 2, 3, 3, 4, 4, 5]
    assert rows[-1][:2] == ["38", "0"]
    returns = [float(r[2]) for r in rows]
    first = next(i for i in range(2, len(returns)) if np.mean(returns[i - 2 : i + 1]) >= 4.0)
    assert first == len(rows) - 1  # the last row is the first episode at which R3 reached the target
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("9 episodes, R3 4.33, 38 steps, ") and ", solved; logs in " in summary


def test_target_return_is_reached_when_the_mean_equals_it(mod, tmp_path):
    """R2 of Growing-v0 is exactly 4 at the 8th episode (env 1's fourth, 4 and 4), ending on env step 13 of
    each env (episodes of 1 to 4 steps, each followed by a reset step): `>=`, not `>`, stops the run there."""
    args = small_args(
        mod,
        env=env_for(mod, "Growing-v0", "GrowingCont-v0"),
        num_steps=8,
        vectorization="sync",
        total_timesteps=1600,
        target_return=4.0,
        target_window=2,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    assert result["solved"] and result["episodes"] == 8 and result["global_step"] == 26


def test_target_return_needs_a_full_window(mod, tmp_path):
    """--target-return averages the last --target-window episodes only once there are that many: on Growing-v0
    (returns 1, 1, 2, 2, ...) with target 1 and a window of 3, the first episodes (return 1, the target) do not
    stop the run; the third does (R3 = 4/3), on the 4th step of each env (episodes of 1 and 2 steps and a reset
    step between), global step 8."""
    args = small_args(
        mod,
        env=env_for(mod, "Growing-v0", "GrowingCont-v0"),
        num_steps=8,
        vectorization="sync",
        total_timesteps=1600,
        target_return=1.0,
        target_window=3,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    assert result["solved"] and result["episodes"] == 3 and result["global_step"] == 8


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_eval_checkpoint_uses_the_saved_observation_statistics(kind, tmp_path):
    """--eval-checkpoint plays with the observation statistics in the checkpoint (the discrete script with
    --norm-obs): its mean and std of the return are those of evaluate() on the trained agent with those
    statistics, and differ from an evaluation without them (or with fresh ones)."""
    mod = SCRIPTS[kind]
    env = env_for(mod, "CartPole-v1", "Pendulum-v1")
    result = mod.train(
        small_args(mod, env=env, total_timesteps=1024, norm_obs=True, save_model=True, log_dir=str(tmp_path))
    )
    path = os.path.join(result["run_dir"], "agent.pt")
    saved = mod.load_rms(mod.RunningMeanStd(), torch.load(path, weights_only=True)["obs_rms"])
    assert np.array_equal(saved.mean, result["obs_rms"].mean) and saved.count > 1000

    def line(obs_rms) -> str:
        returns = mod.evaluate(result["agent"], env, {}, 4, 1, torch.device("cpu"), None, obs_rms)  # seed 1: --seed's
        return f"{env}: 4 episodes, return {returns.mean():.2f} +- {returns.std():.2f}"

    expected = line(saved)
    assert expected != line(None) and expected != line(mod.RunningMeanStd(saved.mean.shape))  # the check has teeth
    out = run_script(FILES[kind], "--eval-checkpoint", path, "--eval-episodes", "4")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == expected


def test_reward_scaler_statistics_leave_reset_rows_out():
    """The running std that scales rewards is that of the discounted returns of real steps only: a reset row
    (marked invalid; reward 0, its return just zeroed) adds nothing, by hand and through a rollout."""
    mod, gamma = CONTINUOUS, 0.5
    scaler = mod.RewardScaler(num_envs=2, gamma=gamma)
    steps = [  # (rewards, valid, done) for 2 envs: env 1 ends an episode on step 1, step 2 is its reset row
        ([1.0, 2.0], [True, True], [False, True]),
        ([1.0, 0.0], [True, False], [False, False]),
        ([1.0, 4.0], [True, True], [False, False]),
    ]
    for rewards, valid, done in steps:
        scaler(np.array(rewards), np.array(valid), np.array(done))
    counted = np.array([1.0, 2.0, 1.5, 1.75, 4.0])  # env 0: 1, 1.5, 1.75; env 1: 2 (then reset), 4
    assert scaler.rms.count == pytest.approx(len(counted) + 1e-4)
    assert scaler.rms.mean == pytest.approx(counted.mean(), rel=1e-4)
    assert scaler.rms.var == pytest.approx(counted.var(), rel=1e-4)

    # A rollout on StepIndexCont-v0 (reward 1, episodes of 5 steps, observation = step index i, so the return
    # after the step is 1 + gamma + ... + gamma^i): the statistics hold exactly the valid rows' returns.
    envs = mod.make_envs("StepIndexCont-v0", {}, 3, "sync")
    agent = mod.Agent(1, 1, (8,), "tanh", 0.0)
    scaler = mod.RewardScaler(num_envs=3, gamma=gamma)
    obs, _ = envs.reset(seed=0)
    autoreset = np.zeros(3, dtype=bool)
    rollout, _, _ = mod.collect_rollout(envs, agent, obs, autoreset, 23, torch.device("cpu"), None, scaler)
    envs.close()
    valid = rollout["valid"].numpy()
    assert (~valid).sum() == 9  # rows 5, 11 and 17 of each env: reset rows to leave out
    index = rollout["obs"][..., 0].numpy()[valid]
    returns = (1 - gamma ** (index + 1)) / (1 - gamma)
    assert scaler.rms.count == pytest.approx(valid.sum() + 1e-4)
    assert scaler.rms.mean == pytest.approx(returns.mean(), rel=1e-4)
    assert scaler.rms.var == pytest.approx(returns.var(), rel=1e-3)


def video_files(run_dir: str) -> list[str]:
    return sorted(glob.glob(os.path.join(run_dir, "videos", "**", "*.mp4"), recursive=True))


def assert_playable(path: str, min_frames: int) -> None:
    """A real mp4: an ISO media file ('ftyp' box) that ffmpeg decodes into at least `min_frames` RGB frames."""
    import imageio.v2 as imageio

    with open(path, "rb") as f:
        assert f.read(12)[4:8] == b"ftyp", path
    reader = imageio.get_reader(path, "ffmpeg")
    frames = [frame for frame in reader]
    reader.close()
    assert len(frames) >= min_frames and frames[0].ndim == 3 and frames[0].shape[2] == 3 and frames[0].std() > 0


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_capture_video_writes_a_playable_mp4(kind, tmp_path):
    """--capture-video: the evaluation after training and --eval-checkpoint each write an mp4 of the episode, in
    the run's videos/ folder (the checkpoint's evaluation in a folder of its own)."""
    require_module("moviepy")
    mod = SCRIPTS[kind]
    env = env_for(mod, "CartPole-v1", "Pendulum-v1")
    result = mod.train(
        small_args(
            mod,
            env=env,
            total_timesteps=256,
            save_model=True,
            capture_video=True,
            eval_episodes=1,
            log_dir=str(tmp_path),
        )
    )
    (after_training,) = video_files(result["run_dir"])
    assert_playable(after_training, 5)
    out = run_script(
        FILES[kind],
        "--eval-checkpoint",
        os.path.join(result["run_dir"], "agent.pt"),
        "--eval-episodes",
        "1",
        "--capture-video",
    )
    assert out.returncode == 0, out.stderr
    (evaluated,) = [p for p in video_files(result["run_dir"]) if p != after_training]
    assert re.search(r"/videos/eval_\d+/", evaluated)
    assert_playable(evaluated, 5)


@pytest.mark.parametrize("missing", ["moviepy", "pygame"])
@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_capture_video_without_its_extra_is_refused_in_one_line(kind, missing, tmp_path):
    """The video extra is moviepy (the encoder) and pygame (classic control's renderer): with either missing (a
    module of that name that fails to import, first on the path), --capture-video is refused before training,
    in one line naming the extra, exit 2."""
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / f"{missing}.py").write_text(f'raise ImportError("No module named {missing}")\n')
    (tmp_path / "runs").mkdir()
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, FILES[kind], "--capture-video", "--log-dir", str(tmp_path / "runs"), *SMALL_FLAGS]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0].startswith(f"{FILES[kind]}: error: --capture-video needs the video extra")
    assert "pip install -e '.[video]'" in lines[0] and os.listdir(tmp_path / "runs") == []


def layers(net: torch.nn.Sequential) -> list:
    """An MLP as (out_features) for each Linear and the class name of each other layer."""
    return [m.out_features if isinstance(m, torch.nn.Linear) else type(m).__name__ for m in net]


def test_hidden_sizes_and_activation_shape_both_networks_train_builds(mod, tmp_path):
    """--hidden-sizes and --activation: the actor and the critic of the agent train builds both have the hidden
    layers asked for, with the activation asked for between them."""
    env = env_for(mod, "CartPole-v1", "Pendulum-v1")
    args = small_args(mod, env=env, hidden_sizes=(8, 5), activation="relu", total_timesteps=64, log_dir=str(tmp_path))
    agent = mod.train(args)["agent"]
    num_actions = 2 if mod is not CONTINUOUS else 1
    assert layers(agent.actor) == [8, "ReLU", 5, "ReLU", num_actions]
    assert layers(agent.critic) == [8, "ReLU", 5, "ReLU", 1]


def test_run_flags_reach_what_they_name(mod, monkeypatch, tmp_path, capsys):
    """--threads sets torch's intra-op threads, --exp-name is the run directory's second part, --seed seeds numpy
    and Python's `random` too (for an env or wrapper that draws from them), and --eval-episodes N plays N
    episodes after training, 0 none (no line, no result, no TensorBoard scalar)."""
    import random

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    drawn = []
    spy(monkeypatch, mod, "collect_rollout", lambda a, k: drawn.append((np.random.random(), random.random())))
    monkeypatch.setattr(torch, "set_num_threads", lambda n: drawn.append(("threads", n)))
    env = env_for(mod, "CartPole-v1", "Pendulum-v1")
    args = small_args(mod, env=env, seed=7, threads=3, exp_name="zz", eval_episodes=2, total_timesteps=64)
    result = mod.train(dataclasses.replace(args, log_dir=str(tmp_path / "a")))
    assert drawn[0] == ("threads", 3)
    np.random.seed(7)
    random.seed(7)
    assert drawn[1] == (np.random.random(), random.random())
    assert os.path.basename(result["run_dir"]).split("__")[:3] == [env, "zz", "7"]
    assert len(result["eval_returns"]) == 2 and "eval: 2 episodes" in capsys.readouterr().out
    result = mod.train(dataclasses.replace(args, eval_episodes=0, log_dir=str(tmp_path / "b")))
    assert "eval_returns" not in result and "eval:" not in capsys.readouterr().out
    acc = EventAccumulator(result["run_dir"])
    acc.Reload()
    assert "eval/mean_return" not in acc.Tags()["scalars"]


def test_no_norm_obs_and_no_norm_reward_train_on_raw_observations_and_rewards(monkeypatch, tmp_path):
    """--no-norm-obs --no-norm-reward: train builds neither statistic, and the rollouts it learns from hold the
    env's own observations and rewards; with the defaults (both on) it builds both and they change the rollout."""
    rollouts = spy(monkeypatch, CONTINUOUS, "collect_rollout")
    args = small_args(CONTINUOUS, env="Pendulum-v1", total_timesteps=128)
    raw = CONTINUOUS.train(dataclasses.replace(args, norm_obs=False, norm_reward=False, log_dir=str(tmp_path / "a")))
    assert raw["obs_rms"] is None and raw["reward_scaler"] is None
    for call in rollouts:
        rollout = call.result[0]
        assert torch.equal(rollout["rewards"], rollout["raw_rewards"])
        cos, sin = rollout["obs"][..., 0], rollout["obs"][..., 1]  # Pendulum's own observation: a point on a circle
        torch.testing.assert_close(cos.square() + sin.square(), torch.ones_like(cos))
    rollouts.clear()
    scaled = CONTINUOUS.train(dataclasses.replace(args, log_dir=str(tmp_path / "b")))
    assert scaled["obs_rms"] is not None and scaled["reward_scaler"] is not None
    rollout = rollouts[-1].result[0]
    assert not torch.equal(rollout["rewards"], rollout["raw_rewards"])
    cos, sin = rollout["obs"][..., 0], rollout["obs"][..., 1]
    assert (cos.square() + sin.square() - 1).abs().max() > 0.1


def test_vectorization_flag_builds_what_it_names(mod):
    """--vectorization: sync steps Gymnasium's SyncVectorEnv, native CartPole's batched implementation, auto the
    native one where it exists and no --env-kwargs are given."""
    env = "CartPole-v1"
    sync = mod.make_envs(env, {}, 2, "sync")
    native = mod.make_envs(env, {}, 2, "native")
    auto = mod.make_envs(env, {}, 2, "auto")
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    assert not isinstance(native, gym.vector.SyncVectorEnv) and type(auto) is type(native)
    assert isinstance(mod.make_envs(env, {"max_episode_steps": 50}, 2, "auto"), gym.vector.SyncVectorEnv)
    for envs in (sync, native, auto):
        envs.close()
