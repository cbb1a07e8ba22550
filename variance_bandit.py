"""Policy-gradient variance of the discretized heads on a one-step bandit, computed exactly.

The seed paper ("Discretizing Continuous Action Space with Unimodal Probability
Distributions for On-Policy RL", section Variance Analysis, eqs. 13-16) argues that on a
one-step bandit with one action dimension in [-1, 1], a constant reward r(a) = R and a
freshly initialized network, the score-function estimator g = r(a_j) grad log p(j),
j ~ p, has a lower variance for the unimodal (Poisson) head, which has one output unit per
dimension, than for the ordinal head, which has K, and that larger K hurts the ordinal
head. This script measures that claim instead of restating it. For every head and K it
enumerates the K actions and computes the variance exactly (no sampling, no p(j) ~ 1/K
approximation), over many seeded initializations, with a Monte-Carlo estimate beside it as
a check. Beyond the paper's assumptions it also measures (a) a non-constant reward with a
baseline, where the signal-to-noise ratio |E g|^2 / tr Var g says more than the variance,
(b) the same after the policy has been trained on that bandit and has sharpened, and
(c) the gaussian head over a range of sigma, whose variance grows as sigma shrinks.

The networks are the training scripts' own: the policy-heads block below is a verbatim
copy (tests/test_copies.py keeps it identical), the torso is Agent.actor_torso with its
standard initialization. The critic is built (the Agent does) but unused.

Outputs in --output-dir: Markdown tables on the console, results.csv and results.json
(every figure, and the per-initialization values), TensorBoard scalars with K on the
x-axis (one run per head, so the heads overlay), and variance_bandit.png when matplotlib
is installed.

Usage:
    python variance_bandit.py                # the default study (a few minutes on 2 CPU cores)
    python variance_bandit.py --quick        # a smoke run, seconds
    python variance_bandit.py --heads ordinal unimodal-poisson --num-bins 11 51 --num-inits 400
    tensorboard --logdir runs/variance_bandit/tensorboard
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.distributions import Beta, Categorical, Distribution, Independent, Normal

# The discrete heads this script compares; unimodal-<variant> is --policy unimodal with
# --unimodal-variant <variant> in the training scripts.
HEAD_LABELS = ("gibbs", "ordinal", "unimodal-poisson", "unimodal-paper", "unimodal-released")
HeadLabel = Literal["gibbs", "ordinal", "unimodal-poisson", "unimodal-paper", "unimodal-released"]


@dataclass
class Args:
    # --- the bandit (the paper's setting) ---
    heads: tuple[HeadLabel, ...] = HEAD_LABELS
    """discrete heads to measure (unimodal-<variant>: --policy unimodal --unimodal-variant <variant>)"""
    num_bins: tuple[int, ...] = (3, 5, 7, 9, 11, 15, 21, 31, 41, 51)
    """values of K, the number of bins of the one action dimension"""
    num_inits: int = 100
    """random network initializations per head and K, seeds --seed ... --seed + num-inits - 1
    (a seed gives the same torso to every head and K: the comparisons are paired)"""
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
    """peak of the non-constant reward r(a) = 1 - (a - peak)^2, off-centre; 0.4 is a bin for
    K = 11, 21, 31, 41, 51 and never midway between two bins of the default K (no tied optimum)"""

    # --- beyond the paper: training on the bandit ---
    train_steps: tuple[int, ...] = (30, 100)
    """measure again after this many steps of exact expected-gradient ascent on the
    non-constant reward (Adam on E[r] computed by enumeration: no sampling noise)"""
    learning_rate: float = 1e-3
    """Adam learning rate of that training (with exact gradients, 100 steps sharpen gibbs and ordinal)"""

    # --- Monte-Carlo check of the exact variance ---
    mc_inits: int = 2
    """initializations (the first ones) that also get a Monte-Carlo estimate, per head and K"""
    mc_samples: int = 20_000
    """sampled actions per Monte-Carlo estimate of a discrete head"""

    # --- beyond the paper: the gaussian reference ---
    sigmas: tuple[float, ...] = (1.0, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01)
    """standard deviations of the gaussian head (its log-std parameter is set to log sigma)"""
    quadrature_points: int = 321
    """trapezoid nodes on mean +- 8 sigma for the gaussian's expectations"""
    gaussian_mc_samples: int = 20_000
    """sampled actions per Monte-Carlo check of the gaussian"""
    gaussian_mc_batch_size: int = 100
    """the gaussian's check differentiates minibatch means of this many samples (one backward pass each)"""

    # --- run ---
    quick: bool = False
    """smoke run, seconds: 8 initializations, K in (3, 11, 51), 30 training steps, 3 sigmas,
    smaller Monte-Carlo checks (overrides those options)"""
    output_dir: str = "runs/variance_bandit"
    """folder for results.csv, results.json, variance_bandit.png and tensorboard/ (replaced)"""
    torch_threads: int = 1
    """torch CPU threads; one is fastest for these small networks"""
    plot: bool = True
    """write variance_bandit.png (needs matplotlib, which is optional)"""


QUICK_SETTINGS = {
    "num_inits": 8,
    "num_bins": (3, 11, 51),
    "train_steps": (30,),
    "mc_inits": 1,
    "mc_samples": 4000,
    "sigmas": (1.0, 0.1, 0.01),
    "gaussian_mc_samples": 4000,
}


# ======================================================================================
# Policy heads. This block (down to the "end of policy heads" line) is copied verbatim
# into every script of the project; tests/test_copies.py keeps the copies identical.
# Every head turns torso features into a torch Distribution over its own sample space
# (Gaussian/Beta variates or bin indices) and maps samples to actions in [-1, 1]^D.
# ======================================================================================

HEADS = ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal")
UNIMODAL_VARIANTS = ("poisson", "paper", "released")
DEFAULT_TAU = {"unimodal": 2.5, "gibbs": 1.5}  # the paper's settings


class UsageError(Exception):
    """Bad input from the user: printed as one line, the script exits with status 2."""


def resolved_tau(args) -> float | None:
    """The temperature the head uses (the start value of a learned one): --tau, or the paper's
    default for the head; a learned tau whose default is not inside its bounds starts midway."""
    if args.policy not in DEFAULT_TAU:
        return None
    if args.tau is not None:
        return args.tau
    tau = DEFAULT_TAU[args.policy]
    if args.learn_tau and not args.tau_min < tau < args.tau_max:
        return (args.tau_min + args.tau_max) / 2  # gibbs' 1.5 sits on the paper's lower bound
    return tau


