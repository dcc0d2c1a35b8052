"""PEFT adapters (LoRA, ...) on the CR network, for `lerobot-train --peft.method_type=LORA --peft.r=16`.

The adapter is injected into the network `CRPolicy.model` in place (PEFT's `inject_adapter_in_model`),
so the policy stays the object LeRobot saves and loads: its checkpoint holds the adapter in PEFT's
files beside what PEFT's own wrapper cannot hold, the curriculum counter and the teacher. Module
names (`--peft.target_modules`, `--peft.full_training_modules`) are relative to that network, e.g.
`paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj`.
"""

from lerobot.utils.import_utils import require_package
from torch import Tensor, nn

ADAPTER_CONFIG_FILE = "adapter_config.json"
ADAPTER_WEIGHTS_FILE = "adapter_model.safetensors"


def default_targets(use_thoughts: bool) -> dict:
    """π0.5's LoRA targets (the action expert's q and v projections, the action and time
    projections; its regex spells π0's `action_time_mlp_*` names, which π0.5 calls `time_mlp_*`),
    plus the thought interface (slot queries, q_phi, p_psi) trained in full: it is new to the
    checkpoint whenever the base is π0.5."""
    expert = r".*\.gemma_expert\..*\.self_attn\.(q|v)_proj"
    projections = "action_in_proj|action_out_proj|time_mlp_in|time_mlp_out"
    return {
        "target_modules": rf"({expert}|{projections})",
        "modules_to_save": ["thoughts"] if use_thoughts else [],
    }


def adapter_config(network: nn.Module):
    """The network's PEFT config, or None when it has no adapter."""
    configs = getattr(network, "peft_config", None)
    return None if configs is None else configs["default"]


def add_adapter(network: nn.Module, peft_config) -> None:
    """Freeze the network and inject the adapter; only the adapter and `modules_to_save` train.
    Adapter weights made in half precision are kept in float32, as `get_peft_model` does
    (`autocast_adapter_dtype`): a bfloat16 LoRA update of lr * grad is mostly rounded away."""
    require_package("peft", extra="peft")
    from peft import inject_adapter_in_model
    from peft.tuners.tuners_utils import cast_adapter_dtype

    network.requires_grad_(False)
    inject_adapter_in_model(peft_config, network)
    cast_adapter_dtype(network, adapter_name="default")


def adapter_state(network: nn.Module, state_dict: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
    """What the adapter file holds: the adapter and `modules_to_save` weights, PEFT's key names
    (`state_dict`: the network's full state, as `save_pretrained` may be given it; default its own)."""
    from peft import get_peft_model_state_dict

    return get_peft_model_state_dict(network, state_dict=state_dict)


def load_adapter_state(network: nn.Module, state: dict[str, Tensor], source: str) -> None:
    """Load an adapter file strictly: its keys must be exactly the adapter's."""
    from peft import set_peft_model_state_dict

    expected = set(adapter_state(network))
    if set(state) != expected:
        raise KeyError(
            f"{source} does not match the adapter of {ADAPTER_CONFIG_FILE} (missing "
            f"{sorted(expected - set(state))[:10]}, unexpected {sorted(set(state) - expected)[:10]})"
        )
    result = set_peft_model_state_dict(network, state)
    if result.unexpected_keys:
        raise KeyError(f"{source}: PEFT could not place {sorted(result.unexpected_keys)[:10]}")


def check_same_adapter(loaded, requested) -> None:
    """A resumed run's --peft flags must describe the adapter its checkpoint holds."""
    fields = ("peft_type", "r", "lora_alpha", "target_modules", "modules_to_save")
    differ = {
        f: (getattr(loaded, f, None), getattr(requested, f, None))
        for f in fields
        if getattr(requested, f, None) != getattr(loaded, f, None)
    }
    if differ:
        raise ValueError(
            f"The checkpoint already holds a {loaded.peft_type.value} adapter that differs from the "
            f"--peft flags in {differ} (checkpoint, asked): resume with the run's own --peft settings"
        )
