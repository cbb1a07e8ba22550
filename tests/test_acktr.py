"""Tests of acktr_unimodal.py: the K-FAC pieces against dense linear algebra first (fast),
then end-to-end runs of the script (subprocess), then one learning check (slow)."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "acktr_unimodal.py"
sys.path.insert(0, str(ROOT))
import acktr_unimodal as acktr  # noqa: E402


def run_acktr(tmp_path: Path, *cli_args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the script in a subprocess with one torch thread, its runs under tmp_path."""
    command = [sys.executable, str(SCRIPT), "--output-dir", str(tmp_path / "runs"), *cli_args]
    environment = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=timeout, env=environment)


def column_major_vec(matrix: torch.Tensor) -> torch.Tensor:
    return matrix.T.reshape(-1)


def random_psd(size: int, generator: torch.Generator) -> torch.Tensor:
    root = torch.randn(size, size + 3, dtype=torch.float64, generator=generator)
    return root @ root.T / (size + 3)


def small_agent_args(policy: str = "unimodal", **overrides) -> acktr.Args:
    return acktr.Args(policy=policy, hidden_size=8, value_hidden_size=8, num_bins=5, **overrides)


# ----------------------------------------------------------------------------- K-FAC math


def test_precondition_equals_dense_kronecker_solve():
    generator = torch.Generator().manual_seed(0)
    out_features, in_features, damping = 3, 4, 1e-2
    factor_a, factor_g = random_psd(in_features + 1, generator), random_psd(out_features, generator)
    grad = torch.randn(out_features, in_features + 1, dtype=torch.float64, generator=generator)
    direction = acktr.kronecker_precondition(grad, acktr.eigen(factor_a), acktr.eigen(factor_g), damping)
    dense = torch.kron(factor_a, factor_g) + damping * torch.eye((in_features + 1) * out_features, dtype=torch.float64)
    expected = torch.linalg.solve(dense, column_major_vec(grad))
    torch.testing.assert_close(column_major_vec(direction), expected, rtol=1e-10, atol=1e-12)


def test_kfac_step_of_one_linear_layer_equals_dense_solve():
    """The whole path: hooks, factors (ones column for the bias), eigenbases, step."""
    torch.manual_seed(0)
    layer = nn.Linear(4, 3).double()
    optimizer = acktr.KFAC([layer], lr=0.1, kl_clip=1e9, damping=1e-2, momentum=0.0, eigen_every=1)
    x = torch.randn(64, 4, dtype=torch.float64)
    with optimizer.fisher_pass():
        out = layer(x)
        noise_target = (out + torch.randn_like(out)).detach()
        (0.5 * ((out - noise_target) ** 2).sum(-1)).mean().backward()
    # the factors are the batch means of a a^T (a with a ones column) and g g^T
    a = torch.cat([x, torch.ones(64, 1, dtype=torch.float64)], 1)
    torch.testing.assert_close(optimizer.factor_a[0], a.T @ a / 64)
    layer.zero_grad()
    (layer(x) ** 2).mean().backward()
    grad = torch.cat([layer.weight.grad, layer.bias.grad[:, None]], 1)
    dense = torch.kron(optimizer.factor_a[0], optimizer.factor_g[0]) + 1e-2 * torch.eye(15, dtype=torch.float64)
    expected = torch.linalg.solve(dense, column_major_vec(grad))
    weight_direction, bias_direction = optimizer.natural_gradient()
    direction = torch.cat([weight_direction, bias_direction[:, None]], 1)
    torch.testing.assert_close(column_major_vec(direction), expected, rtol=1e-9, atol=1e-12)

    before = torch.cat([layer.weight.detach(), layer.bias.detach()[:, None]], 1).clone()
    info = optimizer.step()
    after = torch.cat([layer.weight.detach(), layer.bias.detach()[:, None]], 1)
    assert info["nu"] == 1.0  # kl_clip is huge: no scaling; momentum 0: the step is -lr V
    torch.testing.assert_close(after, before - 0.1 * direction, rtol=1e-9, atol=1e-12)


