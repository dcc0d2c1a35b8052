"""The main job: CR learns Meta-World tasks from scripted experts, offline, on a CPU (~12 min on 2 cores).

1. record expert episodes of a few tasks (examples/record_metaworld.py),
2. train a tiny CR with stock `lerobot-train --policy.type=cr`,
3. evaluate it with stock `lerobot-eval --env.type=cr_metaworld` in distribution and under the
   `position` perturbation, and print the success table,
4. record its latent codes z on one scene for the original and the paraphrased instruction and
   write the reasoning plot (PCA of the z trajectories, coloured by time).

Each stage writes into --out and is skipped when its output is already there, so an
interrupted job continues where it stopped (delete --out to start over).

    MUJOCO_GL=egl python examples/metaworld_main.py --out outputs/metaworld
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

TASKS = "window-open-v3,drawer-open-v3,button-press-v3"
# Meta-World's actions are bounded in [-1, 1]: MIN_MAX is exact for them (see record_metaworld.py).
NORMALIZATION = '{"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MIN_MAX"}'


def train_flags(
    dataset: Path, output_dir: Path, steps: int, seed: int, batch_size: int = 32, save_freq: int | None = None
) -> list[str]:
    """lerobot-train flags of the tiny Meta-World CR (64 px, H = 16 = 4 chunks of 4, 8 steps executed)."""
    return [
        "--policy.type=cr",
        "--policy.paligemma_variant=gemma_tiny",
        "--policy.action_expert_variant=gemma_tiny",
        "--policy.image_resolution=[64,64]",
        "--policy.tokenizer_max_length=32",
        "--policy.n_action_steps=8",
        f"--policy.thought_curriculum_steps=[0,{steps // 2}]",
        f"--policy.normalization_mapping={NORMALIZATION}",
        "--policy.optimizer_lr=1e-3",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        "--dataset.repo_id=local/metaworld_experts",
        f"--dataset.root={dataset}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--num_workers=1",
        f"--log_freq={max(steps // 10, 1)}",
        f"--save_freq={save_freq or steps}",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
    ]


def eval_flags(
    checkpoint: Path,
    output_dir: Path,
    tasks: str,
    perturbation: str,
    episodes: int,
    batch: int,
    seed: int = 1000,
) -> list[str]:
    """lerobot-eval flags: `episodes` per task, episode i seeded `seed + i` (the same starts for
    every checkpoint)."""
    return [
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=cr_metaworld",
        f"--env.task={tasks}",
        f"--env.perturbation={perturbation}",
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={batch}",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
    ]


def lerobot(name: str, *flags: str) -> None:
    """Run a LeRobot console script of this Python's environment; its progress shows as it runs."""
    subprocess.run([str(Path(sys.executable).with_name(name)), *flags], check=True)


def trained_checkpoint(train_dir: Path) -> Path:
    return train_dir / "checkpoints" / "last" / "pretrained_model"


def train(dataset: Path, train_dir: Path, steps: int, seed: int) -> Path:
    checkpoint = trained_checkpoint(train_dir)
    if not (checkpoint / "model.safetensors").exists():
        subprocess.run(["rm", "-rf", str(train_dir)], check=True)
        lerobot("lerobot-train", *train_flags(dataset, train_dir, steps, seed))
    return checkpoint


def evaluate(checkpoint: Path, eval_dir: Path, tasks: str, perturbation: str, episodes: int, *extra: str):
    """Success rate per task, from lerobot-eval's eval_info.json (run once, then read back)."""
    info_file = eval_dir / "eval_info.json"
    if not info_file.exists():
        lerobot(
            "lerobot-eval", *eval_flags(checkpoint, eval_dir, tasks, perturbation, episodes, episodes), *extra
        )
    info = json.loads(info_file.read_text())
    return {task: group["pc_success"] for task, group in info["per_group"].items()}


def success_table(results: dict[str, dict[str, float]]) -> str:
    """Markdown table: one row per task, one column per perturbation, success in %."""
    perturbations = list(results)
    tasks = list(next(iter(results.values())))
    lines = ["| task | " + " | ".join(perturbations) + " |", "|---" * (len(perturbations) + 1) + "|"]
    for task in tasks:
        lines.append(f"| {task} | " + " | ".join(f"{results[p][task]:.0f}" for p in perturbations) + " |")
    means = [sum(results[p].values()) / len(results[p]) for p in perturbations]
    lines.append("| **mean** | " + " | ".join(f"**{m:.0f}**" for m in means) + " |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/metaworld")
    parser.add_argument("--tasks", default=TASKS)
    parser.add_argument("--episodes", type=int, default=15, help="expert episodes per task")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=10, help="per task and perturbation")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from reasoning_plot import plot_latent_trajectories
    from record_metaworld import record_once

    out = Path(args.out)
    dataset = out / "dataset"
    record_once(dataset, args.tasks.split(","), args.episodes)
    checkpoint = train(dataset, out / "train", args.steps, args.seed)

    results = {
        perturbation: evaluate(
            checkpoint, out / "eval" / perturbation, args.tasks, perturbation, args.eval_episodes
        )
        for perturbation in ("none", "position")
    }
    table = success_table(results)
    (out / "success.md").write_text(table + "\n")

    # Reasoning plot: 5 rollouts of the first task from the same 5 scenes (same seeds), instructed
    # with the training instruction and with its paraphrase (`semantic`), over their first 10
    # horizons (80 steps). LeRobot freezes a finished rollout's observation, so its codes stop moving.
    scene_task = args.tasks.split(",")[0]
    codes = {}
    for perturbation in ("none", "semantic"):
        codes[perturbation] = out / "reasoning" / f"{perturbation}.jsonl"
        if not (out / "reasoning" / perturbation / "eval_info.json").exists():
            codes[perturbation].unlink(missing_ok=True)
        flags = [f"--policy.latent_codes_file={codes[perturbation]}", "--env.episode_length=80"]
        evaluate(checkpoint, out / "reasoning" / perturbation, scene_task, perturbation, 5, *flags)
    plot = plot_latent_trajectories(codes, out / "reasoning" / "z_pca.png", title=scene_task)

    print(f"\nCR success (%) on Meta-World, {args.eval_episodes} episodes per task and perturbation:\n")
    print(table)
    print(f"\nreasoning plot: {plot}\ncheckpoint: {checkpoint}")


if __name__ == "__main__":
    main()
