"""acktr_unimodal.py: the K-FAC pieces against dense linear algebra, every head on a tiny
budget, resume, bad input, and (marked `learning`) a learning check."""

import contextlib
import copy
import re

import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import HEAD_TAGS, assert_one_line_error, run_script, tensorboard_scalars, train_in_process

import acktr_unimodal as acktr

TINY = dict(env_id="Hopper-v4", num_steps=64, total_timesteps=128, final_eval_episodes=1, eval_every=0)


def column_major_vec(matrix: torch.Tensor) -> torch.Tensor:
    return matrix.T.reshape(-1)


def random_psd(size: int, generator: torch.Generator) -> torch.Tensor:
    root = torch.randn(size, size + 3, dtype=torch.float64, generator=generator)
    return root @ root.T / (size + 3)


def small_agent(policy: str = "unimodal", **settings) -> acktr.Agent:
    args = acktr.Args(policy=policy, hidden_size=8, value_hidden_size=8, num_bins=5, **settings)
    return acktr.Agent(obs_dim=5, action_dim=2, args=args)


def actor_and_critic(agent: acktr.Agent, **settings) -> tuple[acktr.KFAC, acktr.KFAC]:
    return acktr.KFAC([agent.actor_torso, agent.head], **settings), acktr.KFAC([agent.critic], **settings)


def fisher_pass(agent: acktr.Agent, obs: torch.Tensor, *optimizers: acktr.KFAC) -> None:
    with contextlib.ExitStack() as stack:
        for optimizer in optimizers:
            stack.enter_context(optimizer.fisher_pass())
        # actor and critic are separate networks: each term reaches only its own layers
        (acktr.policy_fisher_loss(agent, obs) + acktr.value_fisher_loss(agent, obs)).backward()


