"""Interruption, periodic checkpoints and non-finite losses: nothing trained is lost or silently corrupted."""

import glob
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import ROOT, SCRIPTS, run_script

FILES = {"discrete": "ppo_discrete.py", "continuous": "ppo_continuous.py"}


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_with_a_checkpoint(kind, sig, tmp_path):
    cmd = [sys.executable, FILES[kind], "--total-timesteps", "10000000", "--log-dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not glob.glob(str(tmp_path / "*" / "episodes.csv")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # well into training
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    (ckpt,) = glob.glob(str(tmp_path / "*" / "agent.pt"))
    assert f"{sig.name} received" in out and ckpt in out
    state = torch.load(ckpt, weights_only=True)
    assert 0 < state["global_step"] < 10_000_000


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_save_every_writes_checkpoints_during_training(kind, tmp_path):
    mod = SCRIPTS[kind]
    args = mod.Args(total_timesteps=4096, save_every=1, log_dir=str(tmp_path), eval_episodes=0)
    result = mod.train(args)
    state = torch.load(os.path.join(result["run_dir"], "agent.pt"), weights_only=True)
    assert state["global_step"] == 4096


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_non_finite_loss_stops_with_message_and_keeps_checkpoint(kind, tmp_path):
    env = "NaNRewardCont-v0" if kind == "continuous" else "NaNReward-v0"
    # Run in a fresh process that registers the broken env, as a user's own env module would.
    code = (
        f"import sys; sys.path[:0] = [{ROOT!r}, {os.path.join(ROOT, 'tests')!r}];"
        f"import conftest, {FILES[kind][:-3]} as m;"
        f"sys.argv = ['{FILES[kind]}', '--env', '{env}', '--num-envs', '1', '--num-steps', '128',"
        f" '--num-minibatches', '4', '--save-every', '1', '--vectorization', 'sync', '--no-norm-obs',"
        f" '--log-dir', {str(tmp_path)!r}, '--total-timesteps', '4096']; m.main()"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stderr
    errors = [line for line in out.stderr.splitlines() if "error" in line]  # the rest is the progress line
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "non-finite" in errors[0] and "in iteration 3 " in errors[0] and "untouched" in errors[0]
    (ckpt,) = glob.glob(str(tmp_path / "*" / "agent.pt"))
    state = torch.load(ckpt, weights_only=True)
    assert state["global_step"] == 256  # written after iteration 2, the last good one
    assert all(torch.isfinite(v).all() for v in state["agent"].values())
    # The TensorBoard log of the good iterations is on disk, to show how the run got there.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(os.path.dirname(ckpt))
    acc.Reload()
    assert [e.step for e in acc.Scalars("charts/SPS")] == [128, 256]


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_sigint_then_resume_equals_an_uninterrupted_run(kind, tmp_path):
    """A run stopped by SIGINT and continued with --resume writes the same episodes (every CSV row) and ends
    with the same weights, optimizer and normalization statistics as one that never stopped, in the same
    run directory. Holds wherever the signal lands, since the run always stops between iterations."""
    small = ["--num-envs", "2", "--num-steps", "512", "--num-minibatches", "16", "--hidden-sizes", "64", "64"]
    flags = ["--total-timesteps", "30720", "--save-every", "1", "--eval-episodes", "0"]
    flags += small if kind == "continuous" else []  # 30 iterations, not the defaults' 15 on 256x256 networks
    full = run_script(FILES[kind], *flags, "--log-dir", str(tmp_path / "full"))
    assert full.returncode == 0, full.stderr
    cmd = [sys.executable, FILES[kind], *flags, "--log-dir", str(tmp_path / "cut")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not glob.glob(str(tmp_path / "cut" / "*" / "agent.pt")) and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "SIGINT received" in out, (out, err)
    (ckpt,) = glob.glob(str(tmp_path / "cut" / "*" / "agent.pt"))
    assert torch.load(ckpt, weights_only=True)["global_step"] < 30720
    resumed = run_script(FILES[kind], "--resume", ckpt)
    assert resumed.returncode == 0 and "resuming" in resumed.stdout, resumed.stderr

    def outcome(log_dir):
        (run_dir,) = glob.glob(str(log_dir / "*"))
        with open(os.path.join(run_dir, "episodes.csv")) as f:
            rows = f.read().splitlines()
        return rows, torch.load(os.path.join(run_dir, "agent.pt"), weights_only=True)

    (rows_full, state_full), (rows_cut, state_cut) = outcome(tmp_path / "full"), outcome(tmp_path / "cut")
    assert len(rows_full) > 50 and rows_cut == rows_full
    assert state_cut["global_step"] == state_full["global_step"] == 30720
    for key in ("agent", "obs_rms", "reward_rms"):
        if state_full.get(key) is not None:
            for name, value in state_full[key].items():
                assert torch.equal(torch.as_tensor(state_cut[key][name]), torch.as_tensor(value)), (key, name)
    opt_full, opt_cut = state_full["optimizer"], state_cut["optimizer"]
    assert opt_full["param_groups"] == opt_cut["param_groups"] and len(opt_full["state"]) > 0
    for index, moments in opt_full["state"].items():
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(moments[key], opt_cut["state"][index][key]), (index, key)