def test_factors_change_only_in_the_fisher_pass():
    torch.manual_seed(0)
    agent = acktr.Agent(obs_dim=5, action_dim=2, args=small_agent_args())
    actor = acktr.KFAC(acktr.actor_modules(agent), lr=0.1, kl_clip=1e-3, damping=1e-2)
    critic = acktr.KFAC([agent.critic], lr=0.1, kl_clip=1e-3, damping=1e-2)
    obs = torch.randn(32, 5)
    with acktr.fisher_pass(actor, critic):
        acktr.fisher_loss(agent, obs).backward()
    snapshot = copy.deepcopy((actor.factor_a, actor.factor_g, critic.factor_a, critic.factor_g))
    assert all(f is not None for factors in snapshot for f in factors)
    for layer in actor.layers + critic.layers:  # no hook outlives the Fisher pass
        assert not layer._forward_pre_hooks and not layer._backward_hooks

    with torch.no_grad():  # a rollout forward
        agent.distribution(obs).sample()
        agent.value(obs)
    agent.zero_grad()  # the ordinary loss backward
    dist = agent.distribution(obs)
    loss = -(torch.randn(32) * dist.log_prob(dist.sample())).mean() + (agent.value(obs) ** 2).mean()
    loss.backward()
    actor.step()
    critic.step()
    unchanged = (actor.factor_a, actor.factor_g, critic.factor_a, critic.factor_g)
    for old, new in zip(snapshot, unchanged, strict=True):
        for old_factor, new_factor in zip(old, new, strict=True):
            assert torch.equal(old_factor, new_factor)

    with acktr.fisher_pass(actor, critic):
        acktr.fisher_loss(agent, torch.randn(32, 5)).backward()
    for old, new in zip(snapshot, (actor.factor_a, actor.factor_g, critic.factor_a, critic.factor_g), strict=True):
        assert all(not torch.equal(o, n) for o, n in zip(old, new, strict=True))


@pytest.mark.parametrize("lr", [1e-3, 0.1, 10.0])
def test_scaled_step_respects_the_trust_region(lr):
    """After scaling, 0.5 lr^2 nu^2 sum <V, dW> (the quadratic KL the K-FAC Fisher predicts
    for the step, checked here against the dense damped Fisher) is at most kl_clip."""
    torch.manual_seed(1)
    kl_clip = 1e-3
    agent = acktr.Agent(obs_dim=5, action_dim=2, args=small_agent_args("gaussian")).double()
    optimizer = acktr.KFAC(acktr.actor_modules(agent), lr=lr, kl_clip=kl_clip, damping=1e-2, momentum=0.0)
    assert [tuple(p.shape) for p in optimizer.other_params] == [(2,)]  # log_std: plain gradient
    obs = torch.randn(128, 5, dtype=torch.float64)
    with optimizer.fisher_pass():
        acktr.fisher_loss(agent, obs).backward()
    agent.zero_grad()
    dist = agent.distribution(obs)
    (-(torch.randn(128, dtype=torch.float64) * dist.log_prob(dist.sample())).mean()).backward()
    before = [p.detach().clone() for p in optimizer.params]
    info = optimizer.step()
    assert info["quadratic_kl"] <= kl_clip / 2 * (1 + 1e-9)
    assert lr**2 * info["nu"] ** 2 * info["gradient_dot"] <= kl_clip * (1 + 1e-9)
    # the same number from the actual parameter change and the dense (A kron G + damping I)
    kl_of_step = 0.0
    deltas = [p.detach() - b for p, b in zip(optimizer.params, before, strict=True)]
    for index in range(len(optimizer.layers)):
        delta = torch.cat([deltas[2 * index], deltas[2 * index + 1][:, None]], 1)
        fisher = torch.kron(optimizer.factor_a[index], optimizer.factor_g[index])
        fisher = fisher + 1e-2 * torch.eye(fisher.shape[0], dtype=torch.float64)
        kl_of_step += 0.5 * column_major_vec(delta) @ fisher @ column_major_vec(delta)
    kl_of_step += 0.5 * (deltas[-1] ** 2).sum()  # identity block of log_std
    assert float(kl_of_step) == pytest.approx(info["quadratic_kl"], rel=1e-6)
    assert float(kl_of_step) <= kl_clip
    if lr == 10.0:
        assert info["nu"] < 1.0 and info["quadratic_kl"] == pytest.approx(kl_clip / 2, rel=1e-9)


