"""variance_bandit.py: its exact variance against brute force and Monte Carlo, the zero mean
gradient of a constant reward, the gaussian reference's growth as sigma shrinks, training that
sharpens the policy, a quick run end to end and bad input. Small networks and few
initializations keep it fast; all but the command-line check run in this process."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import variance_bandit as vb

ROOT = Path(__file__).resolve().parent.parent
HEADS = vb.Args().heads
# small networks: the identities checked here do not depend on the width
SMALL = vb.Args(num_inits=2, hidden_size=32, obs_dim=5, train_steps=(), mc_inits=2, mc_samples=20_000)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def fixed_state(args: vb.Args) -> torch.Tensor:
    return torch.randn(1, args.obs_dim, generator=torch.Generator().manual_seed(args.seed), dtype=torch.float64)


def per_action_grams(actor, state, samples):
    """Brute force: one autograd.grad per action, the full score vectors, their Gram matrices."""
    distribution = actor(state)
    log_probs = (
        distribution.base_dist.logits.flatten() if samples is None else distribution.log_prob(samples).squeeze(-1)
    )
    names, values = zip(*actor.named_parameters(), strict=True)
    rows = {group: [] for group in vb.PARAMETER_GROUPS}
    for log_prob in log_probs:
        gradients = torch.autograd.grad(log_prob, values, retain_graph=True)
        for group in vb.PARAMETER_GROUPS:
            prefix = "head." if group == "output" else "torso."
            rows[group].append(
                torch.cat([g.flatten() for n, g in zip(names, gradients, strict=True) if n.startswith(prefix)])
            )
    return log_probs.detach(), {group: torch.stack(r) @ torch.stack(r).T for group, r in rows.items()}


@pytest.mark.parametrize("head", HEADS)
def test_gram_matrices_match_per_action_autograd(head):
    """score_grams' Linear-layer identity (no score vectors formed) equals brute force."""
    args = dataclasses.replace(SMALL, seed=3)
    state = fixed_state(args)
    actors, params = vb.make_actors(head, 7, args)
    log_probs, grams = vb.score_grams(actors[0], params, state)
    for index, actor in enumerate(actors):
        expected_log_probs, expected = per_action_grams(actor, state, None)
        torch.testing.assert_close(log_probs[index], expected_log_probs, rtol=1e-12, atol=1e-12)
        for group in vb.PARAMETER_GROUPS:
            torch.testing.assert_close(grams[group][index], expected[group], rtol=1e-9, atol=1e-14)


