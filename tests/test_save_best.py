"""--save-best and --eval-every: the best policy a run found is kept, rewritten only on a new high, survives
--resume and plays with --eval-checkpoint; periodic evaluation leaves training untouched.

The best-policy runs train on Peak-v0 (conftest), whose returns rise and fall on a schedule whatever the policy
does: 10 episodes an iteration, R20 a new high at each of iterations 2 to 7, then falling. Where the peak is
does not depend on the trajectory, so on no machine's float rounding; the weights compared are one machine's,
in one run."""

import contextlib
import csv
import dataclasses
import io
import os
import re

import numpy as np
import pytest
import torch

from conftest import SCRIPTS, interrupt_at, run_main, small_args

FILES = {"discrete": "ppo_discrete.py", "continuous": "ppo_continuous.py"}
BATCH = 2 * 25  # 2 envs x 25 steps: 5 episodes of 4 steps and a reset step each, per env and iteration
PEAK_STEP = 7 * BATCH  # R20 of iteration 7: episodes 26..35, returns 26..30, 29..25, the highest window


def peaked_args(kind: str, log_dir, **overrides):
    """Constant learning rate and entropy bonus: a run stopped early is the same run up to there."""
    mod = SCRIPTS[kind]
    return small_args(
        mod,
        env="Peak-v0" if kind == "discrete" else "PeakCont-v0",
        num_envs=2,
        num_steps=25,
        vectorization="sync",
        total_timesteps=16 * BATCH,
        anneal_lr=False,
        anneal_ent=False,
        log_dir=str(log_dir),
        **overrides,
    )


