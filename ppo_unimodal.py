"""PPO with a unimodal (Poisson) policy over discretized continuous actions.

A single-file reference for "Discretizing Continuous Action Space with Unimodal
Probability Distributions for On-Policy Reinforcement Learning". Each action dimension
is split into K bins; the policy over the bins is softmax(h / tau), where h is the log
probability mass function of a Poisson distribution whose rate f(s) > 0 the network
outputs, one unit per action dimension. The baselines the paper compares against live in
the same file: gaussian, gaussian-tanh, beta, gibbs (softmax) and ordinal heads.

Where the paper's printed formulas are wrong, the default head implements the correct
mathematics and the paper's versions sit behind --unimodal-variant (see README.md).

Usage:
    python ppo_unimodal.py --env-id Humanoid-v4 --num-bins 11
    python ppo_unimodal.py --env-id Hopper-v4 --policy gaussian --total-timesteps 300000
    tensorboard --logdir runs
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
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
    """parallel environments (stepped in this process, one after another)"""
    torch_threads: int = 1
    """torch CPU threads; one is fastest for these small networks"""
    cuda: bool = False
    """run the networks on a CUDA device when one is available"""
    output_dir: str = "runs"
    """folder that holds one sub-folder per run (TensorBoard logs, checkpoint, summary.json)"""
    run_name: str | None = None
    """name of the run folder; default: env__ppo__policy__seed__time"""

    # --- policy head ---
    policy: Literal["gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal"] = "unimodal"
    """policy head; the discrete ones split each action dimension into --num-bins bins"""
    num_bins: int = 11
    """K, bins per action dimension (gibbs, ordinal, unimodal)"""
    tau: float | None = None
    """softmax temperature (default: 2.5 for unimodal as in the paper, 1.5 for gibbs; with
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
    hidden_size: int = 128
    """units in each of the two hidden layers of the policy network (paper: 128)"""
    value_hidden_size: int = 128
    """units in each of the two hidden layers of the value network (paper: 128 for PPO)"""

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
    """write <run>/checkpoint.pt every --save-every iterations and at the end (Ctrl-C always saves)"""
    save_every: int = 10
    """iterations between checkpoints when --save-model is set"""
    resume: str | None = None
    """continue the run saved in this checkpoint"""
    eval_checkpoint: str | None = None
    """only evaluate this checkpoint (its own settings) for --final-eval-episodes episodes"""


ALGORITHM = "ppo"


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
# Environments, normalization, evaluation, checkpoints. This block (down to the "end of
# run bookkeeping" line) is also copied verbatim into every training script and kept
# identical by tests/test_copies.py: the three algorithms share it to the letter.
# ======================================================================================


class NonFiniteError(Exception):
    """A loss or gradient became NaN or infinite: the run stops, keeping its last good checkpoint."""


def check_finite(iteration: int, **quantities: torch.Tensor) -> None:
    for name, value in quantities.items():
        if not torch.isfinite(value).all():
            raise NonFiniteError(f"non-finite {name.replace('_', ' ')} at iteration {iteration}")


def make_env(env_id: str, render_mode: str | None = None) -> gym.Env:
    """One environment whose actions are expressed in [-1, 1]^D (rescaled to its Box bounds)."""
    try:
        env = gym.make(env_id, render_mode=render_mode)
    except gym.error.Error as error:
        raise UsageError(f"cannot make environment {env_id!r}: {error}") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        raise UsageError(f"{env_id} has a {type(env.action_space).__name__} action space; only Box is supported")
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        raise UsageError(f"{env_id} has unbounded actions; the heads need finite Box bounds")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise UsageError(f"{env_id} must have a flat Box observation space (got {env.observation_space})")
    bound = np.ones(env.action_space.shape, dtype=np.float32)
    return gym.wrappers.RescaleAction(env, -bound, bound)


def make_vector_env(args) -> gym.vector.SyncVectorEnv:
    # SAME_STEP autoreset: the step that ends an episode already returns the next episode's
    # first observation, and the final one in infos["final_obs"]. (Gymnasium 1.x defaults to
    # NEXT_STEP, where the step after a done is a fake reset transition with reward 0.)
    make_envs = [lambda: make_env(args.env_id) for _ in range(args.num_envs)]
    make_env(args.env_id).close()  # a bad id fails here with a clear message
    return gym.vector.SyncVectorEnv(make_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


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

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"].copy(), state["var"].copy(), state["count"]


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
        return {
            "obs": self.obs_stats.state_dict(),
            "return": self.return_stats.state_dict(),
            "discounted_return": self.discounted_return.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.obs_stats.load_state_dict(state["obs"])
        self.return_stats.load_state_dict(state["return"])
        self.discounted_return = state["discounted_return"].copy()


class EpisodeTracker:
    """Undiscounted return and length of the running episode of each environment."""

    def __init__(self, num_envs: int):
        self.returns, self.lengths = np.zeros(num_envs), np.zeros(num_envs, dtype=np.int64)
        self.recent = deque(maxlen=20)

    def step(self, reward: np.ndarray, episode_end: np.ndarray) -> list[tuple[float, int]]:
        self.returns += reward
        self.lengths += 1
        if not episode_end.any():
            return []
        finished = [(float(self.returns[i]), int(self.lengths[i])) for i in np.flatnonzero(episode_end)]
        self.recent.extend(episode_return for episode_return, _ in finished)
        self.returns[episode_end], self.lengths[episode_end] = 0.0, 0
        return finished

    def state_dict(self) -> dict:
        return {"returns": self.returns.copy(), "lengths": self.lengths.copy(), "recent": list(self.recent)}

    def load_state_dict(self, state: dict) -> None:
        self.returns, self.lengths = state["returns"].copy(), state["lengths"].copy()
        self.recent.clear()
        self.recent.extend(state["recent"])


def evaluate(agent: Agent, normalizer: Normalizer, env: gym.Env, episodes: int, seed: int, device) -> list[float]:
    """Deterministic actions, frozen normalization statistics, fixed episode seeds: the result
    depends on the agent and the statistics only, not on the history of the run."""
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + 10_000 + episode)
        episode_return, done = 0.0, False
        while not done:
            obs_tensor = torch.as_tensor(normalizer.observation(obs[None], update=False), device=device)
            with torch.no_grad():
                action = agent.deterministic_action(obs_tensor)[0].cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
    return returns


def record_video(agent: Agent, normalizer: Normalizer, args, run_dir: str, device) -> None:
    """One deterministic episode to <run>/videos; optional, since rendering needs moviepy and a
    headless OpenGL backend (e.g. MUJOCO_GL=egl or osmesa) that a machine may not have."""
    try:
        env = gym.wrappers.RecordVideo(make_env(args.env_id, render_mode="rgb_array"), os.path.join(run_dir, "videos"))
        evaluate(agent, normalizer, env, 1, args.seed, device)
        env.close()
        print(f"video written to {os.path.join(run_dir, 'videos')}")
    except Exception as error:  # noqa: BLE001 - any rendering failure only skips the video
        print(f"video skipped: {type(error).__name__}: {error} (needs moviepy and MUJOCO_GL=egl or osmesa)")


def env_state(env: gym.Env) -> dict:
    """What an exact resume needs of one environment: its random generator, the time-limit
    step counter and, for MuJoCo, the full integration state (positions, velocities, warm start)."""
    base, state = env.unwrapped, {}
    state["np_random"] = base.np_random.bit_generator.state
    wrapper = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, gym.wrappers.TimeLimit):
            state["elapsed_steps"] = wrapper._elapsed_steps
        wrapper = wrapper.env
    if hasattr(base, "model") and hasattr(base, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buffer = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, buffer, spec)
        state["mujoco"] = buffer
    return state


def load_env_state(env: gym.Env, state: dict) -> None:
    base = env.unwrapped
    base.np_random.bit_generator.state = state["np_random"]
    wrapper = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, gym.wrappers.TimeLimit):
            wrapper._elapsed_steps = state["elapsed_steps"]
        wrapper = wrapper.env
    if "mujoco" in state:
        import mujoco

        mujoco.mj_setState(base.model, base.data, state["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(base.model, base.data)


# Settings a checkpoint must share with the run that loads it: they shape the networks,
# the environments, or the meaning of the saved statistics.
CHECKPOINT_KEYS = (
    "env_id", "num_envs", "policy", "num_bins", "tau", "learn_tau", "tau_min", "tau_max",
    "unimodal_variant", "hidden_size", "value_hidden_size",
)  # fmt: skip


def save_checkpoint(path: str, state: dict) -> None:
    """Write to a temporary file and rename it over the old one: a crash mid-write never
    leaves a truncated checkpoint."""
    temporary = f"{path}.tmp"
    torch.save(state, temporary)
    os.replace(temporary, path)


def load_checkpoint(path: str, args=None) -> dict:
    """Load a checkpoint of this script; with args, also check it matches the run's settings."""
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint {path!r} does not exist")
    try:
        # our own pickled file (numpy arrays, RNG states): load only checkpoints you trust
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # noqa: BLE001 - any unreadable file gets the same one-line error
        raise UsageError(f"cannot read checkpoint {path!r}: {type(error).__name__}") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("algorithm") != ALGORITHM:
        found = checkpoint.get("algorithm") if isinstance(checkpoint, dict) else None
        raise UsageError(f"{path!r} is not a checkpoint of {ALGORITHM}_unimodal.py (found {found!r})")
    if args is not None:
        saved = checkpoint["args"]
        different = [key for key in CHECKPOINT_KEYS if saved.get(key) != getattr(args, key)]
        if different:
            detail = ", ".join(
                f"--{key.replace('_', '-')} {saved.get(key)} (given {getattr(args, key)})" for key in different
            )
            raise UsageError(f"checkpoint {path!r} was saved with other settings: {detail}")
    return checkpoint


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def load_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class InterruptFlag:
    """The first Ctrl-C asks the run to stop at the end of the current iteration, where its
    state is consistent and can be saved; a second Ctrl-C stops at once."""

    def __init__(self):
        self.requested = False
        self.previous_handler = signal.signal(signal.SIGINT, self._handle)

    def restore(self):
        signal.signal(signal.SIGINT, self.previous_handler)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: stopping after this iteration (Ctrl-C again to stop now)", flush=True)


def run_directory(args) -> str:
    name = args.run_name or f"{args.env_id}__{ALGORITHM}__{args.policy}__{args.seed}__{int(time.time())}"
    path = os.path.join(args.output_dir, name)
    os.makedirs(path, exist_ok=True)
    return path


def progress_line(
    iteration: int, num_iterations: int, global_step: int, recent, last_eval, steps_per_second, eta
) -> str:
    recent_text = f"{np.mean(recent):9.1f}" if recent else "        -"
    eval_text = f"{last_eval:9.1f}" if last_eval is not None else "        -"
    eta_text = time.strftime("%H:%M:%S", time.gmtime(eta))
    return (
        f"iter {iteration:5d}/{num_iterations} | step {global_step:9d} | return {recent_text} | "
        f"eval {eval_text} | {steps_per_second:6.0f} steps/s | ETA {eta_text}"
    )


def write_summary(
    run_dir: str, args, returns: list[float], global_step: int, train_seconds: float, wall_seconds: float
):
    summary = {
        "args": asdict(args),
        "algorithm": ALGORITHM,
        "global_step": global_step,
        "final_eval_mean": float(np.mean(returns)),
        "final_eval_std": float(np.std(returns)),
        "final_eval_returns": returns,
        "steps_per_second": global_step / max(train_seconds, 1e-9),
        "wall_time_seconds": wall_seconds,
    }
    with open(os.path.join(run_dir, "summary.json"), "w") as file:
        json.dump(summary, file, indent=2)
    return summary


def evaluate_checkpoint(args) -> None:
    """--eval-checkpoint: rebuild the agent with the checkpoint's own settings and evaluate it."""
    checkpoint = load_checkpoint(args.eval_checkpoint)
    saved = Args(**checkpoint["args"])
    env = make_env(saved.env_id)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], saved)
    agent.load_state_dict(checkpoint["agent"])
    normalizer = Normalizer(env.observation_space.shape[0], saved.num_envs, saved.gamma)
    normalizer.load_state_dict(checkpoint["normalizer"])
    returns = evaluate(agent, normalizer, env, args.final_eval_episodes, saved.seed, "cpu")
    print(
        f"{saved.env_id} {saved.policy} after {checkpoint['global_step']} steps: "
        f"eval return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} episodes"
    )


