"""Properties of every policy head, checked against brute force or closed forms.

The heads are imported from ppo_unimodal.py; tests/test_copies.py shows the other scripts
hold identical copies, so these properties hold for them too.
"""

import math
from types import SimpleNamespace

import pytest
import torch
from torch.distributions import kl_divergence

import ppo_unimodal as ppo

OBS_DIM, ACTION_DIM, BATCH = 7, 3, 16

# (policy, unimodal variant, learn tau): every head and every unimodal variant
HEADS = ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal", "discrete-gaussian")
CONFIGS = [(policy, "poisson", False) for policy in HEADS]
CONFIGS += [("unimodal", "paper", False), ("unimodal", "released", False), ("ordinal", "released", False)]
CONFIGS += [("unimodal", "poisson", True), ("gibbs", "poisson", True)]
IDS = [f"{policy}-{variant}{'-learn-tau' if learn else ''}" for policy, variant, learn in CONFIGS]


def head_args(policy, variant="poisson", learn_tau=False, num_bins=5, tau=None, hidden_size=32):
    if learn_tau and policy == "gibbs" and tau is None:
        tau = 2.0  # gibbs' default 1.5 sits on the default lower bound
    return SimpleNamespace(
        policy=policy,
        num_bins=num_bins,
        tau=tau,
        learn_tau=learn_tau,
        tau_min=1.5,
        tau_max=3.0,
        unimodal_variant="poisson" if policy == "ordinal" else variant,
        ordinal_variant="released" if policy == "ordinal" and variant == "released" else "formula",
        hidden_size=hidden_size,
        value_hidden_size=hidden_size,
        min_std=0.0,
    )


def make_agent(policy, variant="poisson", learn_tau=False, seed=0, spread=3.0, **kwargs):
    """An agent whose head outputs are far from their initial near-uniform values, so the
    comparisons below see varied distributions."""
    torch.manual_seed(seed)
    agent = ppo.Agent(OBS_DIM, ACTION_DIM, head_args(policy, variant, learn_tau, **kwargs))
    with torch.no_grad():
        for name, parameter in agent.head.named_parameters():
            if policy == "discrete-gaussian" and name == "log_std":
                # sigma 0.37 to 1.35: a much sharper head puts some bins below float32's smallest
                # probability, where torch's categorical KL is inf, not the finite true value
                parameter.copy_(torch.linspace(-1.0, 0.3, parameter.numel()))
            elif name != "rate.bias":  # keep the unimodal rate near the centre of the bins
                parameter.add_(spread * torch.randn_like(parameter) / math.sqrt(parameter.shape[-1]))
    return agent


def observations(seed=1):
    return torch.randn(BATCH, OBS_DIM, generator=torch.Generator().manual_seed(seed))


