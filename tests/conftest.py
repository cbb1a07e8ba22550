"""Shared test helpers: train in this process (quick), or run a script as a user would."""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
torch.set_num_threads(1)  # these networks are tiny; more threads only slow them down here
warnings.filterwarnings("ignore", message=".*is out of date.*")  # the v4 ids are the paper's

# the head diagnostics every training script logs, per head
HEAD_TAGS = {
    "gaussian": {"head/std"},
    "gaussian-tanh": {"head/std"},
    "beta": {"head/concentration"},
    "gibbs": {"head/tau", "head/modal_mass", "head/end_bin_mode_share", "head/end_bin_mode_share_max"},
    "ordinal": {"head/modal_mass", "head/end_bin_mode_share", "head/end_bin_mode_share_max"},
    "unimodal": {"head/tau", "head/poisson_rate", "head/modal_mass", "head/end_bin_mode_share"},
    "discrete-gaussian": {"head/std", "head/modal_mass", "head/end_bin_mode_share", "head/end_bin_mode_share_max"},
}


def train_in_process(module, output_dir: Path, run_name: str = "run", **settings) -> dict:
    """module.train(module.Args(...)) with its runs under output_dir; returns summary.json."""
    args = module.Args(output_dir=str(output_dir), run_name=run_name, **settings)
    module.train(args)
    return json.loads((output_dir / run_name / "summary.json").read_text())


def run_script(script: str, *cli_args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    """Run `python <script> <cli_args>` from the project root and return the finished process.
    With check, a non-zero exit fails the test and shows the script's stderr."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    result = subprocess.run(
        [sys.executable, str(ROOT / script), *cli_args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    if check and result.returncode != 0:
        pytest.fail(f"{script} {' '.join(cli_args)} exited {result.returncode}:\n{result.stderr[-3000:]}")
    return result


def assert_one_line_error(result: subprocess.CompletedProcess, fragment: str, status: int = 2) -> None:
    # Python warnings (e.g. Gymnasium's note that v4 ids are out of date) are not errors
    lines = [line for line in result.stderr.splitlines() if line.strip() and "Warning" not in line and "logger." not in line]  # fmt: skip
    assert result.returncode == status, result.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], result.stderr


def tensorboard_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of a run folder's TensorBoard files, as (step, value) pairs."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir))
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
