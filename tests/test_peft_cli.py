"""Stock lerobot-train with --peft (LoRA, bfloat16) on a CR checkpoint: adapter checkpoints,
exact resume, and stock lerobot-eval from the adapter checkpoint (CLI, ~2 min)."""

import json
import re

import pytest
import torch
from safetensors.torch import load_file

from tiny import eval_one_episode, resumable_copy, run_cli, tiny_train_flags

pytestmark = pytest.mark.slow
PUSHT = ["--policy.default_task=push the T-shaped block onto the target", "--policy.n_action_steps=8"]


def test_lora_trains_resumes_exactly_and_evaluates_from_its_adapter_checkpoint(tmp_path):
    from examples.make_env_dataset import make_dataset

    dataset = make_dataset("pusht", tmp_path / "dataset", episodes=2, steps=10)

    def flags(output, steps):
        return [*tiny_train_flags(dataset.repo_id, dataset.root, output, steps), *PUSHT]

    run_cli("lerobot-train", *flags(tmp_path / "base", 2), cwd=tmp_path)
    base = tmp_path / "base" / "checkpoints" / "last" / "pretrained_model"

    output = tmp_path / "lora"
    lora_flags = [
        *flags(output, 4),
        f"--policy.pretrained_path={base}",
        "--policy.dtype=bfloat16",
        "--peft.method_type=LORA",
        "--peft.r=4",
        "--policy.optimizer_lr=1e-3",
        "--log_freq=1",
        "--save_freq=2",
        "--seed=5",
    ]
    straight_log = run_cli("lerobot-train", *lora_flags, cwd=tmp_path)
    final = output / "checkpoints" / "000004" / "pretrained_model"
    names = {p.name for p in final.iterdir()}
    assert {"adapter_config.json", "adapter_model.safetensors", "policy_buffers.safetensors"} <= names
    assert "teacher.safetensors" in names and "model.safetensors" not in names
    assert json.loads((final / "adapter_config.json").read_text())["base_model_name_or_path"] == str(
        base.resolve()
    )
    assert int(load_file(final / "policy_buffers.safetensors")["training_step"]) == 2 + 4
    teacher = load_file(final / "teacher.safetensors")
    assert teacher and all(".lora_" in k or k.startswith("thoughts.modules_to_save.") for k in teacher)

    resumed = tmp_path / "resumed"
    config = resumable_copy(output, resumed, resume_step=2, last_step=4)
    resumed_log = run_cli("lerobot-train", "--resume=true", f"--config_path={config}", cwd=tmp_path)
    straight_parts, resumed_parts = (
        re.findall(r"step:(\d+) .*?( fm:.*)", log) for log in (straight_log, resumed_log)
    )
    assert len(resumed_parts) == 2 and straight_parts[2:] == resumed_parts
    again = load_file(resumed / "checkpoints" / "000004" / "pretrained_model" / "teacher.safetensors")
    assert teacher.keys() == again.keys() and all(torch.equal(teacher[k], again[k]) for k in teacher)

    pusht = [
        "--env.type=pusht",
        "--env.observation_height=96",
        "--env.observation_width=96",
        "--env.episode_length=10",
    ]
    assert eval_one_episode(final, pusht, tmp_path / "eval", tmp_path)["overall"]["n_episodes"] == 1
