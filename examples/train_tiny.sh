#!/usr/bin/env bash
# The main job on its embedded default: a small local dataset, then a tiny CR trained with
# stock lerobot-train (offline, CPU, ~1 min), then its last checkpoint resumed for a few steps.
set -euo pipefail
OUT=${OUT:-outputs/tiny}
STEPS=${STEPS:-40}
export HF_HUB_OFFLINE=1

python -m examples.make_tiny_dataset --root "$OUT/dataset"
rm -rf "$OUT/train"
lerobot-train \
  --policy.type=cr \
  --policy.paligemma_variant=gemma_tiny \
  --policy.action_expert_variant=gemma_tiny \
  --policy.image_resolution="[32,32]" \
  --policy.tokenizer_max_length=48 \
  --policy.thought_curriculum_steps="[0,$((STEPS / 2))]" \
  --policy.device=cpu \
  --policy.optimizer_lr=1e-3 \
  --policy.push_to_hub=false \
  --wandb.enable=false \
  --dataset.repo_id=local/cr_tiny_reach \
  --dataset.root="$OUT/dataset" \
  --steps="$STEPS" \
  --batch_size=8 \
  --num_workers=0 \
  --log_freq=10 \
  --save_freq=$((STEPS / 2)) \
  --output_dir="$OUT/train"

# Resume from the half-way checkpoint: the EMA teacher and the thought curriculum continue.
rm -rf "$OUT/train/checkpoints/$(printf '%06d' "$STEPS")" "$OUT/train/checkpoints/last"
lerobot-train --resume=true \
  --config_path="$OUT/train/checkpoints/$(printf '%06d' $((STEPS / 2)))/pretrained_model/train_config.json"
echo "checkpoint: $OUT/train/checkpoints/last/pretrained_model"
