"""The math: GAE against a slow reference, time-limit bootstrapping, autoreset rows, the first-minibatch ratio."""

import dataclasses
import math
import os
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import SCRIPTS, interrupt_at, make_agent, make_envs, small_args, spy


def slow_gae(rewards, values, next_values, terminations, truncations, gamma, lam):
    """The report's O(T^2) double loop, per env, extended with the two kinds of episode end."""
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            discount, total = 1.0, 0.0
            for k in range(t, T):
                future = 0.0 if terminations[k, i] else next_values[k, i]
                total += discount * (rewards[k, i] + gamma * future - values[k, i])
                if terminations[k, i] or truncations[k, i]:
                    break
                discount *= gamma * lam
            adv[t, i] = total
    return adv


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_slow_reference(mod, seed):
    rng = np.random.default_rng(seed)
    T, N = 64, 5
    rewards, values, next_values = rng.normal(size=(3, T, N))
    terminations = rng.random((T, N)) < 0.08
    truncations = (rng.random((T, N)) < 0.08) & ~terminations
    expected = slow_gae(rewards, values, next_values, terminations, truncations, 0.97, 0.9)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    adv, ret = mod.compute_gae(
        f32(rewards), f32(values), f32(next_values), torch.tensor(terminations), torch.tensor(truncations), 0.97, 0.9
    )
    np.testing.assert_allclose(adv.numpy(), expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ret.numpy(), expected + values, rtol=1e-4, atol=1e-4)


def test_gae_hand_built_episode_ends(mod):
    # One env, gamma 0.5, lambda 1, zero values except V(next obs) = 4 everywhere.
    rewards = torch.ones(4, 1)
    values = torch.zeros(4, 1)
    next_values = torch.full((4, 1), 4.0)
    term = torch.tensor([[False], [True], [False], [False]])
    trunc = torch.tensor([[False], [False], [False], [True]])
    adv, _ = mod.compute_gae(rewards, values, next_values, term, trunc, 0.5, 1.0)
    # step 1 terminates: 1 (no bootstrap); step 0: 1 + 0.5 * (4 - 0) ... as a TD sum: delta0 + 0.5 * delta1.
    # delta0 = 1 + 0.5 * 4 = 3, delta1 = 1 -> 3.5. Step 3 is truncated: bootstrapped, 1 + 0.5 * 4 = 3.
    # Step 2: delta2 = 3, + 0.5 * 3 = 4.5.
    assert adv[:, 0].tolist() == [3.5, 1.0, 4.5, 3.0]


def make_args(mod, env_id, **kw):
    return mod.Args(env=env_id, vectorization="sync", **kw)


def rollout_for(mod, args, agent, num_steps):
    envs = make_envs(mod, args)
    next_obs, _ = envs.reset(seed=args.seed)
    autoreset = np.zeros(args.num_envs, dtype=bool)
    extra = [mod.RunningMeanStd(envs.single_observation_space.shape) if args.norm_obs else None]
    if mod is SCRIPTS["continuous"]:
        extra.append(mod.RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None)
    rollout, _, _ = mod.collect_rollout(envs, agent, next_obs, autoreset, num_steps, torch.device("cpu"), *extra)
    envs.close()
    return rollout


def test_truncated_episode_bootstraps_from_final_observation(mod):
    """pitfall 1: reward 1 forever, observation = step index, time limit 10, so every episode is truncated with
    the real final observation 10 while the env resets to 0. With a critic whose values differ across states
    (V(10) and V(0) far apart) and lambda 0, every row's target is r + gamma * V(next observation), and the next
    observation is always this one plus 1: on a truncation row, 1 + gamma * V(10), not 1 + gamma * V(0) (the
    reset observation) nor 1 (the time limit taken for a termination)."""
    env_id = "ForeverTenCont-v0" if mod is SCRIPTS["continuous"] else "ForeverTen-v0"
    args = make_args(mod, env_id, num_envs=3, gamma=0.9, norm_obs=False, hidden_sizes=(16, 16))
    if hasattr(args, "norm_reward"):
        args.norm_reward = False  # raw rewards: targets in the env's own units
    envs = make_envs(mod, args)
    torch.manual_seed(0)
    agent = make_agent(mod, envs, args)
    envs.close()
    with torch.no_grad():
        agent.critic[-1].weight.mul_(20.0)
        value = lambda x: agent.value(torch.as_tensor(x, dtype=torch.float32).reshape(-1, 1))  # noqa: E731
        assert (value([10.0]) - value([0.0])).abs().item() > 1.0  # the two bootstraps are told apart
    rollout = rollout_for(mod, args, agent, num_steps=35)
    assert rollout["truncations"].sum() == 9 and rollout["terminations"].sum() == 0
    _, returns = mod.compute_gae(
        rollout["rewards"],
        rollout["values"],
        rollout["next_values"],
        rollout["terminations"],
        rollout["truncations"],
        0.9,
        0.0,
    )
    valid, truncated = rollout["valid"], rollout["truncations"]
    with torch.no_grad():
        expected = 1.0 + 0.9 * value(rollout["obs"][..., 0] + 1.0).reshape(returns.shape)
        torch.testing.assert_close(returns[valid], expected[valid], rtol=0, atol=1e-5)
        torch.testing.assert_close(returns[truncated], (1.0 + 0.9 * value([10.0])).expand(9), rtol=0, atol=1e-5)