def test_gaussian_gram_matrices_match_per_sample_autograd():
    state = fixed_state(SMALL)
    actors, params = vb.make_actors("gaussian", None, SMALL, log_std=math.log(0.3))
    samples = torch.tensor([-1.3, -0.2, 0.0, 0.4, 2.5], dtype=torch.float64).view(1, -1, 1, 1).expand(2, -1, -1, -1)
    _, grams = vb.score_grams(actors[0], params, state, samples)
    for index, actor in enumerate(actors):
        _, expected = per_action_grams(actor, state, samples[index])
        for group in vb.PARAMETER_GROUPS:
            torch.testing.assert_close(grams[group][index], expected[group], rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("head", HEADS)
@pytest.mark.parametrize("num_bins", [5, 11])
def test_exact_variance_matches_monte_carlo(head, num_bins):
    """Sampled bins, ordinary backward passes: within 4 standard errors (seeded)."""
    _, checks = vb.study(head, SMALL, fixed_state(SMALL), num_bins, None)
    assert len(checks) == 2 * SMALL.mc_inits
    informative = [check for check in checks if check["z"] is not None]
    assert informative, "every Monte-Carlo sample fell in one bin: no check"
    for check in informative:
        assert abs(check["z"]) < 4, check
        assert check["standard_error"] < 0.1 * check["exact"], check  # a check that can fail


def test_a_check_with_too_few_samples_off_the_mode_has_no_z():
    """K = 31, unimodal-released, the paper's network: its mode holds nearly all the mass, and the
    exact variance sits in bins that 20,000 samples meet once or never (a z of -237 before)."""
    args = dataclasses.replace(vb.Args(), heads=("unimodal-released",), num_inits=2, train_steps=())
    _, checks = vb.study("unimodal-released", args, fixed_state(args), 31, None)
    assert any(check["off_mode_samples"] < vb.MIN_OFF_MODE for check in checks)
    for check in checks:
        assert (check["z"] is None) == (check["off_mode_samples"] < vb.MIN_OFF_MODE), check


def test_gaussian_exact_variance_matches_monte_carlo():
    for sigma in (1.0, 0.1):
        _, checks = vb.study("gaussian", SMALL, fixed_state(SMALL), None, sigma)
        assert len(checks) == 2 * SMALL.mc_inits
        for check in checks:
            assert abs(check["z"]) < 4, check
            assert check["standard_error"] < 0.2 * check["exact"], check


@pytest.mark.parametrize("head", HEADS)
def test_constant_reward_has_zero_mean_gradient(head):
    """E g = R sum_j p_j grad log p_j = R grad sum_j p_j = 0, to float64 precision."""
    args = dataclasses.replace(SMALL, mc_inits=0)
    state = fixed_state(args)
    results, _ = vb.study(head, args, state, 9, None)
    constant = results["constant_init"]
    assert (constant["tr_var"] > 0).all()
    assert (constant["mean_sq"].abs() <= 1e-12 * constant["tr_var"]).all()  # the quadratic form's rounding
    # and E g itself, by autograd, against the size of one estimate
    actor = vb.make_actors(head, 9, args)[0][0]
    log_probs = actor(state).base_dist.logits.flatten()
    mean_gradient = torch.autograd.grad(
        (log_probs.exp().detach() * args.constant_reward * log_probs).sum(), list(actor.parameters())
    )
    norm = math.sqrt(sum((g**2).sum().item() for g in mean_gradient))
    assert norm <= 1e-12 * math.sqrt(constant["tr_var"][0].item())


def test_gaussian_variance_grows_as_sigma_shrinks():
    """With r = R the score is (u / sigma) grad mean + (u^2 - 1) e_log_std, u ~ N(0, 1), so
    tr Var g = R^2 (|grad mean|^2 / sigma^2 + 2): growing without bound as sigma -> 0."""
    args = dataclasses.replace(SMALL, num_inits=3, mc_inits=0)
    state = fixed_state(args)
    sigmas = (1.0, 0.3, 0.1, 0.03, 0.01)
    variances = torch.stack(
        [vb.study("gaussian", args, state, None, s)[0]["gaussian_constant"]["tr_var"] for s in sigmas]
    )
    assert (variances[1:] > variances[:-1]).all()
    assert (variances[-1] > 1000 * variances[0]).all()
    scaled = (variances - 2.0 * args.constant_reward**2) * torch.tensor(sigmas, dtype=torch.float64)[:, None] ** 2
    torch.testing.assert_close(scaled, scaled[:1].expand_as(scaled), rtol=1e-6, atol=0.0)


def test_trained_policies_sharpen():
    """Exact expected-gradient Adam raises E[r] and concentrates gibbs and ordinal."""
    args = dataclasses.replace(SMALL, mc_inits=0, train_steps=(100,))
    for head in ("gibbs", "ordinal"):
        results, _ = vb.study(head, args, fixed_state(args), 11, None)
        before, after = results["quadratic_init"], results["quadratic_trained100"]
        assert (after["expected_reward"] > before["expected_reward"] + 0.3).all()
        assert (after["modal_mass"] > 2 * before["modal_mass"]).all()


def test_quick_run_writes_its_outputs(tmp_path, capsys):
    """--quick end to end (two heads, to stay fast): plain tables on the console, every record in the files."""
    heads = ("ordinal", "unimodal-poisson")
    summary = vb.run(vb.Args(quick=True, heads=heads, output_dir=str(tmp_path)))
    console = capsys.readouterr().out
    assert "| K  | ordinal " in console and "unimodal-poisson |" in console
    assert "&#124;" not in console and "Monte-Carlo checks:" in console
    assert "| 3  | 7.29 ± 0.174 | 0.447 ± 0.0107   |" in console  # K = 3 in the paper's setting: figures held fixed
    assert summary["args"]["num_inits"] == vb.QUICK["num_inits"]
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(summary))
    settings = {record["setting"] for record in summary["records"]}
    assert {
        "constant_init",
        "quadratic_init",
        "quadratic_trained30",
        "gaussian_constant",
        "gaussian_quadratic",
    } <= settings
    assert all(len(record["values"]) == record["n"] == vb.QUICK["num_inits"] for record in summary["records"])
    csv_lines = (tmp_path / "results.csv").read_text().splitlines()
    assert (
        csv_lines[0].startswith("setting,head,num_bins,sigma,quantity,n,mean")
        and len(csv_lines) == len(summary["records"]) + 1
    )
    try:
        import matplotlib  # noqa: F401

        assert (tmp_path / "variance_bandit.png").stat().st_size > 0
    except ImportError:
        assert "plot skipped: matplotlib is not installed" in console


@pytest.mark.parametrize(
    "change",
    [dict(num_bins=(1,)), dict(num_inits=0), dict(sigmas=(0.1, -0.2)), dict(mc_inits=3, num_inits=2),
     dict(unimodal_tau=0.0), dict(learning_rate=-1.0), dict(train_steps=(0,)), dict(mc_samples=150),
     dict(reward_peak=float("nan")), dict(constant_reward=float("inf")), dict(heads=()), dict(sigmas=(float("inf"),)),
     dict(sigmas=()), dict(seed=2**64), dict(seed=-1), dict(constant_reward=0.0)],
)  # fmt: skip
def test_bad_input_is_refused(change):
    with pytest.raises(vb.UsageError):
        vb.Args(**change)


def test_a_head_given_twice_is_one_column():
    assert vb.Args(heads=("gibbs", "ordinal", "gibbs")).heads == ("gibbs", "ordinal")


@pytest.mark.parametrize(
    ("cli_args", "message"),
    [
        (["--seed", str(2**64)], f"--seed must lie in [0, 2**32) (got {2**64})"),
        (["--constant-reward", "0", "--heads", "gibbs", "--sigmas"], "--constant-reward must not be 0"),
    ],
)
def test_what_failed_after_measuring_is_one_line_before_anything_is_written(tmp_path, cli_args, message):
    command = [sys.executable, str(ROOT / "variance_bandit.py"), *cli_args, "--output-dir", str(tmp_path / "out")]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert result.stderr.startswith(f"error: {message}") and not (tmp_path / "out").exists()


def test_bad_input_gives_one_line(tmp_path):
    command = [sys.executable, str(ROOT / "variance_bandit.py"), "--num-bins", "1", "--output-dir", str(tmp_path)]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: --num-bins needs values of at least 2 (got (1,))"]
    assert not Path(tmp_path, "results.json").exists()


def test_an_output_folder_that_cannot_be_made_is_one_line_before_any_measurement(tmp_path):
    (tmp_path / "a-file").write_text("")
    command = [
        sys.executable,
        str(ROOT / "variance_bandit.py"),
        "--quick",
        "--output-dir",
        str(tmp_path / "a-file" / "x"),
    ]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "measured" not in result.stdout
    assert result.stderr.strip().splitlines() == [
        f"error: cannot write to --output-dir '{tmp_path}/a-file/x': Not a directory"
    ]
