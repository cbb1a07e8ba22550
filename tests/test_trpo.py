"""Tests of trpo_unimodal.py: the Fisher-vector product against explicit Fisher matrices,
conjugate gradient, the line search, every head on a tiny budget, resume, bad input, and
(marked `learning`) a learning check."""

import copy
import itertools
import math
import re

import numpy as np
import pytest
import torch
from conftest import HEAD_TAGS, assert_one_line_error, run_script, tensorboard_scalars, train_in_process

import trpo_unimodal as trpo

OBS_DIM, ACTION_DIM, HIDDEN, BATCH = 3, 2, 4, 5

# (policy, extra Args fields): all six heads, the unimodal variants and a learned temperature
HEAD_CASES = [
    ("gaussian", {}),
    ("gaussian-tanh", {}),
    ("beta", {}),
    ("gibbs", {}),
    ("ordinal", {}),
    ("unimodal", {}),
    ("unimodal", {"unimodal_variant": "paper"}),
    ("unimodal", {"unimodal_variant": "released"}),
    ("unimodal", {"learn_tau": True}),
    ("gibbs", {"learn_tau": True, "tau": 2.0}),
    ("discrete-gaussian", {}),
]
DISCRETE_CASES = [case for case in HEAD_CASES if case[0] in trpo.DISCRETE_HEADS]
CONTINUOUS_CASES = [case for case in HEAD_CASES if case[0] in ("gaussian", "gaussian-tanh", "beta")]


def case_id(case) -> str:
    policy, extra = case
    return "-".join([policy, *(f"{k}={v}" for k, v in extra.items())])


def small_agent(policy: str, extra: dict, num_bins: int = 3, seed: int = 0) -> trpo.Agent:
    """A tiny float64 agent whose head is moved off its initialization, so the Fisher is generic."""
    torch.manual_seed(seed)
    args = trpo.Args(policy=policy, num_bins=num_bins, hidden_size=HIDDEN, value_hidden_size=HIDDEN, **extra)
    agent = trpo.Agent(OBS_DIM, ACTION_DIM, args).double()
    with torch.no_grad():
        for parameter in agent.head.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    return agent


