"""Policy-gradient variance of the discretized heads on a one-step bandit, computed exactly.

The seed paper ("Discretizing Continuous Action Space with Unimodal Probability Distributions for On-Policy
RL", section Variance Analysis, eqs. 13-16) argues that on a one-step bandit (one action dimension in [-1, 1],
a constant reward r(a) = R, a freshly initialized network) the estimator g = r(a_j) grad log p(j), j ~ p, has
a lower variance for the unimodal (Poisson) head, with one output unit per dimension, than for the ordinal
head, with K, and that larger K hurts the ordinal head. This script measures that: for every head and K it
enumerates the K actions and computes tr Var g exactly (no sampling, no p(j) ~ 1/K approximation) over many
seeded initializations of the training scripts' own networks (the heads imported from ppo_unimodal.py),
with a Monte-Carlo check. Beyond the paper: a non-constant reward with a baseline and its
signal-to-noise ratio |E g|^2 / tr Var g, the same after training on the bandit, and the gaussian head over a
range of sigma. It prints Markdown tables and writes every figure to results.csv and results.json, and a
plot to variance_bandit.png (if matplotlib is installed).

Usage: python variance_bandit.py [--quick]    (a few minutes on 2 CPU cores; --quick: seconds)
"""

import dataclasses
import json
import math
import os
import sys
import time
from collections import OrderedDict
from types import SimpleNamespace
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

# the heads that the training scripts train, from ppo_unimodal.py beside this file (from any working directory)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ppo_unimodal import UsageError, layer_init, make_head  # noqa: E402

HeadLabel = Literal["gibbs", "ordinal", "unimodal-poisson", "unimodal-paper", "unimodal-released", "discrete-gaussian"]


