import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_policy_cr.modeling_cr import CRPolicy
from tiny import ACTION_DIM, tiny_batch, tiny_config


def test_rtc_guidance_makes_the_delayed_prefix_follow_the_previous_chunk():
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(rtc_config=RTCConfig(enabled=True, execution_horizon=8)))
    assert policy.supports_rtc()
    batch = tiny_batch(policy.config, batch_size=1)
    noise = torch.randn(1, 16, 32)
    leftover = torch.randn(1, 12, ACTION_DIM)
    delay = 4
    guided = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=delay, prev_chunk_left_over=leftover
    )
    policy.config.rtc_config.enabled = False
    free = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=delay, prev_chunk_left_over=leftover
    )
    guided_error = (guided[:, :delay] - leftover[:, :delay]).abs().mean()
    free_error = (free[:, :delay] - leftover[:, :delay]).abs().mean()
    assert guided_error < 0.2 * free_error
