"""PPO with a unimodal (Poisson) policy over discretized continuous actions.

A single-file reference for "Discretizing Continuous Action Space with Unimodal Probability
Distributions for On-Policy Reinforcement Learning". Each action dimension is split into K
bins, bin j standing for the action -1 + 2j / (K - 1). The network outputs ONE number per
dimension, a Poisson rate f(s) > 0, and the policy over the bins is

    h_j = j log f - f - log j!            (log Poisson pmf, the paper's eq. 2)
    p_j = softmax_j(h_j / tau)            (eq. 4, with the sign corrected: see UnimodalHead)

which is unimodal in j for every f, tau and K. The paper's baselines are in the same file
(gaussian, gaussian-tanh, beta, gibbs, ordinal), and so are its printed variants
(--unimodal-variant). Every head returns a torch Distribution, so the PPO-clip update
(Schulman et al. 2017) below is the same for all of them:

    L = E[max(-A ratio, -A clip(ratio, 1 - eps, 1 + eps))] + c_v (V - R)^2 - c_e H

Usage:
    python ppo_unimodal.py --env-id Humanoid-v4 --num-bins 11
    python ppo_unimodal.py --env-id Hopper-v4 --policy gaussian --total-timesteps 300000
    tensorboard --logdir runs
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.distributions import Beta, Categorical, Distribution, Independent, Normal


@dataclass
class Args:
    # --- experiment ---
    env_id: str = "Hopper-v4"
    """Gymnasium id of an environment with a Box action space (MuJoCo v4 and v5 ids)"""
    seed: int = 1
    """seed of the environments, of torch and of numpy"""
    total_timesteps: int = 1_000_000
    """environment steps to train for (all environments together)"""
    num_envs: int = 1
    """parallel environments (stepped in this process, one after another; at most 256)"""
    torch_threads: int = 1
    """torch CPU threads; one is fastest for these small networks"""
    cuda: bool = False
    """run the networks on a CUDA device when one is available (the run prints and records its device)"""
    output_dir: str = "runs"
    """folder that holds one sub-folder per run (TensorBoard logs, checkpoint, summary.json)"""
    run_name: str | None = None
    """name of the run folder in --output-dir, never one of another run; default: env__ppo__policy__seed__time"""

    # --- policy head ---
    policy: Literal["gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal", "discrete-gaussian"] = (
        "unimodal"
    )
    """policy head; the discrete ones (gibbs, ordinal, unimodal, discrete-gaussian) split each action
    dimension into --num-bins bins"""
    num_bins: int = 11
    """K, bins per action dimension of the discrete heads, 2 to 1000 (to 100 for the paper and released variants)"""
    min_std: float = 0.0
    """floor of the gaussian heads' std, std = min-std + exp(log std) (0: none; below 1, the initial std)"""
    tau: float | None = None
    """softmax temperature in [0.001, 1000] (default: 2.5 for unimodal as in the paper, 1.5 for gibbs; with
    --learn-tau the start value, by default the middle of the bounds when 1.5 or 2.5 is not inside)"""
    learn_tau: bool = False
    """learn one temperature per action dimension, kept smoothly inside [tau-min, tau-max]"""
    tau_min: float = 1.5
    """lower bound of a learned temperature"""
    tau_max: float = 3.0
    """upper bound of a learned temperature"""
    unimodal_variant: Literal["poisson", "paper", "released"] = "poisson"
    """poisson: softmax(+h/tau) (correct, unimodal); paper: the printed extra ordinal step;
    released: the per-bin transform of the paper's released code (see README)"""
    ordinal_variant: Literal["formula", "released"] = "formula"
    """formula: the ordinal head of Tang & Agrawal's paper; released: the per-bin transform their
    released code computes instead (see README)"""
    hidden_size: int = 128
    """units in each of the two hidden layers of the policy network (paper: 128; at most 4096)"""
    value_hidden_size: int = 128
    """units in each of the two hidden layers of the value network (paper: 128 for PPO; at most 4096)"""

    # --- PPO ---
    learning_rate: float = 3e-4
    """Adam learning rate (paper: 2e-5)"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to zero over the run"""
    num_steps: int = 2048
    """steps per environment in each rollout"""
    num_minibatches: int = 32
    """minibatches per epoch (2048 steps / 32 = 64 per minibatch, as in the paper)"""
    update_epochs: int = 10
    """epochs over each rollout"""
    gamma: float = 0.99
    """discount factor (paper: 0.98)"""
    gae_lambda: float = 0.95
    """lambda of generalized advantage estimation"""
    clip_coef: float = 0.2
    """PPO ratio clipping"""
    clip_vloss: bool = True
    """clip the value loss around the old value estimates, as in the PPO baselines"""
    norm_adv: bool = True
    """normalize advantages within each minibatch"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """global gradient norm clipping"""
    target_kl: float | None = None
    """stop the epochs of an update early once the approximate KL exceeds this"""

    # --- evaluation, checkpoints ---
    eval_every: int = 10
    """deterministic evaluation every this many iterations (0: only at the end)"""
    eval_episodes: int = 5
    """episodes of each periodic evaluation"""
    final_eval_episodes: int = 10
    """episodes of the final evaluation reported in summary.json"""
    capture_video: bool = False
    """record one final evaluation episode to <run>/videos (needs moviepy and an OpenGL backend)"""
    save_model: bool = False
    """write <run>/checkpoint.pt every --save-every iterations and at the end (Ctrl-C and SIGTERM always save)"""
    save_every: int = 10
    """iterations between checkpoints of a run that saves"""
    resume: str | None = None
    """continue the run of this checkpoint, in its folder (it keeps checkpointing; one stopped at its end finishes)"""
    eval_checkpoint: str | None = None
    """only evaluate this checkpoint (its own settings; any other given must agree) for --final-eval-episodes"""


ALGORITHM = "ppo"


# ======================================================================================
# Policy heads. This block (down to the "end of policy heads" line) is copied verbatim
# into every training script; tests/test_copies.py keeps the copies identical.
# Every head turns torso features into a torch Distribution over its own sample space
# (Gaussian/Beta variates or bin indices) and maps samples to actions in [-1, 1]^D.
# ======================================================================================

DEFAULT_TAU = {"unimodal": 2.5, "gibbs": 1.5}  # the paper's settings
DISCRETE_HEADS = ("gibbs", "ordinal", "unimodal", "discrete-gaussian")  # the heads over --num-bins bins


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
    gaussian-tanh puts tanh on the mean only (no squashing of samples, no Jacobian). With a floor
    (--min-std), std = min_std + exp(log_std): it starts at 1 and, smoothly, never falls below it."""

    def __init__(self, hidden: int, action_dim: int, tanh_mean: bool, min_std: float):
        super().__init__()
        self.mean = layer_init(nn.Linear(hidden, action_dim), std=0.01)
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log1p(-min_std)))
        self.tanh_mean, self.min_std = tanh_mean, min_std

    def forward(self, features: torch.Tensor) -> Distribution:
        mean = self.mean(features)
        if self.tanh_mean:
            mean = torch.tanh(mean)
        std = (self.min_std + self.log_std.exp()).expand_as(mean)
        return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        return sample.clamp(-1.0, 1.0)

    def deterministic(self, dist: Distribution) -> torch.Tensor:
        return dist.base_dist.loc

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        return {"std": self(features).base_dist.scale.mean().item()}  # the std samples are drawn with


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


