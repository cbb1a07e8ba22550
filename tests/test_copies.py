"""The copied blocks are identical in every script, as text and in behaviour.

Each training script stands alone, so the policy heads (with Agent), the on-policy core and
the plumbing are copied into each one; ppo_unimodal.py holds the reference copy, and
`python tools/sync_copies.py` updates the others after an edit there.
"""

import importlib
from types import SimpleNamespace

import pytest
import torch

from tools.sync_copies import BLOCKS, COPIES, REFERENCE, block

HEAD_SCRIPTS = COPIES["policy heads"]


@pytest.mark.parametrize("name", BLOCKS)
@pytest.mark.parametrize("module", HEAD_SCRIPTS)
def test_blocks_are_identical_text(module, name):
    assert block(module, name) == block(REFERENCE, name)


def test_the_variance_study_imports_the_trained_heads():
    """variance_bandit.py holds no copy: it studies the very heads that ppo_unimodal.py trains."""
    variance_bandit, reference = importlib.import_module("variance_bandit"), importlib.import_module(REFERENCE)
    assert variance_bandit.make_head is reference.make_head and variance_bandit.layer_init is reference.layer_init


CONFIGS = [
    (policy, "poisson", False)
    for policy in ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "discrete-gaussian")
]
CONFIGS += [("unimodal", variant, False) for variant in ("poisson", "paper", "released")] + [
    ("unimodal", "poisson", True)
]


@pytest.mark.parametrize("module", HEAD_SCRIPTS)
@pytest.mark.parametrize(("policy", "variant", "learn_tau"), CONFIGS)
def test_heads_behave_identically(module, policy, variant, learn_tau):
    """Same weights and inputs give the same probabilities, log-probabilities and entropies."""
    args = SimpleNamespace(policy=policy, num_bins=7, tau=None, learn_tau=learn_tau, tau_min=1.5, tau_max=3.0,
                           unimodal_variant=variant, ordinal_variant="formula", hidden_size=16, value_hidden_size=16,
                           min_std=0.0)  # fmt: skip
    reference, other = importlib.import_module(REFERENCE), importlib.import_module(module)
    torch.manual_seed(0)
    reference_agent = reference.Agent(5, 2, args)
    other_agent = other.Agent(5, 2, args)
    other_agent.load_state_dict(reference_agent.state_dict())
    obs = torch.randn(8, 5, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        p, q = reference_agent.distribution(obs), other_agent.distribution(obs)
        sample = p.sample()
        assert torch.equal(p.log_prob(sample), q.log_prob(sample))
        assert torch.equal(p.entropy(), q.entropy())
        assert torch.equal(reference_agent.deterministic_action(obs), other_agent.deterministic_action(obs))
        assert torch.equal(reference_agent.value(obs), other_agent.value(obs))
