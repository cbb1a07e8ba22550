"""Where a PPO iteration's time goes: the per-step cost of the policy and value networks in the
rollout, and the cost of one PPO minibatch step, for the gaussian and the unimodal heads.

Figures in microseconds (best of several repeats, one torch thread); compare them with the
MuJoCo step itself (benchmarks/speed.py's raw rate).

Usage:
    python benchmarks/profile_step.py --env-id Hopper-v4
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


def profile(policy: str, obs_dim: int, action_dim: int, repeats: int) -> None:
    torch.manual_seed(0)
    agent = ppo.Agent(obs_dim, action_dim, ppo.Args(policy=policy))
    obs = torch.randn(1, obs_dim)
    with torch.no_grad():
        dist = agent.distribution(obs)
        sample = dist.sample()
        parts = {
            "distribution": microseconds(lambda: agent.distribution(obs), repeats),
            "sample": microseconds(lambda: dist.sample(), repeats),
            "log_prob": microseconds(lambda: dist.log_prob(sample), repeats),
            "value": microseconds(lambda: agent.value(obs), repeats),
            "to_unit_action": microseconds(lambda: agent.head.to_unit_action(sample).numpy(), repeats),
        }
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5, fused=True)
    batch_obs = torch.randn(64, obs_dim)
    with torch.no_grad():
        batch_samples = agent.distribution(batch_obs).sample()
        old_logprobs = agent.distribution(batch_obs).log_prob(batch_samples)

    def minibatch_step():
        dist = agent.distribution(batch_obs)
        ratio = (dist.log_prob(batch_samples) - old_logprobs).exp()
        loss = -ratio.mean() + 0.5 * (agent.value(batch_obs) ** 2).mean() - 0.0 * dist.entropy().mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5, foreach=True)
        optimizer.step()

    minibatch = microseconds(minibatch_step, max(repeats // 10, 20))
    rollout = " + ".join(f"{name} {value:.0f}" for name, value in parts.items())
    print(f"{policy:9s} per rollout step: {sum(parts.values()):.0f} us ({rollout})")
    print(f"{policy:9s} per minibatch step (64 samples): {minibatch / 1000:.2f} ms")


def main() -> None:
    args = tyro.cli(Args)
    torch.set_num_threads(1)
    env = gym.make(args.env_id)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    for policy in ("gaussian", "unimodal"):
        profile(policy, obs_dim, action_dim, args.repeats)


if __name__ == "__main__":
    main()