def check_policy_args(args) -> None:
    """Reject head settings that have no meaning, with a message that says why."""
    if args.policy not in HEADS:
        raise UsageError(f"unknown --policy {args.policy!r}; choose one of {', '.join(HEADS)}")
    if args.policy in ("gibbs", "ordinal", "unimodal") and args.num_bins < 2:
        raise UsageError(f"--num-bins must be at least 2 (got {args.num_bins})")
    if args.tau is not None and args.policy not in DEFAULT_TAU:
        raise UsageError(f"--tau applies to the gibbs and unimodal heads, not to {args.policy}")
    if args.learn_tau and args.policy not in DEFAULT_TAU:
        raise UsageError(f"--learn-tau applies to the gibbs and unimodal heads, not to {args.policy}")
    tau = resolved_tau(args)
    if tau is not None and not tau > 0:
        raise UsageError(f"--tau must be positive (got {tau})")
    if args.learn_tau:
        if not args.tau_min > 0:
            raise UsageError(f"--tau-min must be positive (got {args.tau_min})")
        if args.tau_min >= args.tau_max:
            raise UsageError(f"--tau-min ({args.tau_min}) must be below --tau-max ({args.tau_max})")
        if not args.tau_min < tau < args.tau_max:
            raise UsageError(
                f"a learned temperature starts at --tau = {tau}, which must lie strictly between "
                f"--tau-min {args.tau_min} and --tau-max {args.tau_max}"
            )


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    """Orthogonal weights and a constant bias, the usual initialization of on-policy baselines."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class ClampedBeta(Beta):
    """Beta whose samples stay in [eps, 1 - eps]: float32 sampling can return exactly 0 or 1,
    whose log-density is -inf. The clamped value is what gets stored and trained on."""

    eps = 1e-6

    def sample(self, sample_shape=()):
        return super().sample(sample_shape).clamp(self.eps, 1.0 - self.eps)


class GaussianHead(nn.Module):
    """Diagonal Gaussian: the mean from the torso, a state-independent log-std (init 0).
    The raw sample is stored and trained on; only the environment sees it clipped.
    gaussian-tanh puts tanh on the mean only (no squashing of samples, no Jacobian)."""

    def __init__(self, hidden: int, action_dim: int, tanh_mean: bool):
        super().__init__()
        self.mean = layer_init(nn.Linear(hidden, action_dim), std=0.01)
        self.log_std = nn.Parameter(torch.zeros(action_dim))
        self.tanh_mean = tanh_mean

    def forward(self, features: torch.Tensor) -> Distribution:
        mean = self.mean(features)
        if self.tanh_mean:
            mean = torch.tanh(mean)
        std = self.log_std.exp().expand_as(mean)
        return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        return sample.clamp(-1.0, 1.0)

    def deterministic(self, dist: Distribution) -> torch.Tensor:
        return dist.base_dist.loc

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        return {"std": self.log_std.exp().mean().item()}


class BetaHead(nn.Module):
    """Beta(alpha, beta) on [0, 1] per dimension, action = 2x - 1 (Chou et al. 2017).
    alpha, beta = 1 + softplus(.) keeps the density bounded and unimodal."""

    def __init__(self, hidden: int, action_dim: int):
        super().__init__()
        self.concentrations = layer_init(nn.Linear(hidden, 2 * action_dim), std=0.01)

    def forward(self, features: torch.Tensor) -> Distribution:
        alpha, beta = (1.0 + F.softplus(self.concentrations(features))).chunk(2, dim=-1)
        return Independent(ClampedBeta(alpha, beta, validate_args=False), 1, validate_args=False)

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        return 2.0 * sample - 1.0

    def deterministic(self, dist: Distribution) -> torch.Tensor:
        return dist.base_dist.mean

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        base = self(features).base_dist
        return {"concentration": (base.concentration1 + base.concentration0).mean().item()}


class Temperature(nn.Module):
    """Softmax temperature, one per action dimension: fixed, or learned as
    tau = tau_min + (tau_max - tau_min) * sigmoid(rho). The smooth map passes a gradient
    everywhere; a hard clamp would pass none at the bound."""

    def __init__(self, action_dim: int, tau: float, learn: bool, tau_min: float, tau_max: float):
        super().__init__()
        self.learn, self.tau_min, self.tau_max = learn, tau_min, tau_max
        if learn:
            fraction = (tau - tau_min) / (tau_max - tau_min)
            self.rho = nn.Parameter(torch.full((action_dim,), math.log(fraction / (1.0 - fraction))))
        else:
            self.register_buffer("fixed", torch.full((action_dim,), float(tau)))

    def forward(self) -> torch.Tensor:
        if self.learn:
            return self.tau_min + (self.tau_max - self.tau_min) * torch.sigmoid(self.rho)
        return self.fixed


def ordinal_logits(log_s: torch.Tensor, log_not_s: torch.Tensor) -> torch.Tensor:
    """L_k = sum_{j<=k} log s_j + sum_{j>k} log(1 - s_j) along the last axis (Tang & Agrawal 2020)."""
    cumulative_not = log_not_s.cumsum(-1)
    return log_s.cumsum(-1) + (cumulative_not[..., -1:] - cumulative_not)


def log_one_minus_softmax(z: torch.Tensor) -> torch.Tensor:
    """log(1 - softmax(z)) exactly: logsumexp of the other logits minus logsumexp of all.
    (log1p(-p) on a rounded p loses everything once p is within float eps of 1.)"""
    num_bins = z.shape[-1]
    diagonal = torch.eye(num_bins, dtype=torch.bool, device=z.device)
    others = z.unsqueeze(-2).masked_fill(diagonal, float("-inf"))  # row k: every logit but z_k
    return others.logsumexp(-1) - z.logsumexp(-1, keepdim=True)


class DiscreteHead(nn.Module):
    """Factorized categorical over K bins per dimension; bin j stands for -1 + 2j / (K - 1).
    Subclasses define logits(features) of shape (batch, action_dim, K)."""

    def __init__(self, action_dim: int, num_bins: int):
        super().__init__()
        self.action_dim, self.num_bins = action_dim, num_bins
        self.register_buffer("bin_values", torch.linspace(-1.0, 1.0, num_bins))

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, features: torch.Tensor) -> Distribution:
        bins = Categorical(logits=self.logits(features), validate_args=False)
        return Independent(bins, 1, validate_args=False)

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        return self.bin_values[sample.long()]

    def deterministic(self, dist: Distribution) -> torch.Tensor:
        return dist.base_dist.probs.argmax(-1)

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        modal_mass, mode = self(features).base_dist.probs.max(-1)
        mode_at_end = ((mode == 0) | (mode == self.num_bins - 1)).float().mean(0)
        stats = {
            "modal_mass": modal_mass.mean().item(),
            "end_bin_mode_share": mode_at_end.mean().item(),
            "end_bin_mode_share_max": mode_at_end.max().item(),
        }
        if hasattr(self, "temperature"):
            stats["tau"] = self.temperature().mean().item()
        return stats


class GibbsHead(DiscreteHead):
    """Plain softmax over K logits per dimension, divided by a temperature."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int, temperature: Temperature):
        super().__init__(action_dim, num_bins)
        self.scores = layer_init(nn.Linear(hidden, action_dim * num_bins), std=0.01)
        self.temperature = temperature

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        scores = self.scores(features).unflatten(-1, (self.action_dim, self.num_bins))
        return scores / self.temperature().unsqueeze(-1)


