"""A widely used library's PPO (Stable-Baselines3) with ppo_unimodal.py's settings and evaluation.

The gaussian head of ppo_unimodal.py is the baseline every unimodal row is read against; this
script answers whether that baseline is as strong as the library's PPO with the same settings:
2048 steps per rollout, minibatches of 64, 10 epochs, gamma 0.99, lambda 0.95, clip 0.2,
separate 2 x 128 tanh policy and value networks with orthogonal initialization, log-std 0 at
the start, Adam (eps 1e-5) at 3e-4 annealed linearly to 0, gradient norm 0.5, observations
normalized and rewards scaled by the running return std (both clipped to +-10), time limits
bootstrapped. The library's own value loss is the unclipped squared error, weight 0.5.

The environment is ppo_unimodal.make_env (actions rescaled to [-1, 1]) and the evaluation is
ppo_unimodal.evaluate itself: deterministic actions (the mean), frozen normalization statistics,
the same fixed episode seeds. A run folder gets the summary.json and TensorBoard scalars
(charts/episodic_return, eval/episodic_return) of a training script's run, so
benchmarks/sweep.py records it like one. Runs are short and write no checkpoint.

Usage (needs requirements-bench.txt):
    python benchmarks/peer_ppo.py --env-id Hopper-v4 --seed 1 --total-timesteps 300000
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import ppo_unimodal as ours  # noqa: E402 - the project's environment and evaluation


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """Gymnasium id of an environment with a Box action space"""
    seed: int = 1
    """seed of the library (environment, torch, numpy)"""
    total_timesteps: int = 1_000_000
    """environment steps to train for"""
    output_dir: str = "runs"
    """folder that holds one sub-folder per run"""
    run_name: str | None = None
    """name of the run folder; default: env__peer-ppo__seed__time"""
    eval_every: int = 10
    """deterministic evaluation every this many rollouts (0: only at the end), as ppo_unimodal.py"""
    eval_episodes: int = 5
    """episodes of each periodic evaluation"""
    final_eval_episodes: int = 10
    """episodes of the final evaluation reported in summary.json"""


class PeerAgent(nn.Module):
    """The library's policy behind the two members ppo_unimodal.evaluate uses."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy.get_distribution(obs).get_actions(deterministic=True)


def frozen_normalizer(vec_normalize, obs_dim: int) -> ours.Normalizer:
    """ppo_unimodal's Normalizer holding the library's observation statistics (the same formula:
    clip((obs - mean) / sqrt(var + 1e-8), -10, 10))."""
    normalizer = ours.Normalizer(obs_dim, 1, vec_normalize.gamma)
    statistics = vec_normalize.obs_rms
    normalizer.obs_stats.mean, normalizer.obs_stats.var = statistics.mean.copy(), statistics.var.copy()
    return normalizer


def train(args: Args) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    from torch.utils.tensorboard import SummaryWriter

    torch.set_num_threads(1)
    run_dir = os.path.join(
        args.output_dir, args.run_name or f"{args.env_id}__peer-ppo__{args.seed}__{int(time.time())}"
    )
    os.makedirs(run_dir, exist_ok=True)
    writer = SummaryWriter(run_dir)
    venv = VecNormalize(DummyVecEnv([lambda: Monitor(ours.make_env(args.env_id))]), gamma=0.99, clip_obs=10.0,
                        clip_reward=10.0, epsilon=1e-8)  # fmt: skip
    eval_env = ours.make_env(args.env_id)
    obs_dim = eval_env.observation_space.shape[0]
    model = PPO(
        "MlpPolicy", venv, learning_rate=lambda remaining: 3e-4 * remaining, n_steps=2048, batch_size=64,
        n_epochs=10, gamma=0.99, gae_lambda=0.95, clip_range=0.2, normalize_advantage=True, ent_coef=0.0,
        vf_coef=0.5, max_grad_norm=0.5, seed=args.seed, device="cpu",
        policy_kwargs={"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": nn.Tanh,
                       "ortho_init": True, "log_std_init": 0.0},
    )  # fmt: skip
    timing = {"eval_seconds": 0.0, "rollouts": 0}

    def evaluate(episodes: int) -> list[float]:
        start = time.time()
        returns = ours.evaluate(
            PeerAgent(model.policy), frozen_normalizer(venv, obs_dim), eval_env, episodes, args.seed
        )
        timing["eval_seconds"] += time.time() - start
        return returns

    class Logging(BaseCallback):
        """Each finished training episode, and a periodic evaluation after every --eval-every
        updates (at the start of the next rollout, when the update is done)."""

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    writer.add_scalar("charts/episodic_return", info["episode"]["r"], self.num_timesteps)
                    writer.add_scalar("charts/episodic_length", info["episode"]["l"], self.num_timesteps)
            return True

        def _on_rollout_start(self) -> None:
            if timing["rollouts"] and args.eval_every > 0 and timing["rollouts"] % args.eval_every == 0:
                mean = float(np.mean(evaluate(args.eval_episodes)))
                writer.add_scalar("eval/episodic_return", mean, self.num_timesteps)
                print(f"step {self.num_timesteps:9d} | eval {mean:9.1f}", flush=True)
            timing["rollouts"] += 1

    start = time.time()
    # whole rollouts only, as ppo_unimodal.py (the library would start one more past the budget)
    model.learn(total_timesteps=args.total_timesteps // 2048 * 2048, callback=Logging())
    returns = evaluate(args.final_eval_episodes)
    seconds = time.time() - start
    writer.add_scalar("eval/episodic_return", float(np.mean(returns)), model.num_timesteps)
    writer.close()
    summary = {"args": asdict(args), "algorithm": "peer-ppo (stable-baselines3)", "global_step": model.num_timesteps,
               "final_eval_mean": float(np.mean(returns)), "final_eval_std": float(np.std(returns)),
               "final_eval_returns": returns,
               "steps_per_second": model.num_timesteps / (seconds - timing["eval_seconds"]),
               "wall_time_seconds": seconds}  # fmt: skip
    with open(os.path.join(run_dir, "summary.json"), "w") as file:
        json.dump(summary, file, indent=2)
    print(f"final deterministic evaluation: {summary['final_eval_mean']:.1f} +- {summary['final_eval_std']:.1f}")
    return summary


if __name__ == "__main__":
    train(tyro.cli(Args))
