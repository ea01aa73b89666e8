"""Interruption, periodic checkpoints and non-finite losses: nothing trained is lost or silently corrupted."""

import glob
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import ROOT, SCRIPTS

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