class OrdinalHead(DiscreteHead):
    """Ordinal parameterization (Tang & Agrawal 2020): s_j = sigmoid(l_j), logits L_k as in
    ordinal_logits. Since L_k - L_0 = l_1 + ... + l_k, it is a softmax over a cumulative
    sum of the network outputs (l_0 has no effect)."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int):
        super().__init__(action_dim, num_bins)
        self.scores = layer_init(nn.Linear(hidden, action_dim * num_bins), std=0.01)

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        scores = self.scores(features).unflatten(-1, (self.action_dim, self.num_bins))
        return ordinal_logits(F.logsigmoid(scores), F.logsigmoid(-scores))


class UnimodalHead(DiscreteHead):
    """The seed paper's head: ONE output per dimension, the Poisson rate f = softplus(x) > 0.
    h_j = j log f - f - log j!  (log Poisson pmf, the paper's eq. 2 with lambda = f(s)).
    poisson:  p = softmax(+h / tau). The paper prints exp(-h / tau) (its eq. 4); with h the
              log-pmf that sign puts the MINIMUM near f. With the plus sign, h / tau is concave
              in j (second difference log(j / (j + 1)) < 0), so p is unimodal for every f, tau
              and K, with its mode at clip(floor(f), 0, K - 1) whatever tau.
    paper:    the printed extra ordinal step (eq. 5) on top of p: softmax of
              sum_{j<=l} log p_j + sum_{j>l} log(1 - p_j). Its successive differences are
              logit(p_l), positive only where p_l > 1/2, so the mode sits at bin 0.
    released: the per-bin transform of the paper's released code, logit_i =
              (K - i) log p_i + i log(1 - p_i), with j = 1..K and rate bias 0."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int, temperature: Temperature, variant: str):
        super().__init__(action_dim, num_bins)
        if variant not in UNIMODAL_VARIANTS:
            raise UsageError(f"unknown --unimodal-variant {variant!r}; choose one of {', '.join(UNIMODAL_VARIANTS)}")
        self.variant, self.temperature = variant, temperature
        first_count = 1 if variant == "released" else 0
        counts = torch.arange(first_count, first_count + num_bins, dtype=torch.float32)
        self.register_buffer("counts", counts)
        self.register_buffer("log_factorial", torch.lgamma(counts + 1.0))  # lgamma: j! overflows float32 at 35
        # softplus(0) = 0.69 would put the initial mode at bin 0 (action -1) for every K:
        # start at f0 = (K - 1) / 2 + 0.5 instead, whose floor is the centre bin.
        initial_rate = (num_bins - 1) / 2 + 0.5
        bias = 0.0 if variant == "released" else math.log(math.expm1(initial_rate))
        self.rate = layer_init(nn.Linear(hidden, action_dim), std=0.01, bias=bias)

    def poisson_rate(self, features: torch.Tensor) -> torch.Tensor:
        # + 1e-6: softplus underflows to 0 in float32 for very negative inputs (log 0 = -inf)
        return F.softplus(self.rate(features)) + 1e-6

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        rate = self.poisson_rate(features).unsqueeze(-1)
        log_pmf = self.counts * rate.log() - rate - self.log_factorial
        z = log_pmf / self.temperature().unsqueeze(-1)
        if self.variant == "poisson":
            return z
        log_p, log_not_p = z.log_softmax(-1), log_one_minus_softmax(z)
        if self.variant == "paper":
            return ordinal_logits(log_p, log_not_p)
        bin_index = torch.arange(self.num_bins, dtype=z.dtype, device=z.device)
        return (self.num_bins - bin_index) * log_p + bin_index * log_not_p

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        return super().diagnostics(features) | {"poisson_rate": self.poisson_rate(features).mean().item()}


def make_head(args, hidden: int, action_dim: int) -> nn.Module:
    if args.policy in ("gaussian", "gaussian-tanh"):
        return GaussianHead(hidden, action_dim, tanh_mean=args.policy == "gaussian-tanh")
    if args.policy == "beta":
        return BetaHead(hidden, action_dim)
    if args.policy == "ordinal":
        return OrdinalHead(hidden, action_dim, args.num_bins)
    temperature = Temperature(action_dim, resolved_tau(args), args.learn_tau, args.tau_min, args.tau_max)
    if args.policy == "gibbs":
        return GibbsHead(hidden, action_dim, args.num_bins, temperature)
    return UnimodalHead(hidden, action_dim, args.num_bins, temperature, args.unimodal_variant)


class Agent(nn.Module):
    """Separate policy and value MLPs (two tanh hidden layers each), the policy ending in a head."""

    def __init__(self, obs_dim: int, action_dim: int, args):
        super().__init__()
        check_policy_args(args)
        hidden, value_hidden = args.hidden_size, args.value_hidden_size
        self.actor_torso = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh()
        )
        self.head = make_head(args, hidden, action_dim)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, value_hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(value_hidden, value_hidden)),
            nn.Tanh(),
            layer_init(nn.Linear(value_hidden, 1), std=1.0),
        )

    def distribution(self, obs: torch.Tensor) -> Distribution:
        return self.head(self.actor_torso(obs))

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        """A sample of the distribution as an action in [-1, 1]^D."""
        return self.head.to_unit_action(sample)

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action in [-1, 1]^D: mean (gaussian, beta) or modal bin (discrete)."""
        return self.head.to_unit_action(self.head.deterministic(self.distribution(obs)))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def diagnostics(self, obs: torch.Tensor) -> dict[str, float]:
        return self.head.diagnostics(self.actor_torso(obs))


# ============================== end of policy heads ===================================


# ======================================================================================
# The bandit. One fixed state, one action dimension; a head's actions are its K bins (or,
# for the gaussian, quadrature nodes), enumerated with their probabilities (weights).
# ======================================================================================

PARAMETER_GROUPS = ("output", "torso")  # the head's Linear (and log-std) vs Agent.actor_torso


@dataclass
class HeadSettings:
    """The fields of the training scripts' Args that the heads block reads (Agent, make_head)."""

    policy: str
    num_bins: int
    tau: float | None = None
    learn_tau: bool = False  # the paper's fixed temperature
    tau_min: float = 1.5
    tau_max: float = 3.0
    unimodal_variant: str = "poisson"
    hidden_size: int = 128
    value_hidden_size: int = 1  # the critic is built after the actor (so it leaves the actor's
    # initialization unchanged) and never used here: keep it tiny