def same(a, b) -> bool:
    """Exact equality of nested dicts, lists and tuples of tensors, arrays and numbers."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[key], b[key]) for key in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return bool(np.array_equal(a, b))


def kronecker_fisher(optimizer: acktr.KFAC, index: int, damping: float) -> torch.Tensor:
    factor_a, factor_g = optimizer.factors[index]
    fisher = torch.kron(factor_a, factor_g)
    return fisher + damping * torch.eye(fisher.shape[0], dtype=fisher.dtype)


def step_and_dense_kl(agent: acktr.Agent, optimizer: acktr.KFAC) -> tuple[dict, float]:
    """A Fisher pass and one step on a random policy-gradient loss; returns the step's info and
    0.5 d^T (A kron G + damping I) d of the actual parameter change d (identity block for log_std)."""
    obs = torch.randn(128, 5, dtype=torch.float64)
    fisher_pass(agent, obs, optimizer)
    agent.zero_grad()
    dist = agent.distribution(obs)
    (-(torch.randn(128, dtype=torch.float64) * dist.log_prob(dist.sample())).mean()).backward()
    before = [p.detach().clone() for p in optimizer.params]
    info = optimizer.step()
    deltas = [p.detach() - b for p, b in zip(optimizer.params, before, strict=True)]
    kl_of_step = 0.5 * (deltas[-1] ** 2).sum()
    for index in range(len(optimizer.layers)):
        delta = column_major_vec(torch.cat([deltas[2 * index], deltas[2 * index + 1][:, None]], 1))
        kl_of_step += 0.5 * delta @ kronecker_fisher(optimizer, index, optimizer.damping) @ delta
    return info, float(kl_of_step)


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
    g = out.detach() - noise_target  # each sample's gradient at the layer output
    torch.testing.assert_close(optimizer.factors[0][0], a.T @ a / 64)
    torch.testing.assert_close(optimizer.factors[0][1], g.T @ g / 64)
    layer.zero_grad()
    (layer(x) ** 2).mean().backward()
    grad = torch.cat([layer.weight.grad, layer.bias.grad[:, None]], 1)
    expected = torch.linalg.solve(kronecker_fisher(optimizer, 0, 1e-2), column_major_vec(grad))
    before = torch.cat([layer.weight.detach(), layer.bias.detach()[:, None]], 1).clone()
    info = optimizer.step()
    after = torch.cat([layer.weight.detach(), layer.bias.detach()[:, None]], 1)
    assert info["nu"] == 1.0  # kl_clip is huge: no scaling; momentum 0: the step is -lr V
    torch.testing.assert_close(column_major_vec(before - after) / 0.1, expected, rtol=1e-9, atol=1e-12)


def test_factors_change_only_in_the_fisher_pass():
    torch.manual_seed(0)
    agent = small_agent()
    actor, critic = actor_and_critic(agent, lr=0.1, kl_clip=1e-3, damping=1e-2)
    obs = torch.randn(32, 5)
    fisher_pass(agent, obs, actor, critic)
    snapshot = copy.deepcopy((actor.factors, critic.factors))
    assert len(snapshot[0]) == 3 and len(snapshot[1]) == 3  # two torso layers and the head; three critic layers
    for layer in actor.layers + critic.layers:  # no hook outlives the Fisher pass
        assert not layer._forward_hooks and not layer._forward_pre_hooks and not layer._backward_hooks

    with torch.no_grad():  # a rollout forward
        agent.distribution(obs).sample()
        agent.value(obs)
    agent.zero_grad()  # the ordinary loss backward, and the steps
    dist = agent.distribution(obs)
    loss = -(torch.randn(32) * dist.log_prob(dist.sample())).mean() + (agent.value(obs) ** 2).mean()
    loss.backward()
    actor.step()
    critic.step()
    assert same(snapshot, (actor.factors, critic.factors))

    fisher_pass(agent, torch.randn(32, 5), actor, critic)
    for old, new in zip(snapshot, (actor.factors, critic.factors), strict=True):
        assert all(
            not same(old_pair[i], new_pair[i]) for old_pair, new_pair in zip(old, new, strict=True) for i in (0, 1)
        )


@pytest.mark.parametrize("policy", ["gaussian", "discrete-gaussian"])
@pytest.mark.parametrize("lr", [1e-3, 0.1, 10.0])
def test_scaled_step_respects_the_trust_region(lr, policy):
    """After scaling, 0.5 lr^2 nu^2 sum <V, dW> (the quadratic KL the K-FAC Fisher predicts
    for the step, checked here against the dense damped Fisher) is at most kl_clip / 2."""
    torch.manual_seed(1)
    kl_clip = 1e-3
    agent = small_agent(policy).double()  # both: a Linear mean layer (K-FAC) and a log-std (plain gradient)
    optimizer = acktr.KFAC([agent.actor_torso, agent.head], lr=lr, kl_clip=kl_clip, damping=1e-2, momentum=0.0)
    assert [tuple(p.shape) for p in optimizer.other_params] == [(2,)]  # log_std: plain gradient
    info, kl_of_step = step_and_dense_kl(agent, optimizer)
    assert info["quadratic_kl"] <= kl_clip / 2 * (1 + 1e-9)
    assert lr**2 * info["nu"] ** 2 * info["gradient_dot"] <= kl_clip * (1 + 1e-9)
    # the same number from the actual parameter change and the dense (A kron G + damping I)
    assert kl_of_step == pytest.approx(info["quadratic_kl"], rel=1e-6)
    assert kl_of_step <= kl_clip
    if lr == 10.0:
        assert info["nu"] < 1.0 and info["quadratic_kl"] == pytest.approx(kl_clip / 2, rel=1e-9)


def test_trust_region_scale_and_step_size_rule():
    assert acktr.trust_region_scale(0.0, 0.1, 1e-3) == 1.0
    assert acktr.trust_region_scale(1e-6, 0.1, 1e-3) == 1.0
    assert acktr.trust_region_scale(4.0, 1.0, 1e-2) == pytest.approx(0.05)
    assert acktr.adapt_step_size(0.3, measured_kl=0.01, kl_target=0.002) == pytest.approx(0.2)
    assert acktr.adapt_step_size(0.2, measured_kl=0.0001, kl_target=0.002) == pytest.approx(0.3)
    assert acktr.adapt_step_size(0.2, measured_kl=0.002, kl_target=0.002) == 0.2
    assert acktr.adapt_step_size(0.9, measured_kl=0.0, kl_target=0.002) == 1.0  # kept in [1e-8, 1]
    assert acktr.adapt_step_size(1e-8, measured_kl=1.0, kl_target=0.002) == 1e-8


def test_logged_kl_is_that_of_the_applied_momentum_step():
    """With momentum the applied step is lr (1 - m) buffer, not lr nu V: the logged quadratic KL is
    0.5 d^T (F + damping I) d of the actual parameter change d (dense Fisher), at each of two steps.
    At the first step it is (1 - m)^2 = 1/100 of the trust region's bound for m = 0.9."""
    torch.manual_seed(2)
    agent = small_agent("gaussian").double()
    optimizer = acktr.KFAC([agent.actor_torso, agent.head], lr=10.0, kl_clip=1e-3, damping=1e-2, eigen_every=1)
    for step in range(2):
        info, kl_of_step = step_and_dense_kl(agent, optimizer)
        assert info["quadratic_kl"] == pytest.approx(kl_of_step, rel=1e-6)
        if step == 0:
            assert info["nu"] < 1 and info["quadratic_kl"] == pytest.approx(0.01 * 1e-3 / 2, rel=1e-6)