def gaussian_log_prob(x, mean, std):
    return (-((x - mean) ** 2) / (2 * std**2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def log_beta_function(a, b):
    return torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b)


@pytest.mark.parametrize(("policy", "variant", "learn_tau"), CONFIGS, ids=IDS)
def test_log_prob_entropy_kl_match_brute_force(policy, variant, learn_tau):
    p_agent, q_agent = make_agent(policy, variant, learn_tau, seed=0), make_agent(policy, variant, learn_tau, seed=1)
    obs = observations()
    with torch.no_grad():
        p, q = p_agent.distribution(obs), q_agent.distribution(obs)
        sample = p.sample()
        assert sample.shape == (BATCH, ACTION_DIM)
        if policy in ppo.DISCRETE_HEADS:
            p_table = p.base_dist.probs
            assert p_table.shape == (BATCH, ACTION_DIM, 5)
            assert (p_table >= 0).all()
            torch.testing.assert_close(p_table.sum(-1), torch.ones(BATCH, ACTION_DIM))
            # log-probabilities as the normalized logits: a sharp discrete-gaussian has bins whose
            # probability rounds to 0 in float32, and 0 * log 0 would be NaN
            log_p, log_q = p.base_dist.logits, q.base_dist.logits
            torch.testing.assert_close(log_p.exp(), p_table)
            chosen = log_p.gather(-1, sample.long().unsqueeze(-1)).squeeze(-1)
            expected_log_prob = chosen.sum(-1)
            expected_entropy = -(p_table * log_p).sum((-1, -2))
            expected_kl = (p_table * (log_p - log_q)).sum((-1, -2))
        elif policy == "beta":
            a1, b1 = p.base_dist.concentration1, p.base_dist.concentration0
            a2, b2 = q.base_dist.concentration1, q.base_dist.concentration0
            assert (a1 >= 1).all() and (b1 >= 1).all()
            expected_log_prob = (
                (a1 - 1) * sample.log() + (b1 - 1) * (1 - sample).log() - log_beta_function(a1, b1)
            ).sum(-1)
            expected_entropy = (
                log_beta_function(a1, b1)
                - (a1 - 1) * torch.digamma(a1)
                - (b1 - 1) * torch.digamma(b1)
                + (a1 + b1 - 2) * torch.digamma(a1 + b1)
            ).sum(-1)
            expected_kl = (
                log_beta_function(a2, b2)
                - log_beta_function(a1, b1)
                + (a1 - a2) * torch.digamma(a1)
                + (b1 - b2) * torch.digamma(b1)
                + (a2 - a1 + b2 - b1) * torch.digamma(a1 + b1)
            ).sum(-1)
        else:
            m1, s1, m2, s2 = p.base_dist.loc, p.base_dist.scale, q.base_dist.loc, q.base_dist.scale
            if policy == "gaussian-tanh":
                assert m1.abs().max() <= 1
            expected_log_prob = gaussian_log_prob(sample, m1, s1)
            expected_entropy = (0.5 * torch.log(2 * math.pi * math.e * s1**2)).sum(-1)
            expected_kl = ((s2 / s1).log() + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)
        torch.testing.assert_close(p.log_prob(sample), expected_log_prob, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(p.entropy(), expected_entropy, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(kl_divergence(p, q), expected_kl, rtol=1e-4, atol=1e-4)
        assert expected_kl.min() > 0  # the two agents differ, so the comparison above is not 0 = 0
        torch.testing.assert_close(kl_divergence(p, p), torch.zeros(BATCH), rtol=0, atol=1e-5)


@pytest.mark.parametrize(("policy", "variant", "learn_tau"), CONFIGS, ids=IDS)
def test_actions_inside_bounds(policy, variant, learn_tau):
    agent = make_agent(policy, variant, learn_tau, spread=30.0)
    obs = 10 * observations()
    with torch.no_grad():
        samples = agent.distribution(obs).sample((50,))
        actions = agent.head.to_unit_action(samples)
        deterministic = agent.deterministic_action(obs)
    assert actions.shape == (50, BATCH, ACTION_DIM) and deterministic.shape == (BATCH, ACTION_DIM)
    assert actions.abs().max() <= 1 and deterministic.abs().max() <= 1
    if policy in ppo.DISCRETE_HEADS:  # bin j stands for -1 + 2j / (K - 1)
        bins = torch.linspace(-1, 1, 5)
        assert torch.isclose(actions.unsqueeze(-1), bins).any(-1).all()


@pytest.mark.parametrize(("policy", "variant", "learn_tau"), CONFIGS, ids=IDS)
@pytest.mark.parametrize("scale", [1e3, -1e3, 1e6])
def test_finite_gradients_for_extreme_outputs(policy, variant, learn_tau, scale):
    agent = make_agent(policy, variant, learn_tau)
    features = torch.full((BATCH, 32), 1.0) * torch.sign(torch.randn(BATCH, 32)) * abs(scale)
    with torch.no_grad():
        for parameter in agent.head.parameters():
            if parameter.dim() == 2:
                parameter.mul_(math.copysign(1.0, scale))
        sample = agent.head(features).sample()
    dist = agent.head(features)
    loss = dist.log_prob(sample).mean() + dist.entropy().mean()
    assert torch.isfinite(loss), loss
    loss.backward()
    for name, parameter in agent.head.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name


def unimodal_head_with_rates(rates, tau, num_bins, variant="poisson"):
    """A unimodal head whose Poisson rate for action dimension i is rates[i] (zero features)."""
    args = head_args("unimodal", variant, num_bins=num_bins, tau=tau)
    head = ppo.make_head(args, 4, len(rates))
    with torch.no_grad():
        head.rate.weight.zero_()
        head.rate.bias.copy_(torch.tensor([math.log(math.expm1(rate)) for rate in rates]))
    return head, torch.zeros(1, 4)


# Rates away from integers: at an integer f the Poisson pmf has two equal modes, f - 1 and f.
RATES = [0.01, 0.3, 0.75, 1.5, 2.25, 3.7, 5.5, 8.25, 13.6, 20.4, 49.5]


@pytest.mark.parametrize("num_bins", [2, 5, 9, 11, 15, 21])
@pytest.mark.parametrize("tau", [0.5, 1.0, 1.5, 2.5, 3.0])
def test_poisson_head_is_unimodal_with_mode_floor_rate(num_bins, tau):
    head, features = unimodal_head_with_rates(RATES, tau, num_bins)
    with torch.no_grad():
        probs = head(features).base_dist.probs[0]
        log_probs = head(features).base_dist.logits[0]  # compared in log space: p underflows
        rates = head.poisson_rate(features)[0]
    for dimension, rate in enumerate(rates.tolist()):
        mode = min(max(math.floor(rate), 0), num_bins - 1)
        assert int(probs[dimension].argmax()) == mode, (rate, probs[dimension])
        steps = log_probs[dimension, 1:] - log_probs[dimension, :-1]
        assert (steps[:mode] > 0).all() and (steps[mode:] < 0).all(), (rate, log_probs[dimension])


def test_printed_minus_sign_gives_a_u_shape():
    """The paper prints softmax(-h / tau); with h the log-pmf that puts the minimum near f."""
    head, features = unimodal_head_with_rates([3.5, 5.5, 7.5], 2.5, 11)
    with torch.no_grad():
        printed_sign = torch.softmax(-head.logits(features)[0], -1)
    for dimension, rate in enumerate([3.5, 5.5, 7.5]):
        p = printed_sign[dimension]
        assert int(p.argmin()) == math.floor(rate)
        assert p[0] > p[math.floor(rate)] and p[-1] > p[math.floor(rate)]


@pytest.mark.parametrize("num_bins", [3, 5, 11, 21])
@pytest.mark.parametrize("variant", ["poisson", "paper"])
def test_initial_poisson_rate_is_centred(num_bins, variant):
    torch.manual_seed(0)
    agent = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("unimodal", variant, num_bins=num_bins))
    rates = agent.head.poisson_rate(agent.actor_torso(observations()))
    assert (rates.floor() == (num_bins - 1) // 2).all()
    if variant == "poisson":
        modes = agent.distribution(observations()).base_dist.probs.argmax(-1)
        assert (modes == (num_bins - 1) // 2).all()


@pytest.mark.parametrize("num_bins", [5, 11, 21])
@pytest.mark.parametrize("tau", [1.0, 2.5])
def test_paper_variant_puts_the_mode_on_bin_zero(num_bins, tau):
    """The printed ordinal step on top of p: successive logit differences are logit(p_l),
    positive only where p_l > 1/2, so the mode is bin 0 and the head is not unimodal around f."""
    head, features = unimodal_head_with_rates(RATES, tau, num_bins, variant="paper")
    poisson_head, _ = unimodal_head_with_rates(RATES, tau, num_bins, variant="poisson")
    with torch.no_grad():
        logits = head.logits(features)[0].double()
        log_p = poisson_head.logits(features)[0].double().log_softmax(-1)
        probs = head(features).base_dist.probs[0]
    log_odds = log_p - torch.log1p(-log_p.exp())
    torch.testing.assert_close(logits[:, 1:] - logits[:, :-1], log_odds[:, 1:], rtol=1e-4, atol=1e-3)
    assert (probs.argmax(-1) == 0).all()


def test_released_variant_is_near_bang_bang():
    """j = 1..K, rate bias 0, per-bin transform: at initialization about half the mass sits on
    each end bin, and for rates 1.5 to 12 over 80 % of it on the last bin (+1)."""
    torch.manual_seed(0)
    agent = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("unimodal", "released", num_bins=11, tau=2.5))
    probs = agent.distribution(observations()).base_dist.probs
    assert ((probs[..., 0] > 0.4) & (probs[..., 0] < 0.6)).all()
    assert ((probs[..., -1] > 0.4) & (probs[..., -1] < 0.6)).all()
    head, features = unimodal_head_with_rates([1.5, 3.0, 5.0, 8.0, 12.0], 2.5, 11, variant="released")
    with torch.no_grad():
        last_bin_mass = head(features).base_dist.probs[0, :, -1]
    assert (last_bin_mass > 0.8).all(), last_bin_mass


def test_ordinal_logits_are_a_cumulative_sum():
    """L_k - L_0 = l_1 + ... + l_k: the ordinal head is a softmax over a cumulative sum."""
    agent = make_agent("ordinal")
    features = agent.actor_torso(observations())
    with torch.no_grad():
        scores = agent.head.scores(features).unflatten(-1, (ACTION_DIM, 5))
        logits = agent.head.logits(features)
    torch.testing.assert_close(logits[..., 1:] - logits[..., :1], scores[..., 1:].cumsum(-1), rtol=1e-5, atol=1e-5)


def test_log_one_minus_softmax_is_exact_where_p_rounds_to_one():
    z = torch.tensor([[0.0, -30.0, -40.0, 5.0], [50.0, 0.0, 0.0, 0.0]])
    exact = torch.log1p(-torch.softmax(z.double(), -1))
    exact[1, 0] = torch.logsumexp(z[1, 1:].double(), 0) - torch.logsumexp(z[1].double(), 0)
    result = ppo.log_one_minus_softmax(z)
    assert torch.isfinite(result).all()
    torch.testing.assert_close(result.double(), exact, rtol=1e-5, atol=1e-5)


def test_learned_tau_stays_in_bounds_and_gets_gradient():
    torch.manual_seed(0)
    agent = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("unimodal", learn_tau=True))
    temperature = agent.head.temperature
    torch.testing.assert_close(temperature(), torch.full((ACTION_DIM,), 2.5))
    for rho in (-30.0, 0.0, 30.0):
        with torch.no_grad():
            temperature.rho.fill_(rho)
        tau = temperature()
        assert ((tau >= 1.5) & (tau <= 3.0)).all()
    with torch.no_grad():
        temperature.rho.fill_(4.0)  # near the upper bound a clamp would pass no gradient
    dist = agent.distribution(observations())
    dist.entropy().mean().backward()
    assert (temperature.rho.grad.abs() > 0).all()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_bins": 1}, "--num-bins must be at least 2"),
        ({"tau": 0.0}, "--tau must lie in"),
        ({"tau": -1.0}, "--tau must lie in"),
        ({"learn_tau": True, "tau": 2.0, "tau_min": 3.5}, "strictly between --tau-min 3.5 and --tau-max 3.0"),
        ({"learn_tau": True, "tau": 3.5}, "strictly between"),
    ],
)
def test_bad_head_settings_are_rejected(overrides, message):
    args = head_args("unimodal")
    for key, value in overrides.items():
        setattr(args, key, value)
    with pytest.raises(ppo.UsageError, match=message):
        ppo.check_policy_args(args)