def head_settings(label: str, num_bins: int, args: Args) -> HeadSettings:
    policy, _, variant = label.partition("-")
    tau = {"unimodal": args.unimodal_tau, "gibbs": args.gibbs_tau}.get(policy)
    return HeadSettings(policy, num_bins, tau=tau, unimodal_variant=variant or "poisson", hidden_size=args.hidden_size)


class BanditPolicy(nn.Module):
    """An Agent's policy at the bandit's one fixed state, as a module whose forward gives
    log-probabilities, so that torch.func can differentiate it with the parameters as inputs."""

    def __init__(self, agent: Agent, state: torch.Tensor):
        super().__init__()
        self.agent = agent
        self.register_buffer("state", state.view(1, -1))

    def distribution(self) -> Distribution:
        return self.agent.distribution(self.state)

    def forward(self, samples: torch.Tensor | None = None) -> torch.Tensor:
        """log pi of samples of the head's distribution, shape (n, 1, 1), as (n,); with None,
        log p_j of every bin j of a discrete head, in order: the Categorical's normalized
        logits, the same numbers as log_prob of each bin index without its (K, K) broadcast."""
        distribution = self.distribution()
        if samples is None:
            return distribution.base_dist.logits.flatten()
        return distribution.log_prob(samples).squeeze(-1)


def parameter_group(name: str) -> str | None:
    if name.startswith("agent.head."):
        return "output"
    if name.startswith("agent.actor_torso."):
        return "torso"
    return None  # the critic


def fixed_state(args: Args) -> torch.Tensor:
    generator = torch.Generator().manual_seed(args.seed)
    return torch.randn(args.obs_dim, generator=generator, dtype=torch.float64)


def make_policies(settings: HeadSettings, seeds: range, state: torch.Tensor) -> list[BanditPolicy]:
    """One policy per seed, initialized exactly as the training scripts do (torch.manual_seed,
    then Agent), then cast to float64 so that the exact moments are exact to ~1e-16."""
    policies = []
    for seed in seeds:
        torch.manual_seed(seed)
        policies.append(BanditPolicy(Agent(state.numel(), 1, settings), state).double())
    return policies


def stacked_actor_parameters(policies: list[BanditPolicy]) -> dict[str, torch.Tensor]:
    """The actor's parameters of every policy, stacked along a leading initialization axis."""
    names = [name for name, _ in policies[0].named_parameters() if parameter_group(name)]
    return {name: torch.stack([dict(p.named_parameters())[name].detach() for p in policies]) for name in names}


