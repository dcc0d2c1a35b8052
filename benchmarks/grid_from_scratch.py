"""CR against π0.5 and CR's ablations on Meta-World: the same data, steps and seeds; resumable, run by hand.

Every cell is (variant, training seed, perturbation, strength): train the variant with stock
lerobot-train (the main job's flags, benchmarks/metaworld.py), evaluate it with stock
lerobot-eval (`--env.type=cr_metaworld`) on the same episode seeds as every other cell, and
append one JSON line to the grid's results file. Cells already there are skipped and a trained
checkpoint is reused, so a grid fills over several sessions: stop it any time and run the same
command again. Two grids:
- `evidence` (EVIDENCE_RESULTS): `full` against `pi05_like` (π0.5 at our scale), trained with the
  same seed (the same data order) at one commit, at `none` and at the graded position shifts
  `STRENGTHS`, seed by seed; then the second tier (`SECOND_TIER`) at the same cells;
- `ablations` (ABLATION_RESULTS): the ablation grid of issues 1-13, `none` and the ungraded families.
Beside the rollouts, every trained checkpoint of the evidence grid gets, on expert episodes
recorded at `none` and at each graded strength, its held-out flow-matching error (COMPANION) and,
with thoughts, its error from another sample's z (EVIDENCE_REUSABILITY); no rollouts:
`--companion` scores the checkpoints already trained.
Run two processes on different seeds with OMP_NUM_THREADS=1 each (2 cores): each trains a
variant in ~5 min and evaluates a cell in ~2.5-4 min (benchmarks/README.md, "What a cell costs").

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python -m benchmarks.grid_from_scratch --seeds 1   # fill
    python -m benchmarks.grid_from_scratch --calibrate --variants pi05_like --seeds 1 \
        --strengths 0.05,0.1,0.2,0.3 --episodes 10   # eval only, rows to CALIBRATION
    python -m benchmarks.grid_from_scratch --report    # tables and curve -> benchmarks/README.md
    python -m benchmarks.grid_from_scratch --pending   # the cells still to run, nothing run
"""

import argparse
from pathlib import Path
from typing import NamedTuple

from benchmarks import grid
from benchmarks.grid import Cell, append, git_commit, pending
from benchmarks.metaworld import (
    ABLATION_RESULTS,
    CALIBRATION,
    COMPANION,
    EVIDENCE,
    EVIDENCE_RESULTS,
    EVIDENCE_REUSABILITY,
    REUSABILITY,
    SEEDS,
    TASKS,
    VARIANTS,
    cell_row,
    graded_shifts,
    held_out_root,
    record_held_out,
    run_dir,
    train_commit,
    train_variant,
    variant_checkpoint,
)

SECOND_TIER = ("no_thoughts", "no_gaussian_latent", "random_wae_init")
LEGACY = ("position", "object", "semantic", "task")  # ungraded: strength = ungraded_strength()
SECOND_TIER_SEEDS = SEEDS[:6]
OLD_SEEDS = SEEDS[:3]  # the ablation grid of issues 1-13


def ungraded_strength(perturbation: str) -> float:
    """The `strength` field of an ungraded family's rows: `position`'s margin (0.5), 1 for the
    others (their one setting); 0 is the training distribution (`none`)."""
    return 0.0 if perturbation == "none" else 0.5 if perturbation == "position" else 1.0


def evidence_cells() -> list[Cell]:
    """The cells of the evidence grid, most informative first: the pair (`EVIDENCE`) seed by
    seed, then the second tier on the first six seeds."""
    shifts = graded_shifts()
    evidence = [Cell(v, s, *shift) for s in SEEDS for v in EVIDENCE for shift in shifts]
    second = [Cell(v, s, *shift) for s in SECOND_TIER_SEEDS for v in SECOND_TIER for shift in shifts]
    return evidence + second


def ablation_cells() -> list[Cell]:
    """The ablation grid of issues 1-13: every variant but `pi05_like`, seeds 1-3, `none` and the
    ungraded families."""
    variants = [v for v in VARIANTS if v != "pi05_like"]
    return [
        Cell(v, s, p, ungraded_strength(p)) for s in OLD_SEEDS for v in variants for p in ("none", *LEGACY)
    ]


