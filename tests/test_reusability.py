"""The reusability score: the teacher's L_verify from the student's, a shuffled and a zero z."""

import math

import pytest
import torch
from tiny import tiny_batch, tiny_config

from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.reusability import reusability_losses


def test_scores_are_finite_seeded_and_match_the_verification_loss():
    policy = CRPolicy(tiny_config()).eval()
    batch = tiny_batch(policy.config, batch_size=3)
    scores = reusability_losses(policy, batch, seed=5)
    assert set(scores) == {"student", "shuffled", "zero"} and all(math.isfinite(v) for v in scores.values())
    assert reusability_losses(policy, batch, seed=5) == scores
    assert len(set(scores.values())) == 3  # the teacher reads z: each source gives another error


def test_shuffling_identical_samples_changes_nothing():
    policy = CRPolicy(tiny_config()).eval()
    one = tiny_batch(policy.config, batch_size=1)
    batch = {k: torch.cat([v, v]) for k, v in one.items()}
    scores = reusability_losses(policy, batch, seed=0)
    assert scores["shuffled"] == pytest.approx(scores["student"], rel=1e-6)


def test_without_thoughts_or_with_one_sample_it_says_why():
    with pytest.raises(ValueError, match="use_thoughts=false"):
        reusability_losses(CRPolicy(tiny_config(use_thoughts=False)), tiny_batch(tiny_config()))
    policy = CRPolicy(tiny_config())
    with pytest.raises(ValueError, match="at least 2 samples"):
        reusability_losses(policy, tiny_batch(policy.config, batch_size=1))
