"""CR and its four ablations on Meta-World, the same data, steps and seeds; resumable, run by hand.

Every cell is (variant, training seed, perturbation): train the variant with stock lerobot-train
(the main job's flags, examples/metaworld_main.py), evaluate with stock lerobot-eval
(`--env.type=cr_metaworld`), and append one JSON line to RESULTS. Cells already in RESULTS are
skipped and a trained checkpoint is reused, so the grid fills over several sessions: stop it
any time and run the same command again. Cells run in the order of `cells()`, most informative
first. On 2 cores, two processes on different seeds with OMP_NUM_THREADS=1 each train at ~1.4
steps/s apiece, against ~2 steps/s for one process on both cores.

    MUJOCO_GL=egl python benchmarks/metaworld_ablations.py              # fill the grid
    MUJOCO_GL=egl python benchmarks/metaworld_ablations.py --variants full --seeds 2   # a subset
    python benchmarks/metaworld_ablations.py --report                    # table + plot -> README
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from metaworld_main import TASKS, eval_flags, lerobot, train_flags

RESULTS = ROOT / "benchmarks" / "results" / "metaworld_ablations.jsonl"
REUSABILITY = ROOT / "benchmarks" / "results" / "metaworld_reusability.jsonl"
VARIANTS = {
    "full": [],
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
PERTURBATIONS = ("none", "position", "object", "semantic", "task")
SEEDS = (1, 2, 3)
HELD_OUT_SEED = 100_000  # the expert recordings use seeds 0 .. 1000·len(TASKS)


def cells() -> list[tuple[str, int, str]]:
    """(variant, seed, perturbation), most informative first: seed 1 of every variant on `none` and
    `position` (full CR trained worse than `use_thoughts=false` there: which component costs?),
    then seeds 2 and 3 of full CR and `use_thoughts=false`, then the rest."""
    first = [(v, SEEDS[0], p) for v in VARIANTS for p in ("none", "position")]
    then = [(v, s, p) for s in SEEDS[1:] for v in ("full", "no_thoughts") for p in ("none", "position")]
    rest = [(v, s, p) for s in SEEDS[1:] for v in list(VARIANTS)[2:] for p in ("none", "position")]
    rest += [(v, s, p) for s in SEEDS for v in VARIANTS for p in PERTURBATIONS[2:]]
    return first + then + rest


def rows(results: Path) -> list[dict]:
    return (
        [json.loads(line) for line in results.read_text().splitlines() if line.strip()]
        if results.exists()
        else []
    )


def append(results: Path, row: dict) -> None:
    results.parent.mkdir(parents=True, exist_ok=True)
    with results.open("a") as file:
        file.write(json.dumps(row) + "\n")


def git_commit() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], check=True, capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()


def train_variant(out: Path, variant: str, seed: int, steps: int) -> Path:
    """The variant's checkpoint: reused when complete, resumed when a run stopped half-way."""
    train_dir = out / f"{variant}-seed{seed}" / "train"
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    final = train_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    if final.exists():
        return checkpoint
    if checkpoint.exists():
        lerobot("lerobot-train", "--resume=true", f"--config_path={checkpoint / 'train_config.json'}")
    else:
        shutil.rmtree(train_dir, ignore_errors=True)
        flags = train_flags(out / "dataset", train_dir, steps, seed, save_freq=steps // 2)
        lerobot("lerobot-train", *flags, *VARIANTS[variant])
    return checkpoint


def run_cell(out: Path, variant: str, seed: int, perturbation: str, steps: int, episodes: int) -> dict:
    checkpoint = train_variant(out, variant, seed, steps)
    eval_dir = out / f"{variant}-seed{seed}" / f"eval-{perturbation}"
    shutil.rmtree(eval_dir, ignore_errors=True)
    start = time.time()
    lerobot("lerobot-eval", *eval_flags(checkpoint, eval_dir, TASKS, perturbation, episodes, episodes))
    info = json.loads((eval_dir / "eval_info.json").read_text())
    return {
        "variant": variant,
        "seed": seed,
        "perturbation": perturbation,
        "success": {task: group["pc_success"] for task, group in info["per_group"].items()},
        "episodes_per_task": episodes,
        "overall_success": info["overall"]["pc_success"],
        "train_steps": steps,
        "train_flags": VARIANTS[variant],
        "eval_seconds": round(time.time() - start),
        "commit": git_commit(),
    }


def score_reusability(out: Path, steps: int, variants: list[str], seeds: list[int]) -> None:
    """REUSABILITY rows for every trained checkpoint with thoughts: on held-out data, the teacher's
    L_verify and the student's own error from each code source (`consumers_of` its config)."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_cr.reusability import consumers_of, reusability_scores

    done = {(r["variant"], r["seed"], r["consumer"]) for r in rows(REUSABILITY)}
    for variant in variants:
        for seed in seeds:
            final = (
                out / f"{variant}-seed{seed}" / "train" / "checkpoints" / f"{steps:06d}" / "pretrained_model"
            )
            if not final.exists():
                continue
            for consumer in consumers_of(PreTrainedConfig.from_pretrained(final)):
                if (variant, seed, consumer) in done:
                    continue
                scores = reusability_scores(str(final), str(out / "held_out"), 8, 32, consumer)
                append(REUSABILITY, {"variant": variant, "seed": seed, **scores, "commit": git_commit()})
                print(f"reusability {variant} seed {seed}: {scores}", flush=True)


def fill(
    out: Path, steps: int, episodes: int, expert_episodes: int, variants: list[str], seeds: list[int]
) -> None:
    from record_metaworld import record

    if not (out / "dataset" / "meta" / "info.json").exists():
        record(out / "dataset", TASKS.split(","), expert_episodes)
    if not (out / "held_out" / "meta" / "info.json").exists():  # other seeds than the training data
        record(out / "held_out", TASKS.split(","), 3, seed=HELD_OUT_SEED, repo_id="local/held_out")
    score_reusability(out, steps, variants, seeds)
    done = {(r["variant"], r["seed"], r["perturbation"]) for r in rows(RESULTS)}
    for cell in cells():
        if cell in done or cell[0] not in variants or cell[1] not in seeds:
            continue
        row = run_cell(out, *cell, steps, episodes)
        append(RESULTS, row)
        print(f"{cell}: {row['overall_success']:.1f}% -> {RESULTS}", flush=True)
        score_reusability(out, steps, variants, seeds)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/ablations")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task")
    parser.add_argument("--expert-episodes", type=int, default=15, help="recorded per task")
    parser.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"comma list, a subset of {','.join(VARIANTS)}"
    )
    parser.add_argument(
        "--seeds", default=",".join(map(str, SEEDS)), help="comma list of training seeds, a subset of 1,2,3"
    )
    parser.add_argument("--report", action="store_true", help="render the table and plot from RESULTS")
    args = parser.parse_args()
    variants = args.variants.split(",")
    if unknown := sorted(set(variants) - set(VARIANTS)):
        parser.error(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    seeds = [int(seed) for seed in args.seeds.split(",")]
    if unknown := sorted(set(seeds) - set(SEEDS)):
        parser.error(f"--seeds: unknown {unknown}; choose from {list(SEEDS)}")
    if args.report:
        from render_ablations import render

        print(render(RESULTS))
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    fill(Path(args.out), args.steps, args.episodes, args.expert_episodes, variants, seeds)


if __name__ == "__main__":
    main()