@dataclass
class Batch:
    """One rollout, flattened over (step, environment), with its advantages and returns."""

    obs: torch.Tensor
    samples: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


def check_rollout_args(args) -> None:
    if args.num_envs < 1 or args.num_steps < 1:
        raise UsageError("--num-envs and --num-steps must be at least 1")
    if args.total_timesteps < args.num_envs * args.num_steps:
        raise UsageError(
            f"--total-timesteps ({args.total_timesteps}) is below one rollout ({args.num_envs * args.num_steps} steps)"
        )


class TrainingRun:
    """What every algorithm's training loop shares: seeding, environments, the agent,
    normalization, rollouts with GAE, logging, evaluation, checkpoints, Ctrl-C and the summary.
    An algorithm builds its optimizer(s) from run.agent, tells the run how to save and load
    them (checkpoint_with), then for each iteration: collect_rollout, advantages, its own update,
    end_iteration; and finally finish."""

    def __init__(self, args):
        check_policy_args(args)
        check_rollout_args(args)
        self.args = args
        torch.set_num_threads(args.torch_threads)
        self.device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
        self.batch_size = args.num_envs * args.num_steps
        self.num_iterations = args.total_timesteps // self.batch_size
        self.saved = load_checkpoint(args.resume, args) if args.resume else None
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)

        self.envs, self.eval_env = make_vector_env(args), make_env(args.env_id)
        self.obs_dim = self.envs.single_observation_space.shape[0]
        self.action_dim = self.envs.single_action_space.shape[0]
        self.agent = Agent(self.obs_dim, self.action_dim, args).to(self.device)
        self.normalizer = Normalizer(self.obs_dim, args.num_envs, args.gamma)
        self.episodes = EpisodeTracker(args.num_envs)
        raw_obs, _ = self.envs.reset(seed=args.seed)
        self.next_obs = self.as_tensor(self.normalizer.observation(raw_obs, update=True))
        self.iteration, self.global_step, self.train_seconds, self.last_eval = 0, 0, 0.0, None

        # Rollout storage. Samples are stored as float (bin indices are exact in float32).
        steps, envs = args.num_steps, args.num_envs
        self.obs = torch.zeros((steps, envs, self.obs_dim), device=self.device)
        self.samples = torch.zeros((steps, envs, self.action_dim), device=self.device)
        self.logprobs, self.rewards, self.episode_ends, self.values = (
            torch.zeros((steps, envs), device=self.device) for _ in range(4)
        )
        self.batch = None

    def as_tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, dtype=torch.float32, device=self.device)

    def checkpoint_with(self, save_state, load_state) -> None:
        """save_state() -> dict and load_state(dict): the algorithm's own part of a checkpoint.
        With --resume, everything is restored here, the algorithm's part through load_state.
        Then the log folder opens."""
        self.save_algorithm_state = save_state
        args, saved = self.args, self.saved
        if saved is not None:
            self.agent.load_state_dict(saved["agent"])
            load_state(saved["algorithm_state"])
            self.normalizer.load_state_dict(saved["normalizer"])
            self.episodes.load_state_dict(saved["episodes"])
            for env, state in zip(self.envs.envs, saved["env_states"], strict=True):
                load_env_state(env, state)
            self.next_obs = saved["next_obs"].to(self.device)
            load_rng_state(saved["rng"])
            self.iteration, self.global_step = saved["iteration"], saved["global_step"]
            self.train_seconds, self.last_eval = saved["train_seconds"], saved["last_eval"]
            print(f"resumed from {args.resume} at iteration {self.iteration} (step {self.global_step})")
        resumed_in_place = args.resume and not args.run_name
        self.run_dir = os.path.dirname(os.path.abspath(args.resume)) if resumed_in_place else run_directory(args)
        self.checkpoint_path = os.path.join(self.run_dir, "checkpoint.pt")
        from torch.utils.tensorboard import SummaryWriter  # imported here: importing the heads stays light

        self.writer = SummaryWriter(self.run_dir)
        table = "\n".join(f"|{key}|{value}|" for key, value in asdict(args).items())
        self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        self.interrupt = InterruptFlag()
        self.wall_start = time.time()

    def state(self) -> dict:
        return {
            "algorithm": ALGORITHM,
            "args": asdict(self.args),
            "agent": self.agent.state_dict(),
            "algorithm_state": self.save_algorithm_state(),
            "normalizer": self.normalizer.state_dict(),
            "episodes": self.episodes.state_dict(),
            "env_states": [env_state(env) for env in self.envs.envs],
            "next_obs": self.next_obs.cpu(),
            "rng": rng_state(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "train_seconds": self.train_seconds,
            "last_eval": self.last_eval,
        }

    def iterations(self):
        """The iteration numbers still to run; the time between one and the next counts as training."""
        for iteration in range(self.iteration + 1, self.num_iterations + 1):
            self.iteration, self.iteration_start = iteration, time.time()
            yield iteration

    def collect_rollout(self) -> None:
        """num_steps steps of every environment with actions sampled from the current policy."""
        agent, normalizer, args = self.agent, self.normalizer, self.args
        for step in range(args.num_steps):
            self.global_step += args.num_envs
            self.obs[step] = self.next_obs
            with torch.no_grad():
                dist = agent.distribution(self.next_obs)
                sample = dist.sample()
                self.logprobs[step] = dist.log_prob(sample)
                self.values[step] = agent.value(self.next_obs)
            self.samples[step] = sample
            raw_obs, reward, terminated, truncated, infos = self.envs.step(agent.to_unit_action(sample).cpu().numpy())
            episode_end = terminated | truncated
            for episode_return, episode_length in self.episodes.step(reward, episode_end):
                self.writer.add_scalar("charts/episodic_return", episode_return, self.global_step)
                self.writer.add_scalar("charts/episodic_length", episode_length, self.global_step)
            scaled_reward = normalizer.reward(reward, episode_end)
            self.next_obs = self.as_tensor(normalizer.observation(raw_obs, update=True))
            # A time limit is not a terminal state: bootstrap with the value of the final
            # observation, r + gamma V(s_T), and cut the advantage chain there as for any end.
            truncated_only = truncated & ~terminated
            if truncated_only.any():
                final_obs = np.stack([infos["final_obs"][i] for i in np.flatnonzero(truncated_only)])
                final_obs = self.as_tensor(normalizer.observation(final_obs, update=False))
                with torch.no_grad():
                    scaled_reward[truncated_only] += args.gamma * agent.value(final_obs).cpu().numpy()
            self.rewards[step] = self.as_tensor(scaled_reward)
            self.episode_ends[step] = self.as_tensor(episode_end)

    def advantages(self, gae_lambda: float) -> Batch:
        """Generalized advantage estimation (Schulman et al. 2016). With SAME_STEP autoreset the
        value after an episode end belongs to the next episode, so it is masked out, never mixed in."""
        gamma = self.args.gamma
        with torch.no_grad():
            following_value = self.agent.value(self.next_obs)
            advantages = torch.zeros_like(self.rewards)
            last_advantage = torch.zeros(self.args.num_envs, device=self.device)
            for t in reversed(range(self.args.num_steps)):
                not_end = 1.0 - self.episode_ends[t]
                delta = self.rewards[t] + gamma * following_value * not_end - self.values[t]
                last_advantage = delta + gamma * gae_lambda * not_end * last_advantage
                advantages[t], following_value = last_advantage, self.values[t]
        self.batch = Batch(
            obs=self.obs.reshape(self.batch_size, self.obs_dim),
            samples=self.samples.reshape(self.batch_size, self.action_dim),
            logprobs=self.logprobs.reshape(-1),
            values=self.values.reshape(-1),
            advantages=advantages.reshape(-1),
            returns=(advantages + self.values).reshape(-1),
        )
        return self.batch

    def end_iteration(self, scalars: dict[str, float]) -> None:
        """Log the algorithm's scalars and the shared ones, evaluate every --eval-every
        iterations, print the progress line, and checkpoint (or stop, after a Ctrl-C)."""
        args, batch, writer, step = self.args, self.batch, self.writer, self.global_step
        with torch.no_grad():
            diagnostics = self.agent.diagnostics(batch.obs)
        self.train_seconds += time.time() - self.iteration_start
        steps_per_second = step / max(self.train_seconds, 1e-9)
        return_variance = batch.returns.var()
        unexplained = (batch.returns - batch.values).var() / return_variance if return_variance > 0 else float("nan")
        scalars = scalars | {"charts/SPS": steps_per_second, "losses/explained_variance": 1.0 - float(unexplained)}
        for name, value in (scalars | {f"head/{name}": value for name, value in diagnostics.items()}).items():
            writer.add_scalar(name, value, step)
        if args.eval_every > 0 and self.iteration % args.eval_every == 0 and self.iteration < self.num_iterations:
            self.last_eval = float(np.mean(self.evaluate(args.eval_episodes)))
            writer.add_scalar("eval/episodic_return", self.last_eval, step)
        eta = (self.num_iterations - self.iteration) * self.batch_size / steps_per_second
        recent = self.episodes.recent
        print(progress_line(self.iteration, self.num_iterations, step, recent, self.last_eval, steps_per_second, eta), flush=True)  # fmt: skip
        if self.interrupt.requested:
            save_checkpoint(self.checkpoint_path, self.state())
            print(f"saved {self.checkpoint_path}; continue with --resume {self.checkpoint_path}")
            self.close()
            sys.exit(130)
        if args.save_model and self.iteration % args.save_every == 0:
            save_checkpoint(self.checkpoint_path, self.state())

    def evaluate(self, episodes: int) -> list[float]:
        return evaluate(self.agent, self.normalizer, self.eval_env, episodes, self.args.seed, self.device)

    def finish(self) -> dict:
        """The final deterministic evaluation, the last checkpoint, an optional video, summary.json."""
        args = self.args
        returns = self.evaluate(args.final_eval_episodes)
        self.writer.add_scalar("eval/episodic_return", float(np.mean(returns)), self.global_step)
        if args.save_model:
            save_checkpoint(self.checkpoint_path, self.state())
        if args.capture_video:
            record_video(self.agent, self.normalizer, args, self.run_dir, self.device)
        wall_seconds = time.time() - self.wall_start
        summary = write_summary(self.run_dir, args, returns, self.global_step, self.train_seconds, wall_seconds)
        print(
            f"final deterministic evaluation: {summary['final_eval_mean']:.1f} +- {summary['final_eval_std']:.1f} "
            f"over {len(returns)} episodes; {summary['steps_per_second']:.0f} steps/s; run folder {self.run_dir}"
        )
        self.close()
        return summary

    def close(self) -> None:
        self.writer.close()
        self.envs.close()
        self.eval_env.close()
        self.interrupt.restore()


def run_cli(args_class, train) -> None:
    """Parse the command line into args_class and train (or only evaluate). Bad input ends with
    one line and status 2, a non-finite loss with status 1, a second Ctrl-C with status 130."""
    args = tyro.cli(args_class)
    try:
        if args.eval_checkpoint:
            evaluate_checkpoint(args)
        else:
            train(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as error:
        print(f"error: {error}; stopped, any earlier checkpoint is kept unchanged", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:  # the second Ctrl-C: stop now, without saving
        print("stopped without saving", file=sys.stderr)
        sys.exit(130)


# ============================== end of run bookkeeping ================================


def check_ppo_args(args: Args) -> None:
    batch_size = args.num_envs * args.num_steps
    if args.num_minibatches < 1 or batch_size % args.num_minibatches:
        raise UsageError(f"--num-minibatches ({args.num_minibatches}) must divide the rollout size {batch_size}")


def train(args: Args) -> dict:
    check_ppo_args(args)
    run = TrainingRun(args)
    agent, batch_size = run.agent, run.batch_size
    minibatch_size = batch_size // args.num_minibatches
    # fused: the whole Adam update in one kernel; on the CPU the foreach path still loops over
    # the parameter tensors, about 0.3 ms of each Humanoid minibatch step (profile_step.py).
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    run.checkpoint_with(save_state=optimizer.state_dict, load_state=optimizer.load_state_dict)

    for iteration in run.iterations():
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.learning_rate * (1.0 - (iteration - 1.0) / run.num_iterations)
        run.collect_rollout()
        batch = run.advantages(args.gae_lambda)

        # PPO-clip update (Schulman et al. 2017), the same for every head: only log_prob and
        # entropy of the head's distribution enter the losses.
        clip_fractions = []
        for _epoch in range(args.update_epochs):
            permutation = torch.randperm(batch_size, device=run.device)
            for start in range(0, batch_size, minibatch_size):
                index = permutation[start : start + minibatch_size]
                dist = agent.distribution(batch.obs[index])
                new_logprob, entropy = dist.log_prob(batch.samples[index]), dist.entropy()
                log_ratio = new_logprob - batch.logprobs[index]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    old_approx_kl = (-log_ratio).mean()
                    approx_kl = ((ratio - 1) - log_ratio).mean()  # k3 estimator, unbiased and >= 0
                    clip_fractions.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                advantages = batch.advantages[index]
                if args.norm_adv:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                clipped_ratio = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)
                policy_loss = torch.max(-advantages * ratio, -advantages * clipped_ratio).mean()
                new_value, old_value, returns = agent.value(batch.obs[index]), batch.values[index], batch.returns[index]
                value_loss = (new_value - returns) ** 2
                if args.clip_vloss:
                    clipped_value = old_value + (new_value - old_value).clamp(-args.clip_coef, args.clip_coef)
                    value_loss = torch.max(value_loss, (clipped_value - returns) ** 2)
                value_loss = 0.5 * value_loss.mean()
                entropy_loss = entropy.mean()
                loss = policy_loss - args.ent_coef * entropy_loss + args.vf_coef * value_loss
                check_finite(iteration, policy_loss=policy_loss, value_loss=value_loss, entropy=entropy_loss)
                optimizer.zero_grad()
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm, foreach=True)
                check_finite(iteration, gradient_norm=grad_norm)
                optimizer.step()
            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        run.end_iteration(
            {
                "charts/learning_rate": optimizer.param_groups[0]["lr"],
                "losses/value_loss": value_loss.item(),
                "losses/policy_loss": policy_loss.item(),
                "losses/entropy": entropy_loss.item(),
                "losses/old_approx_kl": old_approx_kl.item(),
                "losses/approx_kl": approx_kl.item(),
                "losses/clipfrac": float(np.mean(clip_fractions)),
            }
        )
    return run.finish()


def main() -> None:
    run_cli(Args, train)


if __name__ == "__main__":
    main()
