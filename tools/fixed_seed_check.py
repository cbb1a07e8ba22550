"""Fixed-seed fingerprint of every head in every training script: a change that should move no
number (a refactor, a new option that defaults to off) leaves this output the same, digit for digit.

Each run is 2 iterations on Hopper-v4 with seed 1 and the script's defaults otherwise (fewer steps
per rollout); the line is its final deterministic evaluation return and a hash of the trained
network's parameters.

Usage:
    python tools/fixed_seed_check.py > before.txt   # then, after the change:
    python tools/fixed_seed_check.py | diff before.txt -
"""

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
HEADS = ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal", "discrete-gaussian")
STEPS_PER_ROLLOUT = 256


def fingerprint(script: str, policy: str, folder: Path) -> str:
    command = [sys.executable, str(ROOT / script), "--policy", policy, "--seed", "1", "--env-id", "Hopper-v4"]
    command += ["--num-steps", str(STEPS_PER_ROLLOUT), "--total-timesteps", str(2 * STEPS_PER_ROLLOUT)]
    command += ["--final-eval-episodes", "2", "--save-model", "--output-dir", str(folder), "--run-name", policy]
    if script == "ppo_unimodal.py":
        command += ["--num-minibatches", "4"]
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True)
    summary = json.loads((folder / policy / "summary.json").read_text())
    agent = torch.load(folder / policy / "checkpoint.pt", weights_only=False)["agent"]
    digest = hashlib.sha256(b"".join(tensor.numpy().tobytes() for tensor in agent.values())).hexdigest()[:16]
    return f"{script} {policy}: final return {summary['final_eval_mean']!r}, parameters {digest}"


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as folder:
        for script in ("ppo_unimodal.py", "trpo_unimodal.py", "acktr_unimodal.py"):
            for policy in HEADS:
                print(fingerprint(script, policy, Path(folder) / script[:-3]), flush=True)