def observations(seed: int = 1) -> torch.Tensor:
    return torch.randn(BATCH, OBS_DIM, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def fvp_matrix(agent: trpo.Agent, obs: torch.Tensor, subsample: int = 1) -> torch.Tensor:
    """The matrix of v -> F v (no damping), column by column from fisher_vector_product."""
    product = trpo.fisher_vector_product(agent, obs, damping=0.0, subsample=subsample)
    size = sum(p.numel() for p in trpo.policy_parameters(agent))
    return torch.stack([product(column) for column in torch.eye(size, dtype=torch.float64)], dim=1)


def flat_gradient(scalar: torch.Tensor, parameters) -> torch.Tensor:
    return trpo.flat_concat(torch.autograd.grad(scalar, parameters, retain_graph=True, allow_unused=True), parameters)


def kl_hessian(agent: trpo.Agent, obs: torch.Tensor) -> torch.Tensor:
    """Autograd Hessian of the mean KL(old || new) in the flat policy parameters, at new = old,
    built independently of the FVP code (torch.func.functional_call + autograd.functional.hessian)."""
    named = {name: p for name, p in agent.named_parameters() if not name.startswith("critic.")}
    names, shapes = list(named), [p.shape for p in named.values()]
    sizes = [p.numel() for p in named.values()]
    theta = torch.cat([p.detach().reshape(-1) for p in named.values()])
    with torch.no_grad():
        old_dist = agent.distribution(obs)

    class DistributionOf(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.agent = agent

        def forward(self, x):
            return self.agent.distribution(x)

    wrapper = DistributionOf()

    def mean_kl_at(flat: torch.Tensor) -> torch.Tensor:
        pieces = torch.split(flat, sizes)
        parameters = {f"agent.{n}": piece.view(s) for n, piece, s in zip(names, pieces, shapes, strict=True)}
        new_dist = torch.func.functional_call(wrapper, parameters, (obs,))
        return torch.distributions.kl_divergence(old_dist, new_dist).mean()

    return torch.autograd.functional.hessian(mean_kl_at, theta)


# --------------------------------------------------------------------------------------
# Fisher-vector product
# --------------------------------------------------------------------------------------


def test_policy_parameters_are_actor_and_head_only():
    agent = small_agent("unimodal", {"learn_tau": True})
    chosen = {id(p) for p in trpo.policy_parameters(agent)}
    assert id(agent.head.temperature.rho) in chosen
    assert not chosen & {id(p) for p in agent.critic.parameters()}
    assert chosen == {id(p) for p in (*agent.actor_torso.parameters(), *agent.head.parameters())}
    gaussian = small_agent("gaussian", {})
    assert id(gaussian.head.log_std) in {id(p) for p in trpo.policy_parameters(gaussian)}


@pytest.mark.parametrize("case", DISCRETE_CASES, ids=case_id)
def test_fvp_equals_enumerated_fisher_for_discrete_heads(case):
    """F = mean_s sum_a pi(a|s) g g^T, g = grad log pi(a|s), by enumeration of all K^D joint actions."""
    agent = small_agent(*case)
    obs, parameters = observations(), trpo.policy_parameters(agent)
    num_bins = agent.head.num_bins
    size = sum(p.numel() for p in parameters)
    fisher = torch.zeros(size, size, dtype=torch.float64)
    for s in range(BATCH):
        for joint in itertools.product(range(num_bins), repeat=ACTION_DIM):
            log_prob = agent.distribution(obs[s : s + 1]).log_prob(torch.tensor([joint], dtype=torch.float64))[0]
            score = flat_gradient(log_prob, parameters)
            fisher += log_prob.exp().detach() * torch.outer(score, score)
    fisher /= BATCH
    assert fisher.abs().max() > 1e-3  # not a vacuous comparison
    torch.testing.assert_close(fvp_matrix(agent, obs), fisher, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("case", HEAD_CASES, ids=case_id)
def test_fvp_equals_autograd_hessian_of_mean_kl(case):
    agent = small_agent(*case)
    obs = observations()
    hessian = kl_hessian(agent, obs)
    assert hessian.abs().max() > 1e-3
    torch.testing.assert_close(fvp_matrix(agent, obs), hessian, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("policy", ["gaussian", "unimodal"])
def test_fvp_on_a_subsample_is_the_fisher_of_that_subsample(policy):
    """--fvp-subsample 5 (baselines' trpo_mpi): the product is the exact Fisher of every fifth
    observation, and not the whole batch's."""
    agent, obs = small_agent(policy, {}), observations()
    subsampled = fvp_matrix(agent, obs, subsample=5)
    torch.testing.assert_close(subsampled, kl_hessian(agent, obs[::5]), rtol=1e-7, atol=1e-9)
    assert not torch.allclose(subsampled, kl_hessian(agent, obs), rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("case", CONTINUOUS_CASES, ids=case_id)
def test_fvp_equals_closed_form_fisher_for_continuous_heads(case):
    """F = mean_s J^T I J, with J the Jacobian of the distribution's parameters in the network
    parameters and I their closed-form Fisher information: diag(1/sigma^2, 2) in (mean, log-std)
    per dimension for a Gaussian; the trigamma matrix in (alpha, beta) for a Beta."""
    agent = small_agent(*case)
    obs, parameters = observations(), trpo.policy_parameters(agent)
    size = sum(p.numel() for p in parameters)
    fisher = torch.zeros(size, size, dtype=torch.float64)
    for s in range(BATCH):
        base = agent.distribution(obs[s : s + 1]).base_dist
        for i in range(ACTION_DIM):
            if case[0] == "beta":
                alpha, beta = base.concentration1[0, i], base.concentration0[0, i]
                coordinates = [alpha, beta]
                t_a, t_b, t_ab = (torch.polygamma(1, x.detach()) for x in (alpha, beta, alpha + beta))
                information = torch.stack([torch.stack([t_a - t_ab, -t_ab]), torch.stack([-t_ab, t_b - t_ab])])
            else:
                log_std = base.scale[0, i].log()
                coordinates = [base.loc[0, i], log_std]
                information = torch.diag(torch.stack([(-2 * log_std.detach()).exp(), torch.tensor(2.0).double()]))
            jacobian = torch.stack([flat_gradient(c, parameters) for c in coordinates])
            fisher += jacobian.T @ information @ jacobian
    fisher /= BATCH
    torch.testing.assert_close(fvp_matrix(agent, obs), fisher, rtol=1e-7, atol=1e-9)


def test_fvp_adds_damping():
    agent, obs = small_agent("gaussian", {}), observations()
    vector = torch.randn(sum(p.numel() for p in trpo.policy_parameters(agent)), dtype=torch.float64)
    plain = trpo.fisher_vector_product(agent, obs, damping=0.0)(vector)
    damped = trpo.fisher_vector_product(agent, obs, damping=0.1)(vector)
    torch.testing.assert_close(damped, plain + 0.1 * vector)


# --------------------------------------------------------------------------------------
# Conjugate gradient
# --------------------------------------------------------------------------------------


def random_spd(size: int, eigenvalues: torch.Tensor, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(size, size, generator=generator, dtype=torch.float64))
    return q @ torch.diag(eigenvalues) @ q.T


def test_conjugate_gradient_solves_spd_system():
    size = 12
    matrix = random_spd(size, torch.linspace(0.5, 5.0, size, dtype=torch.float64))
    b = torch.randn(size, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    x, residual = trpo.conjugate_gradient(lambda v: matrix @ v, b, iterations=size, residual_tolerance=1e-28)
    torch.testing.assert_close(x, torch.linalg.solve(matrix, b), rtol=1e-9, atol=1e-10)
    assert residual < 1e-9
    assert residual == pytest.approx((b - matrix @ x).norm().item(), abs=1e-9)


def test_conjugate_gradient_is_exact_after_as_many_steps_as_distinct_eigenvalues():
    """In exact arithmetic CG terminates in at most (number of distinct eigenvalues) steps:
    so 10 iterations (the default) solve a 50 x 50 system with 4 distinct eigenvalues."""
    eigenvalues = torch.tensor([1.0, 2.0, 3.0, 7.0], dtype=torch.float64).repeat_interleave(
        torch.tensor([20, 10, 15, 5])
    )
    matrix = random_spd(50, eigenvalues, seed=1)
    b = torch.randn(50, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    x, residual = trpo.conjugate_gradient(lambda v: matrix @ v, b, iterations=10)
    torch.testing.assert_close(x, torch.linalg.solve(matrix, b), rtol=1e-6, atol=1e-8)
    assert residual < 1e-4


def test_conjugate_gradient_error_decreases_in_the_matrix_norm():
    """CG minimizes |x_k - x*|_A over a growing Krylov space, so that error falls monotonically
    with the iteration count (the residual norm itself need not)."""
    size = 30
    matrix = random_spd(size, torch.logspace(-1, 1, size, dtype=torch.float64))
    b = torch.ones(size, dtype=torch.float64)
    solution = torch.linalg.solve(matrix, b)

    def error(iterations: int) -> float:
        difference = trpo.conjugate_gradient(lambda v: matrix @ v, b, iterations)[0] - solution
        return (difference @ matrix @ difference).sqrt().item()

    errors = [error(k) for k in (0, 1, 3, 5, 10)]
    assert all(later < earlier for earlier, later in itertools.pairwise(errors)), errors


# --------------------------------------------------------------------------------------
# Line search
# --------------------------------------------------------------------------------------


def line_search_problem(policy: str = "gaussian", extra: dict | None = None):
    """A small agent, a batch with samples and advantages, and the natural-gradient step
    scaled to max_kl, as train() builds them."""
    agent = small_agent(policy, extra or {})
    obs = torch.randn(64, OBS_DIM, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    with torch.no_grad():
        old_dist = agent.distribution(obs)
        samples = old_dist.sample()
        old_logprobs = old_dist.log_prob(samples)
    advantages = torch.randn(64, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    parameters = trpo.policy_parameters(agent)
    gradient = flat_gradient(trpo.surrogate(agent.distribution(obs), samples, old_logprobs, advantages), parameters)
    product = trpo.fisher_vector_product(agent, obs, damping=0.1)
    direction, _ = trpo.conjugate_gradient(product, gradient, iterations=10)
    max_kl = 0.01
    step = math.sqrt(2 * max_kl / (direction @ product(direction)).item()) * direction
    measure = trpo.surrogate_and_kl(agent, obs, samples, old_logprobs, advantages, old_dist)
    return agent, parameters, step, measure, max_kl


def snapshot(agent: trpo.Agent) -> dict[str, torch.Tensor]:
    return {name: value.detach().clone() for name, value in agent.state_dict().items()}


def assert_bit_identical(agent: trpo.Agent, before: dict[str, torch.Tensor]) -> None:
    after = agent.state_dict()
    assert after.keys() == before.keys()
    for name, value in before.items():
        assert torch.equal(after[name], value), name


@pytest.mark.parametrize("policy", ["gaussian", "unimodal"])
def test_line_search_accepts_a_valid_step(policy):
    agent, parameters, step, measure, max_kl = line_search_problem(policy)
    before, memory = snapshot(agent), [parameter.data_ptr() for parameter in parameters]
    result = trpo.line_search(parameters, step, measure, max_kl)
    assert result.accepted and 1 <= result.steps <= 10
    # written in place: each parameter keeps its own memory, as a reloaded agent has it
    assert [parameter.data_ptr() for parameter in parameters] == memory
    assert 0 < result.kl <= max_kl and result.improvement > 0
    surrogate_now, kl_now = measure()
    assert kl_now == pytest.approx(result.kl) and kl_now <= max_kl
    moved = nn_vector(parameters) - torch.cat([before[n].reshape(-1) for n in policy_names(agent)])
    torch.testing.assert_close(moved, 0.5 ** (result.steps - 1) * step)


def test_line_search_rejects_a_step_that_breaks_the_kl_bound():
    agent, parameters, step, measure, max_kl = line_search_problem()
    before = snapshot(agent)
    huge = 1e5 * step  # even 0.5^9 of it is far outside the trust region
    result = trpo.line_search(parameters, huge, measure, max_kl)
    assert not result.accepted and result.steps == 10 and result.improvement == 0.0
    assert_bit_identical(agent, before)
    assert measure()[1] == 0.0  # the old policy is back: KL(old || current) is exactly zero


def test_line_search_rejects_a_step_that_lowers_the_surrogate():
    agent, parameters, step, measure, max_kl = line_search_problem("beta")
    before = snapshot(agent)
    result = trpo.line_search(parameters, -step, measure, max_kl)  # inside the bound, but downhill
    assert not result.accepted
    assert_bit_identical(agent, before)


def nn_vector(parameters) -> torch.Tensor:
    return torch.nn.utils.parameters_to_vector(parameters).detach()


def policy_names(agent: trpo.Agent) -> list[str]:
    return [name for name, _ in agent.named_parameters() if not name.startswith("critic.")]


# --------------------------------------------------------------------------------------
# The script, end to end (tiny budgets, in this process)
# --------------------------------------------------------------------------------------

TINY = {"env_id": "Hopper-v4", "num_steps": 64, "final_eval_episodes": 1, "eval_every": 0}
TRPO_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/explained_variance",
    "eval/episodic_return",
    "trpo/surrogate_improvement",
    "trpo/expected_improvement",
    "trpo/kl",
    "trpo/line_search_steps",
    "trpo/line_search_failures",
    "trpo/cg_residual",
}


@pytest.mark.parametrize("case", HEAD_CASES, ids=case_id)
def test_every_head_runs_a_tiny_budget_and_logs(case, tmp_path):
    policy, extra = case
    summary = train_in_process(trpo, tmp_path, policy=policy, total_timesteps=128, **TINY, **extra)
    assert summary["algorithm"] == "trpo" and summary["global_step"] == 128
    assert summary["args"]["policy"] == policy and len(summary["final_eval_returns"]) == 1
    assert np.isfinite(summary["final_eval_mean"])
    scalars = tensorboard_scalars(tmp_path / "run")
    missing = (TRPO_TAGS | HEAD_TAGS[policy]) - scalars.keys()
    assert not missing, missing
    assert [step for step, _ in scalars["trpo/kl"]] == [64, 128]
    # what the line search accepts (the quadratic model puts the full step's KL at max_kl; the
    # measured KL may exceed it, by the model's error or with --fvp-subsample by the sample's)
    accepted_kl = summary["args"]["max_kl"] * summary["args"]["line_search_kl_factor"]
    assert all(kl <= accepted_kl * (1 + 1e-6) for _, kl in scalars["trpo/kl"])
    assert all(1 <= steps <= 10 for _, steps in scalars["trpo/line_search_steps"])


def normalizer_arrays(state: dict) -> list[np.ndarray]:
    return [np.asarray(state[part][key]) for part in ("obs", "return") for key in ("mean", "var", "count")]


def test_resume_continues_from_the_checkpoint(tmp_path, monkeypatch, capsys):
    """A resumed run starts from the saved weights, normalizer, critic optimizer and line-search
    counter at the saved step, reaches its own budget and saves that step."""
    settings = {**TINY, "policy": "unimodal", "save_model": True}
    first = train_in_process(trpo, tmp_path, total_timesteps=128, **settings)
    path = tmp_path / "run" / "checkpoint.pt"
    saved = torch.load(path, weights_only=False)
    assert saved["algorithm"] == "trpo" and saved["iteration"] == 2 and saved["global_step"] == first["global_step"]
    saved["algorithm_state"]["line_search_failures"] = 7  # a count only a restored state carries on
    torch.save(saved, path)

    seen = {}
    start_run = trpo.start_run

    def spy(args, agent, normalizer, *rest):
        result = start_run(args, agent, normalizer, *rest)
        seen.update(agent=snapshot(agent), normalizer=copy.deepcopy(normalizer.state_dict()), start=result[1:3])
        return result

    monkeypatch.setattr(trpo, "start_run", spy)
    resumed = train_in_process(trpo, tmp_path, total_timesteps=256, resume=str(path), **settings)
    assert "resumed from" in capsys.readouterr().out
    assert seen["start"] == (2, 128)
    assert all(torch.equal(seen["agent"][name], value) for name, value in saved["agent"].items())
    for now, then in zip(normalizer_arrays(seen["normalizer"]), normalizer_arrays(saved["normalizer"]), strict=True):
        np.testing.assert_array_equal(now, then)

    final = torch.load(path, weights_only=False)
    assert final["global_step"] == resumed["global_step"] == 256 and final["iteration"] == 4
    assert final["algorithm_state"]["line_search_failures"] >= 7
    # Adam counts its steps: two more iterations of the same number of critic updates
    steps = [state["step"].item() for state in final["algorithm_state"]["critic_optimizer"]["state"].values()]
    saved_steps = [state["step"].item() for state in saved["algorithm_state"]["critic_optimizer"]["state"].values()]
    assert steps == [2 * step for step in saved_steps] and saved_steps[0] > 0
    assert [step for step, _ in tensorboard_scalars(tmp_path / "run")["trpo/kl"]] == [64, 128, 192, 256]

    trpo.evaluate_checkpoint(trpo.Args(eval_checkpoint=str(path), final_eval_episodes=1))
    assert "Hopper-v4 unimodal after 256 steps" in capsys.readouterr().out
    with pytest.raises(trpo.UsageError, match="is finished at step 256: to train on, give a --total-timesteps beyond"):
        trpo.train(trpo.Args(**settings, total_timesteps=256, resume=str(path)))


def check_one_line(error: pytest.ExceptionInfo) -> None:
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"max_kl": 0.0}, "--max-kl must be positive"),
        ({"max_kl": float("nan")}, "--max-kl must be a finite number"),
        ({"cg_iters": 0}, "--cg-iters must be positive"),
        ({"fvp_subsample": 0}, "--fvp-subsample must be positive"),
        ({"gae_lambda": -1.0}, "--gae-lambda must lie in [0, 1] (got -1.0)"),
        ({"cg_damping": -0.1}, "--cg-damping must not be negative"),
        ({"line_search_shrink": 1.0}, "--line-search-shrink must lie strictly between 0 and 1"),
        ({"line_search_shrink": 0.0}, "--line-search-shrink must lie strictly between 0 and 1"),
        ({"line_search_max_steps": 0}, "--line-search-max-steps must be positive"),
        ({"critic_learning_rate": -1e-3}, "--critic-learning-rate must be positive"),
        ({"critic_epochs": 0}, "--critic-epochs must be positive"),
        ({"critic_minibatch_size": 0}, "--critic-minibatch-size must lie between 1 and the rollout of 1024 steps"),
        ({"critic_minibatch_size": 4096}, "--critic-minibatch-size must lie between 1 and the rollout of 1024"),
        ({"line_search_kl_factor": 0.0}, "--line-search-kl-factor must be positive"),
        ({"num_steps": 64, "critic_minibatch_size": 65}, "--critic-minibatch-size must lie between 1 and the rollout of 64"),
        ({"total_timesteps": 10}, "a rollout (1024 steps) must have at least 2 and at most --total-timesteps"),
        # one sample: its advantages have no spread to normalize by
        ({"num_steps": 1, "total_timesteps": 1, "critic_minibatch_size": 1}, "rollout (1 steps) must have at least 2"),
        ({"policy": "gaussian", "tau": 2.0}, "--tau and --learn-tau apply to the gibbs and unimodal heads"),
    ],
)  # fmt: skip
def test_bad_trpo_settings_are_refused(settings, message):
    with pytest.raises(trpo.UsageError, match=re.escape(message)) as error:
        trpo.check_args(trpo.Args(**settings))
    check_one_line(error)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"env_id": "NoSuchEnv-v0"}, "cannot make environment 'NoSuchEnv-v0'"),
        ({"env_id": "CartPole-v1"}, "the heads need a bounded Box"),
        ({"env_id": "Humanoid-v3"}, "Humanoid-v4 is the same model on the maintained mujoco bindings"),
        ({"resume": "missing.pt"}, "cannot read checkpoint 'missing.pt'"),
        ({"num_envs": 300}, "--num-envs must be positive and at most 256 (got 300)"),
    ],
)
def test_bad_input_stops_train_before_it_runs(settings, message, tmp_path):
    with pytest.raises(trpo.UsageError, match=re.escape(message)) as error:
        trpo.train(trpo.Args(output_dir=str(tmp_path), **settings))
    check_one_line(error)
    assert not any(tmp_path.iterdir())  # no run folder was made


