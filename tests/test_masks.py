import torch

from lerobot_policy_cr.modeling_cr import action_block_starts, suffix_attention_mask


def test_chunk_causal_mask_h8_c2():
    starts = action_block_starts(8, 2, chunk_causal=True)
    assert starts.tolist() == [1, 0, 1, 0, 1, 0, 1, 0]
    context_pad = torch.tensor([[True, True, False, True]])  # prefix token 2 is padding
    mask = suffix_attention_mask(context_pad, torch.ones(1, 8, dtype=torch.bool), starts[None])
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
    starts = action_block_starts(8, 2, chunk_causal=False)
    assert starts.tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    context_pad = torch.tensor([[True, False, True]])
    mask = suffix_attention_mask(context_pad, torch.ones(1, 8, dtype=torch.bool), starts[None])
    expected = torch.tensor([[1, 0, 1] + [1] * 8] * 8, dtype=torch.bool)
    assert torch.equal(mask[0], expected)