def released_logits(log_s: torch.Tensor, log_not_s: torch.Tensor) -> torch.Tensor:
    """logit_j = (K - j) log s_j + j log(1 - s_j), j = 0..K-1: the released TensorFlow code of
    Tang & Agrawal (and of the seed paper, a fork of it) sums its mask m[i, j] = [i + j <= K - 1]
    over the other axis than ordinal_logits' formula needs, so no bin is coupled to another."""
    bin_index = torch.arange(log_s.shape[-1], dtype=log_s.dtype, device=log_s.device)
    return (log_s.shape[-1] - bin_index) * log_s + bin_index * log_not_s


def log_one_minus_softmax(z: torch.Tensor) -> torch.Tensor:
    """log(1 - softmax(z)) exactly: logsumexp of the other logits minus logsumexp of all.
    (log1p(-p) on a rounded p loses everything once p is within float eps of 1.)"""
    num_bins = z.shape[-1]
    diagonal = torch.eye(num_bins, dtype=torch.bool, device=z.device)
    others = z.unsqueeze(-2).masked_fill(diagonal, float("-inf"))  # row k: every logit but z_k
    return others.logsumexp(-1) - z.logsumexp(-1, keepdim=True)


class GumbelCategorical(Categorical):
    """Categorical sampled by the Gumbel-max trick: argmax_j (logit_j - log E_j) with E_j ~ Exp(1)
    i.i.d. is exactly a draw from softmax(logits) (-log E is Gumbel), in half the time of
    torch.multinomial for a rollout step's few bins."""

    def sample(self, sample_shape=()):
        shape = self._extended_shape(sample_shape) + (self._num_events,)
        noise = torch.empty(shape, dtype=self.logits.dtype, device=self.logits.device)
        return (self.logits - noise.exponential_().log()).argmax(-1)


class DiscreteHead(nn.Module):
    """Factorized categorical over K bins per dimension; bin j stands for -1 + 2j / (K - 1).
    Subclasses define logits(features) of shape (batch, action_dim, K)."""

    def __init__(self, action_dim: int, num_bins: int):
        super().__init__()
        self.action_dim, self.num_bins = action_dim, num_bins
        self.register_buffer("bin_values", torch.linspace(-1.0, 1.0, num_bins))

    def forward(self, features: torch.Tensor) -> Distribution:
        bins = GumbelCategorical(logits=self.logits(features), validate_args=False)
        return Independent(bins, 1, validate_args=False)

    def to_unit_action(self, sample: torch.Tensor) -> torch.Tensor:
        return self.bin_values[sample.long()]

    def deterministic(self, dist: Distribution) -> torch.Tensor:
        return dist.base_dist.probs.argmax(-1)

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        modal_mass, mode = self(features).base_dist.probs.max(-1)
        mode_at_end = ((mode == 0) | (mode == self.num_bins - 1)).float().mean(0)
        stats = {"modal_mass": modal_mass.mean().item(), "end_bin_mode_share": mode_at_end.mean().item(),
                 "end_bin_mode_share_max": mode_at_end.max().item()}  # fmt: skip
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
    """Ordinal parameterization (Tang & Agrawal 2020): s_j = sigmoid(l_j).
    formula:  the paper's logits L_k as in ordinal_logits. Since L_k - L_0 = l_1 + ... + l_k,
              it is a softmax over a cumulative sum of the network outputs (l_0 has no effect).
    released: what their released code computes instead, released_logits: each bin's logit
              depends on its own s_j only. Equal scores give logits linear in j, so the mass
              goes to bin 0 when s > 1/2 (the formula sends it to bin K - 1)."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int, variant: str):
        super().__init__(action_dim, num_bins)
        self.scores = layer_init(nn.Linear(hidden, action_dim * num_bins), std=0.01)
        self.transform = ordinal_logits if variant == "formula" else released_logits

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        scores = self.scores(features).unflatten(-1, (self.action_dim, self.num_bins))
        return self.transform(F.logsigmoid(scores), F.logsigmoid(-scores))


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
    released: the per-bin transform of the paper's released code on p (released_logits),
              with counts j = 1..K in the pmf and rate bias 0."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int, temperature: Temperature, variant: str):
        super().__init__(action_dim, num_bins)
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
        return (ordinal_logits if self.variant == "paper" else released_logits)(log_p, log_not_p)

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        return super().diagnostics(features) | {"poisson_rate": self.poisson_rate(features).mean().item()}


class DiscreteGaussianHead(DiscreteHead):
    """The gaussian head discretized onto the bins: logit_j = -(b_j - mu)^2 / (2 sigma^2) over the
    bin values b_j, with mu from the torso exactly as the gaussian's mean (same layer, same
    initialization) and sigma = exp(log_std) a state-independent parameter per dimension (init 1).
    Its log-probability is quadratic, hence concave, in j: unimodal for every mu, sigma and K, and
    as sharp or as wide as it wants anywhere in the range, with D outputs as the gaussian. Beside
    gaussian and unimodal it separates what discretization does from what the Poisson shape (a
    width tied to the mode) does."""

    def __init__(self, hidden: int, action_dim: int, num_bins: int):
        super().__init__(action_dim, num_bins)
        self.mean = layer_init(nn.Linear(hidden, action_dim), std=0.01)
        self.log_std = nn.Parameter(torch.zeros(action_dim))

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        mean, std = self.mean(features).unsqueeze(-1), self.log_std.exp().unsqueeze(-1)
        return -0.5 * ((self.bin_values - mean) / std) ** 2

    def diagnostics(self, features: torch.Tensor) -> dict[str, float]:
        return super().diagnostics(features) | {"std": self.log_std.exp().mean().item()}


def make_head(args, hidden: int, action_dim: int) -> nn.Module:
    if args.policy in ("gaussian", "gaussian-tanh"):
        return GaussianHead(hidden, action_dim, tanh_mean=args.policy == "gaussian-tanh", min_std=args.min_std)
    if args.policy == "beta":
        return BetaHead(hidden, action_dim)
    if args.policy == "ordinal":
        return OrdinalHead(hidden, action_dim, args.num_bins, args.ordinal_variant)
    if args.policy == "discrete-gaussian":
        return DiscreteGaussianHead(hidden, action_dim, args.num_bins)
    temperature = Temperature(action_dim, resolved_tau(args), args.learn_tau, args.tau_min, args.tau_max)
    if args.policy == "gibbs":
        return GibbsHead(hidden, action_dim, args.num_bins, temperature)
    return UnimodalHead(hidden, action_dim, args.num_bins, temperature, args.unimodal_variant)


class Agent(nn.Module):
    """Separate policy and value MLPs (two tanh hidden layers each), the policy ending in a head."""

    def __init__(self, obs_dim: int, action_dim: int, args):
        super().__init__()
        hidden, value_hidden = args.hidden_size, args.value_hidden_size
        self.actor_torso = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh()
        )
        self.head = make_head(args, hidden, action_dim)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, value_hidden)), nn.Tanh(), layer_init(nn.Linear(value_hidden, value_hidden)),
            nn.Tanh(), layer_init(nn.Linear(value_hidden, 1), std=1.0),
        )  # fmt: skip

    def distribution(self, obs: torch.Tensor) -> Distribution:
        return self.head(self.actor_torso(obs))

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action in [-1, 1]^D: mean (gaussian, beta) or modal bin (discrete)."""
        return self.head.to_unit_action(self.head.deterministic(self.distribution(obs)))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


