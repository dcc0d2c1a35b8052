"""LoRA on CR (`adapters.py`): what trains, the teacher over the shared base, the adapter checkpoint."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_policy_cr.hub import write_hub_folder
from lerobot_policy_cr.modeling_cr import CRPolicy
from test_hub import train_config
from tiny import tiny_batch, tiny_config, train_steps

LORA = {"method_type": "lora", "r": 4, "lora_alpha": 8}
ADAPTER_FILES = [
    "adapter_config.json",
    "adapter_model.safetensors",
    "config.json",
    "policy_buffers.safetensors",
]


def lora_policy(tmp_path, steps=0, **overrides):
    """A tiny CR checkpoint as the base (trained 2 steps, so that its zero-initialised adaRMS
    modulation passes gradients to the time MLP), loaded and wrapped as lerobot-train does."""
    torch.manual_seed(0)
    base = CRPolicy(tiny_config(**overrides))
    train_steps(base, torch.optim.AdamW(base.get_optim_params(), lr=1e-2), 2)
    base.save_pretrained(tmp_path / "base")
    policy = CRPolicy.from_pretrained(
        tmp_path / "base", config=tiny_config(pretrained_path=str(tmp_path / "base"), **overrides)
    )
    policy = policy.wrap_with_peft(peft_cli_overrides=LORA)
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-2)
    train_steps(policy, optimizer, steps)
    return policy


def trained_names(module):
    return sorted(n for n, p in module.named_parameters() if p.requires_grad)


def test_lora_trains_the_adapter_and_the_thought_interface_over_a_frozen_base(tmp_path):
    policy = lora_policy(tmp_path)
    names = trained_names(policy.model)
    adapted = {n.split(".lora_")[0] for n in names if ".lora_" in n}
    assert adapted == {
        *(f"paligemma_with_expert.gemma_expert.model.layers.{i}.self_attn.{p}_proj" for i in (0, 1) for p in "qv"),
        "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out",
    }  # fmt: skip
    assert {n for n in names if ".lora_" not in n} == {
        f"thoughts.modules_to_save.default.{n}"
        for n, _ in policy.model.thoughts.original_module.named_parameters()
    }
    base = {n: p.detach().clone() for n, p in policy.model.named_parameters() if not p.requires_grad}
    start = {n: p.detach().clone() for n, p in policy.model.named_parameters() if p.requires_grad}
    train_steps(policy, torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-2), 3)
    frozen = dict(policy.model.named_parameters())
    assert all(torch.equal(frozen[n], b) for n, b in base.items())
    assert all(not torch.equal(frozen[n], s) for n, s in start.items())


def test_the_teacher_shares_the_frozen_base_and_is_the_ema_of_the_adapter(tmp_path):
    policy = lora_policy(tmp_path, steps=3)
    student, teacher = dict(policy.model.named_parameters()), dict(policy.teacher.network.named_parameters())
    assert student.keys() == teacher.keys()
    shared = [n for n, p in student.items() if not p.requires_grad]
    assert all(teacher[n] is student[n] for n in shared)
    own = [n for n in teacher if teacher[n] is not student[n]]
    assert own == [n for n, p in student.items() if p.requires_grad]
    before = {n: teacher[n].detach().clone() for n in own}
    gamma = policy.config.ema_decay
    policy.update()
    for n in own:
        assert torch.allclose(teacher[n], gamma * before[n] + (1 - gamma) * student[n], atol=1e-7)


def test_adapter_checkpoint_round_trips_actions_step_and_teacher(tmp_path):
    policy = lora_policy(tmp_path, steps=3)
    policy.save_pretrained(tmp_path / "run")
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted(
        [*ADAPTER_FILES, "teacher.safetensors"]
    )
    adapter = json.loads((tmp_path / "run" / "adapter_config.json").read_text())
    assert adapter["base_model_name_or_path"] == str((tmp_path / "base").resolve()) and adapter["r"] == 4
    loaded = CRPolicy.from_pretrained(tmp_path / "run")
    assert int(loaded.training_step) == 2 + 3 and torch.equal(loaded.rng_state, policy.rng_state)
    batch, noise = tiny_batch(policy.config), torch.randn(2, 16, 32)
    policy.eval()
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    )
    assert loaded.wrap_with_peft(peft_cli_overrides=LORA) is loaded  # resume keeps the loaded adapter
    loaded.train()
    loaded(batch)
    for name, (target, _) in policy.teacher.ema.pairs.items():
        assert torch.equal(target, loaded.teacher.ema.pairs[name][0]), name
    with pytest.raises(
        ValueError,
        match=r"already holds a LORA adapter that differs from the --peft flags in \{'r': \(4, 8\)\}",
    ):
        loaded.wrap_with_peft(peft_cli_overrides=LORA | {"r": 8})


def test_a_new_adapter_on_a_cr_checkpoint_starts_its_teacher_as_the_student(tmp_path):
    torch.manual_seed(0)
    full = CRPolicy(tiny_config())
    train_steps(full, torch.optim.AdamW(full.get_optim_params(), lr=1e-2), 2)
    full.save_pretrained(tmp_path / "base")  # with its full-model teacher.safetensors
    policy = CRPolicy.from_pretrained(
        tmp_path / "base", config=tiny_config(pretrained_path=str(tmp_path / "base"))
    )
    policy.wrap_with_peft(peft_cli_overrides=LORA).train()
    policy(tiny_batch(policy.config))  # the first forward builds the teacher (it crashed here before)
    for name, (target, source) in policy.teacher.ema.pairs.items():
        assert torch.equal(target, source), name


def test_adapter_checkpoint_with_wrong_keys_fails(tmp_path):
    lora_policy(tmp_path, steps=1).save_pretrained(tmp_path / "run")
    weights = load_file(tmp_path / "run" / "adapter_model.safetensors")
    weights.pop(min(weights))
    save_file(weights, tmp_path / "run" / "adapter_model.safetensors")
    with pytest.raises(KeyError, match="does not match the adapter of adapter_config.json"):
        CRPolicy.from_pretrained(tmp_path / "run")


def test_a_run_cannot_write_an_adapter_it_could_not_load_back(tmp_path):
    """A regular expression other than CR's default targets is refused in a checkpoint
    (check_checkpoint.py), so a run refuses it at start; module names are fine."""
    base = CRPolicy(tiny_config())
    base.save_pretrained(tmp_path / "base")
    config = tiny_config(pretrained_path=str(tmp_path / "base"))
    with pytest.raises(ValueError, match="--peft: 'target_modules' is a regular expression other than CR's default"):
        CRPolicy.from_pretrained(tmp_path / "base", config=config).wrap_with_peft(
            peft_cli_overrides=LORA | {"target_modules": "(.*)*x"}
        )
    named = CRPolicy.from_pretrained(tmp_path / "base", config=config).wrap_with_peft(
        peft_cli_overrides=LORA | {"target_modules": ["action_in_proj", "action_out_proj"]}
    )
    named.save_pretrained(tmp_path / "run")
    assert CRPolicy.from_pretrained(tmp_path / "run").config.type == "cr"


def test_use_peft_is_refused_with_the_way_to_train_an_adapter():
    with pytest.raises(ValueError, match="policy.use_peft=true: CR saves and loads its PEFT adapter itself"):
        tiny_config(use_peft=True)


def test_bfloat16_base_keeps_float32_adapters_and_bf16_frozen_weights(tmp_path):
    policy = lora_policy(tmp_path, steps=1, dtype="bfloat16")
    dtypes = {n: p.dtype for n, p in policy.model.named_parameters()}
    assert all(dtypes[n] == torch.float32 for n in trained_names(policy.model) if ".lora_" in n)
    assert dtypes["paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.base_layer.weight"] == (
        torch.bfloat16
    )
    assert not policy.teacher.ema.residuals  # float32 adapters: the fused lerp, no bfloat16 residuals


def test_hub_folder_of_a_lora_run_is_the_adapter_and_buffers_without_teacher(tmp_path):
    policy = lora_policy(tmp_path, steps=2, repo_id="me/cr-tiny-lora")
    folder = write_hub_folder(policy, tmp_path / "upload", train_config(tmp_path, policy))
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [*ADAPTER_FILES, "README.md", "train_config.json"]
    )
    card = (folder / "README.md").read_text()
    assert f"LORA adapter (r=4) on the base policy `{(tmp_path / 'base').resolve()}`" in card
    loaded = CRPolicy.from_pretrained(folder)
    assert loaded.teacher is None and int(loaded.training_step) == 2 + 2  # the base trained 2