def test_autoreset_rows_are_not_training_data(mod):
    """pitfall 2: the observation is the step index (0..4), 5 is an episode's final observation. The row
    that holds observation 5 is the ignored autoreset step; none may reach the batch."""
    env_id = "StepIndexCont-v0" if mod is SCRIPTS["continuous"] else "StepIndex-v0"
    args = make_args(mod, env_id, num_envs=2, norm_obs=False)  # the batch must show the raw step index
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    rollout = rollout_for(mod, args, agent, num_steps=23)
    ends = (rollout["terminations"] | rollout["truncations"]).numpy()
    adv, ret = torch.zeros(23, 2), torch.zeros(23, 2)
    batch = mod.flatten_valid(rollout, adv, ret)
    assert set(batch["obs"][:, 0].tolist()) == {0.0, 1.0, 2.0, 3.0, 4.0}
    # every episode end except those on the last step is followed by one masked row inside this rollout
    assert 2 * 23 - batch["obs"].shape[0] == ends[:-1].sum()
    assert ends.sum() == 8


def test_ratio_is_one_on_first_minibatch(mod, monkeypatch, tmp_path):
    """pitfall 6: in every update of a real run, the first minibatch's probability ratio, as the script's own
    ppo_update computes it from the rollout's stored actions and log-probabilities, is exactly 1, even for
    continuous actions far outside the bounds (a wide initial std makes many); later minibatches move."""
    is_cont = mod is SCRIPTS["continuous"]
    calls = spy(monkeypatch, mod, "ppo_update")
    extra = {"init_log_std": 1.0} if is_cont else {}
    mod.train(
        small_args(
            mod,
            env="Pendulum-v1" if is_cont else "CartPole-v1",
            num_envs=4,
            num_steps=64,
            num_minibatches=4,
            total_timesteps=1024,
            log_dir=str(tmp_path),
            **extra,
        )
    )
    assert len(calls) == 4
    if is_cont:
        assert (calls[0].args[2]["actions"].abs() > 1).float().mean() > 0.3
    for call in calls:
        first, *later = call.result["logratios"]
        torch.testing.assert_close(first.exp(), torch.ones_like(first), rtol=0, atol=1e-6)
        assert max(logratio.abs().max().item() for logratio in later) > 1e-4


def update_with(mod, agent, optimizer, batch, ent_coef: float = 0.0, **flags) -> dict:
    """The script's ppo_update: 4 epochs of 4 minibatches, the usual coefficients, unless `flags` say otherwise."""
    usual = {
        "update_epochs": 4,
        "num_minibatches": 4,
        "clip_coef": 0.2,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "norm_adv": True,
        "clip_vloss": False,
        "target_kl": None,
    }
    args = mod.Args(**{**usual, **flags})
    return mod.ppo_update(agent, optimizer, batch, torch.Generator().manual_seed(0), args, ent_coef)


def test_target_kl_stops_after_one_gradient_step(mod):
    """pitfall 7: with a tiny target_kl the first step moves the policy, the second minibatch sees KL > target
    and the whole update (all epochs) stops."""
    is_cont = mod is SCRIPTS["continuous"]
    args = make_args(mod, "Pendulum-v1" if is_cont else "CartPole-v1", num_envs=4, hidden_sizes=(16, 16))
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    rollout = rollout_for(mod, args, agent, num_steps=64)
    advantages = torch.randn(64, 4)
    batch = mod.flatten_valid(rollout, advantages, advantages)
    optimizer = torch.optim.Adam(agent.parameters(), 1e-3, eps=1e-5)
    stats = update_with(mod, agent, optimizer, batch, target_kl=1e-9)
    assert stats["grad_steps"] == 1
    stats = update_with(mod, agent, optimizer, batch, target_kl=None)
    assert stats["grad_steps"] == 4 * 4  # every step of 4 epochs of 4 minibatches


def test_rollout_tensors_are_float32(mod):
    """pitfall 11: float64 numpy rewards and observations are cast once, to float32, for every device."""
    is_cont = mod is SCRIPTS["continuous"]
    args = make_args(mod, "Pendulum-v1" if is_cont else "CartPole-v1", num_envs=2)
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    rollout = rollout_for(mod, args, agent, num_steps=8)
    for key in ("obs", "logprobs", "values", "next_values", "rewards"):
        assert rollout[key].dtype == torch.float32, key