# ============================== end of policy heads ===================================


# ======================================================================================
# The on-policy core: environments, normalization, the rollout, GAE, evaluation. This
# block (down to the "end of on-policy core" line) is copied verbatim into every training
# script and kept identical by tests/test_copies.py: the three algorithms share it.
# ======================================================================================


def make_env(env_id: str, render_mode: str | None = None) -> gym.Env:
    """One environment whose actions are expressed in [-1, 1]^D (rescaled to its Box bounds)."""
    try:
        env = gym.make(env_id, render_mode=render_mode)
    except (gym.error.Error, ImportError) as error:  # ImportError: a package the id needs is not installed
        if env_id[-3:] in ("-v2", "-v3") and f"{env_id[:-3]}-v4" in gym.registry:  # the paper's, on mujoco-py
            raise UsageError(f"{env_id} needs mujoco-py (unmaintained); {env_id[:-3]}-v4 is the same model on the "
                             f"maintained mujoco bindings, -v5 a revision: use {env_id[:-3]}-v4") from None  # fmt: skip
        raise UsageError(f"cannot make environment {env_id!r}: {error}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise UsageError(f"{env_id} has the action space {space}; the heads need a bounded Box")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise UsageError(f"{env_id} must have a flat Box observation space (got {env.observation_space})")
    return gym.wrappers.RescaleAction(env, -np.ones(space.shape, np.float32), np.ones(space.shape, np.float32))


def make_vector_env(args) -> gym.vector.VectorEnv:
    # SAME_STEP autoreset: the step that ends an episode already returns the next episode's
    # first observation, and the final one in infos["final_obs"]. (Gymnasium 1.x defaults to
    # NEXT_STEP, where the step after a done is a fake reset transition with reward 0.)
    make_env(args.env_id).close()  # a bad id fails here with a clear message
    mode = gym.vector.AutoresetMode.SAME_STEP
    envs = gym.vector.SyncVectorEnv([lambda: make_env(args.env_id)] * args.num_envs, autoreset_mode=mode)
    return gym.wrappers.vector.RecordEpisodeStatistics(envs)  # undiscounted returns in infos["episode"]


class RunningMeanStd:
    """Running mean and variance of a stream of batches (parallel Welford / Chan et al.)."""

    def __init__(self, shape: tuple[int, ...]):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, batch: np.ndarray) -> None:
        batch_count = batch.shape[0]
        batch_mean = batch.sum(0) / batch_count
        batch_var = ((batch - batch_mean) ** 2).sum(0) / batch_count  # np.var is slower on the hot path
        delta, total = batch_mean - self.mean, self.count + batch_count
        self.mean = self.mean + delta * batch_count / total
        self.var = (
            self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        ) / total
        self.count = total


