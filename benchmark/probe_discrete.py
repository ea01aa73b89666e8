"""Train ppo_discrete.py with a change its flags cannot make, for one-change-at-a-time probes (issue 36).

Usage:
    python benchmark/probe_discrete.py LunarLander-v3 -- --total-timesteps 1000000 --seed 11 --probe-recompute-adv

The first argument is an env id; after `--` come ppo_discrete.py's own flags, and `--probe-recompute-adv`, which
recomputes the values, the advantages and the value targets with the current critic before each epoch after the
first, instead of the script's once per rollout (Andrychowicz et al. 2021, "What Matters in On-Policy Reinforcement
Learning?", found it helps); for runs without `--target-kl`, whose stop it does not carry across epochs.
The runs and their notes are in benchmark/results/discrete-probes/.
"""

import dataclasses
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ppo_discrete  # noqa: E402


def recompute_advantages_each_epoch(script) -> None:
    """Run the update of `script` (ppo_discrete or ppo_continuous, the module) one epoch at a time, with fresh
    advantages before each epoch after the first."""
    plain_collect = script.collect_rollout
    plain_update = script.ppo_update
    last = {}

    def collect(envs, agent, next_obs, autoreset, num_steps, device, obs_rms=None, *more):  # more: a reward scaler
        rollout, next_obs, autoreset = plain_collect(
            envs, agent, next_obs, autoreset, num_steps, device, obs_rms, *more
        )
        final = next_obs if obs_rms is None else obs_rms.normalize(next_obs)
        last["rollout"] = rollout
        last["final_obs"] = torch.as_tensor(final, dtype=torch.float32, device=device)[None]
        return rollout, next_obs, autoreset

    def update(agent, optimizer, batch, generator, args, ent_coef):
        rollout = last["rollout"]
        one_epoch = dataclasses.replace(args, update_epochs=1)
        results = []
        for epoch in range(args.update_epochs):
            if epoch > 0:
                with torch.no_grad():
                    values = agent.value(rollout["obs"])
                    next_values = torch.cat([values[1:], agent.value(last["final_obs"])])
                advantages, returns = script.compute_gae(
                    rollout["rewards"],
                    values,
                    next_values,
                    rollout["terminations"],
                    rollout["truncations"],
                    args.gamma,
                    args.gae_lambda,
                )
                fresh = script.flatten_valid(rollout, advantages, returns)
                # The rollout's log-probabilities and values stay: the ratio and the value clip are taken to them.
                batch = {**batch, "advantages": fresh["advantages"], "returns": fresh["returns"]}
            results.append(plain_update(agent, optimizer, batch, generator, one_epoch, ent_coef))
        return script.UpdateResult(
            logratios=[r for result in results for r in result["logratios"]],
            grad_steps=sum(result["grad_steps"] for result in results),
            policy_loss=results[-1]["policy_loss"],
            value_loss=results[-1]["value_loss"],
            entropy=results[-1]["entropy"],
        )

    script.collect_rollout = collect
    script.ppo_update = update


def main() -> None:
    if len(sys.argv) < 3 or sys.argv[2] != "--":
        raise SystemExit(__doc__.split("\n\n")[1])
    env_id, flags = sys.argv[1], sys.argv[3:]
    if "--probe-recompute-adv" in flags:
        flags.remove("--probe-recompute-adv")
        recompute_advantages_each_epoch(ppo_discrete)
    sys.argv = ["ppo_discrete.py", "--env", env_id, *flags]
    ppo_discrete.main()


if __name__ == "__main__":
    main()
