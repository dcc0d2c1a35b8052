"""The Meta-World setting that the main job (examples/metaworld_main.py) and the grids share: the
tasks, the lerobot-train and lerobot-eval flags of the tiny CR, what a row reads from an
evaluation, the success table, the committed results files of the grids; and what the grids
(grid_from_scratch.py, train_base.py, grid_from_base.py) and probe_reasoning.py share: the variants,
seeds and graded shifts, training a variant and evaluating it at a cell, and the committed base
(`BASE_DIR`, `trained_base`)."""

import hashlib
import json
from pathlib import Path

from benchmarks import grid
from benchmarks.grid import RESULTS_DIR, ROOT, git_commit
from lerobot_policy_cr.checkpoints import STUDENT_FILE
from lerobot_policy_cr.envs.configuration_metaworld import GRADED

TASKS = "window-open-v3,drawer-open-v3,button-press-v3"
# Meta-World's actions are bounded in [-1, 1]: MIN_MAX is exact for them (see record_metaworld.py).
NORMALIZATION = '{"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MIN_MAX"}'

# The results files of the grids (grid_from_scratch.py, train_base.py, grid_from_base.py), which
# render_grids.py reads.
ABLATION_RESULTS = RESULTS_DIR / "metaworld_ablations.jsonl"
EVIDENCE_RESULTS = RESULTS_DIR / "metaworld_evidence.jsonl"
CALIBRATION = RESULTS_DIR / "shift_calibration.jsonl"
REUSABILITY = RESULTS_DIR / "metaworld_reusability.jsonl"
COMPANION = RESULTS_DIR / "metaworld_fm_companion.jsonl"
EVIDENCE_REUSABILITY = RESULTS_DIR / "metaworld_evidence_reusability.jsonl"
BASE_RESULTS = RESULTS_DIR / "metaworld_base.jsonl"
FROM_BASE_RESULTS = RESULTS_DIR / "metaworld_from_base.jsonl"
LATENT_CALIBRATION = RESULTS_DIR / "latent_calibration.jsonl"
# The committed base (trained by train_base.py): what the from-base grid passes as
# --policy.pretrained_path.
BASE_DIR = ROOT / "benchmarks" / "base"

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


VARIANTS = {
    "full": [],
    # π0.5 at our scale: CR with every CR part off (π0.5's expert, one attention block over H).
    "pi05_like": ["--policy.use_thoughts=false", "--policy.use_chunk_causal_mask=false"],
    "no_thoughts": ["--policy.use_thoughts=false"],
    "no_gaussian_latent": ["--policy.use_gaussian_latent=false"],
    "no_self_verification": ["--policy.use_self_verification=false"],
    "no_chunk_causal_mask": ["--policy.use_chunk_causal_mask=false"],
    # not an ablation: L_wae's gradient reaching the thoughts (the paper's objective read literally,
    # the default before issue 13). Rows labelled "... (wae into tau)" were trained that way.
    "wae_into_tau": ["--policy.wae_trains_thoughts=true"],
    # not an ablation: issue 13's candidate, the action expert attending to the committed
    # thoughts only (the observation reaches it through the reasoning prefix).
    "thoughts_only_expert": ["--policy.expert_reads_prefix=false"],
    # not an ablation: PyTorch's init of q_phi and p_psi (the default before issue 13's fix).
    # Rows labelled "... (random wae init)" were trained that way too.
    "random_wae_init": ["--policy.wae_near_identity_init=false"],
}
# The graded position family (`--env.perturbation=position_widened --env.strength=s`); strength 0
# is `none`, draw for draw. Calibrated on seed 1 (CALIBRATION, 10 episodes per task): pi05_like
# scored 53 / 40 / 37 / 30 / 27 / 10 % at s = 0 / 0.1 / 0.2 / 0.3 / 0.5 / 1, full 77 / 73 / 63 /
# 50 / 37 / 17 %. So 0.2 is where pi05_like is nearest 35 % (the shift whose paired CI
# sets the number of seeds), 0.5 is the middle of its fall and 1 is its floor.
STRENGTHS = (0.2, 0.5, 1.0)
SEEDS = tuple(range(1, 13))
HELD_OUT_SEED = 100_000  # the expert recordings use seeds 0 .. 1000·len(TASKS)
# The first episode seed of every cell of these grids. (It meets the expert recordings: the
# second task's demos were recorded from seeds 1000 + try, so at `none` most of drawer-open's
# evaluation starts are training starts; the graded shifts draw other starts from them. The
# from-base grid evaluates away from every recording seed: grid_from_base.EVAL_SEEDS.)
EVAL_SEED = 1000


def graded_shifts() -> list[tuple[str, float]]:
    return [("none", 0.0)] + [("position_widened", s) for s in STRENGTHS]


