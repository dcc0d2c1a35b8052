"""Shared builders for the tests: a tiny CR config and a batch as the CR preprocessor makes it."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cr import CRConfig
from lerobot_policy_cr.modeling_cr import Observation

IMAGE = 32
STATE_DIM = 4
ACTION_DIM = 3
CAMERAS = ("observation.images.top", "observation.images.wrist")


def tiny_config(**overrides) -> CRConfig:
    settings = dict(
        paligemma_variant="gemma_tiny",
        action_expert_variant="gemma_tiny",
        image_resolution=(IMAGE, IMAGE),
        tokenizer_max_length=16,
        thought_curriculum_steps=(0, 0),
        device="cpu",
        input_features={
            **{camera: PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)) for camera in CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    settings.update(overrides)
    return CRConfig(**settings)


def tiny_batch(config: CRConfig, batch_size: int = 2, seed: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    length = config.tokenizer_max_length
    masks = torch.ones(batch_size, length, dtype=torch.bool)
    masks[0, length - 4 :] = False  # one padded prompt
    return {
        **{camera: torch.rand(batch_size, 3, IMAGE, IMAGE, generator=generator) for camera in CAMERAS},
        "observation.state": torch.rand(batch_size, STATE_DIM, generator=generator),
        "observation.language.tokens": torch.randint(4, 800, (batch_size, length), generator=generator),
        "observation.language.attention_mask": masks,
        "action": torch.randn(batch_size, config.chunk_size, ACTION_DIM, generator=generator),
        "action_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool),
    }


def model_inputs(policy, batch) -> Observation:
    """`policy.observation(batch)` without its vocabulary check (which reads a token: not on meta)."""
    images, img_masks = policy._preprocess_images(batch)
    return Observation(
        images, img_masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    )


def run_cli(name: str, *args: str, cwd, expect_success: bool = True) -> str:
    """Run a LeRobot console script of this venv (lerobot-train, lerobot-eval); return its output."""
    command = [str(Path(sys.executable).with_name(name)), *args]
    result = subprocess.run(command, capture_output=True, text=True, cwd=cwd, timeout=900)
    if expect_success:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout + result.stderr


def tiny_train_flags(dataset_repo_id, dataset_root, output_dir, steps: int) -> list[str]:
    return [
        "--policy.type=cr",
        "--policy.paligemma_variant=gemma_tiny",
        "--policy.action_expert_variant=gemma_tiny",
        "--policy.image_resolution=[32,32]",
        "--policy.tokenizer_max_length=48",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--dataset.repo_id={dataset_repo_id}",
        f"--dataset.root={dataset_root}",
        f"--steps={steps}",
        "--batch_size=4",
        "--num_workers=0",
        f"--output_dir={output_dir}",
    ]


def train_steps(policy, optimizer, count: int) -> None:
    """`count` training steps on the tiny batch, as lerobot-train makes them (update() after each)."""
    batch = tiny_batch(policy.config)
    for _ in range(count):
        loss, _ = policy(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()


def resumable_copy(output: Path, copy: Path, resume_step: int, last_step: int) -> Path:
    """A copy of a lerobot-train run without its checkpoints after `resume_step`, for
    `--resume=true --config_path=<returned train_config.json>`."""
    shutil.copytree(output, copy, symlinks=True)
    shutil.rmtree(copy / "checkpoints" / f"{last_step:06d}")
    (copy / "checkpoints" / "last").unlink()  # it pointed at the removed checkpoint
    config = copy / "checkpoints" / f"{resume_step:06d}" / "pretrained_model" / "train_config.json"
    config.write_text(config.read_text().replace(str(output), str(copy)))
    return config


def eval_one_episode(checkpoint, env_flags: list[str], output_dir: Path, cwd, *policy_flags: str) -> dict:
    """Stock lerobot-eval of a checkpoint for one episode on CPU; returns its eval_info.json."""
    run_cli(
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--policy.out_of_bound_actions=count",  # a simulated evaluation of a model trained a few steps
        *policy_flags,
        *env_flags,
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={output_dir}",
        cwd=cwd,
    )
    return json.loads((output_dir / "eval_info.json").read_text())


def save_checkpoint(
    directory, adapter: bool = False, low: float = -1.0, high: float = 1.0, nan_actions: bool = False,
    action_bias: float | None = None, relative: bool = False,
):  # fmt: skip
    """A served robot's CR checkpoint (a 48 x 64 camera 'front', a state and an action of 2) with its
    processors: state and action quantiles q01 = low, q99 = high, min/max 10 times as wide. With
    `adapter`, a LoRA run's checkpoint on a base; with `nan_actions` or `action_bias`, one whose
    action projection has that bias (NaN: every action is NaN); with `relative`, one trained on
    relative actions."""
    from lerobot_policy_cr import make_cr_pre_post_processors
    from lerobot_policy_cr.modeling_cr import CRPolicy

    settings = {
        "input_features": {
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (2,))},
        "tokenizer_max_length": 32,
        "n_action_steps": 8,
        "use_relative_actions": relative,
    }
    config = tiny_config(**settings)
    policy = CRPolicy(config)
    if adapter:
        base = Path(directory).parent / "base"
        policy.save_pretrained(base)
        config = tiny_config(**settings, pretrained_path=str(base))
        policy = CRPolicy.from_pretrained(base, config=config).wrap_with_peft(peft_cli_overrides={"r": 4})
    if nan_actions or action_bias is not None:
        torch.nn.init.constant_(
            policy.model.action_out_proj.bias, float("nan") if nan_actions else action_bias
        )
    policy.save_pretrained(directory)
    quantiles = {"q01": torch.full((2,), low), "q99": torch.full((2,), high)}
    wide = {"min": torch.full((2,), 10 * low), "max": torch.full((2,), 10 * high)}
    stats = {k: quantiles | wide for k in ("observation.state", "action")}
    for pipeline in make_cr_pre_post_processors(config, stats):
        pipeline.save_pretrained(directory)