def test_cold_steps_are_plain_momentum_sgd():
    torch.manual_seed(0)
    layer = nn.Linear(4, 3).double()
    optimizer = acktr.KFAC([layer], lr=0.1, kl_clip=1e-9, damping=1e-2, momentum=0.9, cold_steps=1)
    x = torch.randn(16, 4, dtype=torch.float64)
    with optimizer.fisher_pass():
        (layer(x) ** 2).mean().backward()
    layer.zero_grad()
    (layer(x) ** 2).mean().backward()
    expected = layer.weight.detach() - 0.1 * (1 - 0.9) * layer.weight.grad
    assert optimizer.step()["nu"] == 1.0  # no trust region while cold, however small kl_clip
    torch.testing.assert_close(layer.weight.detach(), expected)
    layer.zero_grad()
    (layer(x) ** 2).mean().backward()
    assert optimizer.step()["nu"] < 1.0  # warm: preconditioned and inside the tiny trust region


def test_kfac_state_dict_round_trip():
    """A restored optimizer takes the very step the original takes."""
    torch.manual_seed(0)
    agent = small_agent(learn_tau=True)
    settings = dict(kl_clip=1e-3, damping=1e-2, eigen_every=2)
    optimizer = acktr.KFAC([agent.actor_torso, agent.head], lr=0.1, **settings)
    assert [tuple(p.shape) for p in optimizer.other_params] == [(2,)]  # rho of the learned tau
    for _ in range(2):  # the second pass updates the factors but not the eigenbases
        fisher_pass(agent, torch.randn(16, 5), optimizer)
        optimizer.step()
    restored = acktr.KFAC([agent.actor_torso, agent.head], lr=1.0, **settings)
    restored.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    assert restored.lr == 0.1 and restored.fisher_passes == 2
    start = copy.deepcopy(agent.state_dict())
    steps = []
    for kfac in (optimizer, restored):
        agent.load_state_dict(start)
        agent.zero_grad()
        agent.distribution(torch.ones(4, 5)).entropy().mean().backward()
        steps.append((kfac.step(), [p.detach().clone() for p in agent.parameters()]))
    assert steps[0][0] == steps[1][0]
    assert all(torch.equal(x, y) for x, y in zip(steps[0][1], steps[1][1], strict=True))


# ----------------------------------------------------------------------------- the script

ACKTR_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/explained_variance",
    "acktr/kl",
    "acktr/nu",
    "acktr/quadratic_kl",
    "acktr/value_nu",
    "acktr/value_quadratic_kl",
    "eval/episodic_return",
}
HEAD_RUNS = [dict(policy=policy) for policy in HEAD_TAGS]
HEAD_RUNS += [dict(policy="unimodal", unimodal_variant=v) for v in ("paper", "released")]
HEAD_RUNS += [dict(policy="unimodal", learn_tau=True)]


@pytest.mark.parametrize("head", HEAD_RUNS, ids=["-".join(str(v) for v in run.values()) for run in HEAD_RUNS])
def test_every_head_runs_and_logs(tmp_path, head):
    summary = train_in_process(acktr, tmp_path, **TINY, **head)
    assert summary["algorithm"] == "acktr" and summary["global_step"] == 128
    assert summary["args"]["policy"] == head["policy"]
    scalars = tensorboard_scalars(tmp_path / "run")
    missing = (ACKTR_TAGS | HEAD_TAGS[head["policy"]]) - set(scalars)
    assert not missing, missing
    assert [step for step, _ in scalars["acktr/nu"]] == [64, 128]
    assert all(0 < nu <= 1 for tag in ("acktr/nu", "acktr/value_nu") for _, nu in scalars[tag])