@dataclasses.dataclass
class Args:
    heads: tuple[HeadLabel, ...] = get_args(HeadLabel)
    """discrete heads to measure (unimodal-<variant>: --policy unimodal --unimodal-variant <variant>)"""
    num_bins: tuple[int, ...] = (3, 5, 7, 9, 11, 15, 21, 31, 41, 51)
    """values of K, the number of bins of the one action dimension"""
    num_inits: int = 100
    """initializations per head and K, seeds --seed, --seed + 1, ... (paired: a seed's torso is the same for all)"""
    seed: int = 1
    """first initialization seed; also seeds the fixed state and the Monte-Carlo samples"""
    obs_dim: int = 11
    """size of the fixed state, drawn once from N(0, I) like a normalized observation (Hopper: 11)"""
    hidden_size: int = 128
    """units in each of the two tanh hidden layers of the policy torso (paper and training scripts: 128)"""
    unimodal_tau: float | None = None
    """fixed temperature of the unimodal heads (default: 2.5, the paper's, as DEFAULT_TAU)"""
    gibbs_tau: float | None = None
    """fixed temperature of the gibbs head (default: 1.5, the paper's, as DEFAULT_TAU)"""
    constant_reward: float = 1.0
    """R of the paper's setting r(a) = R (the variance scales with R^2)"""
    reward_peak: float = 0.4
    """peak of the reward r(a) = 1 - (a - peak)^2; 0.4 is a bin of K = 11, 21, ..., 51, never midway between two"""
    train_steps: tuple[int, ...] = (30, 100)
    """beyond the paper: measure again after this many steps of exact expected-gradient Adam on that reward"""
    learning_rate: float = 1e-3
    """Adam learning rate of that training (with exact gradients, 100 steps sharpen gibbs and ordinal)"""
    mc_inits: int = 2
    """initializations (the first ones) whose exact variance is checked by Monte Carlo, per head and K"""
    mc_samples: int = 20_000
    """sampled actions per Monte-Carlo estimate"""
    sigmas: tuple[float, ...] = (1.0, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01)
    """beyond the paper: standard deviations of the gaussian head (its log-std is set to log sigma)"""
    quadrature_points: int = 321
    """trapezoid nodes on mean +- 8 sigma for the gaussian's expectations"""
    gaussian_mc_batch_size: int = 100
    """the gaussian's check differentiates minibatch means of this many samples (one backward pass each)"""
    quick: bool = False
    """smoke run, seconds: 8 initializations, K in (3, 11, 51), 30 training steps, 3 sigmas, smaller MC checks"""
    output_dir: str = "runs/variance_bandit"
    """folder for the results and plot (an earlier run's files there are overwritten)"""

    def __post_init__(self) -> None:  # bad input: main prints the one-line message and exits with status 2
        self.heads = tuple(dict.fromkeys(self.heads))  # a head given twice is measured once, in one column
        taus = [tau for tau in (self.unimodal_tau, self.gibbs_tau) if tau is not None]
        numbers = {name: value for name, value in vars(self).items() if isinstance(value, float)}
        not_finite = [
            f"--{name.replace('_', '-')} {value}" for name, value in numbers.items() if not math.isfinite(value)
        ]
        problems = [
            (bool(not_finite), f"every number must be finite (got {', '.join(not_finite)})"),
            (not 0 <= self.seed < 2**32, f"--seed must lie in [0, 2**32) (got {self.seed})"),
            (self.constant_reward == 0, "--constant-reward must not be 0: every estimate g = R grad log p would be 0"),
            (not (self.heads and self.sigmas), "--heads and --sigmas need at least one value each"),
            (min(self.num_bins, default=0) < 2, f"--num-bins needs values of at least 2 (got {self.num_bins})"),
            (self.num_inits < 2, f"--num-inits must be at least 2 for a spread (got {self.num_inits})"),
            (not 0 <= self.mc_inits <= self.num_inits, f"--mc-inits must be in [0, --num-inits] (got {self.mc_inits})"),
            (not 1 <= 2 * self.gaussian_mc_batch_size <= self.mc_samples, "--mc-samples must hold 2 gaussian batches"),
            (min(self.train_steps, default=1) < 1, f"--train-steps must be positive (got {self.train_steps})"),
            (not self.learning_rate > 0, f"--learning-rate must be positive (got {self.learning_rate})"),
            (not all(0 < sigma < math.inf for sigma in self.sigmas), f"--sigmas must be positive (got {self.sigmas})"),
            (self.quadrature_points < 3, f"--quadrature-points must be at least 3 (got {self.quadrature_points})"),
            (min(self.obs_dim, self.hidden_size) < 1, "--obs-dim and --hidden-size must be positive"),
            (not all(tau > 0 for tau in taus), f"--unimodal-tau and --gibbs-tau must be positive (got {taus})"),
        ]
        if messages := [message for bad, message in problems if bad]:
            raise UsageError(messages[0])


QUICK = dict(num_inits=8, num_bins=(3, 11, 51), train_steps=(30,), sigmas=(1.0, 0.1, 0.01), mc_inits=1, mc_samples=4000)


# A Monte-Carlo check with fewer samples than this outside the modal bin has no z: its variance sits in bins too
# rare to sample, and a few off-mode samples give an estimate and a standard error both near |g|^2 / n.
MIN_OFF_MODE = 30

PARAMETER_GROUPS = ("output", "torso")  # the head's Linear (and log-std), and the torso


def make_actors(label: str, num_bins: int | None, args: Args, log_std: float | None = None) -> tuple[list, dict]:
    """One actor per seed, built as the training scripts build theirs (torch.manual_seed, Agent.actor_torso's torso,
    make_head), in float64 so that the exact moments are exact to ~1e-16; and their parameters, stacked."""
    policy, _, variant = label.partition("-") if label.startswith("unimodal") else (label, "", "")
    tau = {"unimodal": args.unimodal_tau, "gibbs": args.gibbs_tau}.get(policy)
    fields = SimpleNamespace(policy=policy, num_bins=num_bins, tau=tau, learn_tau=False, tau_min=1.5, tau_max=3.0,
                             unimodal_variant=variant or "poisson", ordinal_variant="formula", min_std=0.0)  # fmt: skip
    obs_dim, hidden, actors = args.obs_dim, args.hidden_size, []
    for seed in range(args.seed, args.seed + args.num_inits):
        torch.manual_seed(seed)
        torso = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh()
        )
        actors.append(nn.Sequential(OrderedDict(torso=torso, head=make_head(fields, hidden, 1))).double())
        if log_std is not None:
            nn.init.constant_(actors[-1].head.log_std, log_std)
    return actors, {name: value.detach() for name, value in torch.func.stack_module_state(actors)[0].items()}