def test_learned_gibbs_tau_starts_midway_when_its_default_is_on_the_bound():
    args = head_args("gibbs", learn_tau=True, tau=None)
    args.tau = None  # head_args picks 2.0 for this case; here the default rule is under test
    agent = ppo.Agent(OBS_DIM, ACTION_DIM, args)
    torch.testing.assert_close(agent.head.temperature(), torch.full((ACTION_DIM,), 2.25))


def test_gumbel_max_sampling_draws_the_categorical_probabilities():
    """The discrete heads sample by Gumbel-max; the frequencies of 200k draws match softmax(logits)
    within 5 standard errors in every bin, for flat, peaked and very unequal probabilities."""
    torch.manual_seed(0)
    logits = torch.tensor([[0.0, 0.0, 0.0, 0.0], [3.0, 0.0, -1.0, 0.5], [-6.0, 0.0, 2.0, -9.0]])
    dist = ppo.GumbelCategorical(logits=logits)
    draws = 200_000
    counts = torch.nn.functional.one_hot(dist.sample((draws,)), 4).sum(0).double()
    probs = dist.probs.double()
    standard_error = (probs * (1 - probs) / draws).sqrt()
    assert ((counts / draws - probs).abs() <= 5 * standard_error + 1e-12).all(), (counts / draws, probs)
    assert dist.sample((7,)).shape == (7, 3)


