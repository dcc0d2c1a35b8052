"""Reusability of CR's latent codes (paper, "Reusable reasoning through self-verification").

A consumer's flow-matching error on held-out data when it acts from
- `student`: the student's own codes z for each sample (what training optimises),
- `shuffled`: another sample's codes (z rolled by one along the batch),
- `zero`: z = 0 (the prior's mean; no information).
The consumer is the EMA teacher (its error is L_verify) or the student itself (does the producer
use its own codes?). A working interface gives student < shuffled and student < zero. Without
self-verification (`use_self_verification=false`) a checkpoint has no teacher: only the student
consumes. `flow_matching_scores` is the plain held-out L_fm of any checkpoint (with thoughts or
without): the evidence grid's companion to closed-loop success.

    python -m lerobot_policy_cr.reusability --policy-path <checkpoint>/pretrained_model \\
        --dataset-root <held-out LeRobotDataset> [--consumer teacher|student --batches 8 --batch-size 32]
"""

import argparse
import json

import torch
from torch import Tensor

CODE_SOURCES = ("student", "shuffled", "zero")
CONSUMERS = ("teacher", "student")


def consumers_of(config) -> tuple[str, ...]:
    """Who can consume a policy's codes: the teacher and the student, the student alone without
    self-verification, nobody without thoughts."""
    if not config.use_thoughts:
        return ()
    return CONSUMERS if config.verification_enabled else ("student",)


def resolve_consumer(config, consumer: str | None) -> str:
    """`consumer`, or by default the first of `consumers_of(config)`; a clear error where it can't consume."""
    available = consumers_of(config)
    if not available:
        raise ValueError("policy.use_thoughts=false has no latent codes to reuse")
    consumer = consumer or available[0]
    if consumer not in CONSUMERS:
        raise ValueError(f"consumer={consumer!r}: choose one of {CONSUMERS}")
    if consumer not in available:
        raise ValueError(
            f"consumer={consumer!r}: this policy trains without self-verification, so it has no EMA "
            "teacher; use consumer='student'"
        )
    return consumer


def flow_matching_inputs(policy, batch: dict[str, Tensor], seed: int):
    """The model's `Observation` of a preprocessed batch and a `FlowMatchingSample` of it, eps and
    t drawn from `seed` (the CPU generator only, restored after)."""
    observation = policy.observation(batch)
    actions = policy.prepare_action(batch)
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(seed)
        noise = policy.model.sample_noise(actions.shape, "cpu").to(actions.device)
        time = policy.model.sample_time(actions.shape[0], "cpu").to(actions.device)
    return observation, policy.flow_matching_sample(batch, actions, noise, time)


@torch.no_grad()
def flow_matching_error(policy, batch: dict[str, Tensor], seed: int = 0) -> float:
    """The student's L_fm (`masked_velocity_loss`, mean over the batch) on a preprocessed batch,
    thinking with the curriculum's active slots as at inference; eps and t drawn from `seed`."""
    observation, sample = flow_matching_inputs(policy, batch, seed)
    velocity, _, _ = policy.model(observation, sample.x_t, sample.time, policy.active_thought_slots)
    return sample.error(velocity).mean().item()


@torch.no_grad()
def reusability_losses(
    policy, batch: dict[str, Tensor], seed: int = 0, consumer: str | None = None
) -> dict[str, float]:
    """The consumer's mean flow-matching error over a preprocessed batch (B >= 2) for each code
    source; ε and t drawn from `seed`. The teacher (the default where there is one) gives L_verify."""
    consumer = resolve_consumer(policy.config, consumer)
    observation, sample = flow_matching_inputs(policy, batch, seed)
    if sample.x_t.shape[0] < 2:
        raise ValueError(
            "reusability needs a batch of at least 2 samples (the shuffled codes are another sample's)"
        )
    _, thoughts = policy.model.think(observation, max(policy.active_thought_slots, 1))
    codes = {
        "student": thoughts.code,
        "shuffled": thoughts.code.roll(1, 0),
        "zero": torch.zeros_like(thoughts.code),
    }
    act = policy.ensure_teacher() if consumer == "teacher" else policy.model.act_from_codes

    def error(z: Tensor) -> float:  # each consumer with its own prefix pass
        return sample.error(act(observation, z, sample.x_t, sample.time, None)).mean().item()

    return {name: error(z) for name, z in codes.items()}


def held_out_batches(policy_path: str, dataset_root: str, batches: int, batch_size: int, device: str):
    """The checkpoint (eval) and up to `batches` preprocessed batches of a local LeRobotDataset
    (as many as it fills, at least one), shuffled with seed 0 (the same batches for every checkpoint)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_pre_post_processors

    from .modeling_cr import CRPolicy

    config = PreTrainedConfig.from_pretrained(policy_path)
    config.device = device
    policy = CRPolicy.from_pretrained(policy_path, config=config).eval()
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=policy_path)
    metadata = LeRobotDatasetMetadata("local/held_out", root=dataset_root)
    dataset = LeRobotDataset(
        "local/held_out", root=dataset_root, delta_timestamps=resolve_delta_timestamps(config, metadata)
    )
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        generator=torch.Generator().manual_seed(0),
        drop_last=True,
    )
    if not len(loader):
        raise ValueError(
            f"{dataset_root} holds fewer frames than one batch of {batch_size}: pass a smaller batch size"
        )
    return policy, (preprocessor(batch) for _, batch in zip(range(batches), loader, strict=False))


def reusability_scores(
    policy_path: str,
    dataset_root: str,
    batches: int,
    batch_size: int,
    consumer: str | None = None,
    device: str = "cpu",
):
    """Mean of `reusability_losses` over the held-out batches (`held_out_batches`) (+ the
    consumer: by default the teacher, or the student where the policy has no teacher)."""
    policy, held_out = held_out_batches(policy_path, dataset_root, batches, batch_size, device)
    consumer = resolve_consumer(policy.config, consumer)
    if consumer == "teacher" and policy.teacher_file is None:
        raise FileNotFoundError(
            f"{policy_path} has no teacher.safetensors: pass a lerobot-train checkpoint directory "
            "(checkpoints/<step>/pretrained_model), which holds the EMA teacher"
        )
    losses = [reusability_losses(policy, batch, index, consumer) for index, batch in enumerate(held_out)]
    return {name: sum(loss[name] for loss in losses) / len(losses) for name in CODE_SOURCES} | {
        "consumer": consumer
    }


def flow_matching_scores(policy_path: str, dataset_root: str, batches: int, batch_size: int, device="cpu"):
    """Mean `flow_matching_error` over the held-out batches (`held_out_batches`)."""
    policy, held_out = held_out_batches(policy_path, dataset_root, batches, batch_size, device)
    errors = [flow_matching_error(policy, batch, index) for index, batch in enumerate(held_out)]
    return sum(errors) / len(errors)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy-path", required=True)
    parser.add_argument("--dataset-root", required=True)
    parser.add_argument(
        "--consumer", choices=CONSUMERS, help="default: teacher, or student where there is none"
    )
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    print(
        json.dumps(
            reusability_scores(
                args.policy_path,
                args.dataset_root,
                args.batches,
                args.batch_size,
                args.consumer,
                args.device,
            )
        )
    )


if __name__ == "__main__":
    main()