class Normalizer:
    """Observation normalization (clipped to +-10) and reward scaling by the running standard
    deviation of the discounted return. Its statistics are part of every checkpoint: a policy
    evaluated with other statistics sees other observations."""

    clip = 10.0

    def __init__(self, obs_dim: int, num_envs: int, gamma: float):
        self.obs_stats, self.return_stats = RunningMeanStd((obs_dim,)), RunningMeanStd(())
        self.discounted_return, self.gamma = np.zeros(num_envs), gamma

    def observation(self, obs: np.ndarray, update: bool) -> np.ndarray:
        if update:
            self.obs_stats.update(obs)
        normalized = (obs - self.obs_stats.mean) / np.sqrt(self.obs_stats.var + 1e-8)
        return np.clip(normalized, -self.clip, self.clip).astype(np.float32)

    def reward(self, reward: np.ndarray, episode_end: np.ndarray) -> np.ndarray:
        self.discounted_return = self.discounted_return * self.gamma + reward
        self.return_stats.update(self.discounted_return)
        self.discounted_return[episode_end] = 0.0
        return np.clip(reward / np.sqrt(self.return_stats.var + 1e-8), -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict:
        return {"obs": vars(self.obs_stats).copy(), "return": vars(self.return_stats).copy()}

    def load_state_dict(self, state: dict) -> None:
        vars(self.obs_stats).update(state["obs"])
        vars(self.return_stats).update(state["return"])


@dataclass
class Rollout:
    """num_steps steps of every environment, each tensor of shape (num_steps, num_envs, ...);
    samples are stored as float (bin indices are exact in float32)."""

    obs: torch.Tensor
    samples: torch.Tensor
    rewards: torch.Tensor
    episode_ends: torch.Tensor
    next_obs: torch.Tensor  # where the next rollout starts


def collect_rollout(agent, envs, normalizer, obs, num_steps: int, gamma: float) -> tuple[Rollout, list]:
    """num_steps steps of every environment with actions sampled from the current policy, and
    the (return, length) of each episode that ended meanwhile. Each step runs only what acting
    needs, the policy at batch size 1: log-probabilities and values of the whole rollout are
    one batched pass afterwards (logprobs_values_and_gae), a small fraction of the per-step cost."""
    device, columns, episodes = obs.device, [], []
    for _step in range(num_steps):
        with torch.no_grad():
            sample = agent.distribution(obs).sample()
        raw_obs, reward, terminated, truncated, infos = envs.step(agent.head.to_unit_action(sample).cpu().numpy())
        episode_end = terminated | truncated
        scaled_reward = normalizer.reward(reward, episode_end)
        next_obs = torch.as_tensor(normalizer.observation(raw_obs, update=True), device=device)
        # A time limit is not a terminal state: bootstrap with the value of the final
        # observation, r + gamma V(s_T), and cut the advantage chain there as for any end.
        truncated_only = truncated & ~terminated
        if truncated_only.any():
            final_obs = normalizer.observation(np.stack(infos["final_obs"][truncated_only]), update=False)
            with torch.no_grad():
                final_value = agent.value(torch.as_tensor(final_obs, device=device)).cpu().numpy()
            scaled_reward[truncated_only] += gamma * final_value
        if "episode" in infos:
            ended = infos["_episode"]
            episodes += zip(infos["episode"]["r"][ended].tolist(), infos["episode"]["l"][ended].tolist(), strict=True)
        columns.append((obs, sample.float(), scaled_reward, episode_end))
        obs = next_obs
    observations, samples, rewards, ends = zip(*columns, strict=True)
    rewards, ends = (torch.as_tensor(np.stack(x), dtype=torch.float32, device=device) for x in (rewards, ends))
    return Rollout(torch.stack(observations), torch.stack(samples), rewards, ends, next_obs=obs), episodes


@dataclass
class Batch:
    """One rollout flattened over (step, environment), with the policy's log-probabilities and
    values at collection time, and the advantages and returns."""

    obs: torch.Tensor
    samples: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


def logprobs_values_and_gae(agent, rollout: Rollout, gamma: float, gae_lambda: float) -> Batch:
    """The rollout as a batch: the log-probabilities and values of the policy that collected it
    (one batched pass, no gradient), then generalized advantage estimation (Schulman et al. 2016)
    and the lambda-returns. With SAME_STEP autoreset the value after an episode end belongs to
    the next episode, so it is masked out, never mixed in."""
    obs, samples = rollout.obs.flatten(0, 1), rollout.samples.flatten(0, 1)
    with torch.no_grad():
        logprobs, flat_values = agent.distribution(obs).log_prob(samples), agent.value(obs)
        following_value = agent.value(rollout.next_obs)
    values = flat_values.view(rollout.rewards.shape)
    advantages, last_advantage = torch.zeros_like(rollout.rewards), torch.zeros_like(following_value)
    for t in reversed(range(len(rollout.rewards))):
        not_end = 1.0 - rollout.episode_ends[t]
        delta = rollout.rewards[t] + gamma * following_value * not_end - values[t]
        last_advantage = delta + gamma * gae_lambda * not_end * last_advantage
        advantages[t], following_value = last_advantage, values[t]
    advantages = advantages.flatten()
    return Batch(obs, samples, logprobs, flat_values, advantages, returns=flat_values + advantages)


def evaluate(agent: Agent, normalizer: Normalizer, env: gym.Env, episodes: int, seed: int) -> list[float]:
    """Deterministic actions, frozen normalization statistics, fixed episode seeds: the result
    depends on the agent and the statistics only, not on the history of the run."""
    returns, device = [], next(agent.parameters()).device
    for episode in range(episodes):
        (obs, _), episode_return, done = env.reset(seed=seed + 10_000 + episode), 0.0, False
        while not done:
            obs_tensor = torch.as_tensor(normalizer.observation(obs[None], update=False), device=device)
            with torch.no_grad():
                action = agent.deterministic_action(obs_tensor)[0].cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return, done = episode_return + float(reward), terminated or truncated
        returns.append(episode_return)
    return returns


# ============================== end of on-policy core =================================


def check_args(args: Args) -> None:
    """Every setting PPO cannot use, as one line (tyro already rejects unknown choices)."""
    check_run_args(args)
    check_positive(args, "learning_rate", "num_minibatches", "update_epochs", "clip_coef", "max_grad_norm")
    check_positive(args, "vf_coef", "ent_coef", or_zero=True)
    if args.target_kl is not None:
        check_positive(args, "target_kl")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches or batch_size // args.num_minibatches < 2:
        raise UsageError(f"--num-minibatches ({args.num_minibatches}) must divide the rollout of {batch_size} "
                         "steps into minibatches of at least 2 samples")  # fmt: skip


def ppo_loss(agent: Agent, obs, samples, old_logprobs, advantages, old_values, returns, args: Args):
    """The clipped surrogate, the (clipped) value loss and the entropy bonus of one minibatch, the
    same for every head: only log_prob (and entropy) of its distribution enter. Returns the total
    loss, its policy and value parts and log(pi / pi_old) of each sample."""
    dist = agent.distribution(obs)
    log_ratio = dist.log_prob(samples) - old_logprobs
    ratio = log_ratio.exp()
    if args.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    clipped_ratio = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)
    policy_loss = torch.max(-advantages * ratio, -advantages * clipped_ratio).mean()
    new_values = agent.value(obs)
    value_loss = (new_values - returns) ** 2
    if args.clip_vloss:
        clipped_values = old_values + (new_values - old_values).clamp(-args.clip_coef, args.clip_coef)
        value_loss = torch.max(value_loss, (clipped_values - returns) ** 2)
    value_loss = 0.5 * value_loss.mean()
    loss = policy_loss + args.vf_coef * value_loss
    if args.ent_coef:  # the entropy's graph costs a backward pass through it: only when it counts
        loss = loss - args.ent_coef * dist.entropy().mean()
    return loss, policy_loss, value_loss, log_ratio


