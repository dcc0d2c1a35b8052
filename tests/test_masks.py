"""The attention masks, against hand-written ones; and what the compiled passes hold of them."""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.common.vla_utils import make_att_2d_masks
from tiny import IMAGE, tiny_batch, tiny_config

from lerobot_policy_cr.modeling_cr import (
    CRPolicy,
    action_block_starts,
    after_context_mask,
    prefix_attention_mask,
    suffix_block_mask,
)


def test_chunk_causal_mask_h8_c2():
    assert action_block_starts(8, 2, chunk_causal=True).tolist() == [1, 0, 1, 0, 1, 0, 1, 0]
    context_pad = torch.tensor([[True, True, False, True]])  # prefix token 2 is padding
    mask = after_context_mask(context_pad, suffix_block_mask(8, 2, chunk_causal=True))
    c = [1, 1, 0, 1]
    expected = torch.tensor(
        [
            c + [1, 1, 0, 0, 0, 0, 0, 0],
            c + [1, 1, 0, 0, 0, 0, 0, 0],
            c + [1, 1, 1, 1, 0, 0, 0, 0],
            c + [1, 1, 1, 1, 0, 0, 0, 0],
            c + [1, 1, 1, 1, 1, 1, 0, 0],
            c + [1, 1, 1, 1, 1, 1, 0, 0],
            c + [1, 1, 1, 1, 1, 1, 1, 1],
            c + [1, 1, 1, 1, 1, 1, 1, 1],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(mask[0], expected)


def test_no_chunk_mask_is_one_block():
    assert action_block_starts(8, 2, chunk_causal=False).tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    context_pad = torch.tensor([[True, False, True]])
    mask = after_context_mask(context_pad, suffix_block_mask(8, 2, chunk_causal=False))
    expected = torch.tensor([[1, 0, 1] + [1] * 8] * 8, dtype=torch.bool)
    assert torch.equal(mask[0], expected)


def test_prefix_mask_is_one_bidirectional_block_of_its_valid_tokens():
    pad = torch.tensor([[True, True, False, True]])  # prefix token 2 is padding
    expected = torch.tensor([[1, 1, 0, 1], [1, 1, 0, 1], [0, 0, 0, 0], [1, 1, 0, 1]], dtype=torch.bool)
    assert torch.equal(prefix_attention_mask(pad)[0], expected)
    assert torch.equal(prefix_attention_mask(pad), make_att_2d_masks(pad, torch.zeros(1, 4)))


def test_appended_tokens_are_causal_after_the_valid_context():
    context_pad = torch.tensor([[True, False, True]])
    expected = torch.tensor([[1, 0, 1, 1, 0, 0], [1, 0, 1, 1, 1, 0], [1, 0, 1, 1, 1, 1]], dtype=torch.bool)
    causal = torch.ones(3, 3, dtype=torch.bool).tril()
    assert torch.equal(after_context_mask(context_pad, causal)[0], expected)


def test_the_compiled_passes_build_no_mask_from_a_cumsum():
    """Inductor miscompiles `make_att_2d_masks`'s cumsums on CUDA (silent NaN at `default`, an
    illegal access at max-autotune: huggingface/lerobot#4178). The only cumsum dynamo may see in
    CR's sampler or training pass is π0.5's prefix position ids, one per prefix pass."""
    graphs = []

    def capture(graph_module, example_inputs):
        graphs.append(graph_module)
        return graph_module.forward

    camera = {"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE))}
    config = tiny_config(num_thought_slots=2, num_inference_steps=3, thought_curriculum_steps=(0, 0))
    config.input_features = camera | {"observation.state": config.input_features["observation.state"]}
    policy = CRPolicy(config)
    batch = tiny_batch(config, batch_size=1)
    observation = policy.observation(batch)
    sample = torch.compile(policy.model.sample_actions, backend=capture, fullgraph=True)
    with torch.no_grad():
        sample(observation, num_slots=2)
    noise = torch.zeros(1, config.chunk_size, config.max_action_dim)
    train = torch.compile(policy.model.forward, backend=capture, fullgraph=True)
    train(observation, noise, torch.full((1,), 0.5), 2)

    def cumsums(graph_module) -> int:
        return sum("cumsum" in str(node.target) for node in graph_module.graph.nodes)

    assert len(graphs) == 2
    assert [cumsums(g) for g in graphs] == [1, 1]
