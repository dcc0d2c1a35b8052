"""The main job: CR learns Meta-World tasks from scripted experts, offline, on a CPU (~15 min, 2 cores).

Measured: 14 min on a fresh clone, 2 cores.

1. record expert episodes of a few tasks (benchmarks/record_metaworld.py),
2. train a tiny CR with stock `lerobot-train --policy.type=cr`,
3. evaluate it with stock `lerobot-eval --env.type=cr_metaworld` in distribution and under the
   `position` perturbation, and print the success table,
4. record its latent codes z on one scene for the original and the paraphrased instruction and
   write the reasoning plot (PCA of the z trajectories, coloured by time).

Each stage writes into --out and is skipped when its output is already there, so an
interrupted job continues where it stopped (delete --out to start over).

    MUJOCO_GL=egl python -m examples.metaworld_main --out outputs/metaworld   # from the repository root

The setting it shares with the benchmark grids (tasks, flags) is benchmarks/metaworld.py.
"""

import argparse
from pathlib import Path

from benchmarks.grid import evaluate, set_up_environment, train
from benchmarks.metaworld import TASKS, eval_flags, success_fields, success_table, train_flags


def success(
    checkpoint: Path, eval_dir: Path, tasks: str, perturbation: str, episodes: int, *extra, writes=()
):
    """Success rate per task, from lerobot-eval's eval_info.json (run once, then read back)."""
    flags = [*eval_flags(checkpoint, eval_dir, tasks, perturbation, episodes, episodes), *extra]
    return success_fields(evaluate(eval_dir, flags, writes)[0])["success"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/metaworld")
    parser.add_argument("--tasks", default=TASKS)
    parser.add_argument("--episodes", type=int, default=15, help="expert episodes per task")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=10, help="per task and perturbation")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    set_up_environment(render_threads=None)
    from benchmarks.record_metaworld import record_once
    from examples.reasoning_plot import plot_latent_trajectories

    out = Path(args.out)
    dataset = out / "dataset"
    record_once(dataset, args.tasks.split(","), args.episodes)
    checkpoint = train(out / "train", train_flags(dataset, out / "train", args.steps, args.seed), args.steps)

    results = {
        perturbation: success(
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
        codes[perturbation] = out / "reasoning" / f"{perturbation}.jsonl"  # appended to by the run
        flags = [f"--policy.latent_codes_file={codes[perturbation]}", "--env.episode_length=80"]
        success(checkpoint, out / "reasoning" / perturbation, scene_task, perturbation, 5, *flags,
                writes=[codes[perturbation]])  # fmt: skip
    plot = plot_latent_trajectories(codes, out / "reasoning" / "z_pca.png", title=scene_task)

    print(f"\nCR success (%) on Meta-World, {args.eval_episodes} episodes per task and perturbation:\n")
    print(table)
    print(f"\nreasoning plot: {plot}\ncheckpoint: {checkpoint}")


if __name__ == "__main__":
    main()