def test_cli_prints_one_line_and_exits_2(tmp_path):
    result = run_script("trpo_unimodal.py", "--max-kl", "0", "--output-dir", str(tmp_path), check=False, timeout=120)
    assert_one_line_error(result, "--max-kl must be positive (got 0.0)")


def test_ppo_checkpoint_is_refused(tmp_path):
    path = tmp_path / "ppo.pt"
    torch.save({"algorithm": "ppo", "args": {}}, path)
    with pytest.raises(trpo.UsageError, match=re.escape("is not a (complete) checkpoint of trpo_unimodal.py")):
        trpo.load_checkpoint(str(path))


# --------------------------------------------------------------------------------------
# Learning (minutes)
# --------------------------------------------------------------------------------------

# the defaults (those of OpenAI baselines' trpo_mpi for MuJoCo)
LEARNING = {"env_id": "InvertedPendulum-v4", "total_timesteps": 100_000, "seed": 1, "eval_every": 0}


@pytest.mark.learning
@pytest.mark.parametrize("policy", ["unimodal", "gaussian"])
def test_inverted_pendulum_is_learned_within_100k_steps(policy, tmp_path):
    summary = train_in_process(trpo, tmp_path, policy=policy, **LEARNING)
    assert summary["final_eval_mean"] >= 500, summary["final_eval_returns"]