def ordinal_head_with_scores(scores, variant, num_bins=11):
    """An ordinal head whose network outputs l_j are `scores` (one row per action dimension)."""
    head = ppo.make_head(head_args("ordinal", variant, num_bins=num_bins), 4, len(scores))
    with torch.no_grad():
        head.scores.weight.zero_()
        head.scores.bias.copy_(torch.tensor(scores, dtype=torch.float32).flatten())
    return head, torch.zeros(1, 4)


def test_released_ordinal_is_the_mask_tiled_along_the_other_axis():
    """A transcription of the released code's construction, the mask m[i, j] = [i + j <= K - 1]
    applied to log s and log(1 - s) and summed over i, gives the released head's distribution."""
    num_bins, scores = 7, torch.randn(3, 7, generator=torch.Generator().manual_seed(0)) * 2
    head, features = ordinal_head_with_scores(scores.tolist(), "released", num_bins)
    index = torch.arange(num_bins)
    mask = (index[:, None] + index[None, :] <= num_bins - 1).float()  # rows i, columns j
    s = torch.sigmoid(scores).unsqueeze(-2)  # (dimension, 1, j), tiled over the rows i
    transcribed = (mask * s.log() + (1 - mask) * (1 - s).log()).sum(-2)
    with torch.no_grad():
        torch.testing.assert_close(head(features).base_dist.probs[0], torch.softmax(transcribed, -1))


