"""What the scripts' fast paths save over the readable forms they stand beside.

Usage:
    python benchmark/acting.py            # a table: microseconds per call, readable form and fast path

Each script keeps `Agent.act` and `Agent.policy` (a torch.distributions object) for a reader, for evaluation
and for tests, and uses a faster form where it runs millions of times:
    acting, one rollout step   `agent.act(obs)` against what `collect_rollout` does per step
    the loss's three terms     `agent.policy(obs).log_prob(a)` and `.entropy()` against `evaluate_actions`,
                               forward and backward on one minibatch of the defaults
Both forms give the same numbers: exactly for continuous acting, to float rounding otherwise (tests check).
Run it alone on the machine: it times calls of a few microseconds.
"""

import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ppo_continuous  # noqa: E402
import ppo_discrete  # noqa: E402


def per_call_us(fn, calls: int = 5000) -> float:
    """Median over 5 blocks of `calls` calls, after a warm-up block."""
    fn()
    for _ in range(200):
        fn()
    blocks = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        blocks.append((time.perf_counter() - start) / calls * 1e6)
    return float(np.median(blocks))


def discrete_rows(num_envs: int = 8, minibatch: int = 32) -> list[tuple[str, float, float]]:
    """CartPole-sized: the defaults' 64x64 tanh networks, 8 envs, minibatches of 32."""
    agent = ppo_discrete.Agent(4, 2)
    obs = np.random.default_rng(0).standard_normal((num_envs, 4)).astype(np.float32)
    actor = ppo_discrete.plain_forward(agent.actor)
    gumbel = -np.log(np.random.default_rng(1).exponential(size=(num_envs, 2)))

    def readable_act():
        with torch.no_grad():
            return agent.act(torch.from_numpy(obs)).numpy()

    def fast_act():
        return (actor(obs) + gumbel).argmax(-1)

    mb_obs = torch.randn(minibatch, 4)
    mb_actions = torch.randint(0, 2, (minibatch,))

    def readable_loss_terms():
        policy = agent.policy(mb_obs)
        total = policy.log_prob(mb_actions).sum() + policy.entropy().sum() + agent.value(mb_obs).sum()
        total.backward()

    def fast_loss_terms():
        logprob, entropy, value = agent.evaluate_actions(mb_obs, mb_actions)
        (logprob.sum() + entropy.sum() + value.sum()).backward()

    return [
        ("discrete: act, one rollout step (8 envs)", per_call_us(readable_act), per_call_us(fast_act)),
        ("discrete: loss terms, one minibatch of 32", per_call_us(readable_loss_terms), per_call_us(fast_loss_terms)),
    ]


def continuous_rows(minibatch: int = 64) -> list[tuple[str, float, float]]:
    """Pendulum-sized: the defaults' 256x256 ReLU networks, 1 env, minibatches of 64."""
    agent = ppo_continuous.Agent(3, 1, (256, 256), "relu", -0.5)
    obs = torch.from_numpy(np.random.default_rng(0).standard_normal((1, 3)).astype(np.float32))
    actor = ppo_continuous.plain_forward(agent.actor)

    def readable_act():
        with torch.inference_mode():
            return agent.act(obs).numpy()

    with torch.inference_mode():
        std = agent.actor_logstd.exp()  # once per rollout, as policy_sampler does

    def fast_act():
        with torch.inference_mode():
            mean = actor(obs)
            return (mean + std * torch.randn_like(mean)).numpy()

    mb_obs = torch.randn(minibatch, 3)
    mb_actions = torch.randn(minibatch, 1)

    def readable_loss_terms():
        policy = agent.policy(mb_obs)
        logprob = policy.log_prob(mb_actions).sum(-1)
        entropy = policy.entropy().sum(-1)
        (logprob.sum() + entropy.sum() + agent.value(mb_obs).sum()).backward()

    def fast_loss_terms():
        logprob, entropy, value = agent.evaluate_actions(mb_obs, mb_actions)
        (logprob.sum() + entropy.sum() + value.sum()).backward()

    return [
        ("continuous: act, one rollout step (1 env)", per_call_us(readable_act), per_call_us(fast_act)),
        ("continuous: loss terms, one minibatch of 64", per_call_us(readable_loss_terms), per_call_us(fast_loss_terms)),
    ]


def main() -> None:
    torch.set_num_threads(1)  # as the scripts run by default
    print(f"{'what':<46} {'readable µs':>12} {'fast µs':>9} {'ratio':>6}")
    for name, readable, fast in discrete_rows() + continuous_rows():
        print(f"{name:<46} {readable:>12.1f} {fast:>9.1f} {readable / fast:>6.1f}")


if __name__ == "__main__":
    main()
