"""CR learns, and its flow matching is π0.5's: the training target and the sampler are checked
against LeRobot's own π0.5 code paths run on the same network, not against a restated formula."""

import copy

import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch
from scipy import stats

from lerobot_policy_cr.modeling_cr import CRPolicy
from tiny import ACTION_DIM, model_inputs, tiny_batch, tiny_config

PI05_LIKE = {"use_thoughts": False, "use_chunk_causal_mask": False}


def test_the_training_loss_is_pi05s_own_training_pass_for_the_same_noise_and_time():
    """CR with every CR part off computes, per sample, the loss π0.5's `PI05Pytorch.forward`
    computes for the noise and time CR drew (x_t = t eps + (1 - t) a, u_t = eps - a)."""
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(**PI05_LIKE))
    batch = tiny_batch(policy.config)
    stream = policy.rng_state.clone()
    noise, time, _ = policy._draw_training_noise(2, 0, "cpu")
    policy.rng_state.copy_(stream)
    losses, _ = policy.compute_losses(batch)
    actions = policy.prepare_action(batch)
    pi05 = PI05Pytorch.forward(policy.model, *model_inputs(policy, batch), actions, noise, time)
    assert torch.allclose(losses["fm"], pi05[..., :ACTION_DIM].mean(dim=(1, 2)), atol=1e-5)


def test_training_time_and_noise_follow_pi05s_distributions():
    """The time CR trains at is π0.5's Beta time (KS test against PI05Pytorch.sample_time), the
    noise a standard normal."""
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(**PI05_LIKE))
    draws = [policy._draw_training_noise(64, 0, "cpu") for _ in range(50)]
    times = torch.cat([time for _, time, _ in draws])
    noise = torch.cat([n.flatten() for n, _, _ in draws])
    reference = policy.model.sample_time(len(times), "cpu")
    assert stats.ks_2samp(times.numpy(), reference.numpy()).pvalue > 0.01
    assert abs(times.mean().item() - 0.6) < 0.05  # Beta(1.5, 1) has mean 0.6: t is not 1 - t
    assert stats.kstest(noise[:20000].numpy(), "norm").pvalue > 0.01


def test_sampling_integrates_from_noise_as_pi05s_sampler():
    """CR's sampler with every CR part off gives π0.5's `PI05Pytorch.sample_actions` chunk for
    the same noise: the same Euler steps from t = 1 to t = 0 over the same field."""
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(**PI05_LIKE)).eval()
    inputs = model_inputs(policy, tiny_batch(policy.config))
    noise = torch.randn(2, 16, 32)
    ours, _ = policy.model.sample_actions(inputs, noise=noise, num_slots=0)
    theirs = PI05Pytorch.sample_actions(policy.model, *inputs, noise=noise)
    assert torch.allclose(ours, theirs, atol=1e-5)


def test_cr_overfits_one_batch_and_samples_near_its_actions():
    """Full CR (both slots, WAE, teacher) on one fixed batch: L_fm falls below half of where it
    started within 150 steps, and its sampled chunk lies closer to the batch's actions than an
    untrained policy's. (Measured: L_fm 2.11 -> 0.51, chunk error 0.35 against 2.20.)"""
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config()).train()
    untrained = copy.deepcopy(policy)
    batch = tiny_batch(policy.config)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    fm = []
    for _ in range(150):
        loss, info = policy(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        fm.append(info["fm"])
    assert sum(fm[-10:]) < 0.5 * sum(fm[:10])
    noise = torch.randn(2, 16, 32, generator=torch.Generator().manual_seed(1))

    def chunk_error(p):
        return (p.predict_action_chunk(batch, noise=noise) - batch["action"]).pow(2).mean()

    assert chunk_error(policy) < 0.5 * chunk_error(untrained)