def train(args: Args) -> dict:
    # --- set-up: environments, agent, optimizer; with --resume, their saved state ---
    check_args(args)
    device = setup_torch(args)
    envs, eval_env = make_vector_env(args), make_env(args.env_id)
    obs_dim, action_dim = eval_env.observation_space.shape[0], eval_env.action_space.shape[0]
    agent = Agent(obs_dim, action_dim, args).to(device)
    normalizer = Normalizer(obs_dim, args.num_envs, args.gamma)
    # fused: the whole Adam update in one kernel; on the CPU the foreach path still loops over
    # the parameter tensors, about 0.3 ms of each Humanoid minibatch step (profile_step.py).
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    run, start_iteration, global_step, saved = start_run(
        args, agent, normalizer, eval_env, lambda: {"optimizer": optimizer.state_dict()}
    )
    if saved:
        optimizer.load_state_dict(saved["optimizer"])
    batch_size = args.num_envs * args.num_steps
    minibatch_size, num_iterations = batch_size // args.num_minibatches, args.total_timesteps // batch_size
    raw_obs, _ = envs.reset(seed=args.seed + global_step)  # a resumed run starts fresh episodes
    next_obs = torch.as_tensor(normalizer.observation(raw_obs, update=True), device=device)

    for iteration in range(start_iteration + 1, num_iterations + 1):
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.learning_rate * (1.0 - (iteration - 1.0) / num_iterations)

        # --- rollout (a time limit bootstraps r + gamma V(s_T)), then GAE advantages ---
        rollout, episodes = collect_rollout(agent, envs, normalizer, next_obs, args.num_steps, args.gamma)
        next_obs, global_step = rollout.next_obs, global_step + batch_size
        batch = logprobs_values_and_gae(agent, rollout, args.gamma, args.gae_lambda)

        # --- PPO-clip update: epochs of shuffled minibatches, each one Adam step on ppo_loss ---
        clip_fractions = []
        for _epoch in range(args.update_epochs):
            # one shuffled copy per epoch, minibatches are views of it: 6 gathers per epoch, not per minibatch
            permutation = torch.randperm(batch_size, device=device)
            fields = (batch.obs, batch.samples, batch.logprobs, batch.advantages, batch.values, batch.returns)
            shuffled = [tensor[permutation] for tensor in fields]
            for start in range(0, batch_size, minibatch_size):
                minibatch = [tensor[start : start + minibatch_size] for tensor in shuffled]
                loss, policy_loss, value_loss, log_ratio = ppo_loss(agent, *minibatch, args)
                optimizer.zero_grad()
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm, foreach=True)
                check_finite(iteration, gradient_norm=grad_norm)  # a non-finite loss shows here too
                optimizer.step()
                with torch.no_grad():
                    ratio = log_ratio.exp()
                    old_approx_kl = (-log_ratio).mean()
                    approx_kl = ((ratio - 1) - log_ratio).mean()  # k3 estimator, unbiased and >= 0
                    clip_fractions.append(((ratio - 1.0).abs() > args.clip_coef).float().mean())
            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        # --- log, evaluate, checkpoint ---
        with torch.no_grad():
            entropy = agent.distribution(batch.obs).entropy().mean()  # of the updated policy
        scalars = {
            "charts/learning_rate": optimizer.param_groups[0]["lr"],
            "losses/value_loss": value_loss.item(),
            "losses/policy_loss": policy_loss.item(),
            "losses/entropy": entropy.item(),
            "losses/old_approx_kl": old_approx_kl.item(),
            "losses/approx_kl": approx_kl.item(),
            "losses/clipfrac": torch.stack(clip_fractions).mean().item(),
        }
        end_iteration(run, batch, episodes, scalars, iteration, global_step)

    return finish_run(run, envs, global_step)


# ======================================================================================
# Plumbing: argument checks, the run folder and its logs, checkpoints and resume, signals,
# the progress line, summary.json, --eval-checkpoint and main. This block (down to the
# "end of plumbing" line) is copied verbatim into every training script and kept
# identical by tests/test_copies.py.
# ======================================================================================


class UsageError(Exception):
    """Bad input from the user: printed as one line, the script exits with status 2."""


class RunError(Exception):
    """A non-finite loss or gradient, or a checkpoint that cannot be written: status 1, the last good one kept."""


def check_finite(iteration: int, **quantities: torch.Tensor) -> None:
    for name, value in quantities.items():
        if not torch.isfinite(value).all():
            raise RunError(f"non-finite {name.replace('_', ' ')} at iteration {iteration}")


# Bounds far above any use (the paper: 1 environment, 64 to 128 units): a slip is one line, not out of memory
MAX_SIZES = {"num_envs": 256, "hidden_size": 4096, "value_hidden_size": 4096}


def check_positive(args, *names: str, or_zero: bool = False) -> None:
    for name in names:
        value, at_most = getattr(args, name), MAX_SIZES.get(name, math.inf)
        if not (value >= 0 if or_zero else value > 0) or value > at_most:  # "not" also rejects NaN
            kind = "must not be negative" if or_zero else "must be positive"
            bound = f" and at most {at_most}" if at_most < math.inf else ""
            raise UsageError(f"--{name.replace('_', '-')} {kind}{bound} (got {value})")


def check_policy_args(args) -> None:
    """Reject head settings that have no meaning, with a message that says why."""
    max_bins = 100 if args.policy == "unimodal" and args.unimodal_variant != "poisson" else 1000  # K^2 memory there
    if args.policy in DISCRETE_HEADS and not 2 <= args.num_bins <= max_bins:
        raise UsageError(f"--num-bins must be at least 2 and at most {max_bins} for this head (got {args.num_bins})")
    if (args.tau is not None or args.learn_tau) and args.policy not in DEFAULT_TAU:
        raise UsageError(f"--tau and --learn-tau apply to the gibbs and unimodal heads, not to {args.policy}")
    if not 0 <= args.min_std < 1 or (args.min_std and args.policy not in ("gaussian", "gaussian-tanh")):
        raise UsageError(f"--min-std applies to the gaussian heads and lies in [0, 1) (got {args.min_std})")
    # a temperature divides float32 logits, where 1e-300 is 0 and 1e300 infinite (the paper's are 1 to 3)
    if (tau := resolved_tau(args)) is not None and not 1e-3 <= tau <= 1e3:
        raise UsageError(f"--tau must lie in [0.001, 1000] (got {tau})")
    if args.learn_tau and not 1e-3 <= args.tau_min < tau < args.tau_max <= 1e3:
        raise UsageError(f"a learned temperature starts at --tau = {tau}, which must lie strictly between --tau-min "
                         f"{args.tau_min} and --tau-max {args.tau_max}, within [0.001, 1000]")  # fmt: skip