HELD_OUT_EPISODES = 3  # per task, at every shift


def held_out_root(out: Path, strength: float) -> Path:
    """Expert episodes at held-out seeds (HELD_OUT_SEED), in distribution (`held_out`, also the
    reusability data) or under the graded position shift `strength` (the same seeds)."""
    return out / "held_out" if strength == 0 else out / f"held_out-widened{strength:g}"


def record_held_out(out: Path, strengths: tuple[float, ...] = (0.0, *STRENGTHS)) -> None:
    """Record the held-out expert episodes at each of `strengths` (once: `record_once`)."""
    from benchmarks.record_metaworld import record_once

    for strength in strengths:
        root = held_out_root(out, strength)
        shift = {"perturbation": "position_widened", "strength": strength} if strength else {}
        record_once(
            root, TASKS.split(","), HELD_OUT_EPISODES, seed=HELD_OUT_SEED, repo_id="local/held_out", **shift
        )


def run_dir(out: Path, variant: str, seed: int) -> Path:
    """A variant's training run (`train`) and its evaluations (one directory per cell)."""
    return out / f"{variant}-seed{seed}"


def variant_checkpoint(out: Path, variant: str, seed: int, steps: int) -> Path:
    """Where a variant's training run saves its last step (complete once it exists)."""
    return grid.final_checkpoint(run_dir(out, variant, seed) / "train", steps)


def train_commit(run: Path) -> str:
    """The commit the training run in `run` (`run_dir`) started at (`train_variant`)."""
    return (run / "train_commit").read_text().strip()


def train_variant(
    out: Path, variant: str, seed: int, steps: int, flags: list[str], save_freq: int | None = None
) -> Path:
    """The variant's checkpoint, trained on out/dataset with the main job's flags and `flags`
    (`grid.train`: reused when complete, resumed when a run stopped half-way; checkpoints every
    `save_freq` steps, default half the run). The commit it was trained at is kept beside it
    (`train_commit`), for the rows to name."""
    run = run_dir(out, variant, seed)
    main_flags = train_flags(out / "dataset", run / "train", steps, seed, save_freq=save_freq or steps // 2)
    return grid.train(run / "train", [*main_flags, *flags], steps, commit_file=run / "train_commit")


def evaluate_cell(
    checkpoint: Path,
    eval_dir: Path,
    perturbation: str,
    strength: float,
    episodes: int,
    eval_seed: int,
    tasks: tuple[str, ...] = tuple(TASKS.split(",")),
) -> dict:
    """One stock lerobot-eval over `tasks` (the grid's three; episode seeds from `eval_seed`, the
    same for every cell of a grid; `grid.evaluate`); the row's success fields, each episode's
    success included (cells pair episode by episode)."""
    flags = eval_flags(checkpoint, eval_dir, ",".join(tasks), perturbation, episodes, episodes, eval_seed)
    strength_flags = [f"--env.strength={strength}"] if perturbation in GRADED else []
    info, seconds = grid.evaluate(eval_dir, [*flags, *strength_flags])
    return {**success_fields(info), "episodes_per_task": episodes, "eval_seconds": round(seconds)}


def cell_row(
    checkpoint: Path,
    eval_dir: Path,
    variant: str,
    seed: int,
    perturbation: str,
    strength,
    episodes,
    eval_seed: int = EVAL_SEED,
):
    """Evaluate a trained checkpoint in eval_dir (inside its `run_dir`) and return the row: the
    cell, its success fields, the commit the checkpoint was trained at (`train_commit`) and the
    commit evaluating it."""
    return {
        "variant": variant,
        "seed": seed,
        "perturbation": perturbation,
        "strength": strength,
        "eval_seed": eval_seed,
        **evaluate_cell(checkpoint, eval_dir, perturbation, strength, episodes, eval_seed),
        "train_commit": train_commit(eval_dir.parent),
        "commit": git_commit(),
    }


def weights_hash(checkpoint: Path) -> str:
    """The first 16 hex digits of the sha256 of a checkpoint's model.safetensors."""
    return hashlib.sha256((checkpoint / STUDENT_FILE).read_bytes()).hexdigest()[:16]


def trained_base() -> tuple[Path, dict]:
    """The committed base and what a row says of it: its path in the repository, the commit it
    was trained at and the hash of its weights."""
    if not (BASE_DIR / STUDENT_FILE).exists():
        raise FileNotFoundError(f"no base in {BASE_DIR}: run python -m benchmarks.train_base --out <dir>")
    provenance = json.loads((BASE_DIR / "provenance.json").read_text())
    return BASE_DIR, {
        "path": str(BASE_DIR.relative_to(ROOT)),
        "commit": provenance["train_commit"],
        "sha256": weights_hash(BASE_DIR),
    }
