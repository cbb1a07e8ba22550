"""Shared test helpers: run a project script as a user would, in a subprocess."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run_script(script: str, *cli_args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    """Run `python <script> <cli_args>` from the project root and return the finished process.
    With check, a non-zero exit fails the test and shows the script's stderr."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    result = subprocess.run(
        [sys.executable, str(ROOT / script), *cli_args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and result.returncode != 0:
        pytest.fail(f"{script} {' '.join(cli_args)} exited {result.returncode}:\n{result.stderr[-3000:]}")
    return result


def tensorboard_tags(run_dir: Path) -> set[str]:
    """The scalar tags written to the TensorBoard event files of a run folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir))
    accumulator.Reload()
    return set(accumulator.Tags()["scalars"])
