"""The Meta-World setting that the main job (examples/metaworld_main.py) and the grids share: the
tasks, the lerobot-train and lerobot-eval flags of the tiny CR, what a row reads from an
evaluation, the success table, and the committed results files of the grids."""

from pathlib import Path

from benchmarks.grid import RESULTS_DIR

TASKS = "window-open-v3,drawer-open-v3,button-press-v3"
# Meta-World's actions are bounded in [-1, 1]: MIN_MAX is exact for them (see record_metaworld.py).
NORMALIZATION = '{"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MIN_MAX"}'

# The results files of the grids (grid_from_scratch.py, train_base.py, grid_from_base.py), which
# render_grids.py reads.
RESULTS = RESULTS_DIR / "metaworld_ablations.jsonl"
EVIDENCE_RESULTS = RESULTS_DIR / "metaworld_evidence.jsonl"
CALIBRATION = RESULTS_DIR / "shift_calibration.jsonl"
REUSABILITY = RESULTS_DIR / "metaworld_reusability.jsonl"
COMPANION = RESULTS_DIR / "metaworld_fm_companion.jsonl"
EVIDENCE_REUSABILITY = RESULTS_DIR / "metaworld_evidence_reusability.jsonl"
BASE_RESULTS = RESULTS_DIR / "metaworld_base.jsonl"
FROM_BASE_RESULTS = RESULTS_DIR / "metaworld_from_base.jsonl"
LATENT_CALIBRATION = RESULTS_DIR / "latent_calibration.jsonl"

EVIDENCE = ("pi05_like", "full")  # the paired comparison, its reference first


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


def success_fields(info: dict) -> dict:
    """What a row keeps of lerobot-eval's eval_info.json: success per task (%), each episode's
    success per task (cells pair episode by episode) and the overall success (%)."""
    return {
        "success": {task: group["pc_success"] for task, group in info["per_group"].items()},
        "episode_successes": {
            t["task_group"]: [bool(x) for x in t["metrics"]["successes"]] for t in info["per_task"]
        },
        "overall_success": info["overall"]["pc_success"],
    }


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
