"""ppo_unimodal.py end to end: every head on a tiny budget, determinism, exact resume,
clear errors for bad input, and (marked `learning`) a learning check."""

import json
import signal
import subprocess
import sys

import pytest
import torch
from conftest import ROOT, run_script, tensorboard_tags

SCRIPT = "ppo_unimodal.py"
TINY = ("--env-id", "Hopper-v4", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "2")
TINY += ("--total-timesteps", "128", "--eval-every", "1", "--eval-episodes", "1", "--final-eval-episodes", "2")
PPO_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/old_approx_kl",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
    "eval/episodic_return",
}
HEAD_TAGS = {
    "gaussian": {"head/std"},
    "gaussian-tanh": {"head/std"},
    "beta": {"head/concentration"},
    "gibbs": {"head/tau", "head/modal_mass", "head/end_bin_mode_share", "head/end_bin_mode_share_max"},
    "ordinal": {"head/modal_mass", "head/end_bin_mode_share", "head/end_bin_mode_share_max"},
    "unimodal": {"head/tau", "head/poisson_rate", "head/modal_mass", "head/end_bin_mode_share"},
}
HEAD_RUNS = [(policy, "poisson") for policy in HEAD_TAGS]
HEAD_RUNS += [("unimodal", "paper"), ("unimodal", "released")]


def load_state(path):
    return torch.load(path, map_location="cpu", weights_only=False)


@pytest.mark.parametrize(("policy", "variant"), HEAD_RUNS, ids=[f"{p}-{v}" for p, v in HEAD_RUNS])
def test_every_head_runs_and_logs(tmp_path, policy, variant):
    run_script(
        SCRIPT,
        *TINY,
        "--policy",
        policy,
        "--unimodal-variant",
        variant,
        "--output-dir",
        str(tmp_path),
        "--run-name",
        "run",
    )
    run_dir = tmp_path / "run"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["global_step"] == 128
    assert len(summary["final_eval_returns"]) == 2
    assert summary["args"]["policy"] == policy and summary["steps_per_second"] > 0
    missing = (PPO_TAGS | HEAD_TAGS[policy]) - tensorboard_tags(run_dir)
    assert not missing, missing


def test_same_seed_same_run(tmp_path):
    for name in ("a", "b"):
        run_script(SCRIPT, *TINY, "--save-model", "--output-dir", str(tmp_path), "--run-name", name)
    a, b = (json.loads((tmp_path / name / "summary.json").read_text()) for name in ("a", "b"))
    assert a["final_eval_returns"] == b["final_eval_returns"]
    state_a, state_b = (load_state(tmp_path / name / "checkpoint.pt")["agent"] for name in ("a", "b"))
    assert all(torch.equal(state_a[key], state_b[key]) for key in state_a)
    run_script(SCRIPT, *TINY, "--seed", "2", "--save-model", "--output-dir", str(tmp_path), "--run-name", "c")
    state_c = load_state(tmp_path / "c" / "checkpoint.pt")["agent"]
    assert not all(torch.equal(state_a[key], state_c[key]) for key in state_a)


