"""Where a PPO iteration's time goes: the per-step cost of acting in the rollout, the batched
log-probability and value pass after it, and the cost of one PPO minibatch step, for the
gaussian and the unimodal heads.

Figures in microseconds (best of several repeats, one torch thread); compare them with the
MuJoCo step itself (benchmarks/speed.py's raw rate). To see an older version beside this one,
run the same command in a checkout of it (e.g. a git worktree).

Usage:
    python benchmarks/profile_step.py --env-id Humanoid-v4
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import ppo_unimodal as ppo  # noqa: E402


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """environment whose observation and action sizes are used"""
    repeats: int = 2000
    """calls per rollout measurement"""


def microseconds(function, repeats: int) -> float:
    function()
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            function()
        best = min(best, (time.perf_counter() - start) / repeats * 1e6)
    return best


def profile(policy: str, obs_dim: int, action_dim: int, args: Args) -> None:
    torch.manual_seed(0)
    ppo_args = ppo.Args(policy=policy)
    agent = ppo.Agent(obs_dim, action_dim, ppo_args)
    obs, rollout_obs = torch.randn(1, obs_dim), torch.randn(2048, obs_dim)
    with torch.no_grad():
        dist = agent.distribution(obs)
        sample = dist.sample()
        rollout_samples = agent.distribution(rollout_obs).sample().float()
        parts = {
            "distribution": microseconds(lambda: agent.distribution(obs), args.repeats),
            "sample": microseconds(lambda: dist.sample(), args.repeats),
            "to_unit_action": microseconds(lambda: agent.head.to_unit_action(sample).numpy(), args.repeats),
        }

        def batched_pass():  # what logprobs_values_and_gae adds for a 2048-step rollout
            agent.distribution(rollout_obs).log_prob(rollout_samples), agent.value(rollout_obs)

        batched = microseconds(batched_pass, 20) / 2048
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5, fused=True)
    minibatch = (rollout_obs[:64], rollout_samples[:64], torch.randn(64), torch.randn(64), torch.randn(64))
    with torch.no_grad():
        old_logprobs = agent.distribution(minibatch[0]).log_prob(minibatch[1])
    minibatch = (minibatch[0], minibatch[1], old_logprobs, *minibatch[2:])

    def minibatch_step(loss_function):
        loss = loss_function(agent, *minibatch, ppo_args)[0]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5, foreach=True)
        optimizer.step()

    steps = {"eager": microseconds(lambda: minibatch_step(ppo.ppo_loss), max(args.repeats // 10, 20))}
    rollout = " + ".join(f"{name} {value:.0f}" for name, value in parts.items())
    print(f"{policy:9s} per rollout step: {sum(parts.values()):.0f} us ({rollout}), "
          f"then {batched:.1f} us per step for the batched log-prob and value pass")  # fmt: skip
    timed = ", ".join(f"{name} {value / 1000:.2f} ms" for name, value in steps.items())
    print(f"{policy:9s} per minibatch step (64 samples): {timed}")


def main() -> None:
    args = tyro.cli(Args)
    torch.set_num_threads(1)
    env = gym.make(args.env_id)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    for policy in ("gaussian", "unimodal"):
        profile(policy, obs_dim, action_dim, args)


if __name__ == "__main__":
    main()
