"""Stock `lerobot-train --policy.type=cr` on a local dataset: train, checkpoint, resume (CLI, ~1 min)."""

import re

import pytest
import torch
from safetensors.torch import load_file

from tiny import resumable_copy, run_cli, tiny_train_flags

pytestmark = pytest.mark.slow


def test_lerobot_train_logs_cr_losses_saves_the_teacher_and_resumes(tiny_dataset, tokenizer_dir, tmp_path):
    repo_id, root = tiny_dataset
    output = tmp_path / "run"
    straight_log = run_cli(
        "lerobot-train",
        *tiny_train_flags(repo_id, root, output, steps=6),
        f"--policy.tokenizer_name={tokenizer_dir}",
        "--policy.thought_curriculum_steps=[0,4]",
        "--policy.optimizer_lr=1e-3",
        "--log_freq=1",
        "--save_freq=3",
        "--seed=7",
        cwd=tmp_path,
    )
    for part in ("fm", "wae_rec", "mmd", "verify", "active_slots", "z_mean", "z_std"):
        values = [float(v) for v in re.findall(rf" {part}:(-?[0-9.]+)", straight_log)]
        assert len(values) == 6 and all(map(torch.isfinite, torch.tensor(values))), part
    assert re.findall(r"active_slots:([0-9.]+)", straight_log) == [
        "1.000",
        "1.000",
        "2.000",
        "2.000",
        "2.000",
        "2.000",
    ]

    final = output / "checkpoints" / "000006" / "pretrained_model"
    assert (final / "teacher.safetensors").is_file()
    assert int(load_file(final / "model.safetensors")["training_step"]) == 6

    # Resume from step 3 in a copy of the run: teacher, curriculum and losses continue exactly.
    resumed = tmp_path / "resumed"
    config = resumable_copy(output, resumed, resume_step=3, last_step=6)
    resume = ("--resume=true", f"--config_path={config}", f"--policy.tokenizer_name={tokenizer_dir}")  # trusted again
    resumed_log = run_cli("lerobot-train", *resume, cwd=tmp_path)
    straight_parts, resumed_parts = (
        re.findall(r"step:(\d+) .*?( fm:.*)", log) for log in (straight_log, resumed_log)
    )
    assert len(resumed_parts) == 3
    assert straight_parts[3:] == resumed_parts  # steps 4-6, every loss part as logged
    again = resumed / "checkpoints" / "000006" / "pretrained_model"
    assert int(load_file(again / "model.safetensors")["training_step"]) == 6
    straight, continued = load_file(final / "teacher.safetensors"), load_file(again / "teacher.safetensors")
    assert straight.keys() == continued.keys()
    assert all(torch.equal(straight[k], continued[k]) for k in straight)


def test_lerobot_train_fine_tunes_cr_from_a_pi05_like_base(tiny_dataset, tokenizer_dir, tmp_path):
    """`--policy.pretrained_path=<a pi05_like checkpoint>`, the path users take from
    lerobot/pi05_base: CR's modules start new, the rest is the base, the curriculum starts at 0."""
    repo_id, root = tiny_dataset
    flags = [f"--policy.tokenizer_name={tokenizer_dir}", "--log_freq=1", "--seed=3"]
    base_flags = ["--policy.use_thoughts=false", "--policy.use_chunk_causal_mask=false"]
    run_cli("lerobot-train", *tiny_train_flags(repo_id, root, tmp_path / "base", steps=3), *flags, *base_flags,
            cwd=tmp_path)  # fmt: skip
    base = tmp_path / "base" / "checkpoints" / "000003" / "pretrained_model"
    log = run_cli(
        "lerobot-train",
        *tiny_train_flags(repo_id, root, tmp_path / "tuned", steps=2),
        *flags,
        f"--policy.pretrained_path={base}",
        "--policy.thought_curriculum_steps=[0,2]",
        cwd=tmp_path,
    )
    assert "new CR modules" in log
    assert re.findall(r"active_slots:([0-9.]+)", log) == ["1.000", "2.000"]
    base_state = load_file(base / "model.safetensors")
    tuned = load_file(
        tmp_path / "tuned" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors"
    )
    assert int(base_state["training_step"]) == 3 and int(tuned["training_step"]) == 2
    assert set(tuned) - set(base_state) == {k for k in tuned if k.startswith("model.thoughts.")} != set()