def test_overflowing_loss_term_stops_before_the_step(mod):
    """A value loss that overflows to inf (returns of 3e19) while the gradient stays finite (--vf-coef 0 keeps
    it out of the backward pass; the loss is 0 * inf = NaN) must stop the update with the term named, before
    any parameter moves."""
    is_cont = mod is SCRIPTS["continuous"]
    args = make_args(mod, "Pendulum-v1" if is_cont else "CartPole-v1", num_envs=4, hidden_sizes=(16, 16))
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    rollout = rollout_for(mod, args, agent, num_steps=64)
    batch = mod.flatten_valid(rollout, torch.randn(64, 4), torch.full((64, 4), 3e19))
    before = [p.detach().clone() for p in agent.parameters()]
    optimizer = torch.optim.Adam(agent.parameters(), 1e-3, eps=1e-5)
    with pytest.raises(FloatingPointError, match="non-finite value_loss"):
        update_with(mod, agent, optimizer, batch, vf_coef=0.0)
    assert all(torch.equal(b, p) for b, p in zip(before, agent.parameters(), strict=True))


def test_optimizer_state_round_trip_carries_on_bit_for_bit(mod, monkeypatch, tmp_path):
    """What --resume does with the optimizer, through the scripts' own functions: a short run's final checkpoint
    (save_checkpoint, as train calls it), put back with restore_run into a fresh agent, a fresh default Adam and
    a fresh generator, goes on exactly as the run's own objects: 20 more ppo_update calls on the run's last
    batch, with the keyword arguments train passed, a changing learning rate and a gradient norm clipped on
    every step (--max-grad-norm 0.01): same losses, weights and Adam moments, bit for bit."""
    is_cont = mod is SCRIPTS["continuous"]
    calls = spy(monkeypatch, mod, "ppo_update")
    args = small_args(
        mod,
        env="Pendulum-v1" if is_cont else "CartPole-v1",
        total_timesteps=512,
        max_grad_norm=0.01,
        save_model=True,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    # the run's own objects, as its last update left them, and the flags and entropy coefficient train passed
    agent, optimizer, batch, generator, update_args, ent_coef = calls[-1].args
    path = f"{result['run_dir']}/agent.pt"
    contents, saved = mod.load_checkpoint(path, "--resume")
    envs = make_envs(mod, saved)
    envs.reset(seed=saved.seed)  # as train does before restore_run: the envs' RNGs exist to be overwritten
    fresh = [make_agent(mod, envs, saved), None, torch.Generator()]
    fresh[1] = torch.optim.Adam(fresh[0].parameters())  # lr, eps and fused come from the checkpoint
    stats = [mod.RunningMeanStd(envs.single_observation_space.shape) if saved.norm_obs else None]
    if is_cont:
        stats.append(mod.RewardScaler(saved.num_envs, saved.gamma) if saved.norm_reward else None)
    state = mod.restore_run((path, contents), envs, fresh[0], fresh[1], *stats, fresh[2])
    envs.close()
    assert state.global_step == result["global_step"] == 512
    params = lambda a: [p.detach().clone() for p in a.parameters()]  # noqa: E731
    start, norms, clip = params(agent), [], torch.nn.utils.clip_grad_norm_
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda *a, **k: norms.append(clip(*a, **k)) or norms[-1])
    for step in range(20):
        losses = []
        for a, opt, gen in ((agent, optimizer, generator), fresh):
            opt.param_groups[0]["lr"] = 1e-3 * (1 - step / 20)
            out = mod.ppo_update(a, opt, batch, gen, update_args, ent_coef)
            losses.append([out[k].item() for k in ("policy_loss", "value_loss", "entropy")])
        assert losses[0] == losses[1], step
    steps = update_args.update_epochs * update_args.num_minibatches
    assert len(norms) == 2 * 20 * steps and min(norms) > 0.01  # all clipped
    assert not all(torch.equal(a, b) for a, b in zip(start, agent.parameters(), strict=True))  # it moved
    for a, b in zip(agent.parameters(), fresh[0].parameters(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(optimizer.state.values(), fresh[1].state.values(), strict=True):
        assert all(torch.equal(a[k], b[k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    hyper = lambda opt: {k: v for k, v in opt.param_groups[0].items() if k != "params"}  # noqa: E731
    assert hyper(optimizer) == hyper(fresh[1]) and hyper(fresh[1])["eps"] == 1e-5 and hyper(fresh[1])["fused"]


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_continuous_plain_forward_matches_the_module(activation):
    """The continuous rollout acts through `plain_forward(agent.actor)`: the same numbers as the module, to the last
    bit, on the few rows it sees per step and on a batch, before and after the optimizer has moved the parameters."""
    mod = SCRIPTS["continuous"]
    args = make_args(mod, "Pendulum-v1", num_envs=2, activation=activation)
    args.hidden_sizes = (64, 32, 16)
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    actor = mod.plain_forward(agent.actor)
    obs = torch.randn(256, agent.actor[0].in_features) * 3
    for rows in (1, 4, 256):
        assert torch.equal(actor(obs[:rows]), agent.actor(obs[:rows]))
    optimizer = torch.optim.Adam(agent.parameters(), 0.1, eps=1e-5)
    before = actor(obs).detach().clone()
    (agent.actor(obs).square().mean() + sum(p.sum() for p in agent.parameters())).backward()
    optimizer.step()
    after = actor(obs)
    assert not torch.equal(after, before) and torch.equal(after, agent.actor(obs))
    # a layer it has no plain function for is called as a module
    net = torch.nn.Sequential(torch.nn.Linear(obs.shape[1], 8), torch.nn.LayerNorm(8), torch.nn.Tanh())
    assert torch.equal(mod.plain_forward(net)(obs), net(obs))


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_discrete_plain_forward_in_numpy_matches_the_module(activation):
    """The discrete rollout acts through `plain_forward(agent.actor)`, in numpy: the module's numbers up to float32
    rounding, on the few rows it sees per step and on a batch, before and after the optimizer has moved the
    parameters. A layer it has no numpy version for runs as the module, in place."""
    mod = SCRIPTS["discrete"]
    args = make_args(mod, "CartPole-v1", num_envs=2, activation=activation)
    args.hidden_sizes = (64, 32, 16)
    envs = make_envs(mod, args)
    torch.manual_seed(0)
    agent = make_agent(mod, envs, args)
    envs.close()
    obs = torch.randn(256, agent.actor[0].in_features) * 3

    def check(actor):
        for rows in (1, 4, 256):
            out = actor(obs[:rows].numpy())
            with torch.no_grad():
                expected = agent.actor(obs[:rows]).numpy()
            assert out.dtype == np.float32 and out.shape == (rows, 2)
            np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5 * np.abs(expected).max())
        return out

    before = check(mod.plain_forward(agent.actor)).copy()
    optimizer = torch.optim.Adam(agent.parameters(), 0.1, eps=1e-5)
    (agent.actor(obs).square().mean() + sum(p.sum() for p in agent.parameters())).backward()
    optimizer.step()
    assert np.abs(check(mod.plain_forward(agent.actor)) - before).max() > 1e-2
    net = torch.nn.Sequential(torch.nn.Linear(obs.shape[1], 8), torch.nn.LayerNorm(8), torch.nn.Tanh())
    with torch.no_grad():
        expected = net(obs).numpy()
    np.testing.assert_allclose(mod.plain_forward(net)(obs.numpy()), expected, rtol=0, atol=1e-5)


def test_evaluate_actions_is_the_policy_distributions_log_prob_and_entropy(mod):
    """evaluate_actions writes out what the loss needs: the same numbers as Agent.policy's Categorical / Normal
    (log_prob and entropy, summed over the action dimensions for the continuous policy) up to float rounding,
    and the critic's value, on a wide policy and actions far from its mean."""
    torch.manual_seed(0)
    if mod is SCRIPTS["continuous"]:
        agent = mod.Agent(5, 3, (16, 16), "tanh", init_log_std=0.0)
        with torch.no_grad():
            agent.actor_logstd.copy_(torch.tensor([-1.0, 0.0, 0.7]))
        actions = torch.randn(64, 3) * 3
    else:
        agent = mod.Agent(5, 4, (16, 16), "tanh")
        actions = torch.randint(0, 4, (64,))
    with torch.no_grad():
        agent.actor[-1].weight.mul_(300.0)  # logits and means far from the first policy's, row by row
        obs = torch.randn(64, 5)
        logprob, entropy, value = agent.evaluate_actions(obs, actions)
        policy = agent.policy(obs)
        expected_logprob, expected_entropy = policy.log_prob(actions), policy.entropy()
    if mod is SCRIPTS["continuous"]:
        expected_logprob, expected_entropy = expected_logprob.sum(-1), expected_entropy.sum(-1)
    torch.testing.assert_close(logprob, expected_logprob)
    torch.testing.assert_close(entropy, expected_entropy)
    torch.testing.assert_close(value, agent.critic(obs).squeeze(-1), rtol=0, atol=0)
    assert logprob.std() > 0.5  # rows differ: the check is per row
    if mod is SCRIPTS["discrete"]:
        assert entropy.std() > 0.05


@pytest.mark.parametrize("norm_obs", [False, True])
def test_continuous_rollout_actions_are_agent_act_from_the_same_rng_state(norm_obs):
    """The continuous rollout samples through policy_sampler (plain_forward, then mean + std * randn_like(mean)):
    exactly the numbers agent.act (Normal.sample) gives on the stored observations from the same torch RNG state,
    step by step."""
    mod = SCRIPTS["continuous"]
    args = make_args(mod, "Pendulum-v1", num_envs=3, norm_obs=norm_obs, norm_reward=False, hidden_sizes=(16, 16))
    envs = make_envs(mod, args)
    torch.manual_seed(0)
    agent = make_agent(mod, envs, args)
    envs.close()
    with torch.no_grad():
        agent.actor[-1].weight.mul_(100.0)  # means that differ from row to row
        agent.actor_logstd.fill_(0.3)
    torch.manual_seed(5)
    rollout = rollout_for(mod, args, agent, num_steps=40)
    torch.manual_seed(5)
    with torch.no_grad():
        acted = torch.stack([agent.act(obs) for obs in rollout["obs"]])
    assert torch.equal(rollout["actions"], acted)
    assert rollout["actions"].std() > 0.5 and rollout["obs"].std() > 0.1


@pytest.mark.parametrize("norm_obs", [False, True])
def test_discrete_rollout_samples_the_torch_policy(norm_obs):
    """Each action of a discrete rollout is argmax(logits + Gumbel noise), with torch's logits of the stored
    observation and the noise torch's generator draws at the rollout's start: numpy's rounding may decide only
    near-ties. Each rollout acts with the parameters it is given, even ones replaced out of place. And the
    actions follow softmax(logits): with fixed logits (0, 1, 2) over Acrobot's three actions, frequencies
    9.0%, 24.5% and 66.5% (negated noise, argmax(logits - g), would give 5.4%, 24.5% and 70.2%)."""
    mod = SCRIPTS["discrete"]
    args = make_args(mod, "CartPole-v1", num_envs=4, norm_obs=norm_obs)
    envs = make_envs(mod, args)
    torch.manual_seed(0)
    agent = make_agent(mod, envs, args)
    envs.close()
    with torch.no_grad():  # a policy far from uniform, so that wrong noise would show in the actions
        agent.actor[-1].weight.mul_(300.0)
    torch.manual_seed(3)
    rollout = rollout_for(mod, args, agent, num_steps=500)
    torch.manual_seed(3)
    gumbel = -torch.empty(500, 4, 2).exponential_().log()
    with torch.no_grad():
        noisy = agent.actor(rollout["obs"]) + gumbel
    near_tie = (noisy[..., 0] - noisy[..., 1]).abs() < 1e-4
    assert near_tie.float().mean() < 0.01
    assert torch.equal(rollout["actions"][~near_tie], noisy.argmax(-1)[~near_tie])
    assert 0.2 < rollout["actions"].float().mean() < 0.8  # both actions were sampled often: the check had teeth
    agent.actor[-1].bias = torch.nn.Parameter(torch.tensor([30.0, -30.0]))
    assert (rollout_for(mod, args, agent, num_steps=20)["actions"] == 0).all()

    args = make_args(mod, "Acrobot-v1", num_envs=4)
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    envs.close()
    with torch.no_grad():
        agent.actor[-1].weight.zero_()
        agent.actor[-1].bias.copy_(torch.tensor([0.0, 1.0, 2.0]))
    actions = rollout_for(mod, args, agent, num_steps=2500)["actions"]
    frequencies = torch.bincount(actions.reshape(-1), minlength=3) / actions.numel()
    expected = torch.softmax(torch.tensor([0.0, 1.0, 2.0]), 0)
    # 10,000 draws: standard errors 0.003 to 0.005; the negated noise would be off by 0.036
    torch.testing.assert_close(frequencies, expected, rtol=0, atol=0.02)


@pytest.mark.parametrize(
    "flags",
    [
        # The one-row minibatch from the issue: 8 rows, 4 minibatches; once a reset row is dropped, 7 rows split
        # into 2, 2, 2, 1, and the one row's advantage has no std.
        ["--env", "CartPole-v1", "--num-envs", "2", "--num-steps", "4", "--num-minibatches", "4"],
        # More minibatches than rows: without advantage normalization a minibatch may be a single sample, and
        # after dropping reset rows (episodes of 5 steps) some minibatches are empty.
        ["--env", "StepIndex-v0", "--num-envs", "1", "--num-steps", "2", "--num-minibatches", "2", "--no-norm-adv"],
        # A whole rollout of reset rows: one env, one step, episodes of one step: every other batch is empty.
        ["--env", "StepIndexOne-v0", "--num-envs", "1", "--num-steps", "1", "--num-minibatches", "1", "--no-norm-adv"],
    ],
)
def test_tiny_and_empty_minibatches_train(mod, flags, tmp_path):
    """Every configuration that passes validation trains: a minibatch of one row or of none (reset rows dropped)
    takes no step on a 0 / 0, and the run ends with finite weights."""
    if mod is SCRIPTS["continuous"]:
        flags = [f.replace("CartPole-v1", "Pendulum-v1").replace("StepIndex", "StepIndexCont") for f in flags]
    args = tyro_args(
        mod,
        [
            *flags,
            "--total-timesteps",
            "800",
            "--update-epochs",
            "2",
            "--log-dir",
            str(tmp_path),
            "--eval-episodes",
            "0",
        ],
    )
    result = mod.train(args)
    assert result["global_step"] == 800 and result["episodes"] > 0
    assert all(torch.isfinite(p).all() for p in result["agent"].parameters())


def tyro_args(mod, flags):
    import tyro

    return tyro.cli(mod.Args, args=flags)


def test_to_env_action_clips_and_rescales_to_the_bounds():
    """The continuous policy acts in [-1, 1] units: to_env_action clips there and maps -1 to the low bound and 1
    to the high one, linearly, per dimension; the rollout sends exactly that to the env and stores the sampled
    action, not the clipped one (pitfall 6)."""
    mod = SCRIPTS["continuous"]
    space = gym.spaces.Box(np.array([0.0, -5.0], np.float32), np.array([4.0, 5.0], np.float32))
    actions = np.array([[-1.0, 1.0], [0.0, 0.0], [0.5, -0.5], [-3.0, 7.0]], np.float32)
    expected = np.array([[0.0, 5.0], [2.0, 0.0], [3.0, -2.5], [0.0, 5.0]])
    np.testing.assert_allclose(mod.to_env_action(actions, space), expected, rtol=0, atol=1e-6)
    args = make_args(
        mod, "Recording-v0", num_envs=2, norm_obs=False, norm_reward=False, hidden_sizes=(8,), init_log_std=1.0
    )
    envs = make_envs(mod, args)
    agent = make_agent(mod, envs, args)
    next_obs, _ = envs.reset(seed=0)
    rollout, _, _ = mod.collect_rollout(envs, agent, next_obs, np.zeros(2, dtype=bool), 30, torch.device("cpu"))
    stored = rollout["actions"].numpy()[rollout["valid"].numpy()].reshape(-1, 2, 2)  # no reset rows in 30 steps
    assert (np.abs(stored) > 1).mean() > 0.2  # actions outside [-1, 1]: the clip is exercised
    for i, env in enumerate(envs.envs):
        sent = np.array(env.unwrapped.received)
        low, high = np.array([0.0, -5.0]), np.array([4.0, 5.0])
        np.testing.assert_allclose(sent, low + (np.clip(stored[:, i], -1, 1) + 1) / 2 * (high - low), atol=1e-5)
    envs.close()


def test_normalize_never_scales_up_a_feature_that_is_0_in_most_rows(mod):
    """A feature that is 0 in most rows (a contact force) is divided by max(its std, 1); a dense one by its std,
    however small, and a sparse one by its std where that exceeds 1. Saved and loaded, the statistics normalize
    the same; saved without the count of non-zero rows (a checkpoint from before the rule), every feature by its
    std, as then."""
    rng = np.random.default_rng(0)
    dense_small = 0.05 * rng.standard_normal(1000)  # never exactly 0
    sparse_small = np.where(rng.random(1000) < 0.1, 0.3, 0.0)  # 0 in 90% of the rows
    sparse_large = np.where(rng.random(1000) < 0.1, 50.0, 0.0)
    x = np.stack([dense_small, sparse_small, sparse_large], axis=1)
    rms = mod.RunningMeanStd((3,))
    for rows in np.array_split(x, 10):
        rms.update(rows)
    std = np.sqrt(rms.var + 1e-8)
    assert std[0] < 0.1 and std[1] < 0.2 and std[2] > 1  # the three cases are the ones named
    divided = (x - rms.mean) / np.array([std[0], 1.0, std[2]])
    np.testing.assert_allclose(rms.normalize(x), np.clip(divided, -10, 10))
    loaded = mod.load_rms(mod.RunningMeanStd(), mod.rms_state(rms))
    np.testing.assert_array_equal(loaded.normalize(x), rms.normalize(x))
    before_the_rule = {key: value for key, value in mod.rms_state(rms).items() if key != "nonzero"}
    old = mod.load_rms(mod.RunningMeanStd(), before_the_rule)
    np.testing.assert_allclose(old.normalize(x), np.clip((x - rms.mean) / std, -10, 10))


def test_normalized_observations_and_scaled_rewards_are_clipped_to_10(mod):
    """RunningMeanStd.normalize and the reward scaler clip to +-10: an observation or a reward far outside what
    came before (Spike-v0's 150th step) is stored as exactly 10, the values around it unclipped."""
    rms = mod.RunningMeanStd((2,))
    rms.update(np.array([[0.0, 0.0], [1.0, -1.0], [-1.0, 1.0]]))
    np.testing.assert_array_equal(rms.normalize(np.array([[1e3, -1e3]])), [[10.0, -10.0]])
    assert np.abs(rms.normalize(np.array([[1.0, -1.0]]))).max() < 2
    is_cont = mod is SCRIPTS["continuous"]
    if not is_cont:
        return
    scaler = mod.RewardScaler(num_envs=1, gamma=0.9)
    for reward in np.tile([1.0, -1.0, 0.5], 100):  # enough returns that a spike's own can't lift the std to it
        scaler(np.array([reward]), np.ones(1, bool), np.zeros(1, bool))
    assert scaler(np.array([1e4]), np.ones(1, bool), np.zeros(1, bool))[0] == 10.0
    assert scaler(np.array([-1e8]), np.ones(1, bool), np.zeros(1, bool))[0] == -10.0
    # Through the rollout: Spike-v0 (observations and rewards 0.01 x step index, then 1e6 once).
    args = make_args(mod, "Spike-v0", num_envs=1, norm_obs=True, norm_reward=True, hidden_sizes=(8,))
    rollout = rollout_for(mod, args, make_agent(mod, make_envs(mod, args), args), num_steps=170)
    obs, rewards, raw = rollout["obs"][:, 0, 0], rollout["rewards"][:, 0], rollout["raw_rewards"][:, 0]
    spike = int(raw.argmax())
    assert raw[spike] == 1e6 and rewards[spike] == 10.0 and rewards.abs().max() == 10.0
    assert obs[spike + 1] == 10.0 and (obs.abs() < 10).sum() == 169  # the observation after the spike step


def test_rollout_refuses_a_same_step_autoreset_vector_env(mod):
    """collect_rollout is written for NEXT_STEP autoreset: a vector env in SAME_STEP mode would give it the next
    episode's first observation as the final one, silently; it is refused in one line instead."""
    import gymnasium as gym

    env_id = "Pendulum-v1" if mod is SCRIPTS["continuous"] else "CartPole-v1"
    envs = gym.make_vec(
        env_id, 2, vectorization_mode="sync", vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    )
    args = make_args(mod, env_id, num_envs=2)
    agent = make_agent(mod, envs, args)
    obs, _ = envs.reset(seed=0)
    with pytest.raises(ValueError, match="NEXT_STEP"):
        mod.collect_rollout(envs, agent, obs, np.zeros(2, dtype=bool), 4, torch.device("cpu"))
    envs.close()


@pytest.mark.parametrize("best_return, expected", [(1e9, (1e9, 123)), (-1e9, None)])
def test_resume_takes_a_newer_best_record_from_agent_best_pt(mod, tmp_path, best_return, expected):
    """--save-best can write agent_best.pt after the checkpoint a run resumes from: restore_run takes the record in
    agent_best.pt (its score and step) when it is higher than the checkpoint's, so the resumed run does not
    overwrite a better policy; a lower record leaves the checkpoint's own."""
    is_cont = mod is SCRIPTS["continuous"]
    args = small_args(
        mod,
        env="Pendulum-v1" if is_cont else "CartPole-v1",
        total_timesteps=512,
        save_model=True,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    path = f"{result['run_dir']}/agent.pt"
    contents, saved = mod.load_checkpoint(path, "--resume")
    contents["loop"]["best_return"], contents["loop"]["best_step"] = 5.0, 7  # the checkpoint's own record
    own = (5.0, 7)
    torch.save({"loop": {"best_return": best_return, "best_step": 123}}, f"{result['run_dir']}/agent_best.pt")
    envs = make_envs(mod, saved)
    envs.reset(seed=saved.seed)
    agent = make_agent(mod, envs, saved)
    stats = [mod.RunningMeanStd(envs.single_observation_space.shape) if saved.norm_obs else None]
    if is_cont:
        stats.append(mod.RewardScaler(saved.num_envs, saved.gamma) if saved.norm_reward else None)
    state = mod.restore_run(
        (path, contents), envs, agent, torch.optim.Adam(agent.parameters()), *stats, torch.Generator()
    )
    envs.close()
    assert (state.best_return, state.best_step) == (expected or own)


def minibatch_orders(mod, monkeypatch, generator, seed: int = 0, rows: int = 60, epochs: int = 3) -> list[list[int]]:
    """The rows each epoch of the script's ppo_update visits, in the order it visits them, on a batch whose first
    observation feature is the row's index; the global torch RNG is seeded with `seed` first (the shuffle must
    not read it). 4 minibatches of 15 rows an epoch."""
    torch.manual_seed(0)
    agent, batch = crafted_batch_for_order(mod, rows)
    seen = []
    real = agent.evaluate_actions

    def evaluate_actions(obs, action):
        seen.extend(obs[:, 0].round().long().tolist())
        return real(obs, action)

    monkeypatch.setattr(agent, "evaluate_actions", evaluate_actions)
    optimizer = torch.optim.Adam(agent.parameters(), 1e-3, eps=1e-5)
    args = mod.Args(update_epochs=epochs, num_minibatches=4, target_kl=None)
    torch.manual_seed(seed)
    mod.ppo_update(agent, optimizer, batch, generator, args, 0.0)
    return [seen[i * rows : (i + 1) * rows] for i in range(epochs)]


def crafted_batch_for_order(mod, rows: int):
    """An agent of 2 inputs and a batch of `rows` rows whose observation is (row index, noise)."""
    if mod is SCRIPTS["continuous"]:
        agent = mod.Agent(2, 1, (8,), "tanh", -0.5)
        actions = torch.randn(rows, 1)
    else:
        agent = mod.Agent(2, 2, (8,), "tanh")
        actions = torch.randint(0, 2, (rows,))
    obs = torch.stack([torch.arange(rows, dtype=torch.float32), torch.randn(rows)], dim=1)
    with torch.no_grad():
        logprobs, _, values = agent.evaluate_actions(obs, actions)
    batch = {
        "obs": obs,
        "actions": actions,
        "logprobs": logprobs,
        "values": values,
        "advantages": torch.randn(rows),
        "returns": torch.randn(rows),
    }
    return agent, batch


def test_each_epoch_visits_every_row_once_in_an_order_of_the_seeded_generator(mod, monkeypatch):
    """The minibatch shuffle: each epoch of ppo_update visits every row of the batch exactly once, in an order
    that is not the stored one (runs of consecutive, correlated steps) and changes from epoch to epoch. The order
    comes from the generator it is given, not the global torch RNG: the same generator seed gives the same orders
    whatever torch.manual_seed says, another seed other orders."""
    rows = 60
    orders = minibatch_orders(mod, monkeypatch, torch.Generator().manual_seed(7), seed=0, rows=rows)
    for order in orders:
        assert sorted(order) == list(range(rows))  # every row once
        assert order != list(range(rows))  # not the stored order
        # not the stored order cut at another place, nor reversed: most neighbours are not neighbours in the batch
        adjacent = sum(abs(a - b) == 1 for a, b in zip(order, order[1:], strict=False))
        assert adjacent < rows // 4
    assert orders[0] != orders[1] != orders[2] != orders[0]
    assert orders == minibatch_orders(mod, monkeypatch, torch.Generator().manual_seed(7), seed=123, rows=rows)
    assert orders != minibatch_orders(mod, monkeypatch, torch.Generator().manual_seed(8), seed=0, rows=rows)


def test_train_shuffles_with_a_generator_seeded_by_seed_and_resumed_with_the_run(mod, monkeypatch, tmp_path):
    """The generator train hands ppo_update starts from --seed (the rollout does not draw from it), moves on from
    one update to the next, and a run stopped by SIGINT and resumed from its checkpoint hands later updates the
    generator in the very state the uninterrupted run had: the same shuffles."""
    states = []
    spy(monkeypatch, mod, "ppo_update", lambda args, kwargs: states.append(args[3].get_state()))
    env = "Pendulum-v1" if mod is SCRIPTS["continuous"] else "CartPole-v1"
    args = small_args(mod, env=env, seed=5, total_timesteps=6 * 64, log_dir=str(tmp_path / "full"))
    mod.train(args)
    assert len(states) == 6
    assert torch.equal(states[0], torch.Generator().manual_seed(5).get_state())
    assert all(not torch.equal(a, b) for a, b in zip(states, states[1:], strict=False))
    full = list(states)
    states.clear()
    interrupt_at(monkeypatch, mod, 3)
    result = mod.train(dataclasses.replace(args, log_dir=str(tmp_path / "cut")))
    assert result["global_step"] == 3 * 64
    contents, saved = mod.load_checkpoint(os.path.join(result["run_dir"], "agent.pt"), "--resume")
    states.clear()
    mod.train(saved, resume=(os.path.join(result["run_dir"], "agent.pt"), contents))
    assert len(states) == 3
    assert all(torch.equal(a, b) for a, b in zip(states, full[3:], strict=True))


@pytest.mark.parametrize("init_log_std", [-1.6, -0.9])
def test_initial_std_is_exp_init_log_std_in_half_ranges_of_the_bounds(monkeypatch, tmp_path, init_log_std):
    """--init-log-std: the Agent train builds starts with std exp(init_log_std) in every action dimension, in
    units of half the action range, as the flag's help says: on Recording-v0 (bounds [0, 4] x [-5, 5], half
    ranges 2 and 5), the actions the env receives in the first rollout spread by exp(init_log_std) x 2 and x 5
    around the midpoints. A checkpoint restores the std the run ended with, in --eval-checkpoint too."""
    mod = SCRIPTS["continuous"]
    agents, made = [], spy(monkeypatch, mod, "make_envs")
    spy(monkeypatch, mod, "collect_rollout", lambda args, kwargs: agents.append(args[1]))
    args = small_args(
        mod,
        env="Recording-v0",
        num_envs=4,
        num_steps=256,
        total_timesteps=1024,
        init_log_std=init_log_std,
        norm_obs=False,
        save_model=True,
        log_dir=str(tmp_path),
    )
    result = mod.train(args)
    assert agents[0] is result["agent"]
    envs = made[0].result
    received = np.concatenate([np.array(env.unwrapped.received[:256]) for env in envs.envs])  # the first rollout
    std = math.exp(init_log_std)  # at most 0.41 of a half range: under 2% of the actions reach a bound
    np.testing.assert_allclose(received.std(0), [2 * std, 5 * std], rtol=0.1)
    np.testing.assert_allclose(received.mean(0), [2.0, 0.0], atol=0.5 * std)
    trained = result["agent"].actor_logstd.detach()
    assert trained.sub(init_log_std).abs().max() < 0.1  # it moved a little in 4 updates, from the flag's value
    played = []

    def evaluate(agent, *rest):
        played.append(agent)
        return np.zeros(1)

    monkeypatch.setattr(mod, "evaluate", evaluate)
    monkeypatch.setattr(sys, "argv", ["ppo_continuous.py", "--eval-checkpoint", f"{result['run_dir']}/agent.pt"])
    mod.main()
    assert torch.equal(played[0].actor_logstd.detach(), trained)