def test_ordinal_variants_agree_at_initialization_and_part_for_equal_scores():
    """Both start near uniform (scores ~ 0); for equal scores l > 0 (s > 1/2) the formula puts the
    mode on the last bin, the released transform on bin 0, and the other way round for l < 0."""
    torch.manual_seed(0)
    for variant in ("formula", "released"):
        agent = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("ordinal", variant, num_bins=11))
        probs = agent.distribution(observations()).base_dist.probs
        assert (probs - 1 / 11).abs().max() < 0.02, (variant, probs)
    for score, formula_mode, released_mode in ((1.0, 10, 0), (-1.0, 0, 10)):
        modes = {}
        for variant in ("formula", "released"):
            head, features = ordinal_head_with_scores([[score] * 11], variant)
            modes[variant] = int(head(features).base_dist.probs[0, 0].argmax())
        assert modes == {"formula": formula_mode, "released": released_mode}, (score, modes)


# --------------------------------------------------------------------------------------
# The discretized gaussian
# --------------------------------------------------------------------------------------


def discrete_gaussian_head(mean: float, std: float, num_bins: int) -> ppo.DiscreteGaussianHead:
    """A head whose mean layer outputs `mean` for every input and whose sigma is `std`."""
    head = ppo.DiscreteGaussianHead(4, 1, num_bins)
    with torch.no_grad():
        head.mean.weight.zero_(), head.mean.bias.fill_(mean), head.log_std.fill_(math.log(std))
    return head


