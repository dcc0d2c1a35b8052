"""π0.5's PaliGemma + action expert, buildable at any size.

LeRobot's `PaliGemmaWithExpertModel.__init__` hard-codes PaliGemma's 257152-token vocabulary
and the SigLIP-So400m vision tower. `CRPaliGemmaWithExpert` only replaces that constructor so
the vocabulary and vision tower follow the config; forward, embedding, dtype handling and
freezing are π0.5's own. At the π0.5 sizes it builds exactly π0.5's modules (same keys and
shapes, checked by the tests), so π0.5 checkpoints load into it.
"""

from lerobot.policies.pi05.modeling_pi05 import GemmaConfig, PaliGemmaWithExpertModel, get_gemma_config
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
from torch import nn
from transformers.models.auto import CONFIG_MAPPING

TINY_VOCAB_SIZE = 1024  # the small sizes use the packaged tokenizer's vocabulary

# SigLIP-So400m/14 as π0.5 configures it for the π0.5 sizes.
_SO400M = dict(
    hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16, patch_size=14
)
# π0.5's layer code reshapes attention with 8 heads and needs equal depth, head_dim and kv
# heads in the VLM and the expert, so the small sizes only shrink widths and depth (one
# variant name serves both). gemma_tiny is the test size; gemma_bench keeps π0.5's token
# counts (patch 14: 256 tokens per 224-px camera) at widths a 2-core CPU runs in seconds.
SMALL_VARIANTS = {
    "gemma_tiny": (
        GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8),
        dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, patch_size=16),
    ),
    "gemma_bench": (
        GemmaConfig(width=128, depth=4, mlp_dim=256, num_heads=8, num_kv_heads=1, head_dim=16),
        dict(
            hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4, patch_size=14
        ),
    ),
}
GEMMA_VARIANTS = ("gemma_2b", "gemma_300m", *SMALL_VARIANTS)


def vision_config(paligemma_variant: str) -> dict:
    """The vision tower's SigLIP fields for a VLM variant."""
    return SMALL_VARIANTS[paligemma_variant][1] if paligemma_variant in SMALL_VARIANTS else _SO400M


def gemma_config(variant: str) -> GemmaConfig:
    return SMALL_VARIANTS[variant][0] if variant in SMALL_VARIANTS else get_gemma_config(variant)


class CRPaliGemmaWithExpert(PaliGemmaWithExpertModel):
    def __init__(
        self,
        paligemma_variant: str,
        action_expert_variant: str,
        *,
        vocab_size: int,
        image_size: int,
        precision: str,
        freeze_vision_encoder: bool,
        train_expert_only: bool,
    ):
        nn.Module.__init__(self)  # the parent constructor builds the full-size model
        self.freeze_vision_encoder = freeze_vision_encoder
        self.train_expert_only = train_expert_only
        vlm, expert = gemma_config(paligemma_variant), gemma_config(action_expert_variant)
        shared = ("depth", "head_dim", "num_kv_heads", "num_heads")
        if any(getattr(vlm, name) != getattr(expert, name) for name in shared):
            raise ValueError(
                f"policy.paligemma_variant={paligemma_variant!r} and policy.action_expert_variant="
                f"{action_expert_variant!r} differ in {shared}: π0.5's joint attention needs them equal "
                "(use gemma_tiny for both, or the π0.5 sizes gemma_2b + gemma_300m)"
            )
        vision = vision_config(paligemma_variant)
        if image_size % vision["patch_size"]:
            raise ValueError(
                f"policy.image_resolution={image_size} is not a multiple of the vision patch size "
                f"{vision['patch_size']} of paligemma_variant={paligemma_variant!r}"
            )
        vlm_config = CONFIG_MAPPING["paligemma"](
            text_config=dict(
                model_type="gemma",
                hidden_size=vlm.width,
                intermediate_size=vlm.mlp_dim,
                num_attention_heads=vlm.num_heads,
                head_dim=vlm.head_dim,
                num_hidden_layers=vlm.depth,
                num_key_value_heads=vlm.num_kv_heads,
                hidden_activation="gelu_pytorch_tanh",
                vocab_size=vocab_size,
                use_adarms=False,
                adarms_cond_dim=None,
                dtype="float32",
            ),
            vision_config=dict(
                model_type="siglip_vision_model",
                image_size=image_size,
                projector_hidden_act="gelu_fast",
                vision_use_head=False,
                dtype="float32",
                **vision,
            ),
            vocab_size=vocab_size,
            image_token_index=vocab_size,
            projection_dim=vlm.width,  # the projector maps SigLIP features to the VLM width
        )
        expert_config = CONFIG_MAPPING["gemma"](
            head_dim=expert.head_dim,
            hidden_size=expert.width,
            intermediate_size=expert.mlp_dim,
            num_attention_heads=expert.num_heads,
            num_hidden_layers=expert.depth,
            num_key_value_heads=expert.num_kv_heads,
            vocab_size=vocab_size,
            hidden_activation="gelu_pytorch_tanh",
            dtype="float32",
            use_adarms=True,
            adarms_cond_dim=expert.width,
        )
        # Cached incremental passes (thought slots, denoising) use the eager path, as π0.5's sampler.
        vlm_config.text_config._attn_implementation = "eager"
        expert_config._attn_implementation = "eager"
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_config)
        self.gemma_expert = PiGemmaForCausalLM(config=expert_config)
        self.gemma_expert.model.embed_tokens = None
        self.to_bfloat16_for_selected_params(precision)
        self._set_requires_grad()
        # No loss of π0.5's or CR's reads a language-model head (at π0.5 size 0.79 G parameters
        # that never get a gradient): frozen, the EMA teacher shares them instead of copying them.
        for head in (self.paligemma.lm_head, self.gemma_expert.lm_head):
            head.requires_grad_(False)
