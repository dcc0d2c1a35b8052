"""The reusability score: a consumer's flow-matching error from the student's, a shuffled and a zero z."""

import math

import pytest
import torch
from tiny import tiny_batch, tiny_config

from lerobot_policy_cr.modeling_cr import CRPolicy
from lerobot_policy_cr.reusability import (
    flow_matching_error,
    held_out_batches,
    reusability_losses,
    reusability_scores,
)


def test_scores_are_finite_seeded_and_differ_by_code_source():
    policy = CRPolicy(tiny_config()).eval()
    batch = tiny_batch(policy.config, batch_size=3)
    scores = reusability_losses(policy, batch, seed=5)
    assert set(scores) == {"student", "shuffled", "zero"} and all(math.isfinite(v) for v in scores.values())
    assert reusability_losses(policy, batch, seed=5) == scores
    assert len(set(scores.values())) == 3  # the teacher reads z: each source gives another error


def test_the_teachers_error_from_the_students_own_z_is_l_verify():
    """The default consumer, the teacher, scores the student's own codes at exactly the L_verify
    its training pass computes for the same eps and t."""
    policy = CRPolicy(tiny_config()).eval()
    batch = tiny_batch(policy.config, batch_size=3)
    policy.ensure_teacher()
    with torch.no_grad():  # a teacher that differs from the student, so L_verify differs from L_fm
        for parameter in policy.teacher.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    scores = reusability_losses(policy, batch, seed=5)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(5)
        actions = policy.prepare_action(batch)
        noise = policy.model.sample_noise(actions.shape, "cpu")
        time = policy.model.sample_time(actions.shape[0], "cpu")
    prior = torch.randn(3 * policy.config.num_thought_slots, policy.config.latent_dim)
    policy._draw_training_noise = lambda *_: (noise, time, prior)
    losses, _ = policy.compute_losses(batch)
    assert scores["student"] == pytest.approx(losses["verify"].mean().item(), rel=1e-5)
    assert scores["student"] != pytest.approx(losses["fm"].mean().item(), rel=1e-3)  # not the student's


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


def test_the_student_consumes_with_its_own_weights_and_a_teacherless_policy_says_so():
    policy = CRPolicy(tiny_config()).eval()
    batch = tiny_batch(policy.config, batch_size=3)
    policy.ensure_teacher()
    with torch.no_grad():  # a teacher that differs from the student
        for parameter in policy.teacher.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    by_student = reusability_losses(policy, batch, seed=1, consumer="student")
    assert by_student != reusability_losses(policy, batch, seed=1, consumer="teacher")
    # the student's own z is what its training pass commits: its error is L_fm at that ε, t
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        actions = policy.prepare_action(batch)
        noise = policy.model.sample_noise(actions.shape, "cpu")
        time = policy.model.sample_time(actions.shape[0], "cpu")
    observation = policy.observation(batch)
    x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
    with torch.no_grad():
        velocity, _, _ = policy.model(observation, x_t, time, policy.active_thought_slots)
    u_t = (noise - actions)[..., : policy.config.output_features["action"].shape[0]]
    expected = (velocity[..., : u_t.shape[-1]] - u_t).pow(2).mean()
    assert by_student["student"] == pytest.approx(expected.item(), rel=1e-5)

    teacherless = CRPolicy(tiny_config(use_self_verification=False)).eval()
    with pytest.raises(ValueError, match="consumer='student'"):
        reusability_losses(teacherless, batch, consumer="teacher")


@pytest.mark.parametrize("use_thoughts", [True, False], ids=["cr", "pi05_like"])
def test_flow_matching_error_of_a_zero_field_is_the_mean_square_target(use_thoughts):
    """With the output projection zeroed v = 0, so L_fm = mean over valid steps and action dims
    of u_t^2, u_t = eps - a with eps and t drawn from the seed as the function draws them."""
    policy = CRPolicy(tiny_config(use_thoughts=use_thoughts)).eval()
    torch.nn.init.zeros_(policy.model.action_out_proj.weight)
    torch.nn.init.zeros_(policy.model.action_out_proj.bias)
    batch = tiny_batch(policy.config, batch_size=3)
    batch["action_is_pad"][1, -5:] = True
    actions = policy.prepare_action(batch)
    torch.manual_seed(7)
    noise = policy.model.sample_noise(actions.shape, "cpu")
    dims = batch["action"].shape[-1]
    squared = (noise - actions)[..., :dims].pow(2).mean(-1)
    valid = ~batch["action_is_pad"]
    expected = ((squared * valid).sum(1) / valid.sum(1)).mean().item()
    assert flow_matching_error(policy, batch, seed=7) == pytest.approx(expected, rel=1e-6)
    assert flow_matching_error(policy, batch, seed=7) == flow_matching_error(policy, batch, seed=7)
    assert flow_matching_error(policy, batch, seed=8) != pytest.approx(expected, rel=1e-3)


def test_held_out_scores_average_the_batches_the_dataset_fills(tiny_dataset, tmp_path):
    """A held-out set that fills fewer batches than asked for is averaged over those it fills (not
    divided by the number asked for); one too small for a single batch says what to pass."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    repo_id, root = tiny_dataset
    metadata = LeRobotDatasetMetadata(repo_id, root=root)
    policy = make_policy(tiny_config(input_features={}, output_features={}), ds_meta=metadata)
    policy.save_pretrained(tmp_path)
    for pipeline in make_pre_post_processors(policy.config, dataset_stats=metadata.stats):
        pipeline.save_pretrained(tmp_path)
    scores = reusability_scores(str(tmp_path), str(root), 8, 32, "student")
    policy, held_out = held_out_batches(str(tmp_path), str(root), 8, 32, "cpu")
    losses = [reusability_losses(policy, batch, index, "student") for index, batch in enumerate(held_out)]
    assert len(losses) == 3  # 4 episodes of 24 frames: 3 batches of 32, not the 8 asked for
    assert scores == {name: pytest.approx(sum(loss[name] for loss in losses) / 3) for name in losses[0]} | {
        "consumer": "student"
    }
    with pytest.raises(ValueError, match="fewer frames than one batch of 128: pass a smaller batch size"):
        reusability_scores(str(tmp_path), str(root), 1, 128, "student")