def check_run_args(args) -> None:
    """The settings all training scripts share: every number finite, the seed, the discount, the
    head, sizes, the budget, evaluation and saving, the run name."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number (got {value})")
    if not 0 <= args.seed < 2**32:  # numpy's seed range
        raise UsageError(f"--seed must lie in [0, 2**32) (got {args.seed})")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(args, name) <= 1:
            raise UsageError(f"--{name.replace('_', '-')} must lie in [0, 1] (got {getattr(args, name)})")
    check_policy_args(args)
    check_positive(args, "total_timesteps", "num_envs", "num_steps", "torch_threads", "hidden_size",
                   "value_hidden_size", "eval_episodes", "final_eval_episodes", "save_every")  # fmt: skip
    check_positive(args, "eval_every", or_zero=True)
    rollout = args.num_envs * args.num_steps  # advantages are normalized by their spread: one sample has none
    if not 2 <= rollout <= args.total_timesteps:
        raise UsageError(f"a rollout ({rollout} steps) must have at least 2 and at most --total-timesteps steps")
    if args.run_name and (os.path.basename(args.run_name) != args.run_name or args.run_name in (".", "..")):
        raise UsageError(f"--run-name must name a folder in --output-dir, without '/' or '..' (got {args.run_name!r})")


def setup_torch(args) -> torch.device:
    """Threads and seeds; the device the networks run on, said aloud when --cuda cannot be had."""
    torch.set_num_threads(args.torch_threads)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.cuda and not torch.cuda.is_available():
        print("--cuda: no CUDA device is available, running on the CPU")
    return torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")


def record_video(agent: Agent, normalizer: Normalizer, args, run_dir: str) -> None:
    """One deterministic episode to <run>/videos; optional, since rendering needs moviepy and a
    headless OpenGL backend (e.g. MUJOCO_GL=egl or osmesa) that a machine may not have."""
    try:
        env = gym.wrappers.RecordVideo(make_env(args.env_id, render_mode="rgb_array"), os.path.join(run_dir, "videos"))
        evaluate(agent, normalizer, env, 1, args.seed)
        env.close()
        print(f"video written to {os.path.join(run_dir, 'videos')}")
    except Exception as error:  # noqa: BLE001 - any rendering failure only skips the video
        print(f"video skipped: {type(error).__name__}: {error} (needs moviepy and MUJOCO_GL=egl or osmesa)")


# Settings a checkpoint must share with the run that continues it: they shape the networks,
# the rollouts, or the meaning of the saved statistics.
CHECKPOINT_KEYS = ("env_id", "num_envs", "num_steps", "gamma", "policy", "num_bins", "tau", "learn_tau", "tau_min",
                   "tau_max", "unimodal_variant", "ordinal_variant", "hidden_size", "value_hidden_size")  # fmt: skip
# What a resumed run may change: its budget, and where and how often it logs, evaluates and
# saves. Every other setting is the checkpoint's own; given with --resume, it must agree.
MAY_CHANGE_ON_RESUME = {"total_timesteps", "torch_threads", "cuda", "output_dir", "run_name", "resume", "eval_every",
                        "eval_episodes", "final_eval_episodes", "capture_video", "save_model",
                        "save_every"}  # fmt: skip
CHECKPOINT_PARTS = {"algorithm", "args", "iteration", "global_step", "agent", "normalizer", "algorithm_state", "rng"}


def load_checkpoint(path: str, args=None) -> dict:
    """Load a checkpoint of this script; with args, also check that it can continue as that run."""
    try:  # our own pickled file (numpy arrays, RNG states): load only checkpoints you trust
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # noqa: BLE001 - any unreadable file gets the same one-line error
        raise UsageError(f"cannot read checkpoint {path!r}: {type(error).__name__}") from None
    complete = isinstance(checkpoint, dict) and CHECKPOINT_PARTS <= checkpoint.keys()
    if not complete or checkpoint["algorithm"] != ALGORITHM:
        raise UsageError(f"{path!r} is not a (complete) checkpoint of {ALGORITHM}_unimodal.py")
    if args is not None:
        saved, step = checkpoint["args"], checkpoint["global_step"]
        different = [f"--{k.replace('_', '-')} {saved.get(k)} (given {getattr(args, k)})" for k in CHECKPOINT_KEYS
                     if saved.get(k) != getattr(args, k)]  # fmt: skip
        if different:
            raise UsageError(f"checkpoint {path!r} was saved with other settings: {', '.join(different)}")
        # a run stopped at its last step (in its last iteration or final evaluation) has no summary: resuming ends it
        summary = os.path.join(os.path.dirname(path), "summary.json")
        finished = os.path.exists(summary) and json.load(open(summary)).get("global_step") == step
        last_iteration = args.total_timesteps // (args.num_envs * args.num_steps)
        if last_iteration < checkpoint["iteration"] or (last_iteration == checkpoint["iteration"] and finished):
            raise UsageError(f"the run of {path!r} is {'finished' if finished else 'saved'} at step {step}: to train "
                             "on, give a --total-timesteps beyond it")  # fmt: skip
    return checkpoint


def saved_settings(args, argv: list[str], path: str, may_change: set[str]):
    """The settings of the run saved at path (resumed or evaluated): its own, except those of
    may_change that the command line (argv) gives; any other setting it gives must agree with them."""
    saved = load_checkpoint(path)["args"]
    named = {token[2:].split("=")[0].replace("-", "_") for token in argv if token.startswith("--")}
    given = {name[3:] if name.startswith("no_") and not hasattr(args, name) else name for name in named}
    disagree = sorted(k for k in given - may_change if saved.get(k, getattr(args, k)) != getattr(args, k))
    if disagree:
        settings = ", ".join(f"--{k.replace('_', '-')} {saved[k]} (given {getattr(args, k)})" for k in disagree)
        raise UsageError(f"{path!r} keeps its own settings; it was saved with {settings}")
    elsewhere = os.path.realpath(args.output_dir) != os.path.dirname(os.path.dirname(os.path.realpath(path)))
    if path == args.resume and "output_dir" in given and elsewhere and not args.run_name:
        raise UsageError("a resumed run stays in its folder, not --output-dir (with --run-name too: a new one there)")
    kept = saved.keys() - given - {"output_dir", "run_name", "resume", "eval_checkpoint"}
    return replace(args, **{name: saved[name] for name in kept if hasattr(args, name)})


def restore(checkpoint: dict, agent: Agent, normalizer: Normalizer) -> tuple[int, int]:
    """The weights, normalizer and random generators of a checkpoint (the environments start
    fresh episodes); returns the saved iteration and step."""
    agent.load_state_dict(checkpoint["agent"])
    normalizer.load_state_dict(checkpoint["normalizer"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    np.random.set_state(checkpoint["rng"]["numpy"])
    return checkpoint["iteration"], checkpoint["global_step"]


@dataclass
class Run:
    """What a run keeps besides the loop's variables: what it evaluates and saves, where it writes, what its logs
    remember. A first Ctrl-C or SIGTERM sets stop_signal: save, stop after the iteration (final evaluation: at once)."""

    args: object
    agent: Agent
    normalizer: Normalizer
    eval_env: gym.Env
    algorithm_state: Callable[[], dict]  # the algorithm's own part of a checkpoint (its optimizer, ...)
    dir: str
    writer: object
    saves: bool  # a run that resumed, or was ever checkpointed, keeps checkpointing
    start_step: int
    start_time: float = field(default_factory=time.time)
    earlier_seconds: float = 0.0  # wall time before the resume, so a resumed run reports its whole time
    eval_seconds: float = 0.0
    last_eval: float | None = None
    recent_returns: deque = field(default_factory=lambda: deque(maxlen=20))
    stop_signal: int | None = None
    final_step: int | None = None  # the step of the final evaluation while it runs: a signal stops it at once

    @property
    def num_iterations(self) -> int:
        return self.args.total_timesteps // (self.args.num_envs * self.args.num_steps)

    def handle_signal(self, signum, frame):
        if self.stop_signal is not None and signum == signal.SIGINT:  # the second Ctrl-C: stop now, unsaved
            path = os.path.join(self.dir, "checkpoint.pt")
            last = f"the last checkpoint is {path} (continue with --resume {path})" if os.path.exists(path) else ""
            raise KeyboardInterrupt(f"stopped without saving; {last or 'this run wrote no checkpoint'}")
        if self.stop_signal is not None:  # a repeated SIGTERM (SLURM signals every process of a job): being handled
            return
        self.stop_signal = signum
        if self.final_step is not None:  # its result is not saved: stop at once, the resumed run evaluates again
            save_checkpoint(self, self.num_iterations, self.final_step)
        print(f"\n{signal.Signals(signum).name}: stopping after this iteration (Ctrl-C again: now)", flush=True)


def start_run(args, agent, normalizer, eval_env, algorithm_state) -> tuple[Run, int, int, dict | None]:
    """With --resume, the saved state; the run folder (a resumed run continues in its own unless --run-name
    is given; never another run's) with TensorBoard, purged of the events after the saved step; signals."""
    checkpoint = load_checkpoint(args.resume, args) if args.resume is not None else None
    start_iteration, global_step = restore(checkpoint, agent, normalizer) if checkpoint else (0, 0)
    saved_dir = os.path.dirname(os.path.realpath(args.resume)) if checkpoint else None
    run_name = args.run_name or f"{args.env_id}__{ALGORITHM}__{args.policy}__{args.seed}__{int(time.time())}"
    run_dir = saved_dir if checkpoint and not args.run_name else os.path.join(args.output_dir, run_name)
    held = os.listdir(run_dir) if os.path.isdir(run_dir) else []
    run_files = [name for name in held if name.startswith(("checkpoint.pt", "summary.json", "events.out"))]
    if run_files and os.path.realpath(run_dir) != saved_dir:  # another run's folder: only its own resume writes there
        raise UsageError(f"the run folder {run_dir!r} holds a run: give another --run-name, or --resume its checkpoint")
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create the run folder {run_dir!r}: {error.strerror}") from None
    if not os.access(run_dir, os.W_OK | os.X_OK):  # an existing folder, e.g. on a read-only file system
        raise UsageError(f"cannot write to the run folder {run_dir!r}")
    from torch.utils.tensorboard import SummaryWriter  # imported here: importing the heads stays light

    writer = SummaryWriter(run_dir, purge_step=global_step + 1 if checkpoint else None)
    table = "\n".join(f"|{name}|{value}|" for name, value in asdict(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    run = Run(args, agent, normalizer, eval_env, algorithm_state, run_dir, writer,
              saves=args.save_model or checkpoint is not None, start_step=global_step,
              earlier_seconds=checkpoint.get("wall_seconds", 0.0) if checkpoint else 0.0)  # fmt: skip
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, run.handle_signal)
    if checkpoint:
        print(f"resumed from {args.resume} at iteration {start_iteration} (step {global_step})")
    return run, start_iteration, global_step, checkpoint["algorithm_state"] if checkpoint else None


def save_checkpoint(run: Run, iteration: int, global_step: int) -> None:
    """Write to a temporary file and rename it over the old one: a crash or a full disk
    mid-write never leaves a truncated checkpoint, and the previous one stays. After a signal
    the run ends here, with the command that continues it and status 128 + the signal."""
    path = os.path.join(run.dir, "checkpoint.pt")
    state = {"algorithm": ALGORITHM, "args": asdict(run.args), "iteration": iteration, "global_step": global_step,
             "wall_seconds": run.earlier_seconds + time.time() - run.start_time, "agent": run.agent.state_dict(),
             "normalizer": run.normalizer.state_dict(), "algorithm_state": run.algorithm_state(),
             "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}}  # fmt: skip
    try:
        torch.save(state, f"{path}.tmp")
        os.replace(f"{path}.tmp", path)
    except (OSError, RuntimeError) as error:  # torch reports a full disk as a RuntimeError
        if os.path.exists(f"{path}.tmp"):
            os.remove(f"{path}.tmp")
        raise RunError(f"cannot write checkpoint {path}: {str(error).splitlines()[0]}") from None
    if run.stop_signal is not None:  # the same command line, with --resume pointing at the new checkpoint
        argv = sys.argv[:]
        if "--resume" in argv:
            del argv[argv.index("--resume") : argv.index("--resume") + 2]
        print(f"saved {path}; continue with:\n  python {shlex.join([*argv, '--resume', path])}")
        run.writer.close()
        sys.exit(128 + run.stop_signal)


def end_iteration(run: Run, batch: Batch, episodes: list, scalars: dict, iteration: int, global_step: int) -> None:
    """Log the algorithm's scalars, the head diagnostics and the episodes; evaluate every
    --eval-every iterations; print the progress line; checkpoint, or stop after a signal."""
    args, writer, agent = run.args, run.writer, run.agent
    if args.eval_every > 0 and iteration % args.eval_every == 0 and iteration < run.num_iterations:
        eval_start = time.time()
        returns = evaluate(agent, run.normalizer, run.eval_env, args.eval_episodes, args.seed)
        run.last_eval, run.eval_seconds = float(np.mean(returns)), run.eval_seconds + time.time() - eval_start
        writer.add_scalar("eval/episodic_return", run.last_eval, global_step)
    elapsed = time.time() - run.start_time
    steps_per_second = (global_step - run.start_step) / (elapsed - run.eval_seconds)
    with torch.no_grad():
        diagnostics = agent.head.diagnostics(agent.actor_torso(batch.obs))
    scalars |= {f"head/{name}": value for name, value in diagnostics.items()}
    return_variance = batch.returns.var().item()  # 0 when every return is equal: nothing to explain
    unexplained = (batch.returns - batch.values).var().item()
    scalars["losses/explained_variance"] = 1 - unexplained / return_variance if return_variance > 0 else float("nan")
    for name, value in (scalars | {"charts/SPS": steps_per_second}).items():
        writer.add_scalar(name, value, global_step)
    for episode_return, episode_length in episodes:
        writer.add_scalar("charts/episodic_return", episode_return, global_step)
        writer.add_scalar("charts/episodic_length", episode_length, global_step)
        run.recent_returns.append(episode_return)
    # the ETA counts evaluations too: the wall time per iteration so far, times those left
    eta = elapsed / (global_step - run.start_step) * args.num_envs * args.num_steps * (run.num_iterations - iteration)
    recent = f"{np.mean(run.recent_returns):9.1f}" if run.recent_returns else "        -"
    last_eval = f"{run.last_eval:9.1f}" if run.last_eval is not None else "        -"
    print(f"iter {iteration:5d}/{run.num_iterations} | step {global_step:9d} | return {recent} | eval {last_eval} | "
          f"{steps_per_second:6.0f} steps/s | ETA {duration(eta)}", flush=True)  # fmt: skip
    if run.stop_signal is not None or (run.saves and iteration % args.save_every == 0):
        save_checkpoint(run, iteration, global_step)


def duration(seconds: float) -> str:
    return f"{int(seconds // 86400)}d {time.strftime('%H:%M:%S', time.gmtime(seconds))}"


def finish_run(run: Run, envs, global_step: int) -> dict:
    """The final deterministic evaluation, the last checkpoint, an optional video, summary.json."""
    args, agent = run.args, run.agent
    eval_start, run.final_step = time.time(), global_step
    returns = evaluate(agent, run.normalizer, run.eval_env, args.final_eval_episodes, args.seed)
    run.eval_seconds, run.final_step = run.eval_seconds + time.time() - eval_start, None
    run.writer.add_scalar("eval/episodic_return", float(np.mean(returns)), global_step)
    if run.saves:
        save_checkpoint(run, run.num_iterations, global_step)
    if args.capture_video:
        record_video(agent, run.normalizer, args, run.dir)
    seconds = time.time() - run.start_time  # since the start or the resume
    summary = {"args": asdict(args), "algorithm": ALGORITHM, "device": str(next(agent.parameters()).device),
               "global_step": global_step, "final_eval_mean": float(np.mean(returns)),
               "final_eval_std": float(np.std(returns)), "final_eval_returns": returns,
               "steps_per_second": (global_step - run.start_step) / (seconds - run.eval_seconds),
               "wall_time_seconds": run.earlier_seconds + seconds}  # fmt: skip
    with open(os.path.join(run.dir, "summary.json.tmp"), "w") as file:
        json.dump(summary, file, indent=2)
    os.replace(file.name, os.path.join(run.dir, "summary.json"))  # renamed when whole: a resume and the sweep read it
    print(f"final deterministic evaluation: {summary['final_eval_mean']:.1f} +- {summary['final_eval_std']:.1f} over "
          f"{len(returns)} episodes; {summary['steps_per_second']:.0f} steps/s; run folder {run.dir}")  # fmt: skip
    for closable in (run.writer, envs, run.eval_env):
        closable.close()
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    return summary


def evaluate_checkpoint(args, argv: list[str] = ()) -> None:
    """--eval-checkpoint: rebuild the agent with the checkpoint's settings (any argv gives must agree), evaluate it."""
    if args.resume is not None:
        raise UsageError("--resume and --eval-checkpoint exclude each other: give one (evaluate, or continue training)")
    check_positive(args, "final_eval_episodes")  # the one setting it takes from the command line
    saved = saved_settings(args, list(argv), args.eval_checkpoint, {"eval_checkpoint", "final_eval_episodes"})
    env, checkpoint = make_env(saved.env_id), load_checkpoint(args.eval_checkpoint)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], saved)
    normalizer = Normalizer(env.observation_space.shape[0], saved.num_envs, saved.gamma)
    restore(checkpoint, agent, normalizer)
    returns = evaluate(agent, normalizer, env, args.final_eval_episodes, saved.seed)
    print(f"{saved.env_id} {saved.policy} after {checkpoint['global_step']} steps: "
          f"eval return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} episodes")  # fmt: skip


def main(train) -> None:
    """Parse the command line, train or evaluate: status 2 on bad input, 1 on a non-finite loss, 130 on Ctrl-C twice."""
    args, argv = tyro.cli(Args), sys.argv[1:]
    try:
        if args.eval_checkpoint is not None:
            evaluate_checkpoint(args, argv)
        else:
            train(args if args.resume is None else saved_settings(args, argv, args.resume, MAY_CHANGE_ON_RESUME))
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    except RunError as error:
        print(f"error: {error}; stopped, any earlier checkpoint is kept", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt as stop:
        print(str(stop) or "stopped without saving", file=sys.stderr)
        sys.exit(130)


# ============================== end of plumbing =======================================


if __name__ == "__main__":
    main(train)