def test_discrete_gaussian_is_the_gaussian_on_the_bins_with_its_parameters():
    """Same parameter count and initialization as the gaussian head; p_j proportional to
    exp(-(b_j - mu)^2 / (2 sigma^2)) over the bin values b_j."""
    torch.manual_seed(0)
    gaussian = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("gaussian"))
    torch.manual_seed(0)
    discrete = ppo.Agent(OBS_DIM, ACTION_DIM, head_args("discrete-gaussian", num_bins=7))
    for (name, a), (other, b) in zip(gaussian.named_parameters(), discrete.named_parameters(), strict=True):
        assert name == other and torch.equal(a, b), name  # the same layers, the same random stream
    obs = observations()
    with torch.no_grad():
        head = discrete.head
        head.log_std.copy_(torch.tensor([-1.0, 0.0, 0.5]))
        features = discrete.actor_torso(obs)
        mean, std = head.mean(features), head.log_std.exp()
        bins = torch.linspace(-1, 1, 7)
        expected = torch.softmax(-((bins - mean.unsqueeze(-1)) ** 2) / (2 * std.unsqueeze(-1) ** 2), -1)
        torch.testing.assert_close(head(features).base_dist.probs, expected)
        assert head.diagnostics(features)["std"] == pytest.approx(std.mean().item())


@pytest.mark.parametrize("num_bins", [2, 5, 11, 21])
def test_discrete_gaussian_is_unimodal_for_every_mean_and_width(num_bins):
    """log p_j is quadratic in j, so p rises to its mode and falls after it; no NaN for sigma down
    to 1e-3 or a mean far outside [-1, 1]. The mode is the bin nearest the mean, clipped."""
    for mean in (-5.0, -1.3, -1.0, -0.37, 0.0, 0.21, 0.99, 1.0, 4.0):
        for std in (1e-3, 0.01, 0.1, 0.5, 1.0, 3.0, 30.0):
            head = discrete_gaussian_head(mean, std, num_bins)
            with torch.no_grad():
                probs = head(torch.zeros(1, 4)).base_dist.probs[0, 0].double()
            assert torch.isfinite(probs).all() and abs(probs.sum().item() - 1) < 1e-5, (mean, std)
            mode = int(probs.argmax())
            differences = probs.diff()
            assert (differences[:mode] >= -1e-7).all() and (differences[mode:] <= 1e-7).all(), (mean, std, probs)
            nearest = int(torch.argmin((torch.linspace(-1, 1, num_bins) - mean).abs()))
            assert probs[nearest] == pytest.approx(probs.max().item()), (mean, std)


def test_discrete_gaussian_can_be_sharp_anywhere():
    """Unlike the Poisson head at tau 2.5 (at most about 0.13 on the centre bin of K = 11), it can
    put nearly all its mass on any bin."""
    for bin_value in torch.linspace(-1, 1, 11).tolist():
        with torch.no_grad():
            probs = discrete_gaussian_head(bin_value, 0.02, 11)(torch.zeros(1, 4)).base_dist.probs[0, 0]
        assert probs.max() > 0.999


def push_the_std_down(head, features: torch.Tensor, steps: int) -> torch.Tensor:
    """Adam steps that maximize the likelihood of the mean itself, which drives the std to 0;
    returns the std the head samples with afterwards."""
    optimizer = torch.optim.Adam(head.parameters(), lr=0.1)
    for _ in range(steps):
        dist = head(features)
        optimizer.zero_grad()
        (-dist.log_prob(dist.base_dist.loc.detach())).mean().backward()
        optimizer.step()
    return head(features).base_dist.scale


@pytest.mark.parametrize("policy", ["gaussian", "gaussian-tanh"])
def test_the_std_floor_holds_however_hard_the_optimizer_pushes_it_down(policy):
    torch.manual_seed(0)
    head = ppo.GaussianHead(4, 3, tanh_mean=policy == "gaussian-tanh", min_std=0.3)
    features = torch.randn(64, 4)
    assert torch.allclose(head(features).base_dist.scale, torch.ones(64, 3))  # it starts at 1, as without a floor
    std = push_the_std_down(head, features, 2000)
    assert std.min() >= 0.3 and std.max() < 0.31, std  # at the floor, not below it
    assert head.diagnostics(features)["std"] == pytest.approx(std.mean().item())  # the std samples are drawn with
    # without a floor, a tenth of the same push takes it below
    assert push_the_std_down(ppo.GaussianHead(4, 3, tanh_mean=False, min_std=0.0), features, 200).max() < 0.3
