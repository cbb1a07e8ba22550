"""The probabilities over K = 11 bins that each discrete head of ppo_unimodal.py computes, as one
teaching figure (tools/heads.png): the correct Poisson head for a few rates and temperatures, the
paper's printed minus sign, its extra ordinal step, the released code's per-bin transform, and the
ordinal head in both variants. Every curve comes from the heads themselves, with the network's
last layer set so that it outputs the rate (or scores) named in the legend.

Usage:
    python tools/plot_heads.py    # needs matplotlib (requirements-bench.txt)
"""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import matplotlib
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo_unimodal as ppo  # noqa: E402

K = 11
BINS = torch.linspace(-1, 1, K)


def head_probs(policy: str, outputs: list[float], tau: float | None = None, **variants) -> torch.Tensor:
    """softmax of the head's logits when its last layer outputs `outputs` (one rate per curve for
    unimodal; one score, the same for every bin, per curve for ordinal), shape (curves, K)."""
    settings = dict(policy=policy, num_bins=K, tau=tau, learn_tau=False, tau_min=1.5, tau_max=3.0,
                    unimodal_variant="poisson", ordinal_variant="formula")  # fmt: skip
    args = SimpleNamespace(**(settings | variants))
    head = ppo.make_head(args, 1, len(outputs))
    layer = head.rate if policy == "unimodal" else head.scores
    with torch.no_grad():
        layer.weight.zero_()
        if policy == "unimodal":  # bias = softplus^-1(rate)
            layer.bias.copy_(torch.tensor([math.log(math.expm1(rate)) for rate in outputs]))
        else:
            layer.bias.copy_(torch.tensor(outputs).repeat_interleave(K))
        return head.logits(torch.zeros(1, 1))[0].softmax(-1)


def discrete_gaussian_probs(mean: float, stds: list[float]) -> torch.Tensor:
    """The discrete-gaussian head's probabilities for one mean and each sigma, shape (curves, K)."""
    args = SimpleNamespace(policy="discrete-gaussian", num_bins=K)
    head = ppo.make_head(args, 1, len(stds))
    with torch.no_grad():
        head.mean.weight.zero_(), head.mean.bias.fill_(mean), head.log_std.copy_(torch.tensor(stds).log())
        return head.logits(torch.zeros(1, 1))[0].softmax(-1)


def panel(axis, title: str, curves: torch.Tensor, labels: list[str]) -> None:
    for probs, label in zip(curves, labels, strict=True):
        style = "--" if label.startswith("released") else "-"  # the ordinal variants overlap
        axis.plot(BINS, probs, style, marker="o", markersize=3, label=label)
    axis.set_title(title, fontsize=9)
    axis.set_xlabel("action (bin centre)", fontsize=8)
    axis.set_ylim(0, None)
    axis.legend(fontsize=7)


def main() -> None:
    rates = [0.69, 3.5, 5.5, 8.5]  # 0.69 = softplus(0): the rate of a zero bias; 5.5: our initial rate
    rate_labels = [f"f = {rate}" for rate in rates]
    poisson = head_probs("unimodal", rates, tau=2.5)
    figure, axes = plt.subplots(2, 4, figsize=(17, 7))
    panel(axes[0, 0], "unimodal, poisson (correct): softmax(+h / 2.5)", poisson, rate_labels)
    taus = [0.5, 1.0, 2.5, 3.0]
    by_tau = torch.stack([head_probs("unimodal", [5.5], tau=tau)[0] for tau in taus])
    panel(axes[0, 1], "unimodal, poisson, f = 5.5: the temperature only flattens", by_tau,
          [f"tau = {tau}" for tau in taus])  # fmt: skip
    printed = torch.softmax(-poisson.log(), -1)  # log p = h / tau - log Z, so this is softmax(-h / tau)
    panel(axes[0, 2], "the printed minus sign, softmax(-h / 2.5): minimum near f", printed, rate_labels)
    paper = head_probs("unimodal", rates, tau=2.5, unimodal_variant="paper")
    panel(axes[1, 0], "unimodal, paper: the printed extra ordinal step", paper, rate_labels)
    released = head_probs("unimodal", rates, tau=2.5, unimodal_variant="released")
    panel(axes[1, 1], "unimodal, released: per-bin transform, j = 1..K (init f = 0.69)", released, rate_labels)
    scores = [0.0, 0.5, -0.5]
    ordinal = torch.cat([head_probs("ordinal", scores, ordinal_variant=v) for v in ("formula", "released")])
    labels = [f"{variant}, all scores {score}" for variant in ("formula", "released") for score in scores]
    panel(axes[1, 2], "ordinal, equal scores (0 = init): the variants mirror each other", ordinal, labels)
    stds = [0.1, 0.3, 1.0]  # 1: its initial sigma
    sharp = torch.cat([discrete_gaussian_probs(0.0, stds), discrete_gaussian_probs(-0.7, stds[:1])])
    labels = [f"mu = 0, sigma = {std}" for std in stds] + ["mu = -0.7, sigma = 0.1"]
    panel(axes[0, 3], "discrete-gaussian, logit -(b - mu)^2 / (2 sigma^2)", sharp, labels)
    axes[1, 3].axis("off")
    for axis in axes.flat:
        axis.set_ylabel("probability", fontsize=8)
    figure.suptitle(f"The discrete heads over K = {K} bins (f: Poisson rate of the head's output)")
    figure.tight_layout()
    figure.savefig(ROOT / "tools" / "heads.png", dpi=90)
    print(f"wrote {ROOT / 'tools' / 'heads.png'}")


if __name__ == "__main__":
    main()