def train(kind: str, args, resume=None) -> tuple[str, dict]:
    """Train in this process; (its stdout, train's result)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        result = SCRIPTS[kind].train(args, resume)
    return out.getvalue(), result


def load(path: str) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def records(run_dir: str, batch: int, window: int = 20) -> list[tuple[int, float]]:
    """(step, R20) of every iteration whose last-`window`-episode mean return set a new high, from episodes.csv."""
    with open(os.path.join(run_dir, "episodes.csv")) as f:
        rows = [(int(r["global_step"]), float(r["return"])) for r in csv.DictReader(f)]
    highs, best = [], -np.inf
    for end in range(batch, rows[-1][0] + batch, batch):  # each iteration ends at a multiple of the batch
        done = [ret for step, ret in rows if step <= end][-window:]
        if len(done) == window and np.mean(done) > best:
            best = float(np.mean(done))
            highs.append((end, best))
    return highs


@pytest.fixture(scope="module")
def peaked_runs(tmp_path_factory):
    """Each script's peaked run, uninterrupted, with --save-best --save-model (shared by the tests below)."""
    runs = {}
    for kind in FILES:
        args = peaked_args(kind, tmp_path_factory.mktemp(kind), save_best=True, save_model=True)
        out, result = train(kind, args)
        runs[kind] = (out, result["run_dir"], records(result["run_dir"], BATCH), args)
    return runs


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_best_checkpoint_holds_the_peak_iterations_weights(kind, peaked_runs, tmp_path):
    out, run_dir, highs, args = peaked_runs[kind]
    best_step, best_return = highs[-1]
    assert best_step == PEAK_STEP and [step for step, _ in highs] == [i * BATCH for i in range(2, 8)]
    best, last = load(os.path.join(run_dir, "agent_best.pt")), load(os.path.join(run_dir, "agent.pt"))
    assert best_step < last["global_step"] and last["loop"]["best_return"] == best_return  # the run fell after it
    assert np.mean(last["loop"]["recent_returns"]) < best_return - 10
    assert best["script"] == FILES[kind] and best["global_step"] == best["loop"]["best_step"] == best_step
    assert best["loop"]["best_return"] == best_return
    assert not same_weights(best["agent"], last["agent"])
    assert f"best R20 {best_return:.2f} at step {best_step:,} in {run_dir}/agent_best.pt" in out
    # The same run stopped at the peak's step ends with exactly those weights and statistics (constant lr:
    # its schedule does not depend on --total-timesteps).
    _, short = train(kind, dataclasses.replace(args, total_timesteps=best_step, save_best=False, log_dir=str(tmp_path)))
    short = load(os.path.join(short["run_dir"], "agent.pt"))
    assert short["global_step"] == best_step and same_weights(short["agent"], best["agent"])
    assert same_weights(short["optimizer"]["state"][0], best["optimizer"]["state"][0])
    if kind == "continuous":  # its observation and reward statistics too
        assert torch.equal(short["obs_rms"]["mean"], best["obs_rms"]["mean"])
        assert torch.equal(short["reward_rms"]["var"], best["reward_rms"]["var"])


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_best_checkpoint_is_written_once_per_new_high_and_never_otherwise(kind, tmp_path, monkeypatch):
    mod = SCRIPTS[kind]
    writes = []
    save = mod.save_checkpoint

    def counting_save(path, *rest):
        state = rest[-1]
        writes.append((os.path.basename(path), state.global_step, state.best_return))
        save(path, *rest)

    monkeypatch.setattr(mod, "save_checkpoint", counting_save)
    _, result = train(kind, peaked_args(kind, tmp_path, save_best=True))
    highs = records(result["run_dir"], BATCH)
    assert len(highs) == 6  # a record more than once, so "once per record" is tested
    assert writes == [("agent_best.pt", step, value) for step, value in highs]
    assert load(os.path.join(result["run_dir"], "agent_best.pt"))["loop"]["best_step"] == highs[-1][0]


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_resume_keeps_the_best_so_far(kind, peaked_runs, tmp_path, monkeypatch):
    """Stopped by SIGINT two iterations past the peak and resumed: agent_best.pt is the peak's, untouched by the
    resumed run, which finds no better one; the same file as the uninterrupted run's."""
    mod = SCRIPTS[kind]
    _, full_dir, highs, args = peaked_runs[kind]
    best_step = highs[-1][0]
    interrupt_at(monkeypatch, mod, PEAK_STEP // BATCH + 2)
    out, result = train(kind, dataclasses.replace(args, save_model=False, log_dir=str(tmp_path)))
    assert "SIGINT received" in out
    run_dir = result["run_dir"]
    path = os.path.join(run_dir, "agent.pt")
    stopped = load(path)
    assert stopped["global_step"] == best_step + 2 * BATCH and stopped["loop"]["best_step"] == best_step
    before = os.stat(os.path.join(run_dir, "agent_best.pt")).st_mtime_ns
    contents, saved = mod.load_checkpoint(path, "--resume")
    resumed, result = train(kind, saved, resume=(path, contents))
    assert result["global_step"] == 16 * BATCH
    # No worse policy replaced it after the resume: the file is untouched and the uninterrupted run's best.
    assert os.stat(os.path.join(run_dir, "agent_best.pt")).st_mtime_ns == before
    best, full_best = load(os.path.join(run_dir, "agent_best.pt")), load(os.path.join(full_dir, "agent_best.pt"))
    assert best["global_step"] == best_step and same_weights(best["agent"], full_best["agent"])
    assert f"best R20 {highs[-1][1]:.2f} at step {best_step:,}" in resumed


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_eval_checkpoint_plays_the_best_checkpoint_with_its_own_statistics(kind, tmp_path, monkeypatch, capsys):
    mod = SCRIPTS[kind]
    _, result = train(kind, peaked_args(kind, tmp_path, norm_obs=True, save_best=True, save_model=True))
    path = os.path.join(result["run_dir"], "agent_best.pt")
    best, last = load(path), load(os.path.join(result["run_dir"], "agent.pt"))
    assert best["global_step"] == PEAK_STEP < last["global_step"]  # its statistics are not the final ones
    assert not torch.equal(best["obs_rms"]["mean"], last["obs_rms"]["mean"])
    code, played, err = run_main(mod, monkeypatch, capsys, "--eval-checkpoint", path, "--eval-episodes", "3")
    assert code == 0, err
    # The same evaluation, directly: the best checkpoint's agent and observation statistics.
    env = mod.gym.make(best["args"]["env"])
    action_size = env.action_space.shape[0] if kind == "continuous" else int(env.action_space.n)
    hidden, activation = tuple(best["args"]["hidden_sizes"]), best["args"]["activation"]
    agent = mod.Agent(env.observation_space.shape[0], action_size, hidden, activation)
    agent.load_state_dict(best["agent"])
    obs_rms = mod.load_rms(mod.RunningMeanStd(), best["obs_rms"])
    returns = mod.evaluate(
        agent, best["args"]["env"], best["args"]["env_kwargs"], 3, 1, torch.device("cpu"), None, obs_rms
    )
    assert f"3 episodes, return {returns.mean():.2f} +- {returns.std():.2f}" in played


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_eval_every_logs_evaluations_leaves_training_alone_and_picks_the_best(kind, tmp_path):
    """On a real env (CartPole, Pendulum), whose evaluations differ: the expected values are read off the run."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    mod = SCRIPTS[kind]
    batch = 4 * 32
    args = small_args(
        mod,
        env="CartPole-v1" if kind == "discrete" else "Pendulum-v1",
        num_envs=4,
        total_timesteps=12 * batch,
        learning_rate=0.01,
        anneal_lr=False,
        hidden_sizes=(32, 32),
        eval_episodes=2,
        log_dir=str(tmp_path / "plain"),
    )
    _, plain = train(kind, args)
    evaluated_args = dataclasses.replace(args, eval_every=3, save_best=True, log_dir=str(tmp_path / "eval"))
    out, evaluated = train(kind, evaluated_args)
    with (
        open(os.path.join(plain["run_dir"], "episodes.csv")) as a,
        open(os.path.join(evaluated["run_dir"], "episodes.csv")) as b,
    ):
        assert a.read() == b.read()  # the evaluations use no training RNG, env or statistic
    acc = EventAccumulator(evaluated["run_dir"])
    acc.Reload()
    # Every 3rd of 12 iterations, then the final evaluation after training (at the last step again).
    evals = [(e.step, e.value) for e in acc.Scalars("eval/mean_return")]
    assert [s // batch for s, _ in evals] == [3, 6, 9, 12, 12]
    periodic = evals[:4]
    assert len({value for _, value in periodic}) > 1  # evaluations to choose between
    step, value = max(periodic, key=lambda e: (e[1], -e[0]))  # the first evaluation with the highest mean
    best = load(os.path.join(evaluated["run_dir"], "agent_best.pt"))
    assert best["global_step"] == step and best["loop"]["best_return"] == pytest.approx(value, rel=1e-6)
    assert re.search(rf"best eval return {re.escape(f'{value:.2f}')} at step {step:,} in ", out)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--eval-every", "3", "--eval-episodes", "0"], "--eval-every needs --eval-episodes >= 1"),
        (["--eval-every", "-1"], "--eval-every must be >= 0"),
    ],
)
def test_bad_eval_every_is_one_line_exit_2(kind, flags, needle, tmp_path, monkeypatch, capsys):
    code, _, err = run_main(SCRIPTS[kind], monkeypatch, capsys, *flags, "--log-dir", str(tmp_path))
    assert code == 2 and err.count("\n") == 1 and needle in err, err
    assert not os.listdir(tmp_path)