def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path):
    """Ctrl-C stops at the end of the running iteration and saves; --resume continues it, and
    the result is bit-identical to a run that was never stopped."""
    budget = ("--env-id", "Hopper-v4", "--num-steps", "512", "--num-minibatches", "4", "--update-epochs", "2")
    budget += ("--total-timesteps", "4096", "--eval-every", "3", "--eval-episodes", "1", "--final-eval-episodes", "2")
    run_script(SCRIPT, *budget, "--save-model", "--output-dir", str(tmp_path), "--run-name", "whole")

    command = [sys.executable, str(ROOT / SCRIPT), *budget, "--output-dir", str(tmp_path), "--run-name", "split"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in process.stdout:
        if line.startswith("iter"):
            process.send_signal(signal.SIGINT)
            break
    output = process.stdout.read()
    assert process.wait(timeout=300) == 130, output
    assert "saved" in output
    checkpoint = tmp_path / "split" / "checkpoint.pt"
    stopped_at = load_state(checkpoint)["iteration"]
    assert 1 <= stopped_at < 8
    run_script(SCRIPT, *budget, "--save-model", "--resume", str(checkpoint))

    whole, split = load_state(tmp_path / "whole" / "checkpoint.pt"), load_state(checkpoint)
    assert whole["global_step"] == split["global_step"] == 4096
    for part in ("agent", "algorithm_state"):
        whole_tensors, split_tensors = list(_tensors(whole[part])), list(_tensors(split[part]))
        assert len(whole_tensors) == len(split_tensors)
        assert all(torch.equal(x, y) for x, y in zip(whole_tensors, split_tensors, strict=True)), part
    summaries = [json.loads((tmp_path / name / "summary.json").read_text()) for name in ("whole", "split")]
    assert summaries[0]["final_eval_returns"] == summaries[1]["final_eval_returns"]


def _tensors(tree):
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for key in sorted(tree, key=str):
            yield from _tensors(tree[key])
    elif isinstance(tree, list | tuple):
        for item in tree:
            yield from _tensors(item)


def test_eval_checkpoint_only_evaluates(tmp_path):
    run_script(SCRIPT, *TINY, "--save-model", "--output-dir", str(tmp_path), "--run-name", "run")
    result = run_script(
        SCRIPT, "--eval-checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--final-eval-episodes", "2"
    )
    assert "eval return" in result.stdout and "over 2 episodes" in result.stdout


def assert_one_line_error(result, *fragments):
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    # Python warnings (e.g. Gymnasium's note that v4 ids are out of date) are not errors
    lines = [
        line for line in result.stderr.splitlines() if line.strip() and "Warning" not in line and "logger." not in line
    ]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.parametrize(
    ("cli_args", "fragment"),
    [
        (("--env-id", "CartPole-v1"), "only Box is supported"),
        (("--env-id", "NoSuchEnv-v0"), "cannot make environment"),
        (("--num-bins", "1"), "--num-bins must be at least 2"),
        (("--tau", "0"), "--tau must be positive"),
        (("--learn-tau", "--tau-min", "3", "--tau-max", "2"), "must be below --tau-max"),
        (("--resume", "/nonexistent/checkpoint.pt"), "does not exist"),
        (("--eval-checkpoint", "/nonexistent/checkpoint.pt"), "does not exist"),
    ],
)
def test_bad_input_gives_one_line_error(tmp_path, cli_args, fragment):
    result = run_script(SCRIPT, *TINY, "--output-dir", str(tmp_path), *cli_args, check=False)
    assert_one_line_error(result, fragment)


def test_unreadable_and_mismatched_checkpoints(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    assert_one_line_error(run_script(SCRIPT, *TINY, "--resume", str(garbage), check=False), "cannot read checkpoint")
    run_script(SCRIPT, *TINY, "--policy", "gaussian", "--save-model", "--output-dir", str(tmp_path), "--run-name", "g")
    result = run_script(
        SCRIPT, *TINY, "--policy", "unimodal", "--resume", str(tmp_path / "g" / "checkpoint.pt"), check=False
    )
    assert_one_line_error(result, "other settings", "--policy gaussian")


def test_non_finite_loss_stops_and_keeps_the_checkpoint(tmp_path):
    run_script(SCRIPT, *TINY, "--save-model", "--output-dir", str(tmp_path), "--run-name", "run")
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    before = checkpoint.read_bytes()
    longer = [arg if arg != "128" else "384" for arg in TINY]
    result = run_script(
        SCRIPT,
        *longer,
        "--save-model",
        "--save-every",
        "1",
        "--learning-rate",
        "1e30",
        "--resume",
        str(checkpoint),
        check=False,
    )
    assert_one_line_error(result, "non-finite", "at iteration 3")
    assert result.returncode == 1
    assert checkpoint.read_bytes() == before


@pytest.mark.learning
@pytest.mark.parametrize("policy", ["unimodal", "gaussian"])
def test_learns_inverted_pendulum(tmp_path, policy):
    """A random policy scores under 10; the deterministic policy must reach 500 in 50k steps."""
    run_script(SCRIPT, "--env-id", "InvertedPendulum-v4", "--policy", policy, "--total-timesteps", "50000",
               "--eval-every", "0", "--output-dir", str(tmp_path), "--run-name", "run")  # fmt: skip
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["final_eval_mean"] >= 500, summary["final_eval_returns"]