def test_trust_region_scale_and_step_size_rule():
    assert acktr.trust_region_scale(0.0, 0.1, 1e-3) == 1.0
    assert acktr.trust_region_scale(1e-6, 0.1, 1e-3) == 1.0
    assert acktr.trust_region_scale(4.0, 1.0, 1e-2) == pytest.approx(0.05)
    assert acktr.adapt_step_size(0.3, measured_kl=0.01, kl_target=0.002) == pytest.approx(0.2)
    assert acktr.adapt_step_size(0.2, measured_kl=0.0001, kl_target=0.002) == pytest.approx(0.3)
    assert acktr.adapt_step_size(0.2, measured_kl=0.002, kl_target=0.002) == 0.2


def test_kfac_state_dict_round_trip():
    torch.manual_seed(0)
    agent = acktr.Agent(obs_dim=5, action_dim=2, args=small_agent_args(learn_tau=True))
    optimizer = acktr.KFAC(acktr.actor_modules(agent), lr=0.1, kl_clip=1e-3, damping=1e-2)
    assert [tuple(p.shape) for p in optimizer.other_params] == [(2,)]  # rho of the learned tau
    with optimizer.fisher_pass():
        acktr.fisher_loss(agent, torch.randn(16, 5)).backward()
    optimizer.step()
    restored = acktr.KFAC(acktr.actor_modules(agent), lr=1.0, kl_clip=1e-3, damping=1e-2)
    restored.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    assert restored.lr == 0.1 and restored.fisher_passes == 1
    for key in ("factor_a", "factor_g", "momentum_buffers"):
        for a, b in zip(getattr(optimizer, key), getattr(restored, key), strict=True):
            assert torch.equal(a, b)


# ----------------------------------------------------------------------------- the script

HEAD_CASES = [
    ("gaussian",),
    ("gaussian-tanh",),
    ("beta",),
    ("gibbs",),
    ("ordinal",),
    ("unimodal",),
    ("unimodal", "--unimodal-variant", "paper"),
    ("unimodal", "--unimodal-variant", "released"),
    ("unimodal", "--learn-tau"),
]