def score_grams(
    base: BanditPolicy, params: dict[str, torch.Tensor], samples: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """For each initialization i (leading axis of params and of samples, (N, n, 1, 1);
    samples None: every bin of a discrete head): log pi(sample_k) for every k, and per
    parameter group the Gram matrix S S^T of the scores S[k] = grad log pi(sample_k). The
    Gram matrices are all the exact moments need (see estimator_moments).

    They are computed without forming S (n x 18k numbers per initialization): at one state,
    the gradient of log pi_k with respect to a Linear layer y = W x + b is delta_k x^T and
    delta_k, with delta_k = d log pi_k / dy, so over that layer's parameters
    <grad log pi_j, grad log pi_k> = (delta_j . delta_k) (|x|^2 + 1). The deltas come from
    torch.func.jacrev with respect to zero perturbations added to each layer's output (a
    forward hook), the inputs x from the same hook; any parameter outside a Linear (the
    gaussian's log-std) is differentiated directly. All autograd, vectorized over the
    initializations with torch.func.vmap."""
    linears = {
        name: module
        for name, module in base.named_modules()
        if isinstance(module, nn.Linear) and parameter_group(f"{name}.weight") and f"{name}.weight" in params
    }
    in_linear = {f"{name}.{kind}" for name in linears for kind in ("weight", "bias")}
    dtype = next(iter(params.values())).dtype

    def log_pi(other, linear_params, points, perturbations):
        layer_inputs = {}

        def perturb(name):
            def hook(module, inputs, output):
                if name in layer_inputs:  # the identity assumes one call per forward
                    raise RuntimeError(f"{name} ran twice in one forward")
                layer_inputs[name] = inputs[0]
                return output + perturbations[name]

            return hook

        handles = [module.register_forward_hook(perturb(name)) for name, module in linears.items()]
        try:
            log_probs = torch.func.functional_call(base, {**other, **linear_params}, (points,))
        finally:
            for handle in handles:
                handle.remove()
        return log_probs, (log_probs, layer_inputs)

    def one_initialization(theta, points):
        other = {name: value for name, value in theta.items() if name not in in_linear}
        linear_params = {name: value for name, value in theta.items() if name in in_linear}
        zeros = {name: torch.zeros(1, module.out_features, dtype=dtype) for name, module in linears.items()}
        (other_jacobian, deltas), (log_probs, layer_inputs) = torch.func.jacrev(log_pi, argnums=(0, 3), has_aux=True)(
            other, linear_params, points, zeros
        )
        grams = {group: 0.0 for group in PARAMETER_GROUPS}
        for name in linears:
            delta = deltas[name].flatten(1)  # (n, out_features)
            input_norm = (layer_inputs[name] ** 2).sum()
            grams[parameter_group(f"{name}.weight")] += (delta @ delta.T) * (input_norm + 1.0)
        for name, jacobian in other_jacobian.items():
            scores = jacobian.flatten(1)
            grams[parameter_group(name)] += scores @ scores.T
        return log_probs, grams

    return torch.func.vmap(one_initialization, in_dims=(0, None if samples is None else 0))(params, samples)


def estimator_moments(
    weights: torch.Tensor, rewards: torch.Tensor, grams: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Exact moments of the score-function estimator g = r(a) grad log pi(a), a ~ pi (the
    paper's eq. 13), per initialization: weights (N, n) are the probabilities of the
    enumerated actions (or quadrature weights), rewards (N, n) r(a) with any baseline
    already subtracted, grams the S S^T of score_grams. With w r the weighted rewards,
    E g = sum_k w_k r_k S_k, so |E g|^2 = (w r)^T S S^T (w r), and
    tr Var g = sum_k w_k r_k^2 |S_k|^2 - |E g|^2: eq. 14's first line, without the
    p(j) ~ 1/K approximation and without assuming E g = 0, summed over the parameters."""
    weighted = weights * rewards
    moments = {}
    for group in PARAMETER_GROUPS:
        gram = grams[group]
        second_moment = (weighted * rewards * gram.diagonal(dim1=-2, dim2=-1)).sum(-1)
        mean_square = torch.einsum("nj,njk,nk->n", weighted, gram, weighted)
        moments[f"mean_sq_{group}"], moments[f"tr_var_{group}"] = mean_square, second_moment - mean_square
    moments["mean_sq"] = sum(moments[f"mean_sq_{group}"] for group in PARAMETER_GROUPS)
    moments["tr_var"] = sum(moments[f"tr_var_{group}"] for group in PARAMETER_GROUPS)
    moments["snr"] = moments["mean_sq"] / moments["tr_var"]
    return moments


def quadratic_reward(actions: torch.Tensor, peak: float) -> torch.Tensor:
    """r(a) = 1 - (a - peak)^2 on the executed action a in [-1, 1]: maximal off-centre."""
    return 1.0 - (actions - peak) ** 2


def monte_carlo_variance(
    policy: BanditPolicy, reward_of_action, baseline: float, num_samples: int, seed: int
) -> tuple[float, float]:
    """tr Var g estimated the way a training step meets g, independently of the enumeration:
    actions sampled by the head's own dist.sample(), g = (r(a) - b) grad log pi(a) by ordinary
    backward passes (one per distinct sample: a bin drawn twice has the same gradient).
    Returns the unbiased estimate sum_n |g_n - mean g|^2 / (n - 1) and its standard error,
    the standard deviation of |g_n - mean g|^2 over sqrt(n) (delta method)."""
    torch.manual_seed(seed)
    parameters = [value for name, value in policy.named_parameters() if parameter_group(name)]
    with torch.no_grad():
        samples = policy.distribution().sample((num_samples,)).flatten()
    distinct, counts = torch.unique(samples, return_counts=True)
    if len(distinct) == 1:  # every sample in one bin: no spread seen (rounding would leave ~1e-44)
        return 0.0, 0.0
    rows = []
    for value in distinct:
        gradient = torch.autograd.grad(policy(value.view(1, 1, 1)).sum(), parameters)
        rows.append(torch.cat([part.flatten() for part in gradient]))
    coefficients = reward_of_action(policy.agent.to_unit_action(distinct)) - baseline
    estimates = coefficients[:, None] * torch.stack(rows)  # g for each distinct sample
    counts = counts.to(estimates.dtype)
    mean = (counts[:, None] * estimates).sum(0) / num_samples
    deviations = ((estimates - mean) ** 2).sum(1)
    variance = (counts * deviations).sum() / (num_samples - 1)
    mean_deviation = (counts * deviations).sum() / num_samples
    spread = ((counts * (deviations - mean_deviation) ** 2).sum() / (num_samples - 1)).sqrt()
    return variance.item(), (spread / math.sqrt(num_samples)).item()


def monte_carlo_variance_minibatch(
    policy: BanditPolicy, reward_of_action, baseline: float, num_samples: int, batch_size: int, seed: int
) -> tuple[float, float]:
    """The same check for a head with a continuous sample space (the gaussian), where single
    estimates are heavy-tailed and every sample needs its own backward pass. Actions are
    sampled in minibatches of batch_size; each minibatch's mean estimate is one ordinary
    backward pass, as in a training step. Its variance is Var[g] / batch_size, so
    tr Var g ~ batch_size * sum_m |G_m - mean G|^2 / (M - 1), with standard error
    batch_size * sd(|G_m - mean G|^2) / sqrt(M); minibatch means are close to normal, so
    this error is well calibrated where a per-sample one is not."""
    torch.manual_seed(seed)
    parameters = [value for name, value in policy.named_parameters() if parameter_group(name)]
    rows = []
    for _ in range(num_samples // batch_size):
        with torch.no_grad():
            samples = policy.distribution().sample((batch_size,))  # (batch, 1, 1)
        coefficients = reward_of_action(policy.agent.to_unit_action(samples).flatten()) - baseline
        gradient = torch.autograd.grad((coefficients * policy(samples)).mean(), parameters)
        rows.append(torch.cat([part.flatten() for part in gradient]))
    means = torch.stack(rows)
    deviations = ((means - means.mean(0)) ** 2).sum(1)
    variance = batch_size * deviations.sum() / (len(rows) - 1)
    standard_error = batch_size * deviations.std() / math.sqrt(len(rows))
    return variance.item(), standard_error.item()


def discrete_head_study(label: str, num_bins: int, args: Args, state: torch.Tensor) -> tuple[dict, list[dict]]:
    """Every measurement of one discrete head at one K: {setting: {quantity: (N,) array}}
    and the Monte-Carlo checks."""
    seeds = range(args.seed, args.seed + args.num_inits)
    policies = make_policies(head_settings(label, num_bins, args), seeds, state)
    base = policies[0]
    params = stacked_actor_parameters(policies)
    actions = base.agent.to_unit_action(torch.arange(num_bins))  # a_j = -1 + 2j / (K - 1)
    reward = quadratic_reward(actions, args.reward_peak).expand(len(seeds), -1)
    constant = torch.full_like(reward, args.constant_reward)
    results = {}

    def measure(theta: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        with torch.no_grad():
            log_probs, grams = score_grams(base, theta)
        probs = log_probs.exp()
        expected_reward = (probs * reward).sum(-1, keepdim=True)
        at_constant = estimator_moments(probs, constant, grams)
        quadratic = estimator_moments(probs, reward - expected_reward, grams)  # baseline b = E[r]
        quadratic["tr_var_no_baseline"] = estimator_moments(probs, reward, grams)["tr_var"]
        quadratic["tr_var_constant"] = at_constant["tr_var"]  # how sharp: sum_j p_j |grad log p_j|^2 R^2
        quadratic["expected_reward"] = expected_reward.squeeze(-1)
        quadratic["modal_mass"] = probs.max(-1).values
        return at_constant, quadratic

    results["constant_init"], results["quadratic_init"] = measure(params)

    checks = []
    for index in range(min(args.mc_inits, len(seeds))):
        expected = float(results["quadratic_init"]["expected_reward"][index])
        for setting, reward_of_action, baseline in (
            ("constant_init", lambda a: torch.full_like(a, args.constant_reward), 0.0),
            ("quadratic_init", lambda a: quadratic_reward(a, args.reward_peak), expected),
        ):
            estimate, standard_error = monte_carlo_variance(
                policies[index], reward_of_action, baseline, args.mc_samples, seed=args.seed + 7919 * (index + 1)
            )
            exact = float(results[setting]["tr_var"][index])
            checks.append(
                {
                    "setting": setting,
                    "head": label,
                    "num_bins": num_bins,
                    "init": index,
                    "exact": exact,
                    "monte_carlo": estimate,
                    "standard_error": standard_error,
                    "z": (estimate - exact) / standard_error if standard_error > 0 else None,  # None: no spread seen
                }
            )

    if args.train_steps:
        # Exact expected-gradient ascent on J = sum_j p_j r(a_j) (no sampling noise): one Adam
        # over the stacked parameters of all initializations is N independent Adams, since
        # Adam acts elementwise and the sum of the N objectives separates.
        theta = {name: value.clone().requires_grad_() for name, value in params.items()}
        optimizer = torch.optim.Adam(theta.values(), lr=args.learning_rate, eps=1e-5, fused=True)
        log_pi = torch.func.vmap(lambda t: torch.func.functional_call(base, t, ()))
        for step in range(1, max(args.train_steps) + 1):
            objective = (log_pi(theta).exp() * reward).sum()
            optimizer.zero_grad()
            (-objective).backward()
            optimizer.step()
            if step in args.train_steps:
                detached = {name: value.detach() for name, value in theta.items()}
                results[f"quadratic_trained{step}"] = measure(detached)[1]
    return results, checks


def gaussian_study(sigma: float, args: Args, state: torch.Tensor) -> tuple[dict, list[dict]]:
    """The gaussian head with its log-std set to log sigma. It has no finite enumeration:
    expectations are taken by trapezoid quadrature on quadrature_points nodes over
    mean +- 8 sigma (spectrally accurate for these smooth Gaussian-weighted integrands; the
    clip of the action to [-1, 1] in the reward adds a kink, an O(h^2) error), and checked
    against Monte Carlo on sampled actions."""
    seeds = range(args.seed, args.seed + args.num_inits)
    policies = make_policies(HeadSettings("gaussian", 2, hidden_size=args.hidden_size), seeds, state)
    for policy in policies:
        with torch.no_grad():
            policy.agent.head.log_std.fill_(math.log(sigma))
    base = policies[0]
    params = stacked_actor_parameters(policies)
    with torch.no_grad():
        means = torch.stack([policy.distribution().base_dist.loc.flatten() for policy in policies])  # (N, 1)
    nodes = torch.linspace(-8.0, 8.0, args.quadrature_points, dtype=torch.float64)
    weights = torch.exp(-0.5 * nodes**2)
    weights[0] *= 0.5
    weights[-1] *= 0.5
    weights = (weights / weights.sum()).expand(len(seeds), -1)  # normalized: sum w = 1 exactly
    samples = (means + sigma * nodes).view(len(seeds), -1, 1, 1)  # raw samples; the env sees them clipped
    with torch.no_grad():
        _, grams = score_grams(base, params, samples)
    reward = quadratic_reward(samples.flatten(1).clamp(-1.0, 1.0), args.reward_peak)
    expected_reward = (weights * reward).sum(-1, keepdim=True)
    at_constant = estimator_moments(weights, torch.full_like(reward, args.constant_reward), grams)
    quadratic = estimator_moments(weights, reward - expected_reward, grams)
    quadratic["tr_var_no_baseline"] = estimator_moments(weights, reward, grams)["tr_var"]
    quadratic["expected_reward"] = expected_reward.squeeze(-1)
    results = {"gaussian_constant": at_constant, "gaussian_quadratic": quadratic}

    checks = []
    for index in range(min(args.mc_inits, len(seeds))):
        expected = float(expected_reward[index])
        for setting, reward_of_action, baseline in (
            ("gaussian_constant", lambda a: torch.full_like(a, args.constant_reward), 0.0),
            ("gaussian_quadratic", lambda a: quadratic_reward(a, args.reward_peak), expected),
        ):
            estimate, standard_error = monte_carlo_variance_minibatch(
                policies[index],
                reward_of_action,
                baseline,
                args.gaussian_mc_samples,
                args.gaussian_mc_batch_size,
                seed=args.seed + 104729 * (index + 1) + round(1e6 * sigma),
            )
            exact = float(results[setting]["tr_var"][index])
            checks.append(
                {
                    "setting": setting,
                    "head": "gaussian",
                    "sigma": sigma,
                    "init": index,
                    "exact": exact,
                    "monte_carlo": estimate,
                    "standard_error": standard_error,
                    "z": (estimate - exact) / standard_error if standard_error > 0 else None,  # None: no spread seen
                }
            )
    return results, checks


# ======================================================================================
# Statistics over initializations, tables, files.
# ======================================================================================

SETTINGS = {
    "constant_init": "the paper's setting: r(a) = R, freshly initialized network",
    "quadratic_init": "r(a) = 1 - (a - peak)^2 with the baseline b = E[r], freshly initialized network",
    "quadratic_trained<steps>": "the same after that many steps of exact expected-gradient Adam on E[r]",
    "gaussian_constant": "gaussian head, log-std = log sigma, r(a) = R, freshly initialized",
    "gaussian_quadratic": "gaussian head, log-std = log sigma, r(clip(a)) quadratic with baseline E[r]",
}
QUANTITIES = {
    "tr_var": "tr Var[g] over all actor parameters (the estimator's total variance)",
    "tr_var_output": "its part over the head's output layer (and the gaussian's log-std)",
    "tr_var_torso": "its part over the torso (Agent.actor_torso)",
    "mean_sq": "|E g|^2, the squared norm of the true gradient",
    "mean_sq_output": "|E g|^2 over the output layer",
    "mean_sq_torso": "|E g|^2 over the torso",
    "snr": "signal-to-noise ratio |E g|^2 / tr Var[g] of one sampled estimate",
    "tr_var_no_baseline": "tr Var[g] of the same reward without the baseline",
    "tr_var_constant": "tr Var[g] of this policy under r(a) = R: R^2 times the trace of its Fisher information",
    "expected_reward": "E[r] under the policy",
    "modal_mass": "probability of the most likely bin",
}


def summarize(values: np.ndarray) -> dict[str, float]:
    q25, median, q75 = np.percentile(values, [25, 50, 75])
    return {
        "n": int(values.size),
        "mean": float(values.mean()),
        "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
        "median": float(median),
        "q25": float(q25),
        "q75": float(q75),
        "min": float(values.min()),
        "max": float(values.max()),
    }


def make_records(results: dict, head: str, num_bins: int | None, sigma: float | None) -> list[dict]:
    records = []
    for setting, quantities in results.items():
        for quantity, values in quantities.items():
            values = values.detach().numpy()
            records.append(
                {"setting": setting, "head": head, "num_bins": num_bins, "sigma": sigma, "quantity": quantity}
                | summarize(values)
                | {"values": values.tolist()}
            )
    return records


def number(value: float) -> str:
    return f"{value:.3g}"


def lookup(records: list[dict]) -> dict:
    return {(r["setting"], r["head"], r["num_bins"], r["sigma"], r["quantity"]): r for r in records}


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def discrete_tables(records: list[dict], checks: list[dict], args: Args) -> list[str]:
    """Markdown tables, rows K and columns heads, each with a title line."""
    table = lookup(records)
    heads = list(args.heads)

    def pivot(title: str, setting: str, cell) -> str:
        rows = []
        for num_bins in args.num_bins:
            row = [str(num_bins)]
            for head in heads:

                def get(quantity, _head=head, _k=num_bins):
                    return table[(setting, _head, _k, None, quantity)]

                row.append(cell(get))
            rows.append(row)
        return f"**{title}**\n\n" + markdown_table(["K"] + heads, rows)

    n, reward = args.num_inits, number(args.constant_reward)
    tables = [
        pivot(
            f"Paper's setting (r(a) = {reward}, at initialization): tr Var[g], mean ± std over {n} initializations",
            "constant_init",
            lambda get: f"{number(get('tr_var')['mean'])} ± {number(get('tr_var')['std'])}",
        ),
        pivot(
            "Paper's setting: tr Var[g], median [25 %, 75 %]",
            "constant_init",
            lambda get: (
                f"{number(get('tr_var')['median'])} [{number(get('tr_var')['q25'])}, {number(get('tr_var')['q75'])}]"
            ),
        ),
        pivot(
            "Paper's setting: tr Var[g] over the output layer / over the torso (means)",
            "constant_init",
            lambda get: f"{number(get('tr_var_output')['mean'])} / {number(get('tr_var_torso')['mean'])}",
        ),
    ]
    if checks:
        by_cell = {}
        for check in checks:
            by_cell.setdefault((check["head"], check["num_bins"]), []).append(check)
        rows = []
        for num_bins in args.num_bins:
            row = [str(num_bins)]
            for head in heads:
                zs = by_cell.get((head, num_bins), [])
                row.append(", ".join("all one bin" if c["standard_error"] == 0 else f"{c['z']:+.1f}" for c in zs))
            rows.append(row)
        tables.append(
            f"**Monte-Carlo check: (MC - exact) / SE, r = R then quadratic, for the first {args.mc_inits} "
            f"initialization(s), {args.mc_samples} samples each**\n\n" + markdown_table(["K"] + heads, rows)
        )
    peak = number(args.reward_peak)
    snapshots = [("quadratic_init", "at initialization")] + [
        (f"quadratic_trained{steps}", f"after {steps} Adam steps (lr {number(args.learning_rate)})")
        for steps in sorted(args.train_steps)
    ]
    for setting, when in snapshots:
        tables.append(
            pivot(
                f"r(a) = 1 - (a - {peak})^2 with baseline E[r], {when}: tr Var[g] mean | SNR median",
                setting,
                lambda get: f"{number(get('tr_var')['mean'])} &#124; {number(get('snr')['median'])}",
            )
        )
        tables.append(
            pivot(
                f"The policy {when}: E[r] | modal mass | tr Var[g] under r = R (means)",
                setting,
                lambda get: (
                    f"{get('expected_reward')['mean']:.3f} &#124; {get('modal_mass')['mean']:.2f} "
                    f"&#124; {number(get('tr_var_constant')['mean'])}"
                ),
            ),
        )
    return tables


def gaussian_table(records: list[dict], checks: list[dict], args: Args) -> str:
    table = lookup(records)
    rows = []
    for sigma in args.sigmas:
        constant = {
            q: table[("gaussian_constant", "gaussian", None, sigma, q)]
            for q in ("tr_var", "tr_var_output", "tr_var_torso")
        }
        quadratic = {
            q: table[("gaussian_quadratic", "gaussian", None, sigma, q)] for q in ("tr_var", "snr", "expected_reward")
        }
        zs = [c for c in checks if c["sigma"] == sigma]
        rows.append(
            [
                number(sigma),
                f"{number(constant['tr_var']['mean'])} ± {number(constant['tr_var']['std'])}",
                f"{number(constant['tr_var_output']['mean'])} / {number(constant['tr_var_torso']['mean'])}",
                number(quadratic["tr_var"]["mean"]),
                number(quadratic["snr"]["median"]),
                f"{quadratic['expected_reward']['mean']:.3f}",
                ", ".join("no spread" if c["standard_error"] == 0 else f"{c['z']:+.1f}" for c in zs),
            ]
        )
    header = ["sigma", "tr Var (r = R) mean ± std", "output / torso", "tr Var quadratic", "SNR median", "E[r]", "MC z"]
    return (
        f"**Gaussian reference (log-std = log sigma, at initialization, {args.num_inits} initializations; "
        f"quadrature; MC z = (MC - exact) / SE, r = R then quadratic)**\n\n" + markdown_table(header, rows)
    )


CSV_COLUMNS = (
    "setting",
    "head",
    "num_bins",
    "sigma",
    "quantity",
    "n",
    "mean",
    "std",
    "median",
    "q25",
    "q75",
    "min",
    "max",
)
CHECK_COLUMNS = ("setting", "head", "num_bins", "sigma", "init", "exact", "monte_carlo", "standard_error", "z")


def write_csv(path: str, rows: list[dict], columns: tuple[str, ...]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({column: "" if row.get(column) is None else row.get(column) for column in columns})


def write_tensorboard(directory: str, records: list[dict]) -> None:
    """One TensorBoard run per head (so the heads overlay in each chart), tags
    <setting>/<quantity>_<mean|median>; the step is K, and for the gaussian 1 / sigma."""
    from torch.utils.tensorboard import SummaryWriter  # imported here: TensorBoard stays optional for imports

    shutil.rmtree(directory, ignore_errors=True)  # this script's own folder: no stale points from a rerun
    writers = {}
    for record in records:
        head = record["head"]
        if head not in writers:
            writers[head] = SummaryWriter(os.path.join(directory, head))
        step = record["num_bins"] if record["sigma"] is None else round(1.0 / record["sigma"])
        for statistic in ("mean", "median"):
            value = record[statistic]
            if math.isfinite(value):
                writers[head].add_scalar(f"{record['setting']}/{record['quantity']}_{statistic}", value, step)
    for writer in writers.values():
        writer.close()


def write_plot(path: str, records: list[dict], args: Args) -> bool:
    """variance_bandit.png, or False when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        return False
    table = lookup(records)
    last = f"quadratic_trained{max(args.train_steps)}" if args.train_steps else None
    panels = [
        ("constant_init", "tr_var", "paper's setting: tr Var[g] (r = R)"),
        ("quadratic_init", "snr", "quadratic r, baseline, init: SNR"),
        ("quadratic_init", "tr_var", "quadratic r, baseline, init: tr Var[g]"),
    ]
    if last:
        panels += [
            (last, "snr", f"after {max(args.train_steps)} steps: SNR"),
            (last, "tr_var_constant", f"after {max(args.train_steps)} steps: tr Var[g] under r = R"),
        ]
    figure, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    axes = axes.flatten()
    for axis, (setting, quantity, title) in zip(axes, panels, strict=False):
        for head in args.heads:
            rows = [table[(setting, head, k, None, quantity)] for k in args.num_bins]
            median = [r["median"] for r in rows]
            axis.plot(args.num_bins, median, marker="o", label=head)
            axis.fill_between(args.num_bins, [r["q25"] for r in rows], [r["q75"] for r in rows], alpha=0.2)
        axis.set(title=title, xlabel="K", xscale="log", yscale="log")
        axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())  # only the measured K as ticks
        axis.set_xticks(list(args.num_bins), [str(k) for k in args.num_bins])
    axes[0].legend(fontsize=8)
    axis = axes[len(panels)]
    for setting, label in (("gaussian_constant", "r = R"), ("gaussian_quadratic", "quadratic r, baseline")):
        rows = [table[(setting, "gaussian", None, s, "tr_var")] for s in args.sigmas]
        axis.plot(args.sigmas, [r["median"] for r in rows], marker="o", label=label)
        axis.fill_between(args.sigmas, [r["q25"] for r in rows], [r["q75"] for r in rows], alpha=0.2)
    axis.set(title="gaussian reference: tr Var[g]", xlabel="sigma", xscale="log", yscale="log")
    axis.legend(fontsize=8)
    for axis in axes[len(panels) + 1 :]:
        axis.set_visible(False)
    figure.suptitle(
        f"Policy-gradient variance on a one-step bandit: median and interquartile range over {args.num_inits} initializations"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return True


def check_args(args: Args) -> None:
    if not args.heads:
        raise UsageError("--heads needs at least one head")
    if not args.num_bins or min(args.num_bins) < 2:
        raise UsageError(f"--num-bins needs values of at least 2 (got {args.num_bins})")
    if args.num_inits < 2:
        raise UsageError(f"--num-inits must be at least 2 for a spread (got {args.num_inits})")
    if not 0 <= args.mc_inits <= args.num_inits:
        raise UsageError(f"--mc-inits must lie in [0, --num-inits] (got {args.mc_inits})")
    if args.mc_samples < 2:
        raise UsageError(f"--mc-samples must be at least 2 (got {args.mc_samples})")
    if args.gaussian_mc_batch_size < 1 or args.gaussian_mc_samples < 2 * args.gaussian_mc_batch_size:
        raise UsageError("--gaussian-mc-samples must hold at least two minibatches of --gaussian-mc-batch-size")
    if any(steps < 1 for steps in args.train_steps):
        raise UsageError(f"--train-steps must be positive (got {args.train_steps})")
    if not args.sigmas or min(args.sigmas) <= 0:
        raise UsageError(f"--sigmas must be positive (got {args.sigmas})")
    if args.quadrature_points < 3:
        raise UsageError(f"--quadrature-points must be at least 3 (got {args.quadrature_points})")
    for tau in (args.unimodal_tau, args.gibbs_tau):
        if tau is not None and not tau > 0:
            raise UsageError(f"temperatures must be positive (got {tau})")


def run(args: Args) -> dict:
    """The whole study: measure, print the tables, write the files; returns the JSON content."""
    if args.quick:
        args = dataclasses.replace(args, **QUICK_SETTINGS)
    check_args(args)
    torch.set_num_threads(args.torch_threads)
    os.makedirs(args.output_dir, exist_ok=True)
    state = fixed_state(args)
    start = time.time()
    records, checks = [], []
    for head in args.heads:
        for num_bins in args.num_bins:
            results, head_checks = discrete_head_study(head, num_bins, args, state)
            records += make_records(results, head, num_bins, None)
            checks += head_checks
            print(f"{head:>17} K = {num_bins:2d} measured ({time.time() - start:5.1f} s)", flush=True)
    gaussian_records, gaussian_checks = [], []
    for sigma in args.sigmas:
        results, sigma_checks = gaussian_study(sigma, args, state)
        gaussian_records += make_records(results, "gaussian", None, sigma)
        gaussian_checks += sigma_checks
    print(f"{'gaussian':>17} sigma in {args.sigmas} measured ({time.time() - start:5.1f} s)", flush=True)
    seconds = time.time() - start

    tables = discrete_tables(records, checks, args) + [gaussian_table(gaussian_records, gaussian_checks, args)]
    text = "\n\n".join(tables)
    print("\n" + text + "\n")
    records += gaussian_records
    checks += gaussian_checks
    all_z = [abs(c["z"]) for c in checks if c["standard_error"] > 0]
    degenerate = sum(c["standard_error"] == 0 for c in checks)
    print(
        f"Monte-Carlo checks: {len(all_z)} with spread, largest |z| = {max(all_z, default=0.0):.2f}; "
        f"{degenerate} where every sample fell in one bin (the exact variance comes from bins of "
        f"probability below 1 / samples)"
    )

    summary = {
        "command": " ".join(["python", os.path.basename(sys.argv[0]), *sys.argv[1:]]),
        "args": asdict(args),
        "measure_seconds": seconds,
        "torch_version": torch.__version__,
        "state": state.tolist(),
        "settings": SETTINGS,
        "quantities": QUANTITIES,
        "records": records,
        "monte_carlo_checks": checks,
    }
    with open(os.path.join(args.output_dir, "results.json"), "w") as file:
        json.dump(summary, file, indent=1)
    write_csv(os.path.join(args.output_dir, "results.csv"), records, CSV_COLUMNS)
    write_csv(os.path.join(args.output_dir, "monte_carlo_checks.csv"), checks, CHECK_COLUMNS)
    with open(os.path.join(args.output_dir, "tables.md"), "w") as file:
        file.write(text + "\n")
    write_tensorboard(os.path.join(args.output_dir, "tensorboard"), records)
    written = ["results.json", "results.csv", "monte_carlo_checks.csv", "tables.md", "tensorboard/"]
    if not args.plot:
        pass
    elif write_plot(os.path.join(args.output_dir, "variance_bandit.png"), records, args):
        written.append("variance_bandit.png")
    else:
        print("plot skipped: matplotlib is not installed (pip install matplotlib to get variance_bandit.png)")
    print(f"measured in {seconds:.1f} s; wrote {', '.join(written)} to {args.output_dir}")
    return summary


def main() -> None:
    args = tyro.cli(Args)
    try:
        run(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