def test_resume_continues_from_the_saved_state(tmp_path, monkeypatch):
    """A run saved at step 128 and resumed with a bigger budget starts from the saved weights,
    normalizer, K-FAC factors and step size, and ends at its own budget."""
    train_in_process(acktr, tmp_path, **TINY, save_model=True)
    checkpoint_path = tmp_path / "run" / "checkpoint.pt"
    saved = torch.load(checkpoint_path, weights_only=False)
    assert saved["iteration"] == 2 and saved["global_step"] == 128

    seen = {}  # what the resumed run holds once restored, before its first update
    start_run, fisher_pass = acktr.start_run, acktr.KFAC.fisher_pass

    def spied_start_run(args, agent, normalizer, *rest):
        started = start_run(args, agent, normalizer, *rest)
        seen["agent"], seen["normalizer"] = copy.deepcopy((agent.state_dict(), normalizer.state_dict()))
        return started

    def first_fisher_pass(self):
        seen.setdefault("kfac", []).append(copy.deepcopy(self.state_dict()))
        return fisher_pass(self)

    monkeypatch.setattr(acktr, "start_run", spied_start_run)
    monkeypatch.setattr(acktr.KFAC, "fisher_pass", first_fisher_pass)
    settings = TINY | dict(total_timesteps=256, save_model=True, resume=str(checkpoint_path))
    summary = train_in_process(acktr, tmp_path, **settings)  # the same run folder: it continues in place

    assert same(seen["agent"], saved["agent"]) and same(seen["normalizer"], saved["normalizer"])
    assert same(seen["kfac"][:2], [saved["algorithm_state"]["actor"], saved["algorithm_state"]["critic"]])
    assert saved["algorithm_state"]["actor"]["lr"] != acktr.Args.learning_rate  # the adapted step size
    final = torch.load(checkpoint_path, weights_only=False)
    assert final["global_step"] == summary["global_step"] == 256 and final["iteration"] == 4
    assert final["algorithm_state"]["actor"]["fisher_passes"] == 4
    # one curve in the run folder (two event files, in any order)
    assert sorted(step for step, _ in tensorboard_scalars(tmp_path / "run")["acktr/nu"]) == [64, 128, 192, 256]


@pytest.mark.parametrize(
    ("settings", "fragment"),
    [
        (dict(kl_clip=0.0), "--kl-clip must be positive"),
        (dict(target_kl=-0.1), "--target-kl must be positive"),
        (dict(value_kl_clip=float("nan")), "--value-kl-clip must be a finite number"),
        (dict(damping=-1.0), "--damping must be positive"),
        (dict(learning_rate=0.0), "--learning-rate must be positive"),
        (dict(value_learning_rate=-0.1), "--value-learning-rate must be positive"),
        (dict(eigen_every=0), "--eigen-every must be positive"),
        (dict(stat_decay=1.0), "--stat-decay must lie in [0, 1)"),
        (dict(momentum=-0.5), "--momentum must lie in [0, 1)"),
        (dict(value_iterations=-1), "--value-iterations must not be negative"),
        (dict(num_bins=1), "--num-bins must be at least 2"),  # the shared checks run too
        (dict(total_timesteps=10), "must have at least 2 and at most --total-timesteps"),
        (dict(num_steps=1, total_timesteps=1), "a rollout (1 steps) must have at least 2"),  # no spread to normalize by
        (dict(hidden_size=10_000), "--hidden-size must be positive and at most 4096"),
        (dict(env_id="Walker2d-v3"), "use Walker2d-v4"),
    ],
)
def test_bad_settings_give_a_usage_error(tmp_path, settings, fragment):
    args = acktr.Args(**(TINY | dict(output_dir=str(tmp_path)) | settings))
    with pytest.raises(acktr.UsageError, match=re.escape(fragment)):
        acktr.train(args)
    assert not list(tmp_path.iterdir())  # rejected before anything was made


def test_the_command_line_prints_one_line_and_exits_2():
    result = run_script("acktr_unimodal.py", "--stat-decay", "1.5", check=False)
    assert_one_line_error(result, "--stat-decay must lie in [0, 1) (got 1.5)")


def test_args_match_ppo():
    import ppo_unimodal as ppo

    assert set(ppo.Args.__dataclass_fields__) - set(acktr.Args.__dataclass_fields__) <= {
        "learning_rate", "anneal_lr", "num_minibatches", "update_epochs", "clip_coef", "clip_vloss",
        "vf_coef", "max_grad_norm", "target_kl",
    }  # fmt: skip
    assert acktr.ALGORITHM == "acktr"


# ----------------------------------------------------------------------------- learning


@pytest.mark.learning
def test_unimodal_learns_inverted_pendulum(tmp_path):
    """A random policy scores under 10; with the defaults the deterministic policy must reach 500 in
    100k steps."""
    summary = train_in_process(acktr, tmp_path, env_id="InvertedPendulum-v4", seed=1, total_timesteps=100_000,
                               eval_every=0, policy="unimodal")  # fmt: skip
    assert summary["final_eval_mean"] >= 500, summary["final_eval_returns"]
