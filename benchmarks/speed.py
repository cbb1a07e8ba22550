"""Speed of the training scripts against the physical limit and a widely used library.

In one run, on one machine, for each environment (--num-envs N environments stepped in one
process, 2048 / N steps each per update, 1 torch thread everywhere):
  - the raw stepping rate of N environments with random actions (the limit),
  - steps/s of ppo/trpo/acktr_unimodal.py with the gaussian and the unimodal heads
    (summary.json's figure: training time only, no evaluation, no start-up),
  - with --baseline DIR, the same scripts of another checkout (e.g. a git worktree of an older
    commit), so that before and after are measured side by side,
  - when stable-baselines3 and sb3-contrib are installed (requirements-bench.txt), that
    library's PPO and TRPO with matching settings (2048 steps per update, 2 x 128 tanh
    networks, normalized observations and rewards), timed over learn() alone.
It prints a Markdown table with the ratios ours / library and ours / limit.

Usage:
    python benchmarks/speed.py --env-ids Hopper-v4 Humanoid-v4 --steps 20480
    python benchmarks/speed.py --num-envs 8 --scripts ppo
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

import numpy as np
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
    num_envs: int = 1
    """environments per run, each stepping 2048 / num_envs steps per update (for every side)"""
    baseline: str | None = None
    """folder of another checkout whose scripts are measured too, in columns marked 'before'"""
    repeats: int = 1
    """measure each script this many times (before and after alternating) and report the median"""
    worker: str | None = None
    """internal: measure one library algorithm (sb3-ppo or sb3-trpo) and print its steps/s"""
    env_id: str = "Hopper-v4"
    """internal: the environment of --worker"""


def raw_steps_per_second(env_id: str, steps: int, num_envs: int) -> float:
    """N environments with random actions in one process, reset automatically as in training."""
    import gymnasium as gym

    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync")
    envs.reset(seed=0)
    envs.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps // num_envs):
        envs.step(envs.action_space.sample())
    return steps // num_envs * num_envs / (time.perf_counter() - start)


def script_steps_per_second(root: Path, script: str, policy: str, env_id: str, steps: int, num_envs: int) -> float:
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(root / f"{script}_unimodal.py"), "--env-id", env_id, "--policy", policy]
        command += ["--total-timesteps", str(steps), "--eval-every", "0", "--final-eval-episodes", "1"]
        command += ["--num-envs", str(num_envs), "--num-steps", str(2048 // num_envs)]
        command += ["--output-dir", folder, "--run-name", "speed"]
        subprocess.run(command, check=True, capture_output=True, cwd=root)
        return json.loads((Path(folder) / "speed" / "summary.json").read_text())["steps_per_second"]


def library_worker(algorithm: str, env_id: str, steps: int, num_envs: int) -> float:
    """The library's PPO or TRPO with the settings of our defaults, timed over learn() only."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    env = VecNormalize(make_vec_env(env_id, n_envs=num_envs, seed=0), gamma=0.99)
    n_steps = 2048 // num_envs
    policy_kwargs = {"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": torch.nn.Tanh}
    if algorithm == "sb3-ppo":
        from stable_baselines3 import PPO

        model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=64, n_epochs=10, learning_rate=3e-4,
                    policy_kwargs=policy_kwargs, device="cpu", seed=0, verbose=0)  # fmt: skip
    else:
        from sb3_contrib import TRPO

        model = TRPO("MlpPolicy", env, n_steps=n_steps, batch_size=128, policy_kwargs=policy_kwargs,
                     device="cpu", seed=0, verbose=0)  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - start)


def library_steps_per_second(algorithm: str, env_id: str, steps: int, num_envs: int) -> float | None:
    command = [sys.executable, __file__, "--worker", algorithm, "--env-id", env_id, "--steps", str(steps)]
    command += ["--num-envs", str(num_envs)]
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
        print(library_worker(args.worker, args.env_id, args.steps, args.num_envs))
        return
    have_library = library_available()
    if not have_library:
        print(
            "stable-baselines3 / sb3-contrib not installed (pip install -r requirements-bench.txt): library columns skipped"
        )
    rows = []
    for env_id in args.env_ids:
        row = {"env": env_id, "raw": raw_steps_per_second(env_id, args.steps, args.num_envs)}
        sides = [("", ROOT)] + ([(" before", Path(args.baseline).resolve())] if args.baseline else [])
        for script in args.scripts:
            for policy in HEADS:
                rates = {}
                for _ in range(args.repeats):
                    for suffix, root in sides:  # before and after alternate: a drift of the machine hits both
                        name = f"{script} {policy}{suffix}"
                        rate = script_steps_per_second(root, script, policy, env_id, args.steps, args.num_envs)
                        rates.setdefault(name, []).append(rate)
                        print(f"{env_id} {name}: {rate:.0f} steps/s", flush=True)
                row |= {name: float(np.median(values)) for name, values in rates.items()}
        if have_library:
            for algorithm in ("sb3-ppo", "sb3-trpo"):
                row[algorithm] = library_steps_per_second(algorithm, env_id, args.steps, args.num_envs)
                print(f"{env_id} {algorithm}: {row[algorithm] or float('nan'):.0f} steps/s", flush=True)
        rows.append(row)

    columns = [key for key in rows[0] if key != "env"]
    print(
        f"\nsteps/s, {args.steps} steps, {args.num_envs} env(s) x {2048 // args.num_envs} steps per update, 1 torch thread, "
        f"median of {args.repeats} run(s) per script\n"
    )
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
                if args.baseline:
                    parts.append(f"{ours / row[f'{script} {policy} before']:.2f} x before")
                if script == "ppo" and policy == "unimodal":
                    parts.append(f"{ours / row['ppo gaussian']:.2f} x ppo gaussian")
                library = row.get(f"sb3-{script}")
                if library:
                    parts.append(f"{ours / library:.2f} x sb3-{script}")
                print(f"{row['env']} {script} {policy}: " + ", ".join(parts))


if __name__ == "__main__":
    main()
