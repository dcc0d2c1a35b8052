"""Gemma passes over a KV cache that later passes extend, checkpointed layer by layer.

CR runs the VLM several times per sample (the prefix, then each thought slot) and the action
expert over what they cached. transformers' gradient checkpointing switches the cache off
(`GradientCheckpointingLayer` drops `past_key_values`), and without checkpointing every pass
keeps each layer's activations, including a copy of all cached keys and values per layer and
pass, for backward. `gemma_pass` instead runs π0.5's decoder layers (`PiGemmaModel.layers`,
their own forward) one at a time; with `checkpoint=True` each layer is a non-reentrant
`torch.utils.checkpoint` region whose inputs are its hidden states and the cached keys/values
and whose outputs include the new keys/values: in the forward pass only these are kept, and
backward recomputes one layer at a time, as π0.5's `compute_layer_complete` does for its
single joint pass.

The cache keeps each layer's keys and values as a list of segments, one per committing pass,
so a pass's checkpoint refers to the segments that exist without copying them.
"""

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint as checkpointed


class KVCache:
    """Per decoder layer, the keys and values (B, kv_heads, n, head_dim) of every committed token,
    as segments in commit order."""

    def __init__(self, num_layers: int):
        self.keys: list[list[Tensor]] = [[] for _ in range(num_layers)]
        self.values: list[list[Tensor]] = [[] for _ in range(num_layers)]


class LayerKV:
    """What one layer's `GemmaAttention` receives as `past_key_values` for one pass: `update`
    returns the cached keys and values with the new ones appended and remembers the new ones,
    storing nothing (so a recomputation in backward sees the same cache)."""

    def __init__(self, keys: tuple[Tensor, ...], values: tuple[Tensor, ...]):
        self.keys, self.values = keys, values
        self.new: tuple[Tensor, Tensor] | None = None

    def update(self, key_states: Tensor, value_states: Tensor, layer_idx: int, *args, **kwargs):
        self.new = key_states, value_states
        if not self.keys:
            return key_states, value_states
        return torch.cat([*self.keys, key_states], dim=-2), torch.cat([*self.values, value_states], dim=-2)


def layer_with_kv(
    layer, hidden: Tensor, keys, values, mask, position_ids, position_embeddings, adarms_cond
) -> tuple[Tensor, Tensor, Tensor]:
    """One π0.5 decoder layer over new tokens that attend to the cached ones: (hidden, k, v)."""
    kv = LayerKV(keys, values)
    hidden = layer(
        hidden,
        attention_mask=mask,
        position_ids=position_ids,
        past_key_values=kv,
        position_embeddings=position_embeddings,
        adarms_cond=adarms_cond,
    )
    return hidden, *kv.new


def gemma_pass(
    gemma,
    embeds: Tensor,
    mask: Tensor,
    position_ids: Tensor,
    cache: KVCache,
    commit: int,
    adarms_cond: Tensor | None,
    checkpoint: bool,
) -> Tensor:
    """New tokens embeds (B, m, D) through `gemma` (a `PiGemmaModel`: the VLM's language model or
    the action expert) at `position_ids` (B, m), with the additive mask (B, 1, m, L + m) over the
    cache's L entries and the new tokens. The first `commit` new tokens' keys and values are
    appended to the cache. Returns the final-normed hidden states (B, m, D).

    Computes what `PiGemmaModel.forward` computes with a cache (same dtype handling, rotary
    embedding, layers and final norm; the tests check it against π0.5's joint pass).
    """
    hidden = embeds
    if gemma.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
        hidden = hidden.to(torch.bfloat16)
    position_embeddings = gemma.rotary_emb(hidden, position_ids)
    new = []
    for layer, keys, values in zip(gemma.layers, cache.keys, cache.values, strict=True):
        args = (
            layer,
            hidden,
            tuple(keys),
            tuple(values),
            mask,
            position_ids,
            position_embeddings,
            adarms_cond,
        )
        if checkpoint:
            hidden, k, v = checkpointed(layer_with_kv, *args, use_reentrant=False, preserve_rng_state=False)
        else:
            hidden, k, v = layer_with_kv(*args)
        new.append((k, v))
    if commit:
        for (k, v), keys, values in zip(new, cache.keys, cache.values, strict=True):
            keys.append(k[:, :, :commit])
            values.append(v[:, :, :commit])
    hidden, _ = gemma.norm(hidden, adarms_cond)
    return hidden