def log_pi(actor: nn.Module, params: dict, state: torch.Tensor, samples: torch.Tensor | None) -> torch.Tensor:
    """log pi(samples (n, 1, 1)) as (n,) under params; for None, log p_j of each bin of a discrete head."""
    distribution = torch.func.functional_call(actor, params, (state,))
    return distribution.base_dist.logits.flatten() if samples is None else distribution.log_prob(samples).squeeze(-1)


def score_grams(actor, params, state, samples=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per initialization (leading axis of params, and of samples (N, n, 1, 1); None: every bin of
    a discrete head), log pi(sample_k) and per parameter group the Gram matrix S S^T of the scores
    S[k] = grad log pi(sample_k), without forming S (n x 18k numbers): a Linear y = W x + b has
    grad_W log pi_k = delta_k x^T and grad_b log pi_k = delta_k, so over its parameters
    <grad log pi_j, grad log pi_k> = (delta_j . delta_k) (|x|^2 + 1). The deltas are the Jacobian
    with respect to the biases; x is the state, the first hidden layer or the torso's features
    (each head applies its one Linear to them); the gaussian's log-std is differentiated directly."""

    def one_initialization(theta, points):
        others = {name: value for name, value in theta.items() if not name.endswith(".weight")}
        jacobians = torch.func.jacrev(lambda others: log_pi(actor, theta | others, state, points))(others)
        hidden = torch.tanh(F.linear(state, theta["torso.0.weight"], theta["torso.0.bias"]))
        features = torch.tanh(F.linear(hidden, theta["torso.2.weight"], theta["torso.2.bias"]))
        grams = dict.fromkeys(PARAMETER_GROUPS, 0.0)
        for name, jacobian in jacobians.items():  # (n, size); for a bias, the deltas
            gram = jacobian @ jacobian.T
            if name.endswith(".bias"):
                layer_input = {"torso.0.bias": state, "torso.2.bias": hidden}.get(name, features)
                gram = gram * ((layer_input**2).sum() + 1.0)
            grams["output" if name.startswith("head.") else "torso"] += gram
        return log_pi(actor, theta, state, points), grams

    return torch.func.vmap(one_initialization, in_dims=(0, None if samples is None else 0))(params, samples)


def estimator_moments(weights: torch.Tensor, rewards: torch.Tensor, grams: dict) -> dict[str, torch.Tensor]:
    """Exact moments of the score-function estimator g = r(a) grad log pi(a), a ~ pi (the
    paper's eq. 13), per initialization: weights (N, n) are the probabilities of the
    enumerated actions (or quadrature weights), rewards (N, n) r(a) with any baseline
    already subtracted, grams the S S^T of score_grams. With w r the weighted rewards,
    E g = sum_k w_k r_k S_k, so |E g|^2 = (w r)^T S S^T (w r), and
    tr Var g = sum_k w_k r_k^2 |S_k|^2 - |E g|^2: eq. 14's first line, without the
    p(j) ~ 1/K approximation and without assuming E g = 0, summed over the parameters."""
    weighted, moments = weights * rewards, {}
    for group in PARAMETER_GROUPS:
        second_moment = (weighted * rewards * grams[group].diagonal(dim1=-2, dim2=-1)).sum(-1)
        mean_square = torch.einsum("nj,njk,nk->n", weighted, grams[group], weighted)
        moments[f"mean_sq_{group}"], moments[f"tr_var_{group}"] = mean_square, second_moment - mean_square
    moments["mean_sq"] = sum(moments[f"mean_sq_{group}"] for group in PARAMETER_GROUPS)
    moments["tr_var"] = sum(moments[f"tr_var_{group}"] for group in PARAMETER_GROUPS)
    moments["snr"] = moments["mean_sq"] / moments["tr_var"]
    return moments


def monte_carlo(actor, state, coefficient, seed, num_samples, batch_size=1, actions=None) -> tuple[float, float]:
    """tr Var g estimated as a training step meets g, independently of the enumeration: actions from
    the head's own dist.sample(), g = coefficient(a) grad log pi(a) (coefficient: r(a) - b) by
    ordinary backward passes; for the gaussian, whose single estimates are heavy-tailed, of
    minibatch means G_m (Var G = Var g / batch_size, near normal: a well calibrated standard error).
    Returns sum |g - mean g|^2 / (n - 1), its standard error sd(|g - mean g|^2) / sqrt(n), and how many
    samples fell outside the most sampled bin (a discrete head's; for the gaussian, all of them)."""
    torch.manual_seed(seed)
    parameters = list(actor.parameters())

    def gradient(output):  # by one ordinary backward pass
        return nn.utils.parameters_to_vector(torch.autograd.grad(output, parameters))

    if actions is not None:  # a discrete head (actions: its bins'): a bin drawn twice has the same gradient
        with torch.no_grad():
            bins, counts = torch.unique(actor(state).sample((num_samples,)), return_counts=True)
        rows = [coefficient(actions[b]) * gradient(actor(state).log_prob(b.view(1, 1, 1)).sum()) for b in bins]
    else:
        rows = []
        for _ in range(num_samples // batch_size):
            with torch.no_grad():
                samples = actor(state).sample((batch_size,))  # (batch, 1, 1), raw: trained on unclipped
            coefficients = coefficient(samples.flatten().clamp(-1.0, 1.0))  # the environment sees it clipped
            rows.append(gradient((coefficients * actor(state).log_prob(samples).squeeze(-1)).mean()))
        counts = torch.ones(len(rows))
    estimates, counts = torch.stack(rows), counts.double()
    n = counts.sum()
    deviations = ((estimates - (counts[:, None] * estimates).sum(0) / n) ** 2).sum(1)
    variance = (counts * deviations).sum() / (n - 1)
    spread = ((counts * (deviations - (counts * deviations).sum() / n) ** 2).sum() / (n - 1)).sqrt()
    off_mode = int(n - counts.max()) if actions is not None else num_samples
    return batch_size * variance.item(), batch_size * (spread / n.sqrt()).item(), off_mode


def study(label: str, args: Args, state: torch.Tensor, num_bins: int | None, sigma: float | None) -> tuple[dict, list]:
    """Every measurement of one head, {setting: {quantity: (N,) tensor}}, and the Monte-Carlo
    checks: a discrete head at K = num_bins, or the gaussian with its log-std set to log sigma,
    whose expectations are taken by trapezoid quadrature on mean +- 8 sigma (spectrally accurate
    for these smooth Gaussian-weighted integrands; the clip of the action adds a kink, O(h^2))."""
    discrete, n = sigma is None, args.num_inits
    actors, params = make_actors(label, num_bins, args, log_std=None if discrete else math.log(sigma))
    if discrete:  # a_j = -1 + 2j / (K - 1), in float32 as the heads' bins
        points, actions = None, torch.linspace(-1.0, 1.0, num_bins).double().expand(n, -1)
    else:
        nodes = torch.linspace(-8.0, 8.0, args.quadrature_points, dtype=torch.float64)
        quadrature = torch.exp(-0.5 * nodes**2)
        quadrature[[0, -1]] *= 0.5
        quadrature = (quadrature / quadrature.sum()).expand(n, -1)  # normalized: sum w = 1 exactly
        means = torch.stack([actor(state).base_dist.loc.detach().flatten() for actor in actors])  # (N, 1)
        points = (means + sigma * nodes).view(n, -1, 1, 1)  # raw samples; the environment sees them clipped
        actions = points.flatten(1).clamp(-1.0, 1.0)

    def reward(a: torch.Tensor) -> torch.Tensor:  # on the executed action a in [-1, 1]: maximal off-centre
        return 1.0 - (a - args.reward_peak) ** 2

    def measure(theta: dict[str, torch.Tensor]) -> tuple[dict, dict]:  # r = R; the quadratic r, baseline E[r]
        with torch.no_grad():
            log_probs, grams = score_grams(actors[0], theta, state, points)
        weights, rewards = log_probs.exp() if discrete else quadrature, reward(actions)
        expected_reward = (weights * rewards).sum(-1, keepdim=True)
        at_constant = estimator_moments(weights, torch.full_like(rewards, args.constant_reward), grams)
        quadratic = estimator_moments(weights, rewards - expected_reward, grams)
        quadratic["tr_var_no_baseline"] = estimator_moments(weights, rewards, grams)["tr_var"]
        quadratic["expected_reward"] = expected_reward.squeeze(-1)
        if discrete:  # how sharp the policy is: sum_j p_j |grad log p_j|^2 R^2, and its modal mass
            quadratic["tr_var_constant"], quadratic["modal_mass"] = at_constant["tr_var"], weights.max(-1).values
        return at_constant, quadratic

    settings = ("constant_init", "quadratic_init") if discrete else ("gaussian_constant", "gaussian_quadratic")
    results, checks = dict(zip(settings, measure(params), strict=True)), []
    bins, batch_size = (actions[0], 1) if discrete else (None, args.gaussian_mc_batch_size)
    for index in range(args.mc_inits):
        seed = args.seed + (7919 * (index + 1) if discrete else 104729 * (index + 1) + round(1e6 * sigma))
        baseline = float(results[settings[1]]["expected_reward"][index])
        constant = lambda a: torch.full_like(a, args.constant_reward)  # noqa: E731
        coefficients = (constant, lambda a: reward(a) - baseline)  # noqa: B023
        for setting, coefficient in zip(settings, coefficients, strict=True):
            estimate, error, off_mode = monte_carlo(actors[index], state, coefficient, seed, args.mc_samples,
                                                    batch_size, bins)  # fmt: skip
            exact = float(results[setting]["tr_var"][index])
            z = (estimate - exact) / error if off_mode >= MIN_OFF_MODE else None
            checks.append(dict(setting=setting, head=label, num_bins=num_bins, sigma=sigma, init=index, exact=exact,
                               monte_carlo=estimate, standard_error=error, off_mode_samples=off_mode, z=z))  # fmt: skip
    if discrete:
        # Exact gradient ascent on J = sum_j p_j r(a_j); one Adam on the stacked parameters is N independent
        # Adams, since Adam acts elementwise and the sum of the N objectives separates.
        theta = {name: value.clone().requires_grad_() for name, value in params.items()}
        optimizer = torch.optim.Adam(theta.values(), lr=args.learning_rate, eps=1e-5, fused=True)
        every_log_pi = torch.func.vmap(lambda t: log_pi(actors[0], t, state, None))
        for step in range(1, max(args.train_steps, default=0) + 1):
            optimizer.zero_grad()
            (-(every_log_pi(theta).exp() * reward(actions)).sum()).backward()
            optimizer.step()
            if step in args.train_steps:
                results[f"quadratic_trained{step}"] = measure({name: v.detach() for name, v in theta.items()})[1]
    return results, checks


def make_tables(stats: dict, checks: list[dict], args: Args) -> list[str]:
    """Markdown tables, padded to line up; a cell is a str.format template over a {quantity: record}."""

    def table(title: str, header: list[str], rows: list[list[str]]) -> str:
        widths = [max(map(len, column)) for column in zip(header, *rows, strict=True)]
        rule = ["-" * width for width in widths]
        lines = ["| " + " | ".join(map(str.ljust, row, widths)) + " |" for row in [header, rule, *rows]]
        return f"**{title}**\n\n" + "\n".join(lines)

    def z_scores(no_spread: str, **where) -> str:
        chosen = [check for check in checks if all(check[key] == value for key, value in where.items())]
        return ", ".join(no_spread if check["z"] is None else f"{check['z']:+.1f}" for check in chosen)

    heads = list(args.heads)
    paper = f"Paper's setting (r(a) = {args.constant_reward:.3g}, at initialization)"
    specs = [  # (title, setting, cell template)
        (f"{paper}: tr Var[g], mean ± std over {args.num_inits} initializations", "constant_init",
         "{tr_var[mean]:.3g} ± {tr_var[std]:.3g}"),
        ("Paper's setting: tr Var[g], median [25 %, 75 %]", "constant_init",
         "{tr_var[median]:.3g} [{tr_var[q25]:.3g}, {tr_var[q75]:.3g}]"),
        ("Paper's setting: tr Var[g] over the output layer / over the torso (means)", "constant_init",
         "{tr_var_output[mean]:.3g} / {tr_var_torso[mean]:.3g}"),
    ]  # fmt: skip
    lr = args.learning_rate
    trained = [(f"quadratic_trained{s}", f"after {s} Adam steps (lr {lr:.3g})") for s in sorted(args.train_steps)]
    for setting, when in [("quadratic_init", "at initialization"), *trained]:
        quadratic = f"r(a) = 1 - (a - {args.reward_peak:.3g})^2 with baseline E[r], {when}"
        specs += [(f"{quadratic}: tr Var[g] mean; SNR median", setting, "{tr_var[mean]:.3g}; {snr[median]:.3g}"),
                  (f"The policy {when}: E[r]; modal mass; tr Var[g] under r = R (means)", setting,
                   "{expected_reward[mean]:.3f}; {modal_mass[mean]:.2f}; {tr_var_constant[mean]:.3g}")]  # fmt: skip
    gaussian = {  # column: (setting, cell template); rows sigma
        "tr Var (r = R) mean ± std": ("gaussian_constant", "{tr_var[mean]:.3g} ± {tr_var[std]:.3g}"),
        "output / torso": ("gaussian_constant", "{tr_var_output[mean]:.3g} / {tr_var_torso[mean]:.3g}"),
        "tr Var quadratic": ("gaussian_quadratic", "{tr_var[mean]:.3g}"),
        "SNR median": ("gaussian_quadratic", "{snr[median]:.3g}"),
        "E[r]": ("gaussian_quadratic", "{expected_reward[mean]:.3f}"),
    }  # fmt: skip
    tables = []
    for title, setting, cell in specs:
        rows = [[str(k)] + [cell.format(**stats[(setting, h, k, None)]) for h in heads] for k in args.num_bins]
        tables.append(table(title, ["K", *heads], rows))
    if args.mc_inits:
        rows = [[str(k)] + [z_scores("too few off the mode", head=h, num_bins=k) for h in heads] for k in args.num_bins]
        title = (f"Monte-Carlo check: (MC - exact) / SE, r = R then quadratic, for the first {args.mc_inits} "
                 f"initialization(s), {args.mc_samples} samples each")  # fmt: skip
        tables.insert(3, table(title, ["K", *heads], rows))
    rows = [[f"{s:.3g}"] + [cell.format(**stats[(setting, "gaussian", None, s)]) for setting, cell in gaussian.values()]
            for s in args.sigmas]  # fmt: skip
    rows = [row + [z_scores("no spread", sigma=s)] for row, s in zip(rows, args.sigmas, strict=True)]
    title = (f"Gaussian reference (log-std = log sigma, at initialization, {args.num_inits} initializations; "
             "quadrature; MC z = (MC - exact) / SE, r = R then quadratic)")  # fmt: skip
    return tables + [table(title, ["sigma", *gaussian, "MC z"], rows)]


def write_plot(path: str, stats: dict, args: Args) -> bool:
    """variance_bandit.png (False without matplotlib): medians and interquartile ranges over the initializations."""
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    panels = [("constant_init", "tr_var", "paper's setting (r = R): tr Var[g]"),
              ("quadratic_init", "snr", "quadratic r with baseline: SNR"),
              (None, "tr_var", "gaussian reference: tr Var[g]")]  # fmt: skip
    gaussian = ("gaussian_constant", "gaussian_quadratic")
    figure, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    for axis, (setting, quantity, title) in zip(axes, panels, strict=True):
        xs, curves = (args.num_bins, args.heads) if setting else (args.sigmas, gaussian)
        for curve in curves:  # a head, or a setting of the gaussian
            rows = [stats[(setting, curve, x, None) if setting else (curve, "gaussian", None, x)][quantity] for x in xs]
            axis.plot(xs, [r["median"] for r in rows], marker="o", label=curve)
            axis.fill_between(xs, [r["q25"] for r in rows], [r["q75"] for r in rows], alpha=0.2)
        axis.set(title=title, xlabel="K" if setting else "sigma", xscale="log", yscale="log")
        axis.minorticks_off()  # ticks at the measured values only
        axis.set_xticks(list(xs), [f"{x:g}" for x in xs])
        axis.legend(fontsize=8)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(figure)
    return True


def run(args: Args) -> dict:
    """The whole study: measure, print the tables, write the files; returns the JSON content."""
    args = dataclasses.replace(args, **QUICK) if args.quick else args
    torch.set_num_threads(1)  # fastest for these small networks
    try:  # before anything is measured: a folder that cannot be written fails now, in one line
        os.makedirs(args.output_dir, exist_ok=True)
        if not os.access(args.output_dir, os.W_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as error:
        raise UsageError(f"cannot write to --output-dir {args.output_dir!r}: {error.strerror}") from None
    state = torch.randn(1, args.obs_dim, generator=torch.Generator().manual_seed(args.seed), dtype=torch.float64)
    start, records, checks, stats = time.time(), [], [], {}  # stats: {(setting, head, K, sigma): {quantity: record}}
    cases = [(h, k, None) for h in args.heads for k in args.num_bins] + [("gaussian", None, s) for s in args.sigmas]
    for head, num_bins, sigma in cases:
        results, case_checks = study(head, args, state, num_bins, sigma)
        checks += case_checks
        for setting, quantities in results.items():
            for quantity, values in quantities.items():  # its statistics over the initializations
                v = values.numpy()
                median, q25, q75 = np.percentile(v, [50, 25, 75])
                spread = dict(mean=float(v.mean()), std=float(v.std(ddof=1)), median=float(median), q25=float(q25),
                              q75=float(q75), min=float(v.min()), max=float(v.max()))  # fmt: skip
                records.append(dict(setting=setting, head=head, num_bins=num_bins, sigma=sigma, quantity=quantity,
                                    n=v.size, **spread, values=v.tolist()))  # fmt: skip
                stats.setdefault((setting, head, num_bins, sigma), {})[quantity] = records[-1]
        case = f"K = {num_bins:2d}" if sigma is None else f"sigma = {sigma:g}"
        print(f"{head:>17} {case} measured ({time.time() - start:5.1f} s)", flush=True)
    seconds, zs = time.time() - start, [abs(check["z"]) for check in checks if check["z"] is not None]
    print("\n" + "\n\n".join(make_tables(stats, checks, args)) + "\n")
    print(f"Monte-Carlo checks: {len(zs)} with a z, largest |z| = {max(zs, default=0.0):.2f}; {len(checks) - len(zs)} "
          f"with fewer than {MIN_OFF_MODE} samples outside the modal bin (the exact variance comes from bins of "
          f"probability below {MIN_OFF_MODE} / samples)")  # fmt: skip
    command = " ".join(["python", os.path.basename(sys.argv[0]), *sys.argv[1:]])
    summary = dict(command=command, args=dataclasses.asdict(args), measure_seconds=seconds,
                   torch_version=torch.__version__, state=state.flatten().tolist(), records=records,
                   monte_carlo_checks=checks)  # fmt: skip
    with open(os.path.join(args.output_dir, "results.json"), "w") as file:
        json.dump(summary, file, indent=1)
    with open(os.path.join(args.output_dir, "results.csv"), "w") as file:  # every record but its values
        columns = [key for key in records[0] if key != "values"]
        rows = [columns] + [["" if record[c] is None else record[c] for c in columns] for record in records]
        file.writelines(",".join(map(str, row)) + "\n" for row in rows)
    if not write_plot(os.path.join(args.output_dir, "variance_bandit.png"), stats, args):
        print("plot skipped: matplotlib is not installed (pip install matplotlib to get variance_bandit.png)")
    print(f"measured in {seconds:.1f} s; results in {args.output_dir}")
    return summary


if __name__ == "__main__":
    try:
        run(tyro.cli(Args))
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
