"""Speed of the training scripts against the physical limit and a widely used library.

In one run, on one machine, for each environment (1 env, 1 torch thread everywhere):
  - the raw stepping rate of the environment with random actions (the limit),
  - steps/s of ppo/trpo/acktr_unimodal.py with the gaussian and the unimodal heads
    (summary.json's figure: training time only, no evaluation, no start-up),
  - when stable-baselines3 and sb3-contrib are installed (requirements-bench.txt), that
    library's PPO and TRPO with matching settings (2048 steps per update, 2 x 128 tanh
    networks, normalized observations and rewards), timed over learn() alone.
It prints a Markdown table with the ratios ours / library and ours / limit.

Usage:
    python benchmarks/speed.py --env-ids Hopper-v4 Humanoid-v4 --steps 20480
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ("ppo", "trpo", "acktr")
HEADS = ("gaussian", "unimodal")


@dataclass
class Args:
    env_ids: list[str] = field(default_factory=lambda: ["Hopper-v4", "Humanoid-v4"])
    """environments to measure"""
    steps: int = 20480
    """environment steps per measurement (a multiple of every script's rollout size)"""
    scripts: list[str] = field(default_factory=lambda: list(SCRIPTS))
    """which of ppo, trpo, acktr to measure"""
    worker: str | None = None
    """internal: measure one library algorithm (sb3-ppo or sb3-trpo) and print its steps/s"""
    env_id: str = "Hopper-v4"
    """internal: the environment of --worker"""


def raw_steps_per_second(env_id: str, steps: int) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def script_steps_per_second(script: str, policy: str, env_id: str, steps: int) -> float:
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(ROOT / f"{script}_unimodal.py"), "--env-id", env_id, "--policy", policy]
        command += ["--total-timesteps", str(steps), "--eval-every", "0", "--final-eval-episodes", "1"]
        command += ["--output-dir", folder, "--run-name", "speed"]
        subprocess.run(command, check=True, capture_output=True, cwd=ROOT)
        return json.loads((Path(folder) / "speed" / "summary.json").read_text())["steps_per_second"]


def library_worker(algorithm: str, env_id: str, steps: int) -> float:
    """The library's PPO or TRPO with the settings of our defaults, timed over learn() only."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    env = VecNormalize(make_vec_env(env_id, n_envs=1, seed=0), gamma=0.99)
    policy_kwargs = {"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": torch.nn.Tanh}
    if algorithm == "sb3-ppo":
        from stable_baselines3 import PPO

        model = PPO("MlpPolicy", env, n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4,
                    policy_kwargs=policy_kwargs, device="cpu", seed=0, verbose=0)  # fmt: skip
    else:
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", env, n_steps=2048, batch_size=128, policy_kwargs=policy_kwargs,
                     device="cpu", seed=0, verbose=0)  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - start)


def library_steps_per_second(algorithm: str, env_id: str, steps: int) -> float | None:
    command = [sys.executable, __file__, "--worker", algorithm, "--env-id", env_id, "--steps", str(steps)]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    if result.returncode != 0:
        return None
    return float(result.stdout.strip().splitlines()[-1])


def library_available() -> bool:
    try:
        import sb3_contrib  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def main() -> None:
    args = tyro.cli(Args)
    warnings.filterwarnings("ignore")
    if args.worker:
        print(library_worker(args.worker, args.env_id, args.steps))
        return
    have_library = library_available()
    if not have_library:
        print(
            "stable-baselines3 / sb3-contrib not installed (pip install -r requirements-bench.txt): library columns skipped"
        )
    rows = []
    for env_id in args.env_ids:
        row = {"env": env_id, "raw": raw_steps_per_second(env_id, args.steps)}
        for script in args.scripts:
            for policy in HEADS:
                row[f"{script} {policy}"] = script_steps_per_second(script, policy, env_id, args.steps)
                print(f"{env_id} {script} {policy}: {row[f'{script} {policy}']:.0f} steps/s", flush=True)
        if have_library:
            for algorithm in ("sb3-ppo", "sb3-trpo"):
                row[algorithm] = library_steps_per_second(algorithm, env_id, args.steps)
                print(f"{env_id} {algorithm}: {row[algorithm] or float('nan'):.0f} steps/s", flush=True)
        rows.append(row)

    columns = [key for key in rows[0] if key != "env"]
    print(f"\nsteps/s, {args.steps} steps, 1 env, 1 torch thread\n")
    print("| env | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for row in rows:
        cells = [f"{row[key]:.0f}" if row.get(key) else "-" for key in columns]
        print(f"| {row['env']} | " + " | ".join(cells) + " |")
    print("\nratios\n")
    for row in rows:
        for script in args.scripts:
            for policy in HEADS:
                ours = row[f"{script} {policy}"]
                parts = [f"{ours / row['raw']:.2f} of the raw stepping rate"]
                if script == "ppo" and policy == "unimodal":
                    parts.append(f"{ours / row['ppo gaussian']:.2f} x ppo gaussian")
                library = row.get(f"sb3-{script}")
                if library:
                    parts.append(f"{ours / library:.2f} x sb3-{script}")
                print(f"{row['env']} {script} {policy}: " + ", ".join(parts))


if __name__ == "__main__":
    main()
