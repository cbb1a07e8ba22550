"""variance_bandit.py: its exact variance against brute force and Monte Carlo, the zero mean
gradient of a constant reward, the gaussian reference's growth as sigma shrinks, and a
--quick run end to end. Small networks and few initializations keep the file fast."""

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch
from conftest import run_script, tensorboard_tags

import variance_bandit as vb

# small networks: the identities checked here do not depend on the width
SMALL = vb.Args(num_inits=2, hidden_size=32, obs_dim=5, train_steps=(), mc_inits=2, mc_samples=20_000)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def per_action_grams(policy: vb.BanditPolicy, samples: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """Brute force: one autograd.grad per action, the full score vectors, their Gram matrices."""
    log_probs = policy(samples)
    rows = {group: [] for group in vb.PARAMETER_GROUPS}
    named = [(name, value) for name, value in policy.named_parameters() if vb.parameter_group(name)]
    for log_prob in log_probs:
        gradients = torch.autograd.grad(log_prob, [value for _, value in named], retain_graph=True)
        for group in vb.PARAMETER_GROUPS:
            parts = [
                g.flatten() for (name, _), g in zip(named, gradients, strict=True) if vb.parameter_group(name) == group
            ]
            rows[group].append(torch.cat(parts))
    return {group: torch.stack(r) @ torch.stack(r).T for group, r in rows.items()}


@pytest.mark.parametrize("head", vb.HEAD_LABELS)
def test_gram_matrices_match_per_action_autograd(head):
    """score_grams' Linear-layer identity (no score vectors formed) equals brute force."""
    state = vb.fixed_state(SMALL)
    policies = vb.make_policies(vb.head_settings(head, 7, SMALL), range(3, 5), state)
    log_probs, grams = vb.score_grams(policies[0], vb.stacked_actor_parameters(policies))
    for index, policy in enumerate(policies):
        expected = per_action_grams(policy, None)
        torch.testing.assert_close(log_probs[index], policy(None).detach(), rtol=1e-12, atol=1e-12)
        for group in vb.PARAMETER_GROUPS:
            torch.testing.assert_close(grams[group][index], expected[group], rtol=1e-9, atol=1e-14)


def test_gaussian_gram_matrices_match_per_sample_autograd():
    state = vb.fixed_state(SMALL)
    policies = vb.make_policies(vb.HeadSettings("gaussian", 2, hidden_size=32), range(2), state)
    samples = torch.tensor([-1.3, -0.2, 0.0, 0.4, 2.5], dtype=torch.float64).view(1, -1, 1, 1).expand(2, -1, -1, -1)
    _, grams = vb.score_grams(policies[0], vb.stacked_actor_parameters(policies), samples)
    for index, policy in enumerate(policies):
        expected = per_action_grams(policy, samples[index])
        for group in vb.PARAMETER_GROUPS:
            torch.testing.assert_close(grams[group][index], expected[group], rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("head", vb.HEAD_LABELS)
@pytest.mark.parametrize("num_bins", [5, 11])
def test_exact_variance_matches_monte_carlo(head, num_bins):
    """Sampled bins, ordinary backward passes: within 4 standard errors (seeded)."""
    results, checks = vb.discrete_head_study(head, num_bins, SMALL, vb.fixed_state(SMALL))
    assert len(checks) == 2 * SMALL.mc_inits
    informative = [check for check in checks if check["standard_error"] > 0]
    assert informative, "every Monte-Carlo sample fell in one bin: no check"
    for check in informative:
        assert abs(check["z"]) < 4, check
        assert check["standard_error"] < 0.1 * check["exact"], check  # a check that can fail


def test_gaussian_exact_variance_matches_monte_carlo():
    args = dataclasses.replace(SMALL, gaussian_mc_samples=20_000)
    for sigma in (1.0, 0.1):
        _, checks = vb.gaussian_study(sigma, args, vb.fixed_state(args))
        for check in checks:
            assert abs(check["z"]) < 4, check
            assert check["standard_error"] < 0.2 * check["exact"], check


@pytest.mark.parametrize("head", vb.HEAD_LABELS)
def test_constant_reward_has_zero_mean_gradient(head):
    """E g = R sum_j p_j grad log p_j = R grad sum_j p_j = 0, to float64 precision."""
    args = dataclasses.replace(SMALL, mc_inits=0)
    state = vb.fixed_state(args)
    results, _ = vb.discrete_head_study(head, 9, args, state)
    constant = results["constant_init"]
    assert (constant["tr_var"] > 0).all()
    assert (constant["mean_sq"].abs() <= 1e-12 * constant["tr_var"]).all()  # the quadratic form's rounding
    # and E g itself, by autograd, against the size of one estimate
    policy = vb.make_policies(vb.head_settings(head, 9, args), range(args.seed, args.seed + 1), state)[0]
    log_probs = policy(None)
    parameters = [value for name, value in policy.named_parameters() if vb.parameter_group(name)]
    mean_gradient = torch.autograd.grad((log_probs.exp().detach() * args.constant_reward * log_probs).sum(), parameters)
    norm = math.sqrt(sum((g**2).sum().item() for g in mean_gradient))
    assert norm <= 1e-12 * math.sqrt(constant["tr_var"][0].item())


def test_gaussian_variance_grows_as_sigma_shrinks():
    """With r = R the score is (u / sigma) grad mean + (u^2 - 1) e_log_std, u ~ N(0, 1), so
    tr Var g = R^2 (|grad mean|^2 / sigma^2 + 2): growing without bound as sigma -> 0."""
    args = dataclasses.replace(SMALL, num_inits=3, mc_inits=0)
    state = vb.fixed_state(args)
    sigmas = (1.0, 0.3, 0.1, 0.03, 0.01)
    variances = torch.stack([vb.gaussian_study(s, args, state)[0]["gaussian_constant"]["tr_var"] for s in sigmas])
    assert (variances[1:] > variances[:-1]).all()
    assert (variances[-1] > 1000 * variances[0]).all()
    scaled = (variances - 2.0 * args.constant_reward**2) * torch.tensor(sigmas, dtype=torch.float64)[:, None] ** 2
    torch.testing.assert_close(scaled, scaled[:1].expand_as(scaled), rtol=1e-6, atol=0.0)


def test_trained_policies_sharpen():
    """Exact expected-gradient Adam raises E[r] and concentrates gibbs and ordinal."""
    args = dataclasses.replace(SMALL, mc_inits=0, train_steps=(100,))
    for head in ("gibbs", "ordinal"):
        results, _ = vb.discrete_head_study(head, 11, args, vb.fixed_state(args))
        before, after = results["quadratic_init"], results["quadratic_trained100"]
        assert (after["expected_reward"] > before["expected_reward"] + 0.3).all()
        assert (after["modal_mass"] > 2 * before["modal_mass"]).all()


def test_quick_run_writes_its_outputs(tmp_path):
    output = tmp_path / "bandit"
    result = run_script("variance_bandit.py", "--quick", "--output-dir", str(output), timeout=120)
    assert "| K | gibbs | ordinal | unimodal-poisson | unimodal-paper | unimodal-released |" in result.stdout
    for name in ("results.csv", "results.json", "monte_carlo_checks.csv", "tables.md"):
        assert (output / name).stat().st_size > 0, name
    summary = json.loads((output / "results.json").read_text())
    assert summary["args"]["num_inits"] == vb.QUICK_SETTINGS["num_inits"]
    settings = {record["setting"] for record in summary["records"]}
    assert {"constant_init", "quadratic_init", "quadratic_trained30", "gaussian_constant"} <= settings
    assert all(len(record["values"]) == record["n"] for record in summary["records"])
    assert "constant_init/tr_var_mean" in tensorboard_tags(output / "tensorboard" / "ordinal")
    assert "gaussian_constant/tr_var_mean" in tensorboard_tags(output / "tensorboard" / "gaussian")
    try:
        import matplotlib  # noqa: F401

        assert (output / "variance_bandit.png").stat().st_size > 0
    except ImportError:
        assert "plot skipped: matplotlib is not installed" in result.stdout


def test_bad_input_gives_one_line(tmp_path):
    result = run_script("variance_bandit.py", "--num-bins", "1", "--output-dir", str(tmp_path), check=False)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: --num-bins needs values of at least 2 (got (1,))"]
    assert not Path(tmp_path, "results.json").exists()