GRIDS = {"evidence": (EVIDENCE_RESULTS, evidence_cells), "ablations": (ABLATION_RESULTS, ablation_cells)}


def run_cell(
    out: Path, variant: str, seed: int, perturbation: str, strength: float, steps: int, episodes: int
) -> dict:
    checkpoint = train_variant(out, variant, seed, steps, VARIANTS[variant])
    eval_dir = run_dir(out, variant, seed) / f"eval-{perturbation}-{strength:g}"
    row = cell_row(checkpoint, eval_dir, variant, seed, perturbation, strength, episodes)
    return row | {"train_steps": steps, "train_flags": VARIANTS[variant]}


def calibrate(out: Path, steps: int, episodes: int, variants: list[str], seeds: list[int], strengths) -> None:
    """Eval only: each trained checkpoint of `variants` x `seeds` at each graded strength, rows
    appended to CALIBRATION (same fields as the grids' rows), to choose `STRENGTHS`."""
    cells = (Cell(v, s, "position_widened", x) for v in variants for s in seeds for x in strengths)
    for variant, seed, perturbation, strength in pending(CALIBRATION, cells, episodes_per_task=episodes):
        final = variant_checkpoint(out, variant, seed, steps)
        if not final.exists():
            print(f"calibrate: {variant} seed {seed} is not trained ({final}): skipped", flush=True)
            continue
        eval_dir = run_dir(out, variant, seed) / f"calibrate-{strength:g}"
        row = cell_row(final, eval_dir, variant, seed, perturbation, strength, episodes)
        append(CALIBRATION, row)
        print(f"calibrate {variant} seed {seed} s={strength}: {row['overall_success']:.1f}%", flush=True)


def score_companion(out: Path, steps: int, variants: list[str], seeds: list[int]) -> None:
    """COMPANION rows: each trained checkpoint's held-out flow-matching error on the experts'
    episodes at `none` and at each graded strength (no rollouts: `flow_matching_scores`)."""
    from lerobot_policy_cr.reusability import flow_matching_scores

    cells = (Cell(v, s, *shift) for v in variants for s in seeds for shift in graded_shifts())
    for cell in pending(COMPANION, cells):
        final = variant_checkpoint(out, cell.variant, cell.seed, steps)
        if not final.exists():
            continue
        error = flow_matching_scores(str(final), str(held_out_root(out, cell.strength)), 8, 32)
        trained_at = train_commit(run_dir(out, *cell[:2]))
        append(COMPANION, {**cell._asdict(), "fm_error": error, "train_commit": trained_at,
                           "commit": git_commit()})  # fmt: skip
        print(f"companion {cell.variant} seed {cell.seed} s={cell.strength}: {error:.4f}", flush=True)


def score_reusability(
    out: Path,
    steps: int,
    variants: list[str],
    seeds: list[int],
    results: Path,
    shifts: list[tuple[str, float]],
) -> None:
    """Rows of `results` for every trained checkpoint with thoughts, at each of `shifts`: on the
    held-out expert episodes of that shift (`held_out_root`), each consumer's flow-matching error
    from the student's own codes, another sample's and z = 0 (`reusability_scores`; the teacher's
    own-code error is L_verify). Is z read, and does it stay read under the shift?"""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_cr.reusability import consumers_of, reusability_scores

    for variant in variants:
        for seed in seeds:
            final = variant_checkpoint(out, variant, seed, steps)
            if not final.exists():
                continue
            consumers = consumers_of(PreTrainedConfig.from_pretrained(final))
            cells = (Scored(variant, seed, c, *shift) for c in consumers for shift in shifts)
            for cell in pending(results, cells):
                scores = reusability_scores(
                    str(final), str(held_out_root(out, cell.strength)), 8, 32, cell.consumer
                )
                fields = {k: v for k, v in cell._asdict().items() if k != "consumer"}
                trained_at = train_commit(run_dir(out, variant, seed))
                append(results, {**fields, **scores, "train_commit": trained_at,
                                 "commit": git_commit()})  # fmt: skip
                print(f"reusability {variant} seed {seed} s={cell.strength}: {scores}", flush=True)