@pytest.mark.parametrize("case", HEAD_CASES, ids=["-".join(case).replace("--", "") for case in HEAD_CASES])
def test_every_head_runs_a_tiny_budget(tmp_path, case):
    policy, *extra = case
    result = run_acktr(
        tmp_path,
        "--env-id", "Hopper-v4", "--policy", policy, *extra,
        "--num-steps", "64", "--total-timesteps", "128", "--final-eval-episodes", "1", "--run-name", "tiny",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    run_dir = tmp_path / "runs" / "tiny"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algorithm"] == "acktr" and summary["global_step"] == 128
    assert summary["args"]["policy"] == policy
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert "iter     2/2" in result.stdout


def test_resume_continues_exactly(tmp_path):
    common = ["--env-id", "Hopper-v4", "--num-steps", "64", "--final-eval-episodes", "1", "--save-model"]
    common += ["--save-every", "1", "--eigen-every", "1"]
    straight = run_acktr(tmp_path, *common, "--total-timesteps", "192", "--run-name", "straight")
    first = run_acktr(tmp_path, *common, "--total-timesteps", "64", "--run-name", "split")
    assert straight.returncode == 0 and first.returncode == 0, straight.stderr[-2000:] + first.stderr[-2000:]
    split_checkpoint = tmp_path / "runs" / "split" / "checkpoint.pt"
    resumed = run_acktr(tmp_path, *common, "--total-timesteps", "192", "--resume", str(split_checkpoint))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resumed from" in resumed.stdout
    a = torch.load(tmp_path / "runs" / "straight" / "checkpoint.pt", weights_only=False)
    b = torch.load(split_checkpoint, weights_only=False)
    assert a["iteration"] == b["iteration"] == 3
    for key in a["agent"]:
        assert torch.equal(a["agent"][key], b["agent"][key]), key
    for part in ("actor", "critic"):
        assert a["algorithm_state"][part]["lr"] == b["algorithm_state"][part]["lr"]
        for x, y in zip(a["algorithm_state"][part]["factor_g"], b["algorithm_state"][part]["factor_g"], strict=True):
            assert torch.equal(x, y)


def test_ctrl_c_saves_a_checkpoint_that_resumes(tmp_path):
    command = [sys.executable, str(SCRIPT), "--output-dir", str(tmp_path / "runs"), "--run-name", "stopped"]
    command += ["--env-id", "Hopper-v4", "--num-steps", "64", "--total-timesteps", "64000"]
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in process.stdout:  # wait for the first finished iteration, then press Ctrl-C
        if line.startswith("iter"):
            process.send_signal(signal.SIGINT)
            break
    stdout, _ = process.communicate(timeout=120)
    assert process.returncode == 130
    checkpoint = tmp_path / "runs" / "stopped" / "checkpoint.pt"
    assert checkpoint.is_file() and f"--resume {checkpoint}" in stdout
    state = torch.load(checkpoint, weights_only=False)
    assert state["algorithm"] == "acktr" and state["algorithm_state"]["actor"]["factor_a"][0] is not None


@pytest.mark.parametrize(
    "cli_args",
    [
        ("--num-bins", "1"),
        ("--kl-clip", "0"),
        ("--damping", "-1"),
        ("--stat-decay", "1"),
        ("--policy", "gaussian", "--tau", "2"),
        ("--env-id", "NoSuchEnv-v0"),
        ("--env-id", "CartPole-v1"),
        ("--num-steps", "64", "--total-timesteps", "10"),
        ("--resume", "missing.pt"),
    ],
)
def test_bad_input_gives_one_line_error(tmp_path, cli_args):
    result = run_acktr(tmp_path, "--num-steps", "64", "--total-timesteps", "128", *cli_args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and sum(line.startswith("error") for line in lines) == 1, result.stderr


def test_import_is_light_and_args_match_ppo():
    import ppo_unimodal as ppo

    shared = SimpleNamespace(**{f: None for f in ppo.Args.__dataclass_fields__})
    assert set(vars(shared)) - set(acktr.Args.__dataclass_fields__) <= {
        "learning_rate", "anneal_lr", "num_minibatches", "update_epochs", "clip_coef", "clip_vloss",
        "vf_coef", "max_grad_norm", "target_kl",
    }  # fmt: skip
    assert acktr.ALGORITHM == "acktr"


# ----------------------------------------------------------------------------- learning


LEARNING_SETTINGS = (
    "--env-id", "InvertedPendulum-v4", "--seed", "1", "--total-timesteps", "100000",
    "--num-steps", "1000", "--kl-clip", "0.02", "--eval-every", "0",
)  # fmt: skip


@pytest.mark.learning
def test_unimodal_learns_inverted_pendulum(tmp_path):
    result = run_acktr(
        tmp_path,
        *LEARNING_SETTINGS,
        "--policy", "unimodal", "--run-name", "learn",
        timeout=1200,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((tmp_path / "runs" / "learn" / "summary.json").read_text())
    assert summary["final_eval_mean"] >= 500, summary["final_eval_returns"]
