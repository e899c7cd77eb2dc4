"""Belief: sampling is fresh without a seed and reproducible with one."""

import torch
from torch.distributions import Independent, Normal

from flowbelief.belief import Belief


def test_unseeded_draws_are_fresh_and_seeded_ones_repeat():
    belief = Belief(Independent(Normal(torch.zeros(1, 2), torch.ones(1, 2)), 1), single=True)
    assert not torch.equal(belief.sample(50), belief.sample(50))
    torch.manual_seed(3)
    state = torch.get_rng_state()
    seeded = belief.sample(50, seed=7)
    assert torch.equal(torch.get_rng_state(), state)  # the global generator is left alone
    assert torch.equal(seeded, belief.sample(50, seed=7))
    assert not torch.equal(seeded, belief.sample(50, seed=8))