def score_held_out(out: Path, grid_name: str, steps: int, variants: list[str], seeds: list[int]) -> None:
    """The no-rollout scores of every trained checkpoint: the ablation grid's reusability in
    distribution (REUSABILITY); the evidence grid's reusability (EVIDENCE_REUSABILITY) and
    flow-matching error (COMPANION) at `none` and at every graded strength."""
    if grid_name == "ablations":
        score_reusability(out, steps, variants, seeds, REUSABILITY, [("none", 0.0)])
        return
    score_reusability(out, steps, variants, seeds, EVIDENCE_REUSABILITY, graded_shifts())
    score_companion(out, steps, variants, seeds)


class Scored(NamedTuple):
    """A reusability row's cell: one consumer of a trained variant's codes, at one shift."""

    variant: str
    seed: int
    consumer: str
    perturbation: str
    strength: float


def fill(
    out: Path,
    grid_name: str,
    steps: int,
    episodes: int,
    expert_episodes: int,
    variants: list[str],
    seeds: list[int],
) -> None:
    from benchmarks.record_metaworld import record_once

    record_once(out / "dataset", TASKS.split(","), expert_episodes)
    record_held_out(out)  # other seeds than the training data, at every graded shift
    score_held_out(out, grid_name, steps, variants, seeds)
    results, cells = GRIDS[grid_name]
    for cell in pending(results, cells()):
        if cell.variant not in variants or cell.seed not in seeds:
            continue
        row = run_cell(out, *cell, steps, episodes)
        append(results, row)
        print(f"{tuple(cell)}: {row['overall_success']:.1f}% -> {results}", flush=True)
        score_held_out(out, grid_name, steps, variants, seeds)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", choices=sorted(GRIDS), default="evidence")
    parser.add_argument("--out", default=None, help="checkpoints and evals (default outputs/<grid>)")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task")
    parser.add_argument("--expert-episodes", type=int, default=15, help="recorded per task")
    parser.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"comma list, a subset of {','.join(VARIANTS)}"
    )
    parser.add_argument(
        "--seeds", default=",".join(map(str, SEEDS)), help="comma list of training seeds, 1-12"
    )
    parser.add_argument("--calibrate", action="store_true", help="eval trained checkpoints at --strengths")
    parser.add_argument("--strengths", default="0.05,0.1,0.2,0.3,0.5", help="with --calibrate")
    parser.add_argument(
        "--report", action="store_true", help="render the tables and plots from the results files"
    )
    parser.add_argument(
        "--pending", action="store_true", help="list the --grid's cells still to run, run none"
    )
    parser.add_argument(
        "--companion",
        action="store_true",
        help="only the no-rollout scores of trained checkpoints (held-out error, reusability)",
    )
    args = parser.parse_args()
    variants = args.variants.split(",")
    if unknown := sorted(set(variants) - set(VARIANTS)):
        parser.error(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    seeds = [int(seed) for seed in args.seeds.split(",")]
    if unknown := sorted(set(seeds) - set(SEEDS)):
        parser.error(f"--seeds: unknown {unknown}; choose from {list(SEEDS)}")
    if args.report:
        from benchmarks.render_grids import render_all

        print(render_all())
        return
    if args.pending:
        results, cells = GRIDS[args.grid]
        for cell in pending(results, cells()):
            if cell.variant in variants and cell.seed in seeds:
                print(tuple(cell))
        return
    grid.set_up_environment()
    out = Path(args.out or f"outputs/{args.grid}")
    if args.calibrate:
        strengths = [float(s) for s in args.strengths.split(",")]
        calibrate(out, args.steps, args.episodes, variants, seeds, strengths)
    elif args.companion:
        record_held_out(out)
        score_held_out(out, args.grid, args.steps, variants, seeds)
    else:
        fill(out, args.grid, args.steps, args.episodes, args.expert_episodes, variants, seeds)


if __name__ == "__main__":
    main()
